"""The procedure's report from what it knows: :func:`build_report` (values in
:mod:`needlerig.procedure.report`).

On the emulated rig the report also holds the truth (the true beads, the true entry, the needle's
contacts with the inclusions), asked of the emulator link for the report only: a link that does
not answer leaves those fields empty, never the report.
"""
from __future__ import annotations

import logging
from typing import Any

from needlerig.procedure.context import Context
from needlerig.procedure.phases.insertion import nearest
from needlerig.procedure.report import PhaseTime, ProcedureReport, TargetResult

__all__ = ["TRUE_BEAD_MATCH_MM", "build_report"]

_LOG = logging.getLogger("needlerig.procedure.procedure")

#: the report matches each target to the true bead within this distance (mm; truth, emulator only)
TRUE_BEAD_MATCH_MM = 3.0


def build_report(ctx: Context, *, state: str, fault_reason: str | None,
                 phases: tuple[PhaseTime, ...]) -> ProcedureReport:
    """The report of the procedure as ``ctx`` knows it, in machine state ``state``."""
    k = ctx.knowledge
    beads = _true_beads(ctx)
    rows = []
    for number, t in enumerate(k.targets_mm or (), start=1):
        m = k.reached.get(number)
        # the true bead where it was when the tip arrived (the tip pushes it, issue 21), if known
        at_arrival = beads if m is None or m.true_beads_mm is None else list(m.true_beads_mm)
        rows.append(TargetResult(number, (float(t[0]), float(t[1])), None if m is None else m.tip_mm,
                                 None if m is None else m.true_tip_mm,
                                 nearest(at_arrival, t, TRUE_BEAD_MATCH_MM),
                                 0.0 if m is None or m.true_tip_z_mm is None else m.true_tip_z_mm))
    executed = k.progress.executed
    # an insertion withdrawn for a re-entry counts (knowledge.earlier_damage_mm)
    damage = k.earlier_damage_mm + float(sum(s.length_mm or 0.0 for s in executed if s.op == "insert"))
    turns = sum(1 for s in executed if s.op == "rotate")
    plan = k.plan
    x = None if ctx.placement is None else ctx.placement.get("entry_x_mm")
    return ProcedureReport(
        targets=tuple(rows), closed_loop=ctx.closed_loop, radius_estimate_mm=k.radius_mm,
        tissue_damage_mm=damage,
        planned_damage_mm=None if plan is None else (k.planned_damage_mm or plan.tissue_damage_mm),
        turns=turns, planned_turns=None if plan is None else plan.turns, extra_turns=k.extra_turns,
        phases=phases, state=state, fault_reason=fault_reason,
        entry_mm=None if plan is None else plan.entry_mm,
        true_entry_mm=None if x is None else (float(x), 0.0), replans=ctx.replans, reentries=k.reentries,
        camera=None if k.camera is None else {key: k.camera[key] for key in ("rms_px", "rms_mm", "poses")},
        **_true_contacts(ctx))


def _true_beads(ctx: Context) -> list[tuple[float, float]]:
    """The emulated beads (truth, for the report only); empty on a real rig."""
    if ctx.sim is None:
        return []
    try:
        return list(ctx.sim.true_beads_mm())
    except Exception as exc:  # the truth is for the report only
        _LOG.warning("no true beads from the emulator: %s", exc)
        return []


def _true_contacts(ctx: Context) -> dict[str, Any]:
    """The emulator's record of the needle against its inclusions (for the report only)."""
    if ctx.sim is None:
        return {}
    try:
        clearance, contacts = ctx.sim.true_contacts()
    except Exception as exc:  # the truth is for the report only
        _LOG.warning("no contact record from the emulator: %s", exc)
        return {}
    return {"min_clearance_mm": clearance, "obstacle_contacts": contacts}
