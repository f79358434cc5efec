"""The paper's Table I examples in the paper's configuration, and the issue's JSON numbers."""
import math

import pytest

from needlerig.planner import Constraints, plan
from tests.support.needle_model import assert_plan_hits


def close(a, b, tol):
    return abs(a - b) <= tol


def test_example_1_matches_table_and_issue():
    p = plan([(89.1, 68.2), (102.4, 64.0)], 157.0, order=[1, 2], bevel="left", entry_range_mm=(50, 150))
    d = p.to_dict()
    # the paper (pixels of 0.4265 mm): port 109.6, angle 93.6, T1 (106.1, 24.6), 71.9 / 47.0 / 39.7, 111.5
    assert close(d["entry_mm"][0], 109.6, 0.6)
    assert close(d["insertion_angle_deg"], 93.6, 0.5)
    (tx, ty), = d["turning_points_mm"]
    assert close(tx, 106.1, 0.6) and close(ty, 24.6, 0.6)
    lengths = [s.get("length_mm") for s in d["steps"]]
    assert [s["op"] for s in d["steps"]] == ["insert", "retract", "rotate", "insert"]
    assert close(lengths[0], 71.9, 0.6) and close(lengths[1], 47.0, 0.6) and close(lengths[3], 39.7, 0.6)
    assert close(d["tissue_damage_mm"], 111.5, 0.6)
    # our own full-precision numbers, as the issue states them
    assert round(d["entry_mm"][0], 2) == 109.41
    assert round(d["insertion_angle_deg"], 2) == 93.48
    assert round(lengths[0], 2) == 71.78 and round(lengths[1], 2) == 47.17 and round(lengths[3], 2) == 39.92
    assert round(d["tissue_damage_mm"], 1) == 111.7
    assert d["initial_bevel"] == "left" and d["order"] == [1, 2]
    assert_plan_hits(d)


def test_example_2_order_p2_p1_bevel_right():
    p = plan([(102.4, 61.0), (128.8, 68.7)], 124.8, order=[2, 1], bevel="right", entry_range_mm=(50, 150))
    d = p.to_dict()
    assert close(d["entry_mm"][0], 96.8, 0.6)
    assert close(d["insertion_angle_deg"], 82.7, 0.5)
    (tx, ty), = d["turning_points_mm"]
    assert close(tx, 99.6, 0.6) and close(ty, 14.6, 0.6)
    lengths = [s.get("length_mm") for s in d["steps"]]
    assert close(lengths[0], 77.0, 0.6) and close(lengths[1], 62.1, 0.6) and close(lengths[3], 46.7, 0.6)
    assert close(d["tissue_damage_mm"], 123.7, 0.6)
    assert d["order"] == [2, 1]
    assert_plan_hits(d)


def test_free_order_example_1_picks_p1_first():
    p = plan([(89.1, 68.2), (102.4, 64.0)], 157.0)
    assert p.order == (1, 2)
    assert_plan_hits(p.to_dict())


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_plans_hit_every_target(n):
    targets = [(60.0, 40.0), (95.0, 70.0), (130.0, 55.0), (80.0, 95.0)][:n]
    p = plan(targets, 150.0, entry_range_mm=(0, 200))
    assert p.turns <= n - 1
    assert_plan_hits(p.to_dict())


def test_round_trip():
    from needlerig.planner import Plan

    p = plan([(89.1, 68.2), (102.4, 64.0), (120.0, 90.0)], 157.0)
    assert Plan.from_dict(p.to_dict()).to_dict() == p.to_dict()


def test_target_on_earlier_track_is_reached_by_stopping_there():
    import math

    # two points on one arc from port (100, 0) at 80 deg, bevel left, r = 150, at s = 40 and 70
    r, h = 150.0, math.radians(80.0)

    def on_arc(s):
        return (100 + (math.sin(h + s / r) - math.sin(h)) * r, -(math.cos(h + s / r) - math.cos(h)) * r)

    p = plan([on_arc(70.0), on_arc(40.0), (150.0, 60.0)], r)
    d = p.to_dict()
    ops = [s["op"] for s in d["steps"]]
    # no zero-length insert after a rotation anywhere
    for a, b in zip(d["steps"], d["steps"][1:]):
        if a["op"] == "rotate":
            assert b["length_mm"] > 1e-3
    assert_plan_hits(d)
    # P2 and P1 lie on one arc from a port: the plan reaches them with consecutive inserts
    inserts = [s["target"] for s in d["steps"] if s["op"] == "insert"]
    i2 = inserts.index(2)
    assert ops.count("rotate") <= 1 or inserts[i2 + 1 : i2 + 2] == [1]


def test_constraints_are_respected():
    targets = [(89.1, 68.2), (102.4, 64.0), (120.0, 90.0)]
    free = plan(targets, 157.0)
    c = Constraints(angle_range_deg=(95.0, 150.0), max_depth_mm=150.0, min_turn_depth_mm=30.0)
    p = plan(targets, 157.0, constraints=c)
    assert 95.0 - 1e-9 <= p.insertion_angle_deg <= 150.0 + 1e-9
    assert all(y >= 30.0 - 1e-9 for _, y in p.turning_points_mm)
    depth = 0.0
    for s in p.steps:
        depth += s.length_mm if s.op == "insert" else -(s.length_mm or 0.0) if s.op == "retract" else 0.0
        assert depth <= 150.0 + 1e-9
    assert p.tissue_damage_mm >= free.tissue_damage_mm - 1e-9
    assert_plan_hits(p.to_dict())


def test_arc_longer_than_half_a_turn_when_constraints_demand_it():
    import math

    # a target just left of and under the surface, ports to its right, heading <= 30 deg:
    # only a long arc around the circle reaches it
    p = plan([(95.0, 2.0)], 50.0, entry_range_mm=(100, 110), constraints=Constraints(angle_range_deg=(0, 30)))
    assert p.steps[0].length_mm > math.pi * 50.0
    assert p.insertion_angle_deg <= 30.0 + 1e-9
    assert_plan_hits(p.to_dict())


def test_plan_arcs_end_at_their_targets():
    targets = [(60.0, 40.0), (95.0, 70.0), (130.0, 55.0)]
    p = plan(targets, 150.0, entry_range_mm=(0, 200))
    inserts = [s for s in p.steps if s.op == "insert"]
    arcs = p.arcs()
    assert len(arcs) == len(inserts)
    for arc, step in zip(arcs, inserts):
        assert arc.length_mm == step.length_mm
        x, y = targets[step.target - 1]
        assert math.dist(arc.end_mm, (x, y)) < 1e-6
        assert abs(math.dist(arc.start_mm, arc.center_mm) - 150.0) < 1e-9
