"""The guards of the transition table: ``guard(ctx, firing) -> bool``, read-only, never raising for a
drive that does not answer (that guard is then false).

Their names are the table's (:data:`needlerig.procedure.states.PROCEDURE_TRANSITIONS`); what
each promises is said in its docstring. A guard evaluated for the menu (``firing.probe``) has no
arguments yet: it says whether the trigger could be allowed at all.
"""
from __future__ import annotations

from typing import Any

from needlerig.errors import LimitError, PlanError, RigError
from needlerig.procedure.context import Context, PhaseFunction
from needlerig.procedure.machine import Firing
from needlerig.procedure.rig import INSERTION, ROTATION
from needlerig.tissue import obstacle_problem, target_problem

__all__ = ["CALLBACKS", "PORT_EPSILON_MM", "REASONS", "obstacles_problem", "plan_inputs", "targets_problem"]

#: a retraction must end at least this deep (mm): never past the port
PORT_EPSILON_MM = 1e-6


def at_rest(ctx: Context, firing: Firing) -> bool:
    """Both axes stopped (no move, jog included, in progress)."""
    if ctx.motion.moving:
        return False
    if ctx.rig is None:
        return True
    try:
        return not ctx.rig.is_moving()
    except RigError:
        return False


def radius_calibrated(ctx: Context, firing: Firing) -> bool:
    """A radius of curvature has been measured."""
    return ctx.knowledge.radius_mm is not None


def needle_outside(ctx: Context, firing: Firing) -> bool:
    """The needle is outside the tissue (insertion depth at the port)."""
    if ctx.rig is None or not ctx.rig.is_set_up:
        return False
    try:
        return ctx.depth_now() <= PORT_EPSILON_MM
    except RigError:
        return False


def needle_inside(ctx: Context, firing: Firing) -> bool:
    """The needle is inside the tissue (deeper than the port): there is something to withdraw."""
    if ctx.rig is None or not ctx.rig.is_set_up:
        return False
    try:
        return ctx.depth_now() > PORT_EPSILON_MM
    except RigError:
        return False


def board_configured(ctx: Context, firing: Firing) -> bool:
    """Calibration board poses are configured (camera.board.poses)."""
    return len(ctx.config.camera.board.poses) >= 3


def camera_calibrated(ctx: Context, firing: Firing) -> bool:
    """The camera's px -> mm mapping is known: measured (calibration kind board) or the
    operator's configured choice."""
    return ctx.camera_known()


def targets_problem(ctx: Context, targets: Any) -> str | None:
    """Why ``targets`` are not acceptable (None when they are)."""
    s, k = ctx.settings, ctx.knowledge
    lo, hi = s.entry_range_mm
    return (target_problem(targets, s.phantom, entry_range_mm=(lo, hi),
                           radius_mm=k.radius_mm or s.nominal_radius_mm)
            or obstacle_problem(k.obstacles, k.clearance_mm, targets))


def obstacles_problem(ctx: Context, obstacles: Any, clearance_mm: Any) -> str | None:
    """Why ``obstacles`` with ``clearance_mm`` are not acceptable with the targets held now."""
    return obstacle_problem(obstacles, clearance_mm, ctx.knowledge.targets_mm)


def targets_valid(ctx: Context, firing: Firing) -> bool:
    """The targets (``kwargs['targets_mm']`` for set_targets, else the stored ones) are valid."""
    setting = firing.trigger == "set_targets"
    targets = firing.kwargs.get("targets_mm") if setting else ctx.knowledge.targets_mm
    if targets is None and setting:
        configured = ctx.settings.targets_mm
        targets = configured if not firing.probe else (configured or [(1.0, 1.0)])
    return targets_problem(ctx, targets) is None


def obstacles_valid(ctx: Context, firing: Firing) -> bool:
    """``kwargs['obstacles']`` are good shapes, the clearance a number >= 0, and no target held
    lies inside an obstacle or its clearance."""
    return obstacles_problem(ctx, firing.kwargs.get("obstacles", ()),
                             firing.kwargs.get("clearance_mm", ctx.knowledge.clearance_mm)) is None


def _insert_end_mm(ctx: Context) -> float:
    """Where the next insertion ends (mm): the rest of an interrupted step at its absolute target,
    else the depth now plus its length. RigError when the depth cannot be read."""
    resume = ctx.knowledge.progress.resuming_next()
    if resume is not None:
        return resume.end_depth_mm
    return ctx.depth_now() + float(ctx.knowledge.progress.queue[0].length_mm or 0.0)


def _depth_limit_mm(ctx: Context) -> float:
    return min(ctx.settings.max_depth_mm, ctx.config.axes.insertion.max_mm)


def depth_within_limits(ctx: Context, firing: Firing) -> bool:
    """The next insertion's planned depth lies within the configured limits."""
    queue = ctx.knowledge.progress.queue
    if not queue or queue[0].op != "insert" or ctx.rig is None:
        return False
    try:
        depth = _insert_end_mm(ctx)
    except RigError:
        return False
    return 0.0 <= depth <= _depth_limit_mm(ctx)


def retract_not_past_port(ctx: Context, firing: Firing) -> bool:
    """The next retraction ends inside the tissue (never past the port)."""
    queue = ctx.knowledge.progress.queue
    if not queue or queue[0].op != "retract" or ctx.rig is None:
        return False
    resume = ctx.knowledge.progress.resuming_next()
    try:
        if resume is not None:
            return resume.end_depth_mm > PORT_EPSILON_MM  # an interrupted retraction: its absolute target
        return ctx.depth_now() - float(queue[0].length_mm or 0.0) > PORT_EPSILON_MM
    except RigError:
        return False


def plan_complete(ctx: Context, firing: Firing) -> bool:
    """Every target of the plan has been reached and measured."""
    k = ctx.knowledge
    return bool(k.targets_mm) and not k.remaining() and not k.progress.queue


def reentering(ctx: Context, firing: Firing) -> bool:
    """A re-entry was decided (the needle withdrawn for it): the targets are planned again."""
    return ctx.knowledge.reentry is not None


def jog_within_limits(ctx: Context, firing: Firing) -> bool:
    """The requested jog ends within the soft limits."""
    rig = ctx.rig
    if firing.probe:
        return rig is not None and rig.is_set_up
    if rig is None or not rig.is_set_up:
        return False
    axis, step = firing.kwargs.get("axis"), firing.kwargs.get("step")
    if axis not in (INSERTION, ROTATION) or isinstance(step, bool) or not isinstance(step, (int, float)):
        return False
    try:
        now = rig.depth_mm() if axis == INSERTION else rig.bevel_deg()
        rig.axis(axis).units.check(now + float(step))
    except RigError:
        return False
    return True


def plan_inputs(ctx: Context) -> tuple[Any, ...]:
    """What a plan is made from (targets, radius, obstacles, clearance, loop): a plan made from the same
    is the same plan."""
    k = ctx.knowledge
    return (k.targets_mm, k.radius_mm, tuple(map(repr, k.obstacles)), k.clearance_mm, ctx.closed_loop)


def plan_possible(ctx: Context, firing: Firing) -> bool:
    """A plan reaches the targets (the planner is run here, not in the phase: a plan that cannot be
    made is a refusal with the planner's reason, never a fault; the phase takes the plan made)."""
    if firing.probe:
        return True
    k = ctx.knowledge
    if not k.targets_mm or k.radius_mm is None:
        return False
    key = plan_inputs(ctx)
    if ctx.pending_plan is not None and ctx.pending_plan[0] == key:
        return not isinstance(ctx.pending_plan[1], PlanError)
    try:
        made: Any = ctx.correction.initial_plan(list(k.targets_mm), k.radius_mm, closed_loop=ctx.closed_loop)
    except PlanError as exc:
        made = exc
    ctx.pending_plan = (key, made)
    return not isinstance(made, PlanError)


def follows_plan(ctx: Context, firing: Firing) -> bool:
    """The trigger is the plan's next step (insert/retract/rotate)."""
    queue = ctx.knowledge.progress.queue
    return bool(queue) and queue[0].op == firing.trigger


CALLBACKS: dict[str, PhaseFunction] = {
    g.__name__: g for g in (at_rest, radius_calibrated, needle_outside, board_configured, camera_calibrated,
                            targets_valid, obstacles_valid, depth_within_limits, retract_not_past_port,
                            plan_complete, jog_within_limits, follows_plan, plan_possible, needle_inside,
                            reentering)
}


# ------------------------------------------------------------------ why a guard refused
def _why_at_rest(ctx: Context, firing: Firing) -> str:
    return "an axis is still moving: wait for it, or abort"


def _why_radius(ctx: Context, firing: Firing) -> str:
    return "no radius of curvature is known yet: calibrate first (a calibration insertion measures it)"


def _why_outside(ctx: Context, firing: Firing) -> str:
    if ctx.rig is None or not ctx.rig.is_set_up:
        return "the axes are not set up: run setup first"
    try:
        depth = ctx.depth_now()
    except RigError as exc:
        return f"the needle's depth cannot be read ({exc})"
    return f"the needle is {depth:.2f} mm inside the tissue: withdraw it (or jog it out) first"


def _why_board(ctx: Context, firing: Firing) -> str:
    n = len(ctx.config.camera.board.poses)
    return f"camera.board.poses holds {n} poses: the lens needs at least 3"


def _why_camera(ctx: Context, firing: Firing) -> str:
    return "the camera is not calibrated: lay the board at its poses and fire calibrate_camera first"


def _why_targets(ctx: Context, firing: Firing) -> str | None:
    setting = firing.trigger == "set_targets"
    targets = firing.kwargs.get("targets_mm") if setting else ctx.knowledge.targets_mm
    if targets is None and setting:
        targets = ctx.settings.targets_mm
    return targets_problem(ctx, targets)


def _why_obstacles(ctx: Context, firing: Firing) -> str | None:
    return obstacles_problem(ctx, firing.kwargs.get("obstacles", ()),
                             firing.kwargs.get("clearance_mm", ctx.knowledge.clearance_mm))


def _why_depth(ctx: Context, firing: Firing) -> str | None:
    queue = ctx.knowledge.progress.queue
    if not queue or queue[0].op != "insert":
        return f"the plan's next step is {queue[0].op if queue else 'nothing'}, not an insertion"
    limit = _depth_limit_mm(ctx)
    try:
        depth = _insert_end_mm(ctx)
    except RigError as exc:
        return f"the needle's depth cannot be read ({exc})"
    return f"the insertion would end at {depth:.2f} mm, outside 0..{limit:g} mm (max depth, stage travel)"


def _why_retract(ctx: Context, firing: Firing) -> str | None:
    queue = ctx.knowledge.progress.queue
    if not queue or queue[0].op != "retract":
        return f"the plan's next step is {queue[0].op if queue else 'nothing'}, not a retraction"
    try:
        end = ctx.depth_now() - float(queue[0].length_mm or 0.0)
    except RigError as exc:
        return f"the needle's depth cannot be read ({exc})"
    return f"the retraction would end at {end:.2f} mm: past the port (it must end inside the tissue)"


def _why_complete(ctx: Context, firing: Firing) -> str:
    left = ", ".join(f"P{t}" for t in ctx.knowledge.remaining()) or "none"
    return f"the plan is not complete: targets left {left}; steps left {len(ctx.knowledge.progress.queue)}"


def _why_jog(ctx: Context, firing: Firing) -> str | None:
    rig = ctx.rig
    if rig is None or not rig.is_set_up:
        return "the axes are not set up: run setup first"
    axis, step = firing.kwargs.get("axis"), firing.kwargs.get("step")
    if axis not in (INSERTION, ROTATION):
        return f"jog axis must be {INSERTION} or {ROTATION}, got {axis!r}"
    if isinstance(step, bool) or not isinstance(step, (int, float)):
        return f"jog step must be a number (mm or deg), got {step!r}"
    try:
        now = rig.depth_mm() if axis == INSERTION else rig.bevel_deg()
        rig.axis(axis).units.check(now + float(step))
    except LimitError as exc:
        return f"jog {axis} by {step:g} from {now:g}: {exc}"
    except RigError as exc:
        return f"the {axis} axis cannot be read ({exc})"
    return None


def _why_follows(ctx: Context, firing: Firing) -> str:
    queue = ctx.knowledge.progress.queue
    return f"the plan's next step is {queue[0].op if queue else 'nothing'}, not {firing.trigger}"


def _why_plan(ctx: Context, firing: Firing) -> str | None:
    made = ctx.pending_plan[1] if ctx.pending_plan is not None else None
    return f"no plan: {made}" if isinstance(made, PlanError) else None


#: a refused guard's reason, by guard name: ``why(ctx, firing) -> str | None`` (the value and the rule)
REASONS: dict[str, Any] = {
    "at_rest": _why_at_rest, "radius_calibrated": _why_radius, "needle_outside": _why_outside,
    "board_configured": _why_board, "camera_calibrated": _why_camera, "targets_valid": _why_targets,
    "obstacles_valid": _why_obstacles, "depth_within_limits": _why_depth,
    "retract_not_past_port": _why_retract, "plan_complete": _why_complete, "jog_within_limits": _why_jog,
    "follows_plan": _why_follows, "plan_possible": _why_plan,
    "reentering": lambda ctx, firing: "no re-entry was decided",
    "needle_inside": lambda ctx, firing: "the needle is at the port already: nothing to withdraw",
}
