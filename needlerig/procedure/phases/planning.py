"""Targets, obstacles, the plan and the alignment at the port (the needle outside the tissue).

``targeted`` takes the targets (or keeps them when obstacles changed), ``planned`` asks the
closed loop's planner for the plan and journals it, ``aligned`` aims the first insertion, places
the needle (the emulator's hands; on a real rig the operator confirmed it), takes and saves the
reference frame; ``set_obstacles_now`` is the in-place action of ``set_obstacles``.
"""
from __future__ import annotations

from dataclasses import replace

from needlerig.errors import PlanError
from needlerig.planner.obstacles import parse_obstacle
from needlerig.procedure.context import Context, PhaseFunction
from needlerig.procedure.correction import align_aim
from needlerig.procedure.journal import REFERENCE_NOTE
from needlerig.procedure.machine import Firing, phase_name
from needlerig.procedure.phases.guards import plan_inputs
from needlerig.procedure.phases.progress import journal_plan
from needlerig.procedure.states import State
from needlerig.text import describe_step

__all__ = ["ALIGN_GUIDE_MM", "CALLBACKS"]

#: the guide line drawn along the planned insertion angle in the align overlay (mm)
ALIGN_GUIDE_MM = 40.0


def set_obstacles_now(ctx: Context, firing: Firing) -> None:
    """Action of ``set_obstacles``: the obstacles (and clearance) every later plan keeps."""
    k = ctx.knowledge
    ctx.use_obstacles(tuple(dict(o) for o in firing.kwargs.get("obstacles", ())),
                      float(firing.kwargs.get("clearance_mm", k.clearance_mm)))
    ctx.say("obstacles: " + (", ".join(f"O{i} {parse_obstacle(o).describe()}"
                                       for i, o in enumerate(k.obstacles, 1)) or "none")
            + f"; clearance {k.clearance_mm:g} mm")


def on_enter_targeted(ctx: Context, firing: Firing) -> None:
    k = ctx.knowledge
    if firing.trigger == "set_obstacles":  # from planned or aligned: the same targets, no plan
        set_obstacles_now(ctx, firing)
        k.plan, k.progress.queue, k.progress.resume = None, [], None
        return
    targets = firing.kwargs.get("targets_mm")
    chosen = targets if targets is not None else ctx.settings.targets_mm
    k.targets_mm = tuple((float(x), float(y)) for x, y in chosen)
    k.plan, k.progress.queue, k.progress.resume = None, [], None
    k.reentry, k.earlier_damage_mm, k.reentries = None, 0.0, 0  # new targets: a new procedure
    ctx.say("targets: " + ", ".join(f"P{i} ({x:g}, {y:g})" for i, (x, y) in enumerate(k.targets_mm, 1)))


def on_enter_planned(ctx: Context, firing: Firing) -> None:
    k, p = ctx.knowledge, ctx.knowledge.progress
    assert k.targets_mm and k.radius_mm
    pending, ctx.pending_plan = ctx.pending_plan, None
    reentering = k.reentry is not None
    # a re-entry plans the targets not yet reached (all of them when none was), and keeps what
    # the withdrawn insertion reached; any other plan starts the targets anew
    rest = k.remaining() if reentering else {n: t for n, t in enumerate(k.targets_mm, 1)}
    if k.reentry is not None:  # a re-entry: the withdrawn insertion's damage counts
        if k.reentry.get("radius_mm"):
            k.radius_mm = float(k.reentry["radius_mm"])  # the withdrawn insertion's track showed it
        k.earlier_damage_mm += float(k.reentry["damage_mm"])
        k.reentries += 1
        ctx.say(f"re-entry: {k.reentry['reason']}; "
                + ", ".join(f"P{n}" for n in rest) + " planned again on the radius its track "
                f"showed, {k.radius_mm:.2f} mm, the needle to be aligned once more "
                f"({k.earlier_damage_mm:.2f} mm inserted before"
                + ("".join(f", P{n}" for n in sorted(k.reached)) + " reached" if k.reached else "") + ")")
    else:
        k.earlier_damage_mm, k.reentries = 0.0, 0
    k.reentry = None
    if not reentering and pending is not None and pending[0] == plan_inputs(ctx) \
            and not isinstance(pending[1], PlanError):
        k.plan = plan = pending[1]  # made by the guard plan_possible for this very trigger
    else:
        numbers = tuple(rest)
        plan = ctx.correction.initial_plan([rest[n] for n in numbers], k.radius_mm,
                                           closed_loop=ctx.closed_loop)
        k.plan = plan = plan if len(numbers) == len(k.targets_mm) else plan.renumbered(numbers, k.targets_mm)
    if len(plan.order) == len(k.targets_mm):
        k.planned_damage_mm = plan.tissue_damage_mm
    p.queue = list(plan.steps)
    p.resume = None
    p.executed, p.executed_start_bevel = [], None
    if not reentering:
        k.reached = {}
    # a new plan inserts from outside the tissue: the body measured on an earlier plan (its port
    # x and angle) is not this insertion's, nor a prior for its first fit; its counts start anew
    k.body, k.extra_turns, ctx.replans = None, 0, 0
    # the angle to set at align is known now, before the operator confirms it (issue 20)
    k.aim_angle_deg, p.queue = align_aim(ctx.correction, plan, p.queue, k.radius_mm,
                                         closed_loop=ctx.closed_loop)
    journal_plan(ctx, p.queue)
    ctx.say(f"plan: port x {plan.entry_mm[0]:.2f} mm, angle {plan.insertion_angle_deg:.2f} deg, bevel "
            f"{plan.initial_bevel}, order {'-'.join(f'P{t}' for t in plan.order)}, damage "
            f"{plan.tissue_damage_mm:.2f} mm, {plan.turns} turn(s); steps: "
            + ", ".join(describe_step(s) for s in plan.steps))
    ctx.sensing.plot(plan, "plan.png", **ctx.obstacle_kwargs(shapes=True))
    ctx.sensing.save_plan(plan, "plan", **ctx.obstacle_kwargs())


def on_enter_aligned(ctx: Context, firing: Firing) -> None:
    k, p = ctx.knowledge, ctx.knowledge.progress
    assert k.plan is not None and k.radius_mm is not None
    plan = k.plan
    angle = plan.insertion_angle_deg if k.aim_angle_deg is None else k.aim_angle_deg  # aimed at plan time
    p.resume = None
    journal_plan(ctx, p.queue)  # what is to run now: the aimed angle and first length included
    if ctx.sim is not None:
        ctx.placement = ctx.sim.place(plan.entry_mm[0], angle)
    k.port_mm = (plan.entry_mm[0], 0.0)
    ctx.sensing.take_reference()
    reference = ctx.reference_path()
    ctx.sensing.save_reference(reference)
    ctx.note(REFERENCE_NOTE, path=str(reference))  # a restart may measure against it
    ctx.sensing.save_plan(replace(plan, insertion_angle_deg=angle), "align_guide",
                          image=ctx.sensing.reference, guide_length_mm=ALIGN_GUIDE_MM,
                          **ctx.obstacle_kwargs())
    aimed = angle - plan.insertion_angle_deg
    ctx.say(f"align: needle at port x {plan.entry_mm[0]:.2f} mm, angle {angle:.2f} deg"
            + (f" (aimed {aimed:+.2f} deg for the correction)" if aimed else "")
            + "; operator confirmed")


CALLBACKS: dict[str, PhaseFunction] = {
    phase_name(State.targeted): on_enter_targeted, phase_name(State.planned): on_enter_planned,
    phase_name(State.aligned): on_enter_aligned, "set_obstacles_now": set_obstacles_now,
}
