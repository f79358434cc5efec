"""The closed loop's decisions (procedure.correction) on the pure geometry, without a rig: which
insertions are measured part way and where, how far a re-planned branch is aimed inside its
target, and the continuation band a re-plan may use."""
from __future__ import annotations

import math

import pytest

from needlerig.planner import Step
from needlerig.procedure.closed_loop import BodyEstimate, arc_centre
from needlerig.procedure.correction import (
    MIN_CONTINUE_LEAD_MM,
    MIN_SHORT_LEAD_MM,
    PASS_MARGIN_MM,
    Correction,
    Course,
)
from needlerig.rig_config import CorrectionSection, ProcedureSection
from tests.support.needle_model import along, pose_after

R = 150.0


def _correction(**corr) -> Correction:
    return Correction(ProcedureSection(correction=CorrectionSection(**corr)))


@pytest.mark.parametrize(("length", "continuing", "first"), [
    (50.0, False, 28.0),                      # all but lead_mm (22)
    (50.0, True, 28.0),                       # the same going on from a target
    (25.0, False, 8.0),                       # short new branch: min_first_mm, then corrected over 17
    (8.0 + MIN_SHORT_LEAD_MM - 0.1, False, None),
    (12.0, True, 0.0),                        # short, going on from a target: measured before it moves
    (MIN_CONTINUE_LEAD_MM - 0.1, True, None),
])
def test_first_part(length: float, continuing: bool, first: float | None) -> None:
    got = _correction().first_part_mm(Step("insert", length_mm=length, target=1), continuing=continuing)
    assert got == (None if first is None else pytest.approx(first))


def test_no_split_without_correction_or_target() -> None:
    assert _correction(enabled=False).first_part_mm(Step("insert", length_mm=80.0, target=1)) is None
    assert _correction().first_part_mm(Step("insert", length_mm=80.0, target=None)) is None


def _branch_case(passes: bool):
    """A body 70 mm in (bevel left) and a re-plan that retracts 40 mm, rotates and inserts 45
    mm to target 1 (then on to target 2 without retracting, if ``passes``)."""
    executed = (Step("insert", length_mm=70.0),)
    body = BodyEstimate(100.0, 80.0, R, 0.0, 0)
    course = Course(executed, "left")
    args = course.args(body)
    head = [Step("retract", length_mm=40.0), Step("rotate", angle_deg=180.0),
            Step("insert", length_mm=45.0, target=1)]
    on = pose_after(*args[:3], list(executed) + head, R)[0]
    steps = head + ([Step("insert", length_mm=30.0, target=2)] if passes else [])
    targets = {1: (on.x, on.y)}
    if passes:
        nxt = pose_after(*args[:3], list(executed) + steps, R)[0]
        targets[2] = (nxt.x, nxt.y)
    return body, course, args, steps, targets


@pytest.mark.parametrize("passes", [False, True])
def test_a_replanned_branch_is_aimed_inside_its_target(passes: bool) -> None:
    c = _correction()
    body, course, args, steps, targets = _branch_case(passes)
    biased = c._biased(body, course, args, steps, targets, c.settings.min_turn_depth_mm)
    assert biased is not None and [s.op for s in biased] == [s.op for s in steps]
    pose, bevel = pose_after(*args[:3], list(course.steps) + biased[:2], R)
    centre = arc_centre(pose, bevel, R)
    inside = math.dist(targets[1], centre) - R
    want = PASS_MARGIN_MM if passes else c.settings.correction.margin_mm
    assert inside == pytest.approx(want, abs=1e-6) or inside == pytest.approx(want / 2, abs=1e-6)
    assert biased[2].length_mm - steps[2].length_mm <= 3.0  # BIAS_MAX_COST_MM


def test_a_short_branch_is_not_aimed() -> None:
    c = _correction(lead_mm=40.0)  # 45 mm < lead 40 + min_first 8: too short to aim
    body, course, args, steps, targets = _branch_case(False)
    assert c._biased(body, course, args, steps, targets, 2.0) is None


def test_band_follows_the_lead_and_radius() -> None:
    band = _correction().band(60.0)["band"]
    assert band.outside_mm == pytest.approx(0.75 * 22.0 ** 2 / 60.0) and band.full_mm == 22.0
    assert _correction(enabled=False).band(60.0) == {}


def _inside_case(inside_mm: float):
    """A needle 30 mm in, flipped, 18 mm further (the first part of an insertion), and its
    target 22 mm further on, ``inside_mm`` towards the centre of the present arc, where no flip
    can turn (a branch from the first arc, re-inserted without rotating, can)."""

    course = Course((Step("insert", length_mm=30.0), Step("rotate", angle_deg=180.0),
                     Step("insert", length_mm=18.0)), "left")
    body = BodyEstimate(100.0, 80.0, R, 0.0, 0)
    pose, bevel = Correction.model_tip(body, course)
    q = along(pose, 22.0, R, bevel)
    c = arc_centre(pose, bevel, R)
    u = (q.x - c[0], q.y - c[1])
    n = math.hypot(*u)
    target = (q.x - inside_mm * u[0] / n, q.y - inside_mm * u[1] / n)
    return body, course, pose, bevel, target


def test_a_target_inside_the_arc_is_reached_by_a_re_branch() -> None:
    c = _correction()
    body, course, pose, bevel, target = _inside_case(0.6)
    steps = c.choose_finish(body, course, pose, bevel, 1, target, {})
    assert steps[0].op == "retract" and steps[-1].op == "insert"
    end = pose_after((body.entry_x_mm, 0.0), body.angle_deg, course.start_bevel, list(course.steps) + steps,
                     R)[0]
    tol = c.settings.correction.continue_tolerance_mm
    assert math.hypot(end.x - target[0], end.y - target[1]) <= tol + 1e-6


def test_without_re_branch_the_straight_on_miss_is_taken(monkeypatch) -> None:
    import needlerig.procedure.correction as correction

    monkeypatch.setattr(correction, "REBRANCH_MISS_MM", float("inf"))
    body, course, pose, bevel, target = _inside_case(0.6)
    steps = _correction().choose_finish(body, course, pose, bevel, 1, target, {})
    assert [s.op for s in steps] == ["insert"] and steps[0].length_mm == pytest.approx(22.0, abs=1e-6)


def test_a_slight_inside_miss_is_not_worth_a_re_branch() -> None:
    """Below REBRANCH_MISS_MM the straight-on finish is taken (its miss stays within the aims)."""
    body, course, pose, bevel, target = _inside_case(0.2)
    steps = _correction().choose_finish(body, course, pose, bevel, 1, target, {})
    assert [s.op for s in steps] == ["insert"]


def test_at_a_turning_point_a_slight_inside_miss_is_re_branched() -> None:
    """Retracted to a turning point (the bevel flipped for the next branch), moving the branch point
    back along the track costs no damage yet: a finish that would miss by 0.2 mm (inside the new
    arc, where no flip turns) is re-branched instead (a straight-on insertion from a turning point
    missed by 0.6 mm in the realistic world where the model said 0.29)."""
    course = Course((Step("insert", length_mm=30.0), Step("rotate", angle_deg=180.0),
                     Step("insert", length_mm=40.0), Step("retract", length_mm=22.0),
                     Step("rotate", angle_deg=180.0)), "left")
    body = BodyEstimate(100.0, 80.0, R, 0.0, 0)
    pose, bevel = Correction.model_tip(body, course)
    q = along(pose, 22.0, R, bevel)
    c = arc_centre(pose, bevel, R)
    n = math.hypot(q.x - c[0], q.y - c[1])
    target = (q.x - 0.2 * (q.x - c[0]) / n, q.y - 0.2 * (q.y - c[1]) / n)
    corr = _correction()
    steps = corr.choose_finish(body, course, pose, bevel, 1, target, {})
    assert steps[0].op == "retract" and steps[-1].op == "insert", steps
    end = pose_after((body.entry_x_mm, 0.0), body.angle_deg, course.start_bevel, list(course.steps) + steps,
                     R)[0]
    tol = corr.settings.correction.continue_tolerance_mm
    assert math.hypot(end.x - target[0], end.y - target[1]) <= tol + 1e-6
    # not at a turning point (the tip at the end of an insertion): the straight-on finish stays
    body, course, pose, bevel, target = _inside_case(0.2)
    assert [s.op for s in corr.choose_finish(body, course, pose, bevel, 1, target, {})] == ["insert"]


def _beyond_case(inside_mm: float):
    """A needle 80 mm in (bevel left) at target 1, and target 2 on 22 mm further, ``inside_mm``
    towards the centre of the present arc: on the first branch, with no branch point behind the
    tip to go back to, and inside the circle, where no flip turns."""
    course = Course((Step("insert", length_mm=80.0, target=1),), "left")
    body = BodyEstimate(100.0, 80.0, R, 0.0, 0)
    pose, bevel = Correction.model_tip(body, course)
    q = along(pose, 22.0, R, bevel)
    c = arc_centre(pose, bevel, R)
    n = math.hypot(q.x - c[0], q.y - c[1])
    target = (q.x - inside_mm * (q.x - c[0]) / n, q.y - inside_mm * (q.y - c[1]) / n)
    return body, course, pose, bevel, target


def test_when_no_replan_reaches_a_target_just_inside_the_arc_it_goes_on_from_the_tip() -> None:
    """Harsh tuning seed 112: after P1, P2 (planned on the same arc) lay 0.26 mm inside the
    measured circle. The re-plan allows CONTINUE_INSIDE_MM only, and had faulted; going on along
    the arc misses by 0.26 mm, within the tolerance."""
    from needlerig.errors import PlanError

    c = _correction()
    body, course, pose, bevel, target = _beyond_case(0.26)
    with pytest.raises(PlanError):
        c.replan(body, course, {2: target})
    t, steps = c.go_on(body, course, pose, bevel, {2: target}, [2])
    assert t == 2 and [(s.op, s.target) for s in steps] == [("insert", 2)]
    assert steps[0].length_mm == pytest.approx(22.0, abs=1e-6)


def test_going_on_from_the_tip_refuses_a_miss_beyond_the_tolerance() -> None:
    from needlerig.errors import PlanError

    c = _correction()
    inside = c.settings.tolerance_mm + 0.2
    body, course, pose, bevel, target = _beyond_case(inside)
    with pytest.raises(PlanError, match=r"P2 cannot be reached .* misses it by"):
        c.go_on(body, course, pose, bevel, {2: target}, [2])


@pytest.mark.parametrize("flips", [False, True])
def test_the_look_margin_aims_inside_on_the_arc_the_finish_arrives_on(flips: bool) -> None:
    """inner_aim: the target moved margin_mm towards the centre of the finish's last arc (after its
    flip, the flipped one's), so the finish passes inside it and the look's flip corrects outwards."""
    from needlerig.planner.plan import flip
    from needlerig.procedure.closed_loop import inner_aim

    _, _, pose, bevel, _ = _inside_case(0.0)
    finish = [Step("insert", length_mm=12.0)] + (
        [Step("rotate", angle_deg=180.0), Step("insert", length_mm=9.0)] if flips else [])
    end = along(pose, 12.0, R, bevel)
    last = bevel
    if flips:
        last = flip(bevel)
        end = along(end, 9.0, R, last)
    target = (end.x, end.y)
    c = arc_centre(end, last, R)
    inner = inner_aim(pose, bevel, R, finish, target, 0.25)
    assert math.dist(inner, target) == pytest.approx(0.25, abs=1e-9)
    assert math.dist(inner, c) == pytest.approx(R - 0.25, abs=1e-9)
    with pytest.raises(ValueError, match="retract"):
        inner_aim(pose, bevel, R, [Step("retract", length_mm=3.0), *finish], target, 0.25)
