"""The closed loop's pure geometry (no emulator needed; kept with the procedure's tests):
finishing options hit the target, the body fit recovers a known needle, the first arc's aim
leaves the target outside it, and the re-plan extends past a target when it must."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlerig.errors import PlanError
from needlerig.planner import Constraints, Step
from needlerig.planner.geometry import Pose, advance
from needlerig.planner.replan import replan
from needlerig.planner.steps import simulate
from needlerig.procedure.closed_loop import (
    BodyEstimate,
    arc_centre,
    biased_first_arc,
    body_points,
    finish_options,
    fit_body,
    replan_or_extend,
    z_options,
)

R = 60.0


def _end(pose: Pose, bevel: str, steps: list[Step]) -> Pose:
    lead = [Step("insert", length_mm=20.0)]
    start = advance(pose, -20.0, R, bevel)  # a body behind the pose, so that retracting is possible
    return simulate((start.x, start.y), math.degrees(start.heading_rad), bevel, lead + steps, R)[-1][0]


@settings(deadline=None, max_examples=60)
@given(h=st.floats(0.0, 2 * math.pi), left=st.booleans(), ahead=st.floats(4.0, 30.0),
       out=st.floats(-1.0, 3.0))
def test_finish_options_reach_the_target(h: float, left: bool, ahead: float, out: float) -> None:
    bevel = "left" if left else "right"
    pose = Pose(5.0, 7.0, h)
    c = arc_centre(pose, bevel, R)
    q = advance(pose, ahead, R, bevel)
    v = np.array([q.x, q.y]) - c
    target = tuple(c + v / np.linalg.norm(v) * (R + out))
    options = finish_options(pose, bevel, R, target, max_back_mm=19.0)
    assert options, "there is always at least the straight-on option"
    for miss, steps in options:
        end = _end(pose, bevel, steps)
        assert math.hypot(end.x - target[0], end.y - target[1]) == pytest.approx(miss, abs=1e-6)
        assert sum(1 for s in steps if s.op == "rotate") <= 1
    if out > 0.01:  # outside the present circle: an exact S-curve exists
        assert any(m == 0.0 for m, _ in options)
    for dh, steps in z_options(pose, bevel, R, target):
        end = _end(pose, bevel, steps)
        assert math.hypot(end.x - target[0], end.y - target[1]) < 1e-6
        assert sum(1 for s in steps if s.op == "rotate") == 2 and dh >= 0


def test_z_option_keeps_the_heading_for_a_small_shift() -> None:
    pose = Pose(0.0, 0.0, math.radians(80.0))
    q = advance(pose, 25.0, R, "left")
    c = arc_centre(pose, "left", R)
    v = np.array([q.x, q.y]) - c
    target = tuple(c + v / np.linalg.norm(v) * (R + 0.5))
    dh, _ = z_options(pose, "left", R, target)[0]
    assert dh < math.radians(2.0)


def test_body_fit_recovers_port_angle_and_radius() -> None:
    rng = np.random.default_rng(3)
    truth = (101.3, 84.2, 57.5)
    steps = [Step("insert", length_mm=60.0), Step("retract", length_mm=15.0), Step("rotate", angle_deg=180.0),
             Step("insert", length_mm=25.0)]
    track = body_points(*truth[:2], "left", steps, truth[2], spacing_mm=0.4)
    pose, _ = simulate((truth[0], 0.0), truth[1], "left", steps, truth[2])[-1]
    noisy = track + rng.normal(0.0, 0.05, track.shape)
    prior = BodyEstimate(100.0, 85.0, 60.0, 0.0, 0)
    est = fit_body(noisy, (pose.x, pose.y), steps, "left", prior, radius_prior_mm=60.0)
    assert est.entry_x_mm == pytest.approx(truth[0], abs=0.1)
    assert est.angle_deg == pytest.approx(truth[1], abs=0.2)
    assert est.radius_mm == pytest.approx(truth[2], abs=0.3)
    assert est.rms_mm < 0.08 and est.points > 100


def test_first_arc_aims_inside_the_target() -> None:
    target, margin = (102.4, 64.0), 1.6
    # the planned angle: the left arc from the port through the target
    from needlerig.planner import plan

    p = plan([target], R, entry_range_mm=(136.9, 137.1))
    angle, length = biased_first_arc(p.entry_mm, p.insertion_angle_deg, p.initial_bevel, R, target, margin)
    pose = Pose(p.entry_mm[0], 0.0, math.radians(angle))
    c = arc_centre(pose, p.initial_bevel, R)
    assert math.hypot(target[0] - c[0], target[1] - c[1]) - R == pytest.approx(margin, abs=1e-6)
    assert abs(angle - p.insertion_angle_deg) < 5.0 and 0 < length < 1.2 * p.steps[0].length_mm


def test_replan_extends_past_a_target_when_the_turn_lies_beyond_the_tip() -> None:
    targets = {1: (149.84500896925934, 49.75956255722774), 2: (115.08206963808081, 53.711292912462625)}
    executed = [Step("insert", length_mm=47.98), Step("rotate", angle_deg=180.0),
                Step("insert", length_mm=1.99), Step("rotate", angle_deg=180.0),
                Step("insert", length_mm=20.61)]
    cons = Constraints(entry_range_mm=(20.0, 230.0), max_depth_mm=140.0, min_turn_depth_mm=2.0)
    args = ((52.47, 0.0), 82.06, "right", executed, 54.76)
    with pytest.raises(PlanError):
        replan(*args, targets, constraints=cons)
    steps, added = replan_or_extend(args, targets, cons)
    assert steps[0].op == "insert" and steps[0].target is None and 0 < steps[0].length_mm <= 8.0
    assert {s.target for s in steps if s.op == "insert"} == {None, 1, 2} and added > steps[0].length_mm
