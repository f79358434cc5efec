"""The needle in the tissue: insert, measure (and correct mid-course), retract, rotate, withdraw, done.

An insertion journals its absolute targets before it moves (``insert segments`` note), so that
a restarted controller finishes it with the same absolute moves; with the closed loop it stops
``lead_mm`` short to measure (:func:`midcourse`: re-estimate the body, choose the finish, run
it). After every measurement the closed loop re-plans the remaining targets on the measured body
(:func:`replan_remaining`). In the gel (issue 21) every rotation goes past by the tip's roll lag
expected at its depth and comes back (:func:`rotation`), and at a target the closed loop inserts
on to the bead the tip pushes ahead of it (:func:`approach`).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import replace
from typing import Any

import numpy as np

from needlerig.errors import PlanError, RigError, VisionError
from needlerig.planner import Step
from needlerig.planner.geometry import Bevel, Pose
from needlerig.planner.plan import flip
from needlerig.procedure.closed_loop import BodyEstimate, inner_aim, local_tip_pose
from needlerig.procedure.context import Context, PhaseFunction
from needlerig.procedure.correction import (
    APPROACH_MAX_MM,
    APPROACH_MOVED_MM,
    APPROACH_STEPS,
    approach_mm,
)
from needlerig.procedure.journal import FINISH_NOTE, INSERT_NOTE, REENTRY_NOTE
from needlerig.procedure.machine import Firing, phase_name
from needlerig.procedure.motion import Segment
from needlerig.procedure.phases.calibration import calibration_fit, torsion_fit
from needlerig.procedure.phases.progress import finish_step, journal_plan, pop_step, take_resume
from needlerig.procedure.sensing import Measurement
from needlerig.procedure.states import State
from needlerig.text import describe_step

__all__ = ["BEAD_MATCH_MM", "CALLBACKS", "approach", "beads_seen", "decide_reentry", "go_on_from_tip",
           "midcourse", "nearest", "replan_remaining", "rotation", "run_measure", "second_look_cut",
           "tip_pose"]

#: the closed loop's last correction aims at the bead seen within this distance of its target (mm)
BEAD_MATCH_MM = 2.0


def on_enter_inserting(ctx: Context, firing: Firing) -> None:
    k, p = ctx.knowledge, ctx.knowledge.progress
    assert k.plan is not None
    resume = take_resume(ctx)
    step = pop_step(ctx)
    p.current_target = step.target
    if resume is not None:
        ctx.say(f"insert: continuing step {resume.index} ({resume.what})")
        ctx.motion.start(resume.segments, "reached")
        return
    depth = ctx.depth_now()
    segs: list[Segment] = []
    bevel_deg = None
    if not p.executed:  # outside the tissue: set the initial bevel first
        bevel_deg = ctx.bevel_angle(k.plan.initial_bevel)
        segs.append(Segment("bevel", bevel_deg))
    else:
        want = ctx.bevel_angle(ctx.current_bevel())
        off = hub_off_deg(ctx, want)
        if abs(off) > HUB_TOLERANCE_DEG:
            # a rotation cut short by a restart left the hub part way through its settling swings
            # (its drive finished the swing it was given): settle again at the bevel's angle
            bevel_deg = want
            segs += rotation(ctx, want, None, depth)
            ctx.say(f"insert: the hub is {off:+.2f} deg off the {ctx.current_bevel()} bevel's angle "
                    "(a rotation cut short): settling it there first")
    length = float(step.length_mm or 0.0)
    # going on from a reached target (on its arc, or rotated at the tip), or from a turning point it
    # retracted to: the needle's body up to the tip is in view, so a short insertion is measured
    # before it moves and finished from where the tip really is (its branch point found on the track)
    moved = [st for st in p.executed if st.op != "rotate"]
    continuing = bool(moved) and moved[-1].op in ("insert", "retract")
    first = ctx.correction.first_part_mm(step, continuing=continuing) if ctx.closed_loop else None
    first_depth = None if first is None else depth + first
    if first is not None:
        if first > 0:
            segs.append(Segment("depth", depth + first, step=Step("insert", length_mm=first, target=None)))
        segs.append(Segment("measure", label="midcourse", target=step.target))
    else:
        segs.append(Segment("depth", depth + length,
                            step=Step("insert", length_mm=length, target=step.target)))
    # before any move: the absolute targets of this step, so that a restarted controller
    # can finish it with the same absolute moves (recovery.resume)
    ctx.note(INSERT_NOTE, index=p.active_step, target=step.target, start_depth_mm=depth,
             bevel_deg=bevel_deg, first_depth_mm=first_depth, end_depth_mm=depth + length,
             split=first is not None)
    ctx.say(f"insert: {length:.2f} mm "
            + (f"towards P{step.target}" if step.target else "past the target, to turn")
            + ("" if first is None else " (measuring first)" if first == 0
               else f" (stopping {length - first:.3g} mm before it to measure)"))
    ctx.motion.start(segs, "reached")


def run_measure(ctx: Context, seg: Segment) -> None:
    """The motion's ``on_measure``: a ``measure`` segment of the calibration or a mid-course stop."""
    if seg.label == "calibration":
        calibration_fit(ctx)
    elif seg.label == "torsion" and seg.target is not None:
        torsion_fit(ctx, seg.target)
    elif seg.label == "midcourse" and seg.target is not None:
        midcourse(ctx, seg.target)
    elif seg.label == SECOND_LOOK and seg.target is not None:
        midcourse(ctx, seg.target, second=True)
    else:
        raise RigError(f"unknown measurement segment {seg.label!r}")


def tip_branch(course: Any) -> tuple[float, Bevel]:
    """The branch the tip lies on: how long (mm) it is up to the tip and the bevel that cut it.
    A rotation starts a new branch where the tip is; a retraction goes back along the track, onto
    the branch that cut that part of it."""
    depth, bevel = 0.0, course.start_bevel
    starts: list[tuple[float, Bevel]] = [(0.0, bevel)]  # (depth where a branch began, its bevel)
    for st in course.steps:
        if st.op == "insert":
            if starts[-1][1] != bevel:  # the first insertion after a rotation: a new branch
                starts.append((depth, bevel))
            depth += float(st.length_mm or 0.0)
        elif st.op == "retract":
            depth -= float(st.length_mm or 0.0)
            while len(starts) > 1 and starts[-1][0] >= depth:
                starts.pop()
        elif st.op == "rotate":
            bevel = flip(bevel)
    return depth - starts[-1][0], starts[-1][1]


def estimate_body(ctx: Context, track_mm: np.ndarray, tip_mm: tuple[float, float]) -> BodyEstimate:
    k = ctx.knowledge
    assert k.plan is not None and k.radius_mm is not None
    prior = k.body or BodyEstimate(k.plan.entry_mm[0], k.aim_angle_deg or k.plan.insertion_angle_deg,
                                   k.radius_mm, 0.0, 0)
    k.body = ctx.correction.estimate_body(track_mm, tip_mm, k.course(), prior, k.radius_mm)
    return k.body


def tip_pose(ctx: Context, est: BodyEstimate, track: np.ndarray, tip_mm: tuple[float, float]
             ) -> tuple[Pose, Bevel]:
    """Where the tip is and the bevel it has now: the course run on the fitted body, its heading
    and place then fitted on the track's last part, on the branch the tip lies on (cut by that
    branch's bevel), when that fit holds."""
    course = ctx.knowledge.course()
    pose, bevel = ctx.correction.model_tip(est, course)
    branch_mm, cut_by = tip_branch(course)
    local = local_tip_pose(track, tip_mm, cut_by, est.radius_mm, pose, branch_mm)
    if local is not None:
        ctx.note("local tip", model=[pose.x, pose.y, math.degrees(pose.heading_rad)],
                 local=[local.x, local.y, math.degrees(local.heading_rad)])
        pose = local
    return pose, bevel


#: the label of the finish's second look (CorrectionSection.second_look_mm)
SECOND_LOOK = "second look"
#: a finish's last insertion is split for a second look only when it is at least this much (mm)
#: longer than the second look's distance
SECOND_LOOK_MIN_PART_MM = 4.0


def second_look_cut(finish: list[Step], look_mm: float) -> tuple[int, float] | None:
    """Where a finish stops for its second look, ``look_mm`` before its target along its
    insertions: (index of the insertion it falls on, how far that one goes first), the steps after
    it left to the second look's finish (a flip ahead of it too: the look then sees the needle
    before it flips, not only after). None: no second look (``look_mm`` 0, or the insertions
    shorter than ``look_mm + SECOND_LOOK_MIN_PART_MM``)."""
    lengths = [(i, float(st.length_mm or 0.0)) for i, st in enumerate(finish) if st.op == "insert"]
    total = sum(n for _, n in lengths)
    if look_mm <= 0 or total < look_mm + SECOND_LOOK_MIN_PART_MM:
        return None
    stop, run = total - look_mm, 0.0
    for i, n in lengths:
        if run + n >= stop - 1e-9:
            return i, max(0.0, stop - run)
        run += n
    return None


def midcourse(ctx: Context, target: int, second: bool = False) -> None:
    """Measure part way, re-estimate the body, and finish the insertion on the real state. The
    finish stops ``second_look_mm`` before the target for a ``second`` look (one more measurement
    and finish from there) when it is long enough (:func:`second_look_cut`). Before any target is
    reached, a first target that no finish reaches, or only with a miss beyond ``reenter_miss_mm``,
    is entered again (:func:`decide_reentry`); after one, a target that no finish reaches (within
    the tolerance) is entered again with the rest."""
    k = ctx.knowledge
    assert k.targets_mm is not None
    m, track = ctx.measure("midcourse", target)
    est = estimate_body(ctx, track, m.tip_mm)
    m = replace(m, fit=est.to_dict())
    ctx.record_measurement(m)
    course = k.course()
    pose, bevel = tip_pose(ctx, est, track, m.tip_mm)
    aim = aim_at_bead(ctx, target)
    corr = ctx.settings.correction
    try:
        finish, miss = ctx.correction.finish_and_miss(est, course, pose, bevel, target, aim,
                                                      k.remaining(besides=target))
        if may_reenter(ctx) and not entry_reached(ctx) and miss > corr.reenter_miss_mm:
            raise PlanError(f"P{target}: the best finish from the needle's track misses it by {miss:.2f} mm "
                            f"(more than reenter_miss_mm {corr.reenter_miss_mm:g})")
    except PlanError as exc:
        if not may_reenter(ctx):
            raise
        decide_reentry(ctx, est, exc)
        return  # the insertion ends here; measuring withdraws the needle (trigger reenter)
    look = corr.second_look_mm
    cut = None if second else second_look_cut(finish, look)
    margin = corr.look_margin_mm
    if cut is not None and margin > 0 and all(st.op != "retract" for st in finish):
        # a second look follows: aim inside the target, which the look's flip corrects outwards
        # whichever way the needle drifts meanwhile (no flip corrects inwards)
        inner = inner_aim(pose, bevel, est.radius_mm, finish, aim, margin)
        try:
            biased = ctx.correction.choose_finish(est, course, pose, bevel, target, inner,
                                                  k.remaining(besides=target))
        except PlanError:
            biased = None
        biased_cut = None if biased is None else second_look_cut(biased, look)
        if biased is not None and biased_cut is not None:
            finish, cut = biased, biased_cut
    split = cut is not None
    if cut is None:  # the finish ends at the target
        last = max(i for i, st in enumerate(finish) if st.op == "insert")
        finish[last] = replace(finish[last], target=target)
    else:  # or stops short of it for the second look, on whichever of its insertions that falls
        i, part = cut
        finish = finish[:i] + ([replace(finish[i], length_mm=part, target=None)] if part > 0 else [])
    depth = ctx.depth_now()
    segs: list[Segment] = []
    for st in finish:
        if st.op in ("insert", "retract"):
            length = float(st.length_mm or 0.0)
            depth += length if st.op == "insert" else -length
            segs.append(Segment("depth", depth, step=st))
        else:
            bevel = flip(bevel)
            segs += rotation(ctx, ctx.bevel_angle(bevel), Step("rotate", angle_deg=180.0), depth)
    if split:
        segs.append(Segment("measure", label=SECOND_LOOK, target=target))
    flips = sum(1 for s in finish if s.op == "rotate")
    k.extra_turns += flips
    ctx.note(FINISH_NOTE, index=k.progress.active_step, target=target, flips=flips,
             segments=[sg.to_dict() for sg in segs], second_look=second)
    ctx.say(f"  {'second look' if second else 'mid-course'}: tip ({m.tip_mm[0]:.2f}, {m.tip_mm[1]:.2f}) mm, "
            f"fit port x {est.entry_x_mm:.2f} "
            f"angle {est.angle_deg:.2f} r {est.radius_mm:.2f} (rms {est.rms_mm:.3f} mm); finish "
            + ", ".join(describe_step(s) for s in finish) + (f" (+{flips} turn)" if flips else "")
            + (f", then a second look {look:g} mm before it" if split else ""))
    assert not ctx.motion.has_queued
    ctx.motion.run(deque(segs))  # the finishing moves run now, within this phase


#: before an insertion the hub must be this close (deg) to its bevel's angle (0.007 deg a microstep)
HUB_TOLERANCE_DEG = 0.05


def may_reenter(ctx: Context) -> bool:
    """Whether a target out of reach from the track may be entered again (``correction.reenter``,
    fewer than ``max_reentries`` re-entries so far)."""
    corr = ctx.settings.correction
    return corr.reenter and ctx.knowledge.reentries < corr.max_reentries


def entry_reached(ctx: Context) -> bool:
    """Whether this entry of the needle reached a target already (a re-entry's plan visits only
    the targets the withdrawn insertion had not reached)."""
    k = ctx.knowledge
    assert k.plan is not None
    return any(t in k.reached for t in k.plan.order)


def decide_reentry(ctx: Context, est: BodyEstimate, why: PlanError, at: str = "mid-course") -> None:
    """A target out of reach from the needle's track (``why``). Before this entry reached any: its
    whole body is one arc from where it entered, and the target lies inside that arc's circle,
    where no flip turns, or the best finish would miss it by more than ``reenter_miss_mm`` (the
    needle entered off its plan: placed off the port or at another angle than set). After a
    target: no plan from the track and no finish from the tip reaches the rest. Only another
    entry reaches them: journaled (a restart plans again once the needle is out), the needle
    withdrawn, the targets not yet reached planned again for the operator to align once more
    (``correction.reenter``; the withdrawn insertion's damage counts, its targets stay reached).
    ``at``: where it was decided (what the operator is told)."""
    k = ctx.knowledge
    assert k.plan is not None
    damage = float(sum(st.length_mm or 0.0 for st in k.progress.executed if st.op == "insert"))
    k.reentry = {"reason": str(why), "damage_mm": damage, "radius_mm": est.radius_mm}
    ctx.note(REENTRY_NOTE, reason=str(why), damage_mm=damage, entry_x_mm=est.entry_x_mm,
             angle_deg=est.angle_deg, radius_mm=est.radius_mm, reached=sorted(k.reached))
    ctx.say(f"  {at}: {why}: the needle entered at port x {est.entry_x_mm:.2f} mm, angle "
            f"{est.angle_deg:.2f} deg (planned {k.plan.entry_mm[0]:.2f} mm, "
            f"{k.aim_angle_deg or k.plan.insertion_angle_deg:.2f} deg): withdrawing it to enter again for "
            + ", ".join(f"P{n}" for n in k.remaining()) + f" ({damage:.2f} mm inserted)")


def rotation(ctx: Context, to_deg: float, step: Step | None, depth_mm: float) -> list[Segment]:
    """The hub to ``to_deg`` (from the other bevel's angle): first past it by the roll lag
    expected at ``depth_mm`` and back (torsion compensation, issue 21), else straight there."""
    left = ctx.bevel_angle("left")
    from_deg = left if to_deg != left else ctx.bevel_angle("right")
    path = ctx.correction.rotation_path_deg(from_deg, to_deg, depth_mm)
    return [Segment("bevel", a) for a in path] + [Segment("bevel", to_deg, step=step)]


def aim_at_bead(ctx: Context, target: int) -> tuple[float, float]:
    """The aim of a mid-course correction: the target's bead as seen in the measurement's own
    frame (the tip and the bead through the same mapping: a residual calibration error
    cancels), else the stored target (with a note)."""
    k = ctx.knowledge
    assert k.targets_mm is not None
    stored = k.targets_mm[target - 1]
    frame = ctx.sensing.last_frame
    seen: tuple[float, float] | None = None
    why = "no frame"
    if frame is not None:
        try:
            beads = [tuple(b.mm) for b in ctx.sensing.beads(frame)]
            seen = nearest(beads, stored, BEAD_MATCH_MM)
            why = f"no bead within {BEAD_MATCH_MM:g} mm of it"
        except VisionError as exc:
            why = f"bead detection failed ({exc})"
    if seen is None:
        ctx.note("bead aim", target=target, stored_mm=list(stored), seen_mm=None, why=why)
        ctx.say(f"  mid-course: P{target}'s bead not seen in the frame ({why}): aiming at the stored target")
        return stored
    shift = math.hypot(seen[0] - stored[0], seen[1] - stored[1])
    ctx.note("bead aim", target=target, stored_mm=list(stored), seen_mm=list(seen), shift_mm=shift)
    ctx.say(f"  mid-course: P{target}'s bead seen at ({seen[0]:.2f}, {seen[1]:.2f}) mm in the same frame "
            f"({shift:.3f} mm from the stored target): aiming at it")
    return seen


def replan_remaining(ctx: Context, track: np.ndarray | None = None,
                     tip_mm: tuple[float, float] | None = None) -> None:
    """Re-plan the remaining targets on the body the needle really made (closed loop). When no
    plan from the track reaches them (a target a little inside the present circle, where no flip
    turns, with no branch point behind the tip to go back to), go on from the tip seen in
    ``track`` to the next target that a finish reaches within the tolerance (:func:`go_on_from_tip`)."""
    k = ctx.knowledge
    remaining = k.remaining()
    if not remaining:
        k.progress.queue = []
        return
    if k.body is None:
        return
    est = k.body
    try:
        steps = ctx.correction.replan(est, k.course(), remaining)
    except PlanError as exc:
        if track is None or tip_mm is None:
            raise
        steps = go_on_from_tip(ctx, est, track, tip_mm, remaining, exc)
    k.progress.queue = steps
    ctx.replans += 1
    ctx.note("re-plan", steps=[s.to_dict() for s in steps], entry_x_mm=est.entry_x_mm,
             angle_deg=est.angle_deg, radius_mm=est.radius_mm)
    journal_plan(ctx, steps)
    k.radius_mm = est.radius_mm
    ctx.say("  re-plan on the measured body (port x %.2f, angle %.2f deg, r %.2f mm): %s"
            % (est.entry_x_mm, est.angle_deg, est.radius_mm, ", ".join(describe_step(s) for s in steps)))


def go_on_from_tip(ctx: Context, est: BodyEstimate, track: np.ndarray, tip_mm: tuple[float, float],
                   remaining: dict[int, tuple[float, float]], failed: PlanError) -> list[Step]:
    """When the re-plan ``failed``: ``Correction.go_on`` from the tip seen, the remaining targets
    tried in the order of the plan's queue."""
    k = ctx.knowledge
    pose, bevel = tip_pose(ctx, est, track, tip_mm)
    queued = [st.target for st in k.progress.queue if st.target in remaining]
    order = list(dict.fromkeys([*queued, *sorted(remaining)]))
    try:
        target, steps = ctx.correction.go_on(est, k.course(), pose, bevel, remaining, order)
    except PlanError as exc:
        raise PlanError(f"{failed}; {exc}") from None
    ctx.say(f"  re-plan: {failed}; going on from the tip to P{target}")
    return steps


def on_enter_measuring(ctx: Context, firing: Firing) -> None:
    k = ctx.knowledge
    target = k.progress.current_target
    finish_step(ctx)
    if k.reentry is not None:  # decided at the mid-course measurement (decide_reentry)
        ctx.fire("reenter")
        return
    m, track = ctx.measure("target" if target is not None else "waypoint", target)
    aim = None
    if ctx.closed_loop and target is not None:
        m, track, aim = approach(ctx, target, m, track)
    if ctx.closed_loop:
        est = estimate_body(ctx, track, m.tip_mm)
        m = replace(m, fit=est.to_dict())
    ctx.record_measurement(m)
    if target is None:  # an insertion past a target, to turn where the rest can be reached
        ctx.say(f"measure: tip ({m.tip_mm[0]:.2f}, {m.tip_mm[1]:.2f}) mm past the target")
    else:
        assert k.targets_mm is not None
        k.reached[target] = m
        t = aim or k.targets_mm[target - 1]  # the bead where it is now, if seen
        err = math.hypot(m.tip_mm[0] - t[0], m.tip_mm[1] - t[1])
        true_txt = ""
        if m.true_tip_mm is not None:
            true_err = math.hypot(m.true_tip_mm[0] - t[0], m.true_tip_mm[1] - t[1])
            true_txt = f", true tip error {true_err:.3f} mm"
        ctx.say(f"measure: P{target} tip ({m.tip_mm[0]:.2f}, {m.tip_mm[1]:.2f}) mm, measured error "
                f"{err:.3f} mm" + true_txt)
        tolerance = ctx.settings.tolerance_mm
        if ctx.closed_loop and err > tolerance:
            # the closed loop promises the target: a miss beyond the tolerance is not "done"
            raise RigError(f"P{target} missed: the measured tip is {err:.2f} mm from it (tolerance "
                           f"{tolerance:g} mm): both axes stopped, the operator decides")
    if ctx.closed_loop:
        try:
            replan_remaining(ctx, track, m.tip_mm)
        except PlanError as exc:
            if target is None or k.body is None or not may_reenter(ctx):
                raise
            decide_reentry(ctx, k.body, exc, "re-plan")  # no way on reaches the rest: enter again for them
            ctx.fire("reenter")
            return
    ctx.fire("measured")


def approach(ctx: Context, target: int, m: Measurement, track: np.ndarray
             ) -> tuple[Measurement, np.ndarray, tuple[float, float] | None]:
    """At a target (closed loop): the tip pushes its bead ahead (issue 21), so insert on to the
    bead as the measurement's frame shows it (correction.approach_mm) and measure again; the
    other targets follow their beads as seen. Returns the last measurement, its track and the
    bead seen (None: not seen)."""
    k = ctx.knowledge
    assert k.targets_mm is not None
    bead = None
    total, last = 0.0, math.inf
    unoccluded = k.targets_mm[target - 1]  # where the bead was seen before the needle came
    for i in range(APPROACH_STEPS + 1):
        seen = beads_seen(ctx)
        k.targets_mm = tuple((nearest(seen, t, BEAD_MATCH_MM) or t) if n != target - 1 else t
                             for n, t in enumerate(k.targets_mm))
        found = nearest(seen, k.targets_mm[target - 1], BEAD_MATCH_MM)
        if found is not None and math.dist(found, unoccluded) <= APPROACH_MOVED_MM:
            found = unoccluded  # not pushed: the sighting without the tip over it is the better one
        elif bead is not None:
            # seen before the last insertion on and not now: the tip lies over it, where it was seen
            ctx.note("bead hidden", target=target, last_seen_mm=list(bead))
            ctx.say(f"  approach: P{target}'s bead is hidden under the tip: taken where it was last seen")
            return m, track, bead
        bead = found
        more = None if bead is None or i == APPROACH_STEPS else approach_mm(track, bead)
        # the gap must shrink (a bead pushed ahead gains less than the tip), and in all no
        # more than APPROACH_MAX_MM: else what is seen is not a bead the tip pushes
        if more is None or more >= 0.7 * last or total + more > APPROACH_MAX_MM:
            return m, track, bead
        total, last = total + more, more
        ctx.say(f"  approach: P{target}'s bead is {more:.2f} mm ahead of the tip: inserting on")
        done = ctx.motion.run(deque([Segment("depth", ctx.depth_now() + more,
                                             step=Step("insert", length_mm=more, target=target))]))
        ctx.motion.moving = False  # the move ended (or an abort stopped it)
        if not done:
            return m, track, bead
        m, track = ctx.measure("target", target)
    return m, track, bead


def beads_seen(ctx: Context) -> list[tuple[float, float]]:
    """The beads in the last measurement's frame (tissue mm; empty if none or no frame)."""
    frame = ctx.sensing.last_frame
    if frame is None:
        return []
    try:
        return [(float(b.mm[0]), float(b.mm[1])) for b in ctx.sensing.beads(frame)]
    except VisionError:
        return []


def on_enter_at_target(ctx: Context, firing: Firing) -> None:
    pass


def on_enter_retracting(ctx: Context, firing: Firing) -> None:
    resume = take_resume(ctx)
    step = pop_step(ctx)
    if resume is not None:
        ctx.say(f"retract: continuing step {resume.index} ({resume.what})")
        ctx.motion.start(resume.segments, "reached")
        return
    depth = ctx.depth_now() - float(step.length_mm or 0.0)
    ctx.say(f"retract: {step.length_mm:.2f} mm to depth {depth:.2f} mm")
    ctx.motion.start(turn_before_retract(ctx, depth) + [Segment("depth", depth, step=step)], "reached")


def turn_before_retract(ctx: Context, to_depth_mm: float) -> list[Segment]:
    """When the retraction leads to a rotation (the plan's next step) that the torsion compensation
    settles (``correction.rotate_before_retract``): the hub moves, here, to the next bevel's angle
    through its settling swings, and the retraction follows. Moving along itself releases part of
    the windup the settling leaves (issue 21; ~0.1 of the static windup, whose sign and size no
    overhead camera sees), so the tip starts its new branch closer to the hub's roll; the rotation
    step then finds the hub there (:func:`on_enter_rotating`). None of it without the compensation,
    or when the rotation is not next."""
    queue = ctx.knowledge.progress.queue
    here = ctx.depth_now()
    if not (ctx.settings.correction.rotate_before_retract and queue and queue[0].op == "rotate"
            and here > to_depth_mm):
        return []
    old = course_bevel(ctx)
    to = ctx.bevel_angle(flip(old))
    path = ctx.correction.rotation_path_deg(ctx.bevel_angle(old), to, here)
    if not path:
        return []
    ctx.say(f"  retract: the bevel turned {flip(old)} first, {here:.2f} mm in the gel (its settling "
            f"swings), so that the way back releases what they leave of the windup")
    return [Segment("bevel", a) for a in path] + [Segment("bevel", to)]


def course_bevel(ctx: Context) -> Bevel:
    """The bevel of the executed course, not the hub's: the hub's angle can be the next bevel's
    already (turned before a retraction, or by a restart mid-swing)."""
    return ctx.knowledge.course().end_bevel


def hub_off_deg(ctx: Context, angle_deg: float) -> float:
    """How far (deg, -180..180) the hub is from ``angle_deg``."""
    return (ctx.the_rig().bevel_deg() - angle_deg + 180.0) % 360.0 - 180.0


def on_enter_rotating(ctx: Context, firing: Firing) -> None:
    finish_step(ctx)
    queue = ctx.knowledge.progress.queue
    if queue and queue[0].op == "rotate":
        step = pop_step(ctx)
        new = flip(course_bevel(ctx))
        to = ctx.bevel_angle(new)
        if abs(hub_off_deg(ctx, to)) <= HUB_TOLERANCE_DEG:  # turned and settled before the retraction
            ctx.say(f"rotate: 180 deg (bevel {new}): made before the retraction")
            ctx.motion.start([Segment("bevel", to, step=step)], "reached")
        else:
            ctx.say(f"rotate: 180 deg (bevel {new})")
            ctx.motion.start(rotation(ctx, to, step, ctx.depth_now()), "reached")
    else:  # a plan may retract without flipping: nothing to turn
        ctx.motion.start([], "reached")


def on_enter_aligned_for_next(ctx: Context, firing: Firing) -> None:
    finish_step(ctx)


def on_enter_withdrawing(ctx: Context, firing: Firing) -> None:
    ctx.knowledge.progress.resume = None
    ctx.say("withdraw: back to the port" + (", to enter again" if firing.trigger == "reenter" else ""))
    depth = ctx.depth_now()
    ctx.motion.start([Segment("depth", 0.0, step=Step("retract", length_mm=depth) if depth > 0 else None)],
                     "reached")


def on_enter_done(ctx: Context, firing: Firing) -> None:
    k = ctx.knowledge
    k.progress.queue = []
    ctx.say("done: needle withdrawn")
    if k.plan is not None:
        tips = [k.reached[t].tip_mm for t in sorted(k.reached)]
        loop = "closed" if ctx.closed_loop else "open"
        try:
            ctx.sensing.plot(k.executed_plan(), "result.png", measured_mm=tips or None,
                             title=f"{loop} loop: executed steps (model) and measured tips",
                             **ctx.obstacle_kwargs(shapes=True))
        except ValueError as exc:
            # an aborted move made part of a step that is not an executed step: the withdrawal then
            # retracts more than the recorded insertions. A drawing never faults the rig.
            ctx.say(f"done: no result plot ({exc}: the procedure was interrupted)")
    if k.reentry is not None:
        ctx.fire("replan")


def nearest(points: Any, to: Any, within_mm: float) -> tuple[float, float] | None:
    """The point of ``points`` nearest to ``to`` if it lies within ``within_mm``, else None."""
    best = min(points, key=lambda p: math.hypot(p[0] - to[0], p[1] - to[1]), default=None)
    if best is None or math.hypot(best[0] - to[0], best[1] - to[1]) > within_mm:
        return None
    return float(best[0]), float(best[1])


CALLBACKS: dict[str, PhaseFunction] = {
    phase_name(State.inserting): on_enter_inserting, phase_name(State.measuring): on_enter_measuring,
    phase_name(State.at_target): on_enter_at_target, phase_name(State.retracting): on_enter_retracting,
    phase_name(State.rotating): on_enter_rotating,
    phase_name(State.aligned_for_next): on_enter_aligned_for_next,
    phase_name(State.withdrawing): on_enter_withdrawing, phase_name(State.done): on_enter_done,
}
