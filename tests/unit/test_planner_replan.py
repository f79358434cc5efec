"""Re-planning from the needle's real state."""
import pytest

from needlerig.errors import InfeasiblePlanError
from needlerig.planner import plan
from needlerig.planner.replan import replan
from tests.support.needle_model import NeedleIntegrator

TARGETS = [(60.0, 40.0), (95.0, 70.0), (130.0, 55.0)]


def run(entry, angle, bevel, r, steps):
    n = NeedleIntegrator(entry, angle, bevel, r)
    reached = {}
    for s in steps:
        if s.op == "insert":
            reached[s.target] = n.insert(s.length_mm)
        elif s.op == "retract":
            n.retract(s.length_mm)
        else:
            n.rotate(s.angle_deg)
    return reached


def test_replan_from_the_planned_state_keeps_the_plan():
    p = plan(TARGETS, 150.0, entry_range_mm=(0, 200))
    first = p.steps[0]
    assert first.op == "insert"
    rest = {k: TARGETS[k - 1] for k in p.order[1:]}
    rp = replan(p.entry_mm, p.insertion_angle_deg, p.initial_bevel, [first], 150.0, rest)
    assert rp.added_damage_mm == pytest.approx(p.tissue_damage_mm - first.length_mm, abs=1e-6)
    assert [s.op for s in rp.steps] == [s.op for s in p.steps[1:]]


@pytest.mark.parametrize("d_entry, d_angle, radius", [(0.5, 0.3, 150.0), (-0.4, -0.2, 147.0),
                                                      (0.2, 0.0, 153.0)])
def test_replan_on_the_real_body_hits_the_remaining_targets(d_entry, d_angle, radius):
    p = plan(TARGETS, 150.0, entry_range_mm=(0, 200))
    entry = (p.entry_mm[0] + d_entry, 0.0)
    angle = p.insertion_angle_deg + d_angle
    executed = [p.steps[0]]
    rest = {k: TARGETS[k - 1] for k in p.order[1:]}
    rp = replan(entry, angle, p.initial_bevel, executed, radius, rest)
    assert sorted(rp.order) == sorted(rest)
    reached = run(entry, angle, p.initial_bevel, radius, executed + list(rp.steps))
    for k in rest:
        assert abs(reached[k] - complex(*TARGETS[k - 1])) < 0.5  # 1e-6 unless reached by approach
    # the turning points lie on the real body: every insert after a rotate starts from it
    assert all(y >= 0 for _, y in rp.turning_points_mm)


def test_replan_infeasible_names_targets():
    with pytest.raises(InfeasiblePlanError, match="P2"):
        replan((100.0, 0.0), 90.0, "left", [plan([(100.0, 30.0)], 150.0).steps[0]], 150.0, {2: (900.0, 50.0)})
