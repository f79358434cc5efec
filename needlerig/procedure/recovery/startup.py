"""The daemon's start-up decision: where to start after a restart, from the journal and the drives.

:func:`check_against_drives` (pure) compares what the journal says
(:class:`~needlerig.procedure.recovery.resume.RecoveredState`) with the drives' counters and boot markers:
resume, wait (an axis may still be moving) or fault ("position lost" when a drive rebooted or a
counter disagrees). :func:`decide_start` reads the drives until they are at rest (a drive still
finishing its journaled move is waited for) and turns that into a :class:`StartDecision`:

* an insertion step the daemon's death interrupted (the drives at rest at the journal's confirmed
  or commanded positions) resumes at rest in ``aligned_for_next`` (``aligned`` with the needle at
  the port) with that step next: the operator's ``insert`` continues it with its journaled
  absolute targets (mid-course measurement and finish included); an interrupted retraction (or a
  rotation not yet commanded) resumes in ``at_target``, its trigger continues it;
* another move that completed while the daemon was down has its completion fired (as if watched)
  only when it ended its step and the next state starts no move; otherwise the daemon resumes in
  ``stopping`` and the operator decides.

Nothing is sent to the drives but reads (and a stop, MST, for axes still moving after the wait),
and no step is re-sent. ``needlerig.service.daemon.build_service`` then builds the Procedure in the
decided state and calls ``Procedure.restore``. Positions in microsteps (``_usteps``), depths in mm.
"""
from __future__ import annotations

import logging
import types
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from needlerig.clock import Clock, MonotonicClock
from needlerig.errors import RigError
from needlerig.procedure.journal import Journal
from needlerig.procedure.recovery.resume import RecoveredState, interrupted_step, rotation_step
from needlerig.procedure.states import MOTION_STATES, NOT_SET_UP_STATES, REST_STATES, State
from needlerig.protocol.drive import Axis

__all__ = ["POLL_S", "TOLERANCE_USTEPS", "WAIT_TIMEOUT_S", "Drives", "RecoveryDecision", "StartDecision",
           "check_against_drives", "decide_start"]

_LOG = logging.getLogger("needlerig.daemon")  # the daemon's log (one name for all its parts)

#: a counter within this many microsteps of the journal's value agrees with it
TOLERANCE_USTEPS = 1
#: how long a restarted daemon waits for drives still moving (s), and how often it reads them (s)
WAIT_TIMEOUT_S = 60.0
POLL_S = 0.05


@dataclass(frozen=True)
class RecoveryDecision:
    """What a restarted daemon should do (see :func:`check_against_drives`).

    ``action``: "resume" - build the machine in ``state`` (after journaling ``confirm_usteps``
    as confirmed positions); "wait" - an axis may still be moving: read again when it is at
    rest; "fault" - start in fault with ``reason`` (``position_lost`` if a drive rebooted or
    a counter disagrees). ``last_move_complete``: the recovered motion state's move reached
    its target while the daemon was down: fire its completion trigger (``reached``).
    """

    action: Literal["resume", "wait", "fault"]
    state: State
    reason: str
    position_lost: bool = False
    positions_usteps: Mapping[str, int] = field(default_factory=lambda: types.MappingProxyType({}))
    confirm_usteps: Mapping[str, int] = field(default_factory=lambda: types.MappingProxyType({}))
    last_move_complete: bool = False




class Drives(Protocol):
    """What the start decision reads of the drives (a :class:`~needlerig.procedure.rig.Rig`):
    every axis's moving flag, counter (usteps) and boot marker; it may stop them (MST)."""

    def moving(self) -> dict[str, bool]: ...

    def read_usteps(self) -> dict[str, int]: ...

    def boot_markers_present(self) -> dict[str, bool]: ...

    def stop_all(self) -> list[str]: ...

    def axis(self, name: str) -> Axis: ...


def _per_axis(value: Any, axis: str, default: Any) -> Any:
    if isinstance(value, Mapping):
        return value.get(axis, default)
    return value


def check_against_drives(recovered: RecoveredState, actual_usteps_by_axis: Mapping[str, int],
                         boot_marker_present: bool | Mapping[str, bool], *,
                         tolerance_usteps: int | Mapping[str, int] = TOLERANCE_USTEPS,
                         moving_by_axis: Mapping[str, bool] | None = None,
                         config_digest: str | None = None) -> RecoveryDecision:
    """Compare the journal's state with the drives and decide (pure; never moves anything).

    ``boot_marker_present`` (one flag or per axis) is False when a drive lost the marker setup
    wrote into its user variable, i.e. it rebooted and its counter restarted. ``moving_by_axis``
    None means unknown. ``config_digest``, if given, must match the journal's last session.
    """
    positions = types.MappingProxyType({k: int(v) for k, v in actual_usteps_by_axis.items()})
    state = recovered.state

    def decide(action: str, to: State, reason: str, **kw: Any) -> RecoveryDecision:
        return RecoveryDecision(action, to, reason, positions_usteps=positions, **kw)  # type: ignore[arg-type]

    if state is None or state in NOT_SET_UP_STATES:
        return decide("resume", state or State.disconnected,
                      f"resumed in {(state or State.disconnected).value}: the axes had not been set up")
    assert state is not None
    if config_digest is not None and recovered.config_digest not in (None, config_digest):
        return decide("fault", State.fault, f"configuration changed since the journal was written "
                      f"({recovered.config_digest} -> {config_digest}): check it, then reset")

    def tol_of(name: str) -> int:
        return int(_per_axis(tolerance_usteps, name, TOLERANCE_USTEPS))

    lost: list[str] = []
    classes: dict[str, str] = {}
    for name, axis in recovered.axes.items():
        tol = tol_of(name)
        if not _per_axis(boot_marker_present, name, False):
            lost.append(f"{name} drive rebooted (boot marker gone)")
            continue
        if name not in positions:
            lost.append(f"no position read for {name}")
            continue
        actual = positions[name]
        conf, pending = axis.confirmed_usteps, axis.pending_usteps
        if not pending:
            if conf is not None and abs(actual - conf) > tol:
                lost.append(f"{name} counter at {actual} usteps, journal confirmed {conf}")
            else:
                classes[name] = "agree"
            continue
        target = pending[-1]
        lo, hi = axis.possible_range_usteps() or (target, target)
        if abs(actual - target) <= tol:
            classes[name] = "complete"
        elif conf is not None and abs(actual - conf) <= tol:
            classes[name] = "not_started"
        elif conf is not None and lo - tol <= actual <= hi + tol:
            moving = None if moving_by_axis is None else moving_by_axis.get(name)
            classes[name] = "interrupted" if moving is False else "maybe_moving"
        else:
            where = f"between {conf} and {target}" if conf is not None else f"at {target}"
            lost.append(f"{name} counter at {actual} usteps, journal says {where}")
    if lost:
        return decide("fault", State.fault, "position lost: " + "; ".join(lost), position_lost=True)

    resolved = {n: positions[n] for n, c in classes.items() if c != "agree"}
    confirm = types.MappingProxyType(resolved)
    if "maybe_moving" in classes.values():
        axes = ", ".join(n for n, c in classes.items() if c == "maybe_moving")
        return decide("wait", state, f"{axes} between the confirmed position and the commanded target: "
                      "read again when the axes are at rest")
    moving_now = [n for n in recovered.axes if moving_by_axis and moving_by_axis.get(n)]
    if moving_now:
        return decide("wait", state, f"{', '.join(moving_now)} moving: read again when the axes are at rest")
    values = set(classes.values())

    def describe(kind: str) -> str:
        return ", ".join(f"{n} at {positions[n]} usteps (commanded {recovered.axes[n].commanded_usteps})"
                         for n, c in classes.items() if c == kind)

    if state is State.fault:
        return decide("resume", state, recovered.fault_reason or "fault (no reason given)",
                      confirm_usteps=confirm)
    if state is State.stopping:
        return decide("resume", state, "resumed in stopping", confirm_usteps=confirm)
    if "interrupted" in values:
        return decide("resume", State.stopping,
                      f"step interrupted in {state.value}: {describe('interrupted')}; "
                      "the operator decides (withdraw, release or jog)", confirm_usteps=confirm)
    if state is State.measuring:
        return decide("resume", State.inserting, "measurement interrupted: measure again",
                      confirm_usteps=confirm, last_move_complete=True)
    if state in MOTION_STATES:
        return _motion_decision(recovered, state, positions, classes, confirm, decide, tol_of)
    return decide("resume", state, f"resumed in {state.value}", confirm_usteps=confirm)


def _motion_decision(recovered: RecoveredState, state: State, positions: Mapping[str, int],
                     classes: Mapping[str, str], confirm: Mapping[str, int],
                     decide: Callable[..., RecoveryDecision],
                     tol_of: Callable[[str], int]) -> RecoveryDecision:
    """The daemon died in a motion state: did that state's moves complete, not start, or stop short?"""
    outcome: dict[str, str] = {}
    for name in recovered.axes_moved_in_state:
        axis = recovered.axes[name]
        kind = classes.get(name, "agree")
        if kind == "agree":  # confirmed since the command: at the target, or stopped short of it
            assert axis.confirmed_usteps is not None and axis.commanded_usteps is not None
            near = abs(axis.confirmed_usteps - axis.commanded_usteps) <= tol_of(name)
            kind = "complete" if near else "short"
        outcome[name] = kind
    kinds = set(outcome.values())
    if not kinds or kinds == {"not_started"}:
        back, trigger = recovered.previous_state, recovered.last_trigger
        if back in REST_STATES:
            return decide("resume", back, f"the {state.value} step had not started: resumed in {back.value}",
                          confirm_usteps=confirm)
        if back in MOTION_STATES and trigger == "reached":  # entered on the previous move's completion
            return decide("resume", back, f"the {state.value} step had not started: resumed in {back.value} "
                          "whose move had completed", confirm_usteps=confirm, last_move_complete=True)
        return decide("resume", State.stopping, f"the {state.value} step had not started",
                      confirm_usteps=confirm)
    if kinds == {"complete"} and state is not State.calibrating:
        return decide("resume", state, f"the {state.value} move completed while the daemon was down",
                      confirm_usteps=confirm, last_move_complete=True)
    detail = ", ".join(f"{n} at {positions.get(n)} usteps ({k}, "
                       f"commanded {recovered.axes[n].commanded_usteps})"
                       for n, k in outcome.items())
    what = "calibration interrupted: withdraw and calibrate again" if state is State.calibrating else (
        f"step interrupted in {state.value}")
    return decide("resume", State.stopping,
                  f"{what}: {detail}; the operator decides (withdraw, release or jog)",
                  confirm_usteps=confirm)


@dataclass(frozen=True)
class StartDecision:
    """Where the daemon starts: ``state`` (a machine state name), why, and what the journal knew.

    ``complete_move``: the recovered motion state's move completed while the daemon was down
    (its completion trigger may be fired: that moves nothing). ``positions_trusted``: the
    drives' counters agree with the journal, so moves may start from them.
    """

    state: str
    reason: str
    position_lost: bool = False
    complete_move: bool = False
    positions_trusted: bool = False
    recovered_state: str | None = None
    next_step: int | None = None
    step_in_progress: int | None = None
    plan_steps: int | None = None
    positions_usteps: Mapping[str, int] = field(default_factory=dict)
    resume_step: int | None = None  # the interrupted insertion step the operator's insert continues

    def to_dict(self) -> dict[str, Any]:
        return {"state": self.state, "reason": self.reason, "position_lost": self.position_lost,
                "resume_step": self.resume_step,
                "complete_move": self.complete_move, "degraded": False,  # (every state is restored now)
                "positions_trusted": self.positions_trusted,
                "recovered_state": self.recovered_state, "next_step": self.next_step,
                "step_in_progress": self.step_in_progress, "plan_steps": self.plan_steps,
                "positions_usteps": dict(self.positions_usteps)}


def decide_start(recovered: RecoveredState, rig: Drives, *, config_digest: str | None = None,
                 clock: Clock | None = None,
                 wait_timeout_s: float = WAIT_TIMEOUT_S, poll_s: float = POLL_S,
                 journal: Journal | None = None) -> StartDecision:
    """Decide the start state from the journal's :class:`RecoveredState` and the drives (``rig``).

    Only reads the drives (positions, position-reached, boot markers) - except that axes still
    moving after ``wait_timeout_s`` are stopped (MST), which is always safe. Never sends a move.
    Confirmed positions the drives agree with are journaled (``journal.confirmed``), a fault
    decision as a ``fault`` record.
    """
    clock = clock or MonotonicClock()
    state = recovered.state
    plan_steps = len(recovered.plan.get("steps", [])) if isinstance(recovered.plan, Mapping) else None
    info: dict[str, Any] = dict(recovered_state=None if state is None else state.value,
                                next_step=recovered.next_step, step_in_progress=recovered.step_in_progress,
                                plan_steps=plan_steps)
    if state is None or state in NOT_SET_UP_STATES:
        return StartDecision("disconnected", "the journal holds no set-up axes: connect and set up", **info)
    try:
        deadline = clock.now() + wait_timeout_s
        while True:
            # the moving flags first: a drive found at rest stays there (nothing commands it while
            # the daemon starts), so the positions read after them are where it came to rest; read
            # the other way round, an arrival between the reads looks like a stop half way
            moving = rig.moving()
            usteps = rig.read_usteps()
            markers = rig.boot_markers_present()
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
    target = decision.state
    trusted: dict[str, Any] = dict(positions_usteps=positions, positions_trusted=True, **info)
    resumed = _resume_at_rest(recovered, rig, positions)
    if resumed is not None:
        return StartDecision(resumed[0], resumed[1], resume_step=resumed[2], **trusted)
    if decision.last_move_complete and target in MOTION_STATES:
        why_not = _completion_unsafe(recovered, target)
        if why_not is not None:
            return StartDecision("stopping",
                                 f"{decision.reason}, but {why_not}: resumed in stopping (the operator "
                                 "decides: withdraw, jog or release)", **trusted)
    back = _unfinished_rest_state(recovered, target)
    if back is not None:
        return StartDecision(back[0].value, f"{decision.reason}, but {back[1]}", **trusted)
    return StartDecision(target.value, decision.reason, complete_move=decision.last_move_complete, **trusted)


def _unfinished_rest_state(recovered: RecoveredState, state: State) -> tuple[State, str] | None:
    """The rest state to resume in instead of ``state`` when the phase that entered it had not
    journaled what it made (the needle is outside in both): a plan, an alignment's reference frame."""
    if state in (State.planned, State.aligned) and recovered.plan is None:
        return State.targeted, "the plan was not journaled: resumed in targeted (plan again)"
    if state in (State.done, State.planned) and recovered.reentry is not None:
        return State.targeted, ("the re-entry's new plan was not journaled: resumed in targeted (plan again; "
                                "the withdrawn insertion's damage counts)")
    if state is State.aligned and not recovered.reference_saved:
        return State.planned, ("the alignment had not saved its reference frame: resumed in planned "
                               "(align again)")
    return None


def _resume_at_rest(recovered: RecoveredState, rig: Drives,
                    positions: Mapping[str, int]) -> tuple[str, str, int | None] | None:
    """(state, reason, step) to resume at rest a step the daemon's death interrupted, or None.
    Only when every axis is where the journal put it (its confirmed position or its last
    commanded target, i.e. at rest and not stopped half way). An insertion: the machine starts
    in ``aligned_for_next`` (``aligned`` if the needle is still at the port) with that step
    next, and the operator's ``insert`` continues it (``Procedure.restore``); a retraction (or
    a rotation not yet commanded): ``at_target``, the operator's ``retract``/``rotate``
    continues it. Nothing moves here. A measurement interrupted after its re-plan was
    journaled resumes at the target."""
    if recovered.state not in (State.inserting, State.measuring, State.retracting, State.rotating):
        return None
    for name, axis in recovered.axes.items():
        actual, tol = positions.get(name), TOLERANCE_USTEPS
        if actual is None:
            return None
        if axis.pending_usteps and not (abs(actual - axis.pending_usteps[-1]) <= tol or
                                        (axis.confirmed_usteps is not None and
                                         abs(actual - axis.confirmed_usteps) <= tol)):
            return None  # stopped between the confirmed position and the target: the operator decides
    if recovered.state is State.rotating and "rotation" not in recovered.axes_moved_in_state:
        index = rotation_step(recovered)
        steps = recovered.plan.get("steps", []) if recovered.plan is not None else []
        if index is not None and 0 <= index < len(steps) and steps[index].get("op") != "rotate":
            # the plan retracts without flipping: what the rotating phase would do is nothing
            return ("aligned_for_next", f"the daemon stopped after the retraction before step {index}, "
                    f"with no rotation planned there: resumed in aligned_for_next, step {index} "
                    f"({steps[index].get('op')}) next", None)
    found = interrupted_step(recovered)
    if found is not None and found[1] != "insert":
        index, op = found
        return ("at_target",
                f"the daemon stopped while {recovered.state.value} (step {index}: {op}); the drives "
                "are at rest where the journal says: resumed in at_target, the operator's "
                f"{op} continues step {index}" + (" with its journaled absolute target" if op == "retract"
                                                  else ""),
                index)
    index = None if found is None else found[0]
    if index is None:
        if (recovered.state is State.measuring and recovered.step_in_progress is None
                and recovered.next_step == 0 and recovered.plan is not None):
            return ("at_target", "the daemon stopped after the measurement at the target and its re-plan: "
                    "resumed in at_target", None)
        return None
    assert recovered.plan is not None  # an interrupted step is a step of the journaled plan
    step = recovered.plan["steps"][index]
    ins = positions.get("insertion", 0)
    depth_mm = rig.axis("insertion").units.from_usteps(ins) if "insertion" in positions else 0.0
    outside = abs(ins) <= TOLERANCE_USTEPS and recovered.previous_state is State.aligned
    state = "aligned" if outside else "aligned_for_next"
    towards = f" towards P{step['target']}" if step.get("target") else ""
    what = "measuring" if recovered.state is State.measuring else "inserting"
    return (state, f"the daemon stopped while {what} (step {index}: insert{towards}); the drives are at rest "
            f"where the journal says (depth {depth_mm:.3f} mm): resumed in {state}, the operator's insert "
            f"continues step {index} with its journaled absolute targets", index)


def _completion_unsafe(recovered: RecoveredState, state: State, tolerance_mm: float = 0.01) -> str | None:
    """Why firing ``reached`` for a motion that completed while the daemon was down is not safe
    (None when it is): the completion must not start another move, and the completed move must
    be the end of the step in progress, not a part of it (a mid-course stop)."""
    if state is State.retracting:
        return "its completion would start the rotation on its own"
    if state is State.calibrating:
        return "an interrupted calibration must be redone"
    ins = recovered.axes.get("insertion")
    if state is State.withdrawing:
        if ins is None or ins.commanded_units is None or abs(ins.commanded_units) > tolerance_mm:
            return "the completed move did not end at the port"
        return None
    if state is State.inserting:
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
