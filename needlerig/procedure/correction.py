"""The closed loop's decisions: how the procedure plans, aims, splits, re-plans and finishes on the
needle body it measures.

:mod:`needlerig.procedure.closed_loop` holds the pure geometry (body fit, finishes, biased aims);
this module decides when and how to use it, from the procedure's settings
(``procedure.correction``, ``min_turn_depth_mm`` ...) and the course so far (the executed steps and
the bevel they started with). It never touches the rig, the camera or the journal:
:class:`~needlerig.procedure.procedure.Procedure` feeds it and carries out what it returns.

Numbers (mm unless named): :data:`PLAN_TURN_MARGIN_MM`, :data:`RELAXED_TURN_DEPTH_MM`,
:data:`TURN_COST_MM`, :data:`REBRANCH_MISS_MM`, :data:`AIM_EXTRA_MM`, :data:`MISS_COST_PER_MM`,
:data:`UNREACHABLE_COST_MM`, :data:`BACK_MARGIN_MM`, :data:`CONTINUE_INSIDE_MM`,
:data:`OUTSIDE_GAIN`, :data:`MIN_CONTINUE_LEAD_MM`, :data:`MIN_SHORT_LEAD_MM`,
:data:`PASS_MARGIN_MM`, :data:`BIAS_MAX_COST_MM`.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from needlerig.errors import PlanError
from needlerig.planner import Constraints, Plan, Step, search
from needlerig.planner.geometry import Pose
from needlerig.planner.plan import Bevel, flip
from needlerig.procedure.closed_loop import (
    BodyEstimate,
    biased_branch,
    biased_first_arc,
    finish_options,
    fit_body,
    new_branch,
    replan_or_extend,
    z_options,
)
from needlerig.rig_config import ProcedureSection
from needlerig.text import describe_step

_LOG = logging.getLogger(__name__)

#: the shallowest turning point (tissue y, mm) a re-plan may use when the configured one is infeasible
RELAXED_TURN_DEPTH_MM = 0.5
#: closed loop: how much deeper (mm) than ``min_turn_depth_mm`` the initial plan keeps its turning
#: points, so that a re-plan on the real body still finds them inside the allowed depth
PLAN_TURN_MARGIN_MM = 3.0
#: how much tissue damage (mm) one extra turn is worth when choosing a mid-course finish
TURN_COST_MM = 3.0
#: closed loop: a mid-course finish that would miss by more than this (mm; the target lies inside
#: the present arc, where no flip can turn) is replaced by retracting to a branch point on the
#: track and re-inserting, if that pays (it costs the re-inserted length in damage)
REBRANCH_MISS_MM = 0.3
#: the first insertion is aimed to the inner side of its target only when it is this much longer
#: (mm) than the mid-course lead and the shortest first part together
AIM_EXTRA_MM = 5.0
#: a finish's miss beyond the tolerance costs this much damage (mm) per mm: a miss outweighs any length
MISS_COST_PER_MM = 1000.0
#: the cost (mm) of a finish from whose body the remaining targets cannot be planned
UNREACHABLE_COST_MM = 1e6
#: a finish may retract at most the last insertion's length less this (mm) before it flips
BACK_MARGIN_MM = 1.0
#: a re-plan may reach a target by inserting further on the present arc when the target lies
#: this close (mm) to its circle on the inner side (no flip can correct inwards)
CONTINUE_INSIDE_MM = 0.1
#: ... and up to OUTSIDE_GAIN * l**2 / r outside it (a one-flip finish over the last l mm shifts
#: the path outwards by up to about l**2 / r; l = lead_mm, or the whole insertion if shorter)
OUTSIDE_GAIN = 0.75
#: the shortest insertion on from a reached target that is measured first and finished (mm)
MIN_CONTINUE_LEAD_MM = 3.0
#: the shortest length (mm) a new branch shorter than lead_mm + min_first_mm is corrected over
#: (after its first min_first_mm; it is not aimed inside its target)
MIN_SHORT_LEAD_MM = 10.0
#: a re-planned branch that goes on to another target without retracting is aimed only this
#: much (mm) inside its first one (a larger aim turns the way on away from the next)
PASS_MARGIN_MM = 0.5
#: the most insertion (mm) a branch's aim inside its target may add; else half the margin, else none
BIAS_MAX_COST_MM = 3.0
#: torsion (issue 21): the calibration's two branches, each this long (mm) past the calibration depth
TORSION_BRANCH_MM = 35.0
#: the largest over-rotation (deg) of a compensated rotation
MAX_OVER_ROTATION_DEG = 90.0
#: a measured lag below this (deg) is not compensated (within the measurement's noise)
MIN_LAG_DEG = 0.5
#: the settling dither (``torsion_settle`` "dither"): the hub swings about the new angle, first on
#: past it by DITHER_START times the expected static windup S (the calibration measures the lag
#: after a turn, 0.85-1 of it) plus DITHER_START_PLUS_DEG, then to either side in turn, each swing
#: DITHER_RATIO of the one before, while it is above DITHER_END times S (a swing of less than
#: 0.85 S no longer turns the tip) and DITHER_END_DEG. Measured on the stick-slip of
#: sim_firmware.needle (windups 2-40 deg, kinetic 0.85 of the static): the tip ends within 0.124 S
#: of the new angle, median 0.05 S, in ~17 swings, whether the estimate of S is half or twice
#: the truth; going past once by the estimate and back: within 0.26 S at +-20 % (as good as the
#: estimate); 1.5 S, 0.85 and down to 0.5 deg: within 0.25 S at half the truth, ~24 swings
DITHER_START = 2.0
DITHER_START_PLUS_DEG = 4.0
DITHER_RATIO = 0.9
DITHER_END = 0.4
DITHER_END_DEG = 0.5
#: and never more than this (deg): a hub left part way by a restart still reads on its bevel's side
DITHER_MAX_DEG = 80.0
#: the approach to a bead the tip pushes ahead of it (issue 21): insert on while the bead seen in
#: the frame lies more than APPROACH_MIN_MM ahead of the tip (and at most APPROACH_MAX_MM, within
#: APPROACH_SIDE_MM of the tip's line), at most APPROACH_STEPS times
APPROACH_MIN_MM = 0.04
APPROACH_MAX_MM = 3.0
APPROACH_SIDE_MM = 0.6
APPROACH_STEPS = 4
#: a bead seen within this (mm) of where it was seen before the needle came (unoccluded) has not
#: been pushed: the tip lying over it hides part of it and shifts its fitted centre ~0.1-0.2 mm
#: ahead (in a stream's JPEG frame), so the approach aims at the unoccluded sighting instead
APPROACH_MOVED_MM = 0.3


def journaled_lag_deg_per_mm(measurements: Any) -> float | None:
    """The roll lag per mm in the gel of the last journaled ``torsion`` measurement that has one
    (journal measurement records: ``kind`` and ``values``), else None."""
    lag = None
    for m in measurements:
        fit = (m.get("values") or {}).get("fit") if m.get("kind") == "torsion" else None
        if isinstance(fit, dict) and fit.get("lag_deg_per_mm") is not None:
            lag = float(fit["lag_deg_per_mm"])
    return lag


def tip_direction(track_mm: np.ndarray) -> np.ndarray | None:
    """The measured tip's direction (unit, tissue x y) from the last 3 mm of ``track_mm`` (None: no
    direction)."""
    pts = np.asarray(track_mm, dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return None
    tip = pts[-1]
    back = pts[np.hypot(*(pts - tip).T) >= 3.0]
    t = tip - (back[-1] if len(back) else pts[0])
    norm = float(np.hypot(*t))
    return None if norm <= 0 else t / norm


def approach_mm(track_mm: np.ndarray, bead_mm: tuple[float, float]) -> float | None:
    """How much further to insert to reach a bead that lies ahead of the measured tip (the last
    point of ``track_mm``) along the tip's direction (from its last 3 mm), or None (not ahead,
    too far, too far aside, or already reached)."""
    t = tip_direction(track_mm)
    if t is None:
        return None
    tip = np.asarray(track_mm, dtype=float).reshape(-1, 2)[-1]
    rel = np.asarray(bead_mm, dtype=float) - tip
    along = float(rel @ t)
    side = abs(float(rel[0] * t[1] - rel[1] * t[0]))
    if not APPROACH_MIN_MM < along <= APPROACH_MAX_MM or side > APPROACH_SIDE_MM:
        return None
    return along


@dataclass(frozen=True)
class Course:
    """What the needle did so far: the executed steps from the port and the bevel they began with."""

    steps: tuple[Step, ...]
    start_bevel: Bevel

    @property
    def end_bevel(self) -> Bevel:
        """The bevel after the steps (the start bevel flipped by each rotation)."""
        flips = sum(1 for st in self.steps if st.op == "rotate")
        return self.start_bevel if flips % 2 == 0 else flip(self.start_bevel)

    def args(self, body: BodyEstimate) -> tuple[tuple[float, float], float, Bevel, list[Step], float]:
        """The ``planner.replan`` arguments for this course on ``body``."""
        return ((body.entry_x_mm, 0.0), body.angle_deg, self.start_bevel, list(self.steps), body.radius_mm)


class Correction:
    """The closed-loop decisions under ``settings`` (module doc); ``say`` prints a progress line."""

    def __init__(self, settings: ProcedureSection, say: Callable[[str], None] = lambda text: None) -> None:
        self.settings = settings
        self.say = say
        #: what every plan, re-plan and finish keeps its track away from (the file form, tissue mm),
        #: and by how much: the configured ones until the operator sets others (set_obstacles)
        self.obstacles: tuple[dict[str, Any], ...] = tuple(o.to_dict() for o in settings.obstacles)
        self.clearance_mm: float = settings.clearance_mm
        #: the tip's roll lag per mm of needle in the gel (deg/mm), measured by the calibration
        #: insertion (None: not measured, no compensation)
        self.lag_deg_per_mm: float | None = None

    # ------------------------------------------------------------ torsion (issue 21)
    @property
    def torsion_compensation(self) -> bool:
        return bool(self.settings.correction.torsion_compensation)

    def set_lag(self, lag_deg: float, depth_mm: float, spread_deg: float = 0.0) -> None:
        """The calibration measured a roll lag ``lag_deg`` (its two branches ``spread_deg`` apart
        either way) after rotations at ``depth_mm`` in the gel: the friction grows with the length
        in the gel, so later lags scale with their depth. The estimate is used even when it is
        not larger than its spread: a tip held by a static friction S lags a hub that turns by a
        windup w0 <= S; going past by X and coming back leaves it |X - w0| off while X <= w0 + S,
        and beyond that it follows the hub back and is left behind by at most S, so no X >= 0
        does worse than none (the 4-10 deg lags at 100 mm of soft gels are measured at 45 mm
        to within their own size, and were left uncompensated: 2.6 mm out of the plane on a
        tuning seed). ``spread_deg`` is kept for the record only."""
        self.lag_deg_per_mm = max(0.0, float(lag_deg)) / float(depth_mm)

    def restore_torsion(self, measurements: Any) -> None:
        """The lag from a journaled ``torsion`` measurement (after a restart), if any."""
        lag = journaled_lag_deg_per_mm(measurements)
        if lag is not None:
            self.lag_deg_per_mm = lag

    def over_rotation_deg(self, from_deg: float, to_deg: float, depth_mm: float) -> float:
        """How far past ``to_deg`` (deg, signed along the rotation) a rotation from ``from_deg`` at
        ``depth_mm`` in the gel goes before coming back: the lag expected there, so that the tip,
        which lags the hub by it, ends at ``to_deg`` (coming back by less than the windup does not
        turn the tip). 0 when not compensating, outside the gel or for a small lag."""
        lag = self.lag_deg_per_mm
        if not self.torsion_compensation or lag is None or depth_mm <= 0 or to_deg == from_deg:
            return 0.0
        over = min(lag * depth_mm, MAX_OVER_ROTATION_DEG)
        if over < MIN_LAG_DEG:
            return 0.0
        return math.copysign(over, to_deg - from_deg)

    def rotation_path_deg(self, from_deg: float, to_deg: float, depth_mm: float) -> list[float]:
        """The hub angles (deg) a rotation from ``from_deg`` to ``to_deg`` at ``depth_mm`` in the gel
        passes through before it ends at ``to_deg`` (not included): with the torsion compensation
        the settling dither (``torsion_settle`` "dither": swings about ``to_deg``, the first one on
        past it in the rotation's direction) or the one over-rotation ("over"); none outside the
        gel or without a measured lag; "over" also none for a lag too small to matter. The dither
        settles the tip even when the measured lag is within its noise (a lag of 5 deg at 100 mm
        measures 0.1 +- 3 deg at 45 mm): its swings start DITHER_START_PLUS_DEG past and end at
        DITHER_END_DEG, whatever the estimate (held-out seed 5099 had been left 3 deg behind the
        hub after a rotation at 57 mm, and its next 47 mm branch ended 1 mm out of the plane)."""
        if self.settings.correction.torsion_settle == "over":
            over = self.over_rotation_deg(from_deg, to_deg, depth_mm)
            return [to_deg + over] if over else []
        lag = self.lag_deg_per_mm
        if not self.torsion_compensation or lag is None or depth_mm <= 0 or to_deg == from_deg:
            return []
        # the lag measured after a turn is 0.85-1 of the static windup
        windup = min(lag * depth_mm, MAX_OVER_ROTATION_DEG) / 0.925
        amp = min(DITHER_START * windup + DITHER_START_PLUS_DEG, DITHER_MAX_DEG)
        end = max(DITHER_END * windup, DITHER_END_DEG)
        side = math.copysign(1.0, to_deg - from_deg)
        path = []
        while amp > end:
            path.append(to_deg + side * amp)
            side, amp = -side, amp * DITHER_RATIO
        return path

    def constraints(self) -> Constraints:
        s = self.settings
        return Constraints(entry_range_mm=(s.entry_range_mm[0], s.entry_range_mm[1]),
                           max_depth_mm=s.max_depth_mm,
                           min_turn_depth_mm=s.min_turn_depth_mm, obstacles=self.obstacles,
                           clearance_mm=self.clearance_mm,
                           radius_tolerance=s.plan_radius_tolerance_pct / 100.0)

    def clear_of_obstacles(self, body: BodyEstimate, course: Course) -> Callable[[list[Step]], bool]:
        """A test of steps after ``course`` on ``body``: they keep the clearance from the obstacles,
        or at least come no nearer to them than the track already is (the real body may have come
        closer than planned: a finish must not make it worse). Always true without obstacles."""
        if not self.obstacles:
            return lambda steps: True
        from needlerig.planner.clearance import track_clearance
        from needlerig.planner.search import obstacles_of

        shapes, clearance, _tol = obstacles_of(self.constraints())
        head = ((body.entry_x_mm, 0.0), body.angle_deg, course.start_bevel)
        before, _i, _low = track_clearance(shapes, *head, list(course.steps), body.radius_mm)
        floor = min(clearance, before) - 1e-9

        def keeps(steps: list[Step]) -> bool:
            after, _i, _low = track_clearance(shapes, *head, list(course.steps) + list(steps), body.radius_mm)
            return after > 0 and after >= floor

        return keeps

    # ------------------------------------------------------------------ before the needle moves
    def initial_plan(self, targets_mm: list[tuple[float, float]], radius_mm: float, *,
                     closed_loop: bool) -> Plan:
        """The plan to execute. In closed loop, turning points are first kept PLAN_TURN_MARGIN_MM
        deeper than the configured ``min_turn_depth_mm``: an optimal plan often turns exactly at
        that limit near the port, and the real body (aimed inside for the correction, placed with
        an error) then needs its turning point shallower than any re-plan may use. Falls back to
        the configured constraints when the stricter ones leave no plan."""
        cons = self.constraints()
        entry = tuple(self.settings.entry_range_mm)
        if closed_loop and cons.min_turn_depth_mm is not None and PLAN_TURN_MARGIN_MM > 0:
            strict = replace(cons, min_turn_depth_mm=cons.min_turn_depth_mm + PLAN_TURN_MARGIN_MM)
            try:
                return search.plan(targets_mm, radius_mm, constraints=strict, entry_range_mm=entry)
            except PlanError:
                pass
        return search.plan(targets_mm, radius_mm, constraints=cons, entry_range_mm=entry)

    def aim(self, plan: Plan, first: Step, radius_mm: float) -> tuple[float, Step]:
        """(insertion angle, first step) to align with: with the mid-course correction on and a long
        enough first insertion, aimed ``margin_mm`` to the inner side of its target (a flip can then
        correct outwards); else the plan's own."""
        corr = self.settings.correction
        if corr.enabled and first.op == "insert" and first.target is not None \
                and (first.length_mm or 0.0) >= corr.lead_mm + corr.min_first_mm + AIM_EXTRA_MM:
            angle, length = biased_first_arc(plan.entry_mm, plan.insertion_angle_deg, plan.initial_bevel,
                                             radius_mm, plan.targets_mm[first.target - 1], corr.margin_mm)
            return angle, replace(first, length_mm=length)
        return plan.insertion_angle_deg, first

    def first_part_mm(self, step: Step, *, continuing: bool = False) -> float | None:
        """How far an insertion goes before its mid-course measurement (None: in one go): all
        but ``lead_mm`` of it; one shorter than ``lead_mm + min_first_mm`` goes ``min_first_mm``
        when at least MIN_SHORT_LEAD_MM are then left to correct over. ``continuing``: it goes
        on from a reached target (on its arc, or rotated at the tip) or from a turning point it
        retracted to: the body up to the tip is in view, so a short one (at least
        MIN_CONTINUE_LEAD_MM) is measured before it moves (first part 0) and finished from there."""
        corr = self.settings.correction
        length = float(step.length_mm or 0.0)
        if not corr.enabled or step.target is None:
            return None
        if length >= corr.lead_mm + corr.min_first_mm:
            return length - corr.lead_mm
        if continuing and length >= MIN_CONTINUE_LEAD_MM:
            return 0.0
        if length >= corr.min_first_mm + MIN_SHORT_LEAD_MM:
            return corr.min_first_mm
        return None

    def band(self, radius_mm: float) -> dict[str, Any]:
        """The re-plan's continuation band (planner.replan's ``band``): a target up to
        ``OUTSIDE_GAIN * l**2 / r`` outside the present arc's circle is reached by inserting on,
        l being the length over which the mid-course finish corrects (``lead_mm``, or the whole
        insertion when it is shorter: :meth:`first_part_mm`); inside it, only within
        CONTINUE_INSIDE_MM (no flip corrects inwards). Without the correction: the planner's
        symmetric tolerance."""
        from needlerig.planner.replan import ContinueBand

        corr = self.settings.correction
        if not corr.enabled:
            return {}
        return {"band": ContinueBand(CONTINUE_INSIDE_MM, OUTSIDE_GAIN * corr.lead_mm ** 2 / radius_mm,
                                     full_mm=corr.lead_mm, min_mm=MIN_CONTINUE_LEAD_MM)}

    # ------------------------------------------------------------------ after a measurement
    @staticmethod
    def estimate_body(track_mm: np.ndarray, tip_mm: tuple[float, float], course: Course, prior: BodyEstimate,
                      radius_prior_mm: float) -> BodyEstimate:
        """Port x, insertion angle and radius that explain the observed track."""
        return fit_body(track_mm, tip_mm, list(course.steps), course.start_bevel, prior,
                        radius_prior_mm=radius_prior_mm)

    @staticmethod
    def model_tip(body: BodyEstimate, course: Course) -> tuple[Pose, Bevel]:
        """Where the course leaves the tip on ``body`` (pose and bevel)."""
        from needlerig.planner.steps import simulate

        poses = simulate((body.entry_x_mm, 0.0), body.angle_deg, course.start_bevel, list(course.steps),
                         body.radius_mm)
        return poses[-1]

    def replan(self, body: BodyEstimate, course: Course,
               remaining: dict[int, tuple[float, float]]) -> list[Step]:
        """The remaining targets re-planned on the body the needle really made."""
        args = course.args(body)
        band = self.band(body.radius_mm)
        min_turn_y = self.settings.min_turn_depth_mm
        try:
            try:
                steps, _ = replan_or_extend(args, remaining, self.constraints(), **band)
            except PlanError:
                # turning points may have moved towards the surface on the real body: allow them
                # down to RELAXED_TURN_DEPTH_MM (still inside the tissue) before giving up
                shallowest = min(RELAXED_TURN_DEPTH_MM, self.settings.min_turn_depth_mm or 0.0)
                relaxed = replace(self.constraints(), min_turn_depth_mm=shallowest)
                steps, _ = replan_or_extend(args, remaining, relaxed, **band)
                min_turn_y = shallowest
                self.say(f"  re-plan: turning point allowed down to y = {relaxed.min_turn_depth_mm:g} mm")
            biased = self._biased(body, course, args, steps, remaining, min_turn_y)
            if biased is not None:
                steps = biased
        except PlanError as exc:
            _LOG.debug("re-plan failed from %r for %r", args, remaining)
            raise PlanError(f"re-plan from the measured needle body failed: {exc}") from None
        return steps

    def _biased(self, body: BodyEstimate, course: Course, args: tuple, steps: list[Step],
                remaining: dict[int, tuple[float, float]], min_turn_y: float | None) -> list[Step] | None:
        """``steps`` with the new branch at their head moved (its turning point) so that it
        passes inside its target by a margin a flip over its lead corrects outwards: the
        configured ``margin_mm``, PASS_MARGIN_MM when the branch goes on to another target
        without retracting (a larger aim there spoils the way on), nothing for a branch
        shorter than ``lead_mm + min_first_mm`` (it is measured and corrected only if it must);
        half the margin (then a quarter) if the full one costs more than BIAS_MAX_COST_MM of insertion
        or is not found (the turning point it needs is off the track), else unbiased (None): an
        unbiased branch arrives with its target inside its circle about every other time, where
        no flip reaches it (harsh tuning seed 18: a 66 mm branch found with 0.4 mm only)."""
        corr = self.settings.correction
        head = new_branch(steps)
        if not corr.enabled or corr.margin_mm <= 0 or head is None:
            return None
        length = float(steps[head].length_mm or 0.0)
        if length < corr.lead_mm + corr.min_first_mm:
            return None
        passes = head + 1 < len(steps) and steps[head + 1].op in ("insert", "rotate")
        margin = min(corr.margin_mm, PASS_MARGIN_MM) if passes else corr.margin_mm
        target = steps[head].target
        if target is None:  # a branch that reaches no target is not aimed
            return None
        for m in (margin, 0.5 * margin, 0.25 * margin):
            biased = biased_branch(args, steps, remaining[target], m,
                                   min_turn_y_mm=-math.inf if min_turn_y is None else min_turn_y)
            if biased is None or float(biased[head].length_mm or 0.0) - length > BIAS_MAX_COST_MM:
                continue
            if self._branch_fits(body, course, biased[:head + 1]):
                return biased
        return None

    def _branch_fits(self, body: BodyEstimate, course: Course, branch: list[Step]) -> bool:
        """A biased branch (retract, [rotate,] insert) is split for its mid-course measurement,
        stays within ``max_depth_mm`` and keeps the obstacles' clearance."""
        from needlerig.planner.clearance import max_depth_of

        s = self.settings
        return self.first_part_mm(branch[-1]) is not None \
            and (s.max_depth_mm is None or max_depth_of([*course.steps, *branch]) <= s.max_depth_mm) \
            and self.clear_of_obstacles(body, course)(branch)

    def choose_finish(self, body: BodyEstimate, course: Course, pose: Pose, bevel: Bevel, target: int,
                      target_mm: tuple[float, float], rest: dict[int, tuple[float, float]]) -> list[Step]:
        """The finishing steps that pay (:meth:`finish_and_miss`)."""
        return self.finish_and_miss(body, course, pose, bevel, target, target_mm, rest)[0]

    def finish_and_miss(self, body: BodyEstimate, course: Course, pose: Pose, bevel: Bevel, target: int,
                        target_mm: tuple[float, float], rest: dict[int, tuple[float, float]]
                        ) -> tuple[list[Step], float]:
        """The finishing steps that pay: the smallest miss first, then the least damage for this and
        the remaining targets ``rest`` (each option is tried by re-planning the rest on its body);
        and the miss (mm) the model predicts for them."""
        last = course.steps[-1] if course.steps and course.steps[-1].op == "insert" else None
        back = 0.0 if last is None else max(0.0, (last.length_mm or 0.0) - BACK_MARGIN_MM)
        options = finish_options(pose, bevel, body.radius_mm, target_mm, max_back_mm=back)
        options += [(0.0, steps) for _dh, steps in z_options(pose, bevel, body.radius_mm, target_mm)]
        keeps = self.clear_of_obstacles(body, course)
        options = [(m, st) for m, st in options if keeps(st)]
        tol = self.settings.correction.continue_tolerance_mm
        # at a turning point (retracted to it): moving the branch point along the track costs
        # nothing yet, so the re-planned branch is weighed against a finish that would miss
        moved = [st.op for st in course.steps if st.op != "rotate"]
        at_turn = bool(moved) and moved[-1] == "retract"
        if not options or min(m for m, _ in options) > (tol if at_turn else REBRANCH_MISS_MM):
            options += self._rebranch_options(body, course, target, target_mm, tol)
        if not options:
            raise PlanError(f"P{target} cannot be reached from the measured needle state"
                            + (" while keeping the clearance from the obstacles" if self.obstacles else ""))
        best = None
        for miss, steps in options:
            cost = MISS_COST_PER_MM * (0.0 if miss <= tol else miss) \
                + sum(st.length_mm or 0.0 for st in steps if st.op == "insert") \
                + TURN_COST_MM * sum(1 for st in steps if st.op == "rotate")
            if rest:
                try:
                    longer = Course(course.steps + tuple(steps), course.start_bevel)
                    _, added = replan_or_extend(longer.args(body), rest, self.constraints(),
                                                **self.band(body.radius_mm))
                    cost += added
                except (PlanError, ValueError):
                    cost += UNREACHABLE_COST_MM  # the rest would be unreachable from this body
            _LOG.debug("finish option %s: miss %.3f cost %.2f", [describe_step(x) for x in steps], miss, cost)
            if best is None or cost < best[0]:
                best = (cost, miss, steps)
        assert best is not None
        _, miss, steps = best
        if miss > self.settings.tolerance_mm:
            raise PlanError(f"P{target} cannot be reached from the measured needle state (the best finish "
                            f"misses it by {miss:.2f} mm)")
        return steps, float(miss)

    def go_on(self, body: BodyEstimate, course: Course, pose: Pose, bevel: Bevel,
              remaining: dict[int, tuple[float, float]], order: list[int]) -> tuple[int, list[Step]]:
        """When no plan from the track reaches the ``remaining`` targets (one lies a little
        inside the present circle, where no flip turns, and no branch point behind the tip leads
        to it): the finish from the tip ``pose`` (:meth:`choose_finish`: on along the arc, one
        flip or two) to the first target in ``order`` that one reaches within the tolerance,
        its last insertion aimed at it. The rest is re-planned once it is reached. Returns
        (target, steps); raises PlanError naming each target's reason when none is reached."""
        why = []
        for t in order:
            rest = {n: xy for n, xy in remaining.items() if n != t}
            try:
                finish = self.choose_finish(body, course, pose, bevel, t, remaining[t], rest)
            except PlanError as exc:
                why.append(str(exc))
                continue
            last = max(i for i, st in enumerate(finish) if st.op == "insert")
            finish[last] = replace(finish[last], target=t)
            return t, finish[:last + 1]
        raise PlanError("no finish from the tip either: " + "; ".join(why))

    def _rebranch_options(self, body: BodyEstimate, course: Course, target: int,
                          target_mm: tuple[float, float], tol_mm: float) -> list[tuple[float, list[Step]]]:
        """When no finish from the tip reaches ``target`` (it lies inside the present arc, where
        no flip can turn), the re-planned way there on the fitted body: retract along the track
        to a branch point, [rotate,] insert to the target. (miss 0, steps) or nothing."""
        from needlerig.planner.replan import replan

        try:
            rp = replan(*course.args(body), {target: target_mm}, constraints=self.constraints(),
                        approach_tol_mm=tol_mm)
        except (PlanError, ValueError):
            return []
        steps = list(rp.steps)
        end = next((i for i, st in enumerate(steps) if st.op == "insert" and st.target == target), None)
        if end is None or not steps or steps[0].op != "retract":
            return []
        return [(0.0, steps[:end + 1])]


def align_aim(correction: Correction, plan: Plan, steps: list[Step], radius_mm: float, *,
              closed_loop: bool) -> tuple[float, list[Step]]:
    """The angle the operator sets at align, and the steps with the first one aimed, known when the
    plan is made (so that status, the menu and the page show it before the operator confirms):
    with the closed loop, :meth:`Correction.aim` (the first insertion aimed ``margin_mm`` to the
    inner side of its target); else the plan's angle and steps."""
    if closed_loop and steps:
        angle, first = correction.aim(plan, steps[0], radius_mm)
        return float(angle), [first, *steps[1:]]
    return float(plan.insertion_angle_deg), list(steps)


__all__ = ["AIM_EXTRA_MM", "PLAN_TURN_MARGIN_MM", "REBRANCH_MISS_MM", "RELAXED_TURN_DEPTH_MM", "TURN_COST_MM",
           "Correction", "Course", "align_aim", "approach_mm", "journaled_lag_deg_per_mm"]
