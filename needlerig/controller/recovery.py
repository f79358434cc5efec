"""The daemon's start-up recovery: where to start after a restart (pure decision, reads the drives only).

:func:`recover_start` - at start the journal (:class:`~needlerig.controller.journal.RecoveredState`)
and the drives' counters and boot markers decide where to start (resume, or fault "position lost");
nothing is sent to the drives but reads, and no step is re-sent. An insertion step that the
daemon's death interrupted (the drives at rest at the journal's confirmed or commanded positions)
resumes at rest in ``aligned_for_next`` (``aligned`` with the needle at the port) with that step
next: the operator's ``insert`` continues it with its journaled absolute targets (mid-course
measurement and finish included). Another move that completed while the daemon was down has its
completion fired only when it ended its step and the next state starts no move (rotating,
withdrawing); otherwise the daemon resumes in ``stopping`` and the operator decides. The
:class:`StartDecision` says which, and why; ``daemon.build_service`` builds the Procedure in that
state and calls ``Procedure.restore``. Positions in microsteps (``_usteps``), depths in mm.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from needlerig.controller.control_server import MOTION_STATE_NAMES
from needlerig.errors import RigError

__all__ = ["StartDecision", "recover_start"]

_LOG = logging.getLogger("needlerig.daemon")  # the daemon's log (one name for all its parts)

#: rest states whose data (radius, targets, plan, vision reference) live in the procedure only;
#: without Procedure.restore the daemon resumes them in ``ready`` (the needle is outside)
_OUTSIDE_STATES = frozenset({"calibrated", "targeted", "planned", "aligned", "done"})


@dataclass(frozen=True)
class StartDecision:
    """Where the daemon starts: ``state`` (a machine state name), why, and what the journal knew.

    ``complete_move``: the recovered motion state's move completed while the daemon was down
    (its completion trigger may be fired: that moves nothing). ``degraded``: the procedure
    cannot restore its plan, so a state was replaced by a safe one (``ready`` or ``stopping``).
    """

    state: str
    reason: str
    position_lost: bool = False
    complete_move: bool = False
    degraded: bool = False
    positions_trusted: bool = False  # the drives' counters agree with the journal: moves may start from them
    recovered_state: str | None = None
    next_step: int | None = None
    step_in_progress: int | None = None
    plan_steps: int | None = None
    positions_usteps: Mapping[str, int] = field(default_factory=dict)
    resume_step: int | None = None  # the interrupted insertion step the operator's insert continues

    def to_dict(self) -> dict[str, Any]:
        return {"state": self.state, "reason": self.reason, "position_lost": self.position_lost,
                "resume_step": self.resume_step,
                "complete_move": self.complete_move, "degraded": self.degraded,
                "positions_trusted": self.positions_trusted,
                "recovered_state": self.recovered_state, "next_step": self.next_step,
                "step_in_progress": self.step_in_progress, "plan_steps": self.plan_steps,
                "positions_usteps": dict(self.positions_usteps)}


def recover_start(recovered: Any, rig: Any, *, config_digest: str | None = None, clock: Any = None,
                  wait_timeout_s: float = 60.0, poll_s: float = 0.05, can_restore: bool = False,
                  journal: Any = None) -> StartDecision:
    """Decide the start state from the journal's :class:`RecoveredState` and the drives (``rig``).

    Only reads the drives (positions, position-reached, boot markers) - except that axes still
    moving after ``wait_timeout_s`` are stopped (MST), which is always safe. Never sends a move.
    Confirmed positions the drives agree with are journaled (``journal.confirmed``), a fault
    decision as a ``fault`` record.
    """
    from needlerig.clock import MonotonicClock
    from needlerig.controller.journal import check_against_drives
    from needlerig.controller.machine import State

    clock = clock or MonotonicClock()
    state = recovered.state
    plan_steps = len(recovered.plan.get("steps", [])) if isinstance(recovered.plan, Mapping) else None
    info = dict(recovered_state=None if state is None else state.value, next_step=recovered.next_step,
                step_in_progress=recovered.step_in_progress, plan_steps=plan_steps)
    if state in (None, State.disconnected, State.idle):
        return StartDecision("disconnected", "the journal holds no set-up axes: connect and set up", **info)
    try:
        deadline = clock.now() + wait_timeout_s
        while True:
            usteps = rig.read_usteps()
            markers = rig.boot_markers_present()
            moving = rig.moving()
            decision = check_against_drives(recovered, usteps, markers, moving_by_axis=moving,
                                            config_digest=config_digest)
            if decision.action != "wait":
                break
            if clock.now() >= deadline:
                problems = rig.stop_all()
                reason = (f"axes still moving {wait_timeout_s:g} s after the restart: stopped"
                          + (f" ({'; '.join(problems)})" if problems else "") + f"; {decision.reason}")
                if journal is not None:
                    journal.fault(reason)
                return StartDecision("fault", reason, positions_usteps=usteps, **info)
            _LOG.info("recovery: %s", decision.reason)
            clock.sleep(poll_s)
    except RigError as exc:
        reason = f"position unknown: cannot read the drives at start ({exc})"
        if journal is not None:
            journal.fault(reason)
        return StartDecision("fault", reason, position_lost=True, **info)
    positions = dict(decision.positions_usteps)
    if decision.action == "fault":
        if journal is not None and recovered.state is not State.fault:
            journal.fault(decision.reason, positions_usteps=positions)
        return StartDecision("fault", decision.reason, position_lost=decision.position_lost,
                             positions_usteps=positions, **info)
    if journal is not None:
        for name, value in decision.confirm_usteps.items():
            unit = recovered.axes[name].unit if name in recovered.axes else ""
            axis = rig.axis(name)
            journal.confirmed(name, value, axis.units.from_usteps(value), unit or axis.units.name)
    target = decision.state.value
    reason = decision.reason
    trusted = dict(positions_usteps=positions, positions_trusted=True, **info)
    if can_restore:
        resumed = _resume_at_rest(recovered, rig, positions)
        if resumed is not None:
            return StartDecision(resumed[0], resumed[1], resume_step=resumed[2], **trusted)
    if decision.last_move_complete and target in MOTION_STATE_NAMES:
        why_not = _completion_unsafe(recovered, target)
        if why_not is not None:
            return StartDecision("stopping", f"{reason}, but {why_not}: resumed in stopping (the operator "
                                 "decides: withdraw, jog or release)", **trusted)
    if can_restore or target in ("ready", "stopping", "fault"):
        return StartDecision(target, reason, complete_move=decision.last_move_complete, **trusted)
    if target in _OUTSIDE_STATES:
        why = (f"{reason}; the procedure cannot restore its calibration and plan after a restart: "
               "resumed in ready (calibrate again)")
        return StartDecision("ready", why, degraded=True, **trusted)
    what = "the move completed while the daemon was down" if decision.last_move_complete else reason
    why = (f"restarted in {target} ({what}); the procedure cannot restore its plan after a restart: "
           "resumed in stopping (withdraw, jog or release)")
    return StartDecision("stopping", why, degraded=True, **trusted)


def _resume_at_rest(recovered: Any, rig: Any, positions: Mapping[str, int]) -> tuple[str, str, int | None] | None:
    """(state, reason, step) to resume at rest a step the daemon's death interrupted, or None.
    Only when every axis is where the journal put it (its confirmed position or its last
    commanded target, i.e. at rest and not stopped half way). An insertion: the machine starts
    in ``aligned_for_next`` (``aligned`` if the needle is still at the port) with that step
    next, and the operator's ``insert`` continues it (``Procedure.restore``); a retraction (or
    a rotation not yet commanded): ``at_target``, the operator's ``retract``/``rotate``
    continues it. Nothing moves here. A measurement interrupted after its re-plan was
    journaled resumes at the target."""
    from needlerig.controller.machine import State
    from needlerig.controller.restore import interrupted_step

    if recovered.state not in (State.inserting, State.measuring, State.retracting, State.rotating):
        return None
    for name, axis in recovered.axes.items():
        actual, tol = positions.get(name), 1
        if actual is None:
            return None
        if axis.pending_usteps and not (abs(actual - axis.pending_usteps[-1]) <= tol or
                                        (axis.confirmed_usteps is not None and abs(actual - axis.confirmed_usteps) <= tol)):
            return None  # stopped between the confirmed position and the target: the operator decides
    found = interrupted_step(recovered)
    if found is not None and found[1] != "insert":
        index, op = found
        return ("at_target", f"the daemon stopped while {recovered.state.value} (step {index}: {op}); the drives "
                "are at rest where the journal says: resumed in at_target, the operator's "
                f"{op} continues step {index}" + (" with its journaled absolute target" if op == "retract" else ""),
                index)
    index = None if found is None else found[0]
    if index is None:
        if recovered.state is State.measuring and recovered.step_in_progress is None and recovered.next_step == 0 \
                and recovered.plan is not None:
            return ("at_target", "the daemon stopped after the measurement at the target and its re-plan: "
                    "resumed in at_target", None)
        return None
    step = recovered.plan["steps"][index]
    ins = positions.get("insertion", 0)
    depth_mm = rig.axis("insertion").units.from_usteps(ins) if "insertion" in positions else 0.0
    outside = abs(ins) <= 1 and recovered.previous_state is State.aligned
    state = "aligned" if outside else "aligned_for_next"
    towards = f" towards P{step['target']}" if step.get("target") else ""
    what = "measuring" if recovered.state is State.measuring else "inserting"
    return (state, f"the daemon stopped while {what} (step {index}: insert{towards}); the drives are at rest "
            f"where the journal says (depth {depth_mm:.3f} mm): resumed in {state}, the operator's insert "
            f"continues step {index} with its journaled absolute targets", index)


def _completion_unsafe(recovered: Any, state: str, tolerance_mm: float = 0.01) -> str | None:
    """Why firing ``reached`` for a motion that completed while the daemon was down is not safe
    (None when it is): the completion must not start another move, and the completed move must
    be the end of the step in progress, not a part of it (a mid-course stop)."""
    if state == "retracting":
        return "its completion would start the rotation on its own"
    if state == "calibrating":
        return "an interrupted calibration must be redone"
    ins = recovered.axes.get("insertion")
    if state == "withdrawing":
        if ins is None or ins.commanded_units is None or abs(ins.commanded_units) > tolerance_mm:
            return "the completed move did not end at the port"
        return None
    if state == "inserting":
        plan, index = recovered.plan, recovered.step_in_progress
        steps = plan.get("steps") if isinstance(plan, Mapping) else None
        if not isinstance(steps, list) or index is None or not 0 <= index < len(steps):
            return "the journal does not say which step was running"
        step = steps[index]
        if not isinstance(step, Mapping) or step.get("op") != "insert" or step.get("length_mm") is None:
            return f"step {index} is not an insertion"
        if ins is None or ins.commanded_units is None or ins.confirmed_units is None:
            return "the insertion's start and target are not both in the journal"
        end = ins.confirmed_units + float(step["length_mm"])
        if abs(ins.commanded_units - end) > tolerance_mm:
            return (f"the completed move to {ins.commanded_units:.3f} mm was only part of step {index} "
                    f"(insert to {end:.3f} mm)")
    return None
