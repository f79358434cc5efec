"""After a restart: what the journal says the procedure knew and where it was in its plan (pure, no I/O).

* :func:`recover` replays the records into a :class:`RecoveredState`: the last state, each axis's
  confirmed and commanded positions, the last plan and its step progress, the measurements.
* :func:`interrupted_step` - which plan step a restart interrupted and the operator may continue;
  :func:`start_of_move` - the depth an insertion move started from.
* :func:`rebuild` - the procedure's knowledge rebuilt from a RecoveredState and the records
  (plan, executed steps, measurements, body fit) and, for an interrupted step, the rest of it as
  absolute segments (:class:`Resume`): the operator's next trigger repeats the interrupted move
  with the same absolute target, never a relative one. ``Procedure.restore`` applies it.

Whether the drives agree with the journal is the daemon's start-up decision
(:mod:`needlerig.procedure.recovery.startup`); nothing here reads or moves a drive.
"""
from __future__ import annotations

import dataclasses
import logging
import types
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from needlerig.errors import JournalError
from needlerig.planner import Plan, Step
from needlerig.procedure.closed_loop import BodyEstimate
from needlerig.procedure.correction import journaled_lag_deg_per_mm
from needlerig.procedure.journal import (
    CAMERA_NOTE,
    EXECUTED_NOTE,
    FINISH_NOTE,
    INSERT_NOTE,
    REENTRY_NOTE,
    REFERENCE_NOTE,
    Record,
)
from needlerig.procedure.knowledge import Knowledge, Resume
from needlerig.procedure.motion import Segment
from needlerig.procedure.rig import INSERTION
from needlerig.procedure.sensing import Measurement
from needlerig.procedure.states import HOLDS_TARGETS, RESUMABLE_STATES, State

_LOG = logging.getLogger(__name__)



@dataclass(frozen=True)
class AxisState:
    """What the journal knows about one axis (positions are absolute drive counts)."""

    axis: str
    unit: str
    confirmed_usteps: int | None = None
    confirmed_units: float | None = None
    commanded_usteps: int | None = None  # the last commanded target (absolute)
    commanded_units: float | None = None
    pending_usteps: tuple[int, ...] = ()  # targets commanded since the last confirmation

    @property
    def command_confirmed(self) -> bool:
        """False if a move was commanded and no position was read back since."""
        return not self.pending_usteps

    def possible_range_usteps(self) -> tuple[int, int] | None:
        """Where the axis may be: the confirmed position, or anywhere between it and pending targets."""
        points = [p for p in (self.confirmed_usteps, *self.pending_usteps) if p is not None]
        return (min(points), max(points)) if points else None


@dataclass(frozen=True)
class RecoveredState:
    """The last confirmed state derived from the journal (see :func:`recover`)."""

    state: State | None = None  # None: the journal holds no transition
    previous_state: State | None = None
    last_trigger: str | None = None
    fault_reason: str | None = None
    config_digest: str | None = None
    axes: Mapping[str, AxisState] = field(default_factory=lambda: types.MappingProxyType({}))
    plan: Mapping[str, Any] | None = None
    next_step: int | None = None  # index into plan["steps"] of the next step to run
    step_in_progress: int | None = None  # started and not done
    measurements: tuple[Mapping[str, Any], ...] = ()  # since the last setup (entering ready)
    axes_moved_in_state: tuple[str, ...] = ()  # axes commanded since the last transition
    last_seq: int = 0
    targets_mm: tuple[tuple[float, float], ...] | None = None  # the last set_targets' (None: configured)
    reference_saved: bool = False  # the last alignment's needle-free frame was saved (REFERENCE_NOTE)
    radius_mm: float | None = None  # from the last calibration that reached ``calibrated``
    #: the last set_obstacles' obstacles (file form) and clearance (None: the configured ones)
    obstacles: tuple[Mapping[str, Any], ...] | None = None
    clearance_mm: float | None = None
    camera: Mapping[str, Any] | None = None  # the last measured camera calibration (CAMERA_NOTE's fields)
    #: a re-entry decided (REENTRY_NOTE's reason and damage_mm) whose new plan is not yet journaled
    reentry: Mapping[str, Any] | None = None

    @property
    def unconfirmed_axes(self) -> tuple[str, ...]:
        return tuple(name for name, a in self.axes.items() if not a.command_confirmed)


def _to_state(name: Any, record: Record) -> State:
    try:
        return State(name)
    except ValueError:
        raise JournalError(f"journal record {record.seq} (line {record.line}): "
                           f"unknown state {name!r}") from None


def recover(records: Iterable[Record]) -> RecoveredState:
    """Replay records into the last confirmed state (pure; no I/O)."""
    state: State | None = None
    previous: State | None = None
    last_trigger = fault_reason = digest = None
    axes: dict[str, AxisState] = {}
    plan = None
    next_step = in_progress = None
    measurements: list[Mapping[str, Any]] = []
    moved: list[str] = []
    last_seq = 0
    targets: tuple[tuple[float, float], ...] | None = None
    reference_saved = False
    radius: float | None = None
    measured_radius: float | None = None  # of the calibration in progress
    obstacles: tuple[Mapping[str, Any], ...] | None = None
    clearance: float | None = None
    camera: Mapping[str, Any] | None = None
    reentry: Mapping[str, Any] | None = None
    for r in records:
        last_seq = r.seq
        kind = r.type
        if kind == "session":
            digest = r["config_digest"]
        elif kind == "transition":
            source, dest = _to_state(r["from"], r), _to_state(r["to"], r)
            last_trigger = r["trigger"]
            if last_trigger == "set_obstacles":
                given = r.get("kwargs") or {}
                obstacles = tuple(dict(o) for o in given.get("obstacles") or ())
                clearance = float(given["clearance_mm"]) if "clearance_mm" in given else clearance
            if r.get("internal") and source is dest:
                continue  # jog / abort / set_obstacles in place: the state did not change
            previous, state = source, dest
            moved = []
            if dest is State.fault:
                fault_reason = str(r.get("reason") or "fault (no reason given)")
            elif source is State.fault:
                fault_reason = None
            if dest is State.ready:
                measurements = []
            if dest is State.targeted:  # new targets or obstacles: any plan before them is void
                if last_trigger != "set_obstacles":
                    given = (r.get("kwargs") or {}).get("targets_mm")
                    targets = None if given is None else tuple((float(x), float(y)) for x, y in given)
                plan, next_step, in_progress = None, None, None
            if dest in (State.targeted, State.stopping, State.ready):
                reentry = None  # new targets, an abort or a new setup end a re-entry
            if dest is State.aligned:
                reference_saved = False  # every alignment takes (and saves) a new reference frame
            if dest is State.calibrating:  # a new calibration replaces the radius (if it finishes)
                radius = measured_radius = None
            elif dest is State.calibrated and source is State.calibrating:
                radius = measured_radius  # an interrupted calibration's radius is not taken
        elif kind == "note" and r.get("text") == REFERENCE_NOTE:
            reference_saved = True
        elif kind == "note" and r.get("text") == REENTRY_NOTE:
            reentry = types.MappingProxyType({"reason": str(r.get("reason", "")),
                                              "damage_mm": float(r.get("damage_mm") or 0.0),
                                              "radius_mm": r.get("radius_mm")})
        elif kind == "note" and r.get("text") == CAMERA_NOTE:
            camera = types.MappingProxyType({k: v for k, v in r.fields.items() if k != "text"})
        elif kind == "fault":
            if state is not State.fault:
                previous, state = state, State.fault
            fault_reason = r["reason"]
            moved = []
        elif kind == "commanded":
            name = r["axis"]
            old = axes.get(name, AxisState(name, r["unit"]))
            axes[name] = dataclasses.replace(old, unit=r["unit"], commanded_usteps=r["target_usteps"],
                                             commanded_units=float(r["target_units"]),
                                             pending_usteps=(*old.pending_usteps, r["target_usteps"]))
            if name not in moved:
                moved.append(name)
        elif kind == "confirmed":
            name = r["axis"]
            old = axes.get(name, AxisState(name, r["unit"]))
            axes[name] = dataclasses.replace(old, unit=r["unit"], confirmed_usteps=r["position_usteps"],
                                             confirmed_units=float(r["position_units"]), pending_usteps=())
        elif kind == "measurement":
            measurements.append(types.MappingProxyType(dict(r.fields)))
            fit = r["values"].get("fit") if r["kind"] == "calibration" else None
            if isinstance(fit, dict) and "radius_mm" in fit:
                measured_radius = float(fit["radius_mm"])
        elif kind == "plan":
            plan = r["plan"]
            reentry = None  # the re-entry's new plan (or any later plan) is made
            next_step, in_progress = r["first_step"], None
        elif kind == "step":
            if r["status"] == "started":
                in_progress = r["index"]
            else:
                next_step = r["index"] + 1
                if in_progress == r["index"]:
                    in_progress = None
    return RecoveredState(state=state, previous_state=previous, last_trigger=last_trigger,
                          fault_reason=fault_reason if state is State.fault else None, config_digest=digest,
                          axes=types.MappingProxyType(axes), plan=plan, next_step=next_step,
                          step_in_progress=in_progress, measurements=tuple(measurements),
                          axes_moved_in_state=tuple(moved), last_seq=last_seq, targets_mm=targets,
                          reference_saved=reference_saved, radius_mm=radius, obstacles=obstacles,
                          clearance_mm=clearance, camera=camera, reentry=reentry)



def start_of_move(records: list[Record], after_seq: int) -> float | None:
    """Where the insertion axis was (mm, its last confirmed position) when the first insertion
    move commanded after record ``after_seq`` was sent; None if none was commanded. ``records``
    must reach back to that confirmation: the whole journal (a retraction's start was confirmed
    when the insertion before it ended, before the step and the re-plan were journaled)."""
    cmd = next((r for r in records if r.seq > after_seq and r.type == "commanded"
                and r["axis"] == INSERTION), None)
    if cmd is None:
        return None
    conf = [r for r in records if r.seq < cmd.seq and r.type == "confirmed" and r["axis"] == INSERTION]
    return float(conf[-1]["position_units"]) if conf else None


def rotation_step(recovered: RecoveredState) -> int | None:
    """In ``rotating``: the index of the plan step after the retraction (the rotation, when the
    plan turns there), whether or not its start was journaled; None if the journal cannot say."""
    steps = recovered.plan.get("steps") if isinstance(recovered.plan, Mapping) else None
    index = recovered.step_in_progress
    if index is None:  # the retraction was journaled done, the next step not yet started
        return recovered.next_step
    if isinstance(steps, list) and 0 <= index < len(steps) and steps[index].get("op") == "retract":
        return index + 1  # the retraction had ended (its completion brought the machine here)
    return index


def interrupted_step(recovered: RecoveredState) -> tuple[int, str] | None:
    """(index into ``recovered.plan["steps"]``, op) of the plan step that a controller restart
    interrupted and the operator may continue: an insertion started and not done while
    ``inserting``, or done and not yet measured (``measuring``); a retraction started while
    ``retracting``; a rotation not yet commanded while ``rotating`` (started, or not even that:
    the retraction before it ended, the machine entered ``rotating``, and the restart came before
    the rotation step's record; a commanded one completes on its own: its completion moves
    nothing). None otherwise."""
    state = recovered.state
    plan = recovered.plan
    steps = plan.get("steps") if isinstance(plan, Mapping) else None
    if not isinstance(steps, list):
        return None
    index = recovered.step_in_progress
    if state in (State.inserting, State.measuring):
        op = "insert"
        if index is None and state is State.measuring and recovered.next_step:
            index = recovered.next_step - 1
    elif state is State.retracting:
        op = "retract"
    elif state is State.rotating and "rotation" not in recovered.axes_moved_in_state:
        op = "rotate"
        index = rotation_step(recovered)
    else:
        return None
    if index is None or not 0 <= index < len(steps):
        return None
    step = steps[index]
    return (index, op) if hasattr(step, "get") and step.get("op") == op else None


#: what :func:`rebuild` returns (the name before the knowledge was one object)
Rebuilt = Knowledge


def rebuild(recovered: RecoveredState, records: Iterable[Record] | None, *, state: State,
            depth_mm: Callable[[], float], configured: Knowledge | None = None,
            default_targets_mm: Iterable[tuple[float, float]] = ()) -> Knowledge:
    """The procedure's knowledge after a restart (module doc). ``state`` is the state the machine
    starts in; ``depth_mm()`` reads the insertion depth (asked only for an interrupted insertion);
    ``configured`` is the knowledge before the restore (the configured obstacles and clearance,
    which the operator's journaled ones replace); ``default_targets_mm`` the configured targets
    (``procedure.targets_mm``), held in a targets state whose targets the journal does not name.

    With the journal's ``records``, the executed steps (mid-course ones included) are replayed from
    ``executed`` notes and the latest body fit from the measurements; an insertion step the restart
    interrupted is rebuilt from its journaled absolute targets (``insert segments`` /
    ``mid-course finish`` notes). When the machine starts at rest (aligned, aligned_for_next,
    at_target) that step stays at the head of the queue and its trigger runs only what is left of
    it -- the same absolute targets (a move already made is a move to where the axis is), the
    mid-course measurement if it had not been taken, the rest of the finish -- then measures.
    ``camera`` is the journal's measured camera (its file still to be loaded);
    ``torsion_lag_deg_per_mm`` the calibration's last torsion measurement's (issue 21)."""
    base = configured or Knowledge()
    out = Knowledge(targets_mm=base.targets_mm, radius_mm=recovered.radius_mm,
                    obstacles=(base.obstacles if recovered.obstacles is None
                               else tuple(dict(o) for o in recovered.obstacles)),
                    clearance_mm=(base.clearance_mm if recovered.clearance_mm is None
                                  else recovered.clearance_mm))
    camera = recovered.camera
    if camera is not None and camera.get("file"):
        out.camera = dict(camera)
    p = out.progress
    out.torsion_lag_deg_per_mm = journaled_lag_deg_per_mm(recovered.measurements)
    for m in recovered.measurements:
        try:
            out.measurements.append(Measurement.from_dict(m["values"]))
        except (KeyError, TypeError, ValueError, IndexError):
            _LOG.warning("journal measurement %r not restored", m.get("kind"))
    d = recovered.plan
    if d is None:
        if state in HOLDS_TARGETS:
            out.targets_mm = recovered.targets_mm or (tuple(default_targets_mm) or None)
        return out
    steps = [Step.from_dict(x) for x in d["steps"]]
    out.plan = plan = Plan.from_dict({**d, "steps": d.get("original_steps", d["steps"])})
    out.targets_mm = plan.targets_mm
    out.port_mm = (plan.entry_mm[0], 0.0)
    out.radius_mm = float(d.get("calibrated_radius_mm") or out.radius_mm or plan.radius_mm)
    p.executed = [Step.from_dict(x) for x in d.get("executed_steps", [])]
    p.executed_start_bevel = d.get("executed_start_bevel")
    out.aim_angle_deg = d.get("aim_angle_deg") or plan.insertion_angle_deg
    out.extra_turns = int(d.get("extra_turns", 0))
    out.earlier_damage_mm = float(d.get("earlier_damage_mm") or 0.0)
    out.reentries = int(d.get("reentries") or 0)
    planned = d.get("planned_damage_mm")
    out.planned_damage_mm = plan.tissue_damage_mm if planned is None else float(planned)
    out.reentry = None if recovered.reentry is None else dict(recovered.reentry)
    body = d.get("body")
    out.body = None if not body else BodyEstimate.from_dict(body)
    for k, md in (d.get("reached") or {}).items():
        out.reached[int(k)] = Measurement.from_dict(md)
    for m in recovered.measurements:
        if m.get("kind") == "target" and m.get("target") is not None:
            out.reached[int(m["target"])] = Measurement.from_dict(m["values"])
    done_upto = recovered.next_step or 0
    running = recovered.step_in_progress
    first_open = running if running is not None else done_upto
    after: list[Record] | None = None
    recs: list[Record] = []
    if records is not None:
        recs = list(records)
        last_plan = max((r.seq for r in recs if r.type == "plan"), default=0)
        after = [r for r in recs if r.seq > last_plan]
        for r in after:
            if r.type == "note" and r.get("text") == EXECUTED_NOTE:
                p.executed.append(Step.from_dict(r["step"]))
                if p.executed_start_bevel is None:
                    p.executed_start_bevel = r.get("start_bevel")
            elif r.type == "note" and r.get("text") == FINISH_NOTE:
                out.extra_turns += int(r.get("flips", 0))
            elif r.type == "measurement" and isinstance(r["values"].get("fit"), dict) \
                    and "entry_x_mm" in r["values"]["fit"]:
                out.body = BodyEstimate.from_dict(r["values"]["fit"])  # the latest fit of the needle body
    else:  # the plan's steps stand for what was executed
        p.executed += steps[:first_open]
        if running is not None:
            p.executed.append(steps[running])
    p.journaled_steps = steps
    interrupted = interrupted_step(recovered)
    if interrupted is not None and after is not None and state in RESUMABLE_STATES:
        k, op = interrupted
        p.queue = steps[k:]
        p.step_index, p.active_step = k, None
        if op == "insert":
            p.resume = _rest_of_insert(k, steps[k], after, recs, depth_mm,
                                         measured_only=recovered.state is State.measuring)
            p.current_target = steps[k].target
        else:
            if op == "retract":
                p.resume = _rest_of_retract(k, steps[k], after, recs)
            p.current_target = _last_target(steps[:k])
    else:
        nxt = first_open + (1 if running is not None else 0)
        if (recovered.state is State.rotating and "rotation" in recovered.axes_moved_in_state
                and running is not None and 0 <= running < len(steps) and steps[running].op == "rotate"
                and after is not None):
            started = _started(after, running)
            noted = started is not None and any(
                r.type == "note" and r.get("text") == EXECUTED_NOTE and r.seq > started.seq for r in after)
            if started is not None and not noted:
                p.completed_step = steps[running]
        p.queue = steps[nxt:]
        p.step_index = nxt
        p.active_step = running
        if running is not None and steps[running].op == "insert":
            p.current_target = steps[running].target
        else:
            p.current_target = _last_target(steps[:first_open])
    return out


def _last_target(steps: list[Step]) -> int | None:
    last = next((st for st in reversed(steps) if st.op == "insert"), None)
    return None if last is None else last.target


def _started(after: list[Record], index: int) -> Record | None:
    return next((r for r in after if r.type == "step" and r["index"] == index
                 and r["status"] == "started"), None)


def _rest_of_retract(index: int, step: Step, after: list[Record], history: list[Record]) -> Resume | None:
    """What is left of retraction step ``index``: the move to its journaled absolute target
    (None if it had not been commanded: it runs as a fresh step). Its length counts from where
    the axis was confirmed before the move (in ``history``, the whole journal)."""
    started = _started(after, index)
    if started is None:
        return None
    recs = [r for r in after if r.seq > started.seq]
    cmd = next((r for r in recs if r.type == "commanded" and r["axis"] == INSERTION), None)
    if cmd is None:
        return None
    to = float(cmd["target_units"])
    if any(r.type == "note" and r.get("text") == EXECUTED_NOTE for r in recs):
        # the move ended and was journaled as executed: nothing is left but its completion
        return Resume(index, step, [], to, "its move was complete")
    seg = Segment("depth", to, step=step, start_mm=start_of_move(history, started.seq))
    return Resume(index, step, [seg], to, f"to depth {to:.3f} mm")


def _rest_of_insert(index: int, step: Step, after: list[Record], history: list[Record],
                    depth_mm: Callable[[], float], *, measured_only: bool) -> Resume | None:
    """What is left of insertion step ``index`` after a restart, from the journal records ``after``
    the last plan record (None: nothing of it moved, it runs as a fresh step)."""
    started = _started(after, index)
    if started is None:
        return None
    recs = [r for r in after if r.seq > started.seq]
    seg = next((r for r in recs if r.type == "note" and r.get("text") == INSERT_NOTE
                and r.get("index") == index), None)
    if seg is None:
        return None
    depth = depth_mm()
    done = measured_only or any(r.type == "step" and r["index"] == index and r["status"] == "done"
                                for r in recs)
    if done:
        return Resume(index, step, [], depth, "its moves were complete: measure at the target")
    executed = [r for r in recs if r.type == "note" and r.get("text") == EXECUTED_NOTE]
    start_mm, target = float(seg["start_depth_mm"]), seg.get("target")
    end_mm, split = float(seg["end_depth_mm"]), bool(seg.get("split"))
    segs: list[Segment] = []
    parts: list[str] = []
    if not executed:
        if seg.get("bevel_deg") is not None:
            segs.append(Segment("bevel", float(seg["bevel_deg"])))
        to = float(seg["first_depth_mm"]) if split else end_mm
        if not (split and to == start_mm):  # a first part of 0: measured before it moves
            segs.append(Segment("depth", to, step=Step("insert", length_mm=to - start_mm,
                                                      target=None if split else target), start_mm=start_mm))
            parts.append(f"to depth {to:.3f} mm" + (" (the first part)" if split else ""))
    if split:
        # the latest finish (a second look writes a second one: it replaces what was left of the first)
        finish = next((r for r in reversed(recs) if r.type == "note" and r.get("text") == FINISH_NOTE
                       and r.get("index") == index), None)
        if finish is None:
            segs.append(Segment("measure", label="midcourse", target=target))
            parts.append(f"the mid-course measurement and finish towards P{target}")
        else:
            done_notes = [r for r in executed if r.seq > finish.seq]
            # each executed note ends a move with a step; a move without one (a compensated
            # rotation's going past, issue 21) is passed with the step that follows it
            moves = [Segment.from_dict(x) for x in finish["segments"]]
            k = seen = 0
            while k < len(moves) and seen < len(done_notes):
                seen += moves[k].step is not None
                k += 1
            rest = moves[k:]
            if rest and rest[0].kind == "depth":  # it may have moved: its length counts from its start
                rest[0].start_mm = start_of_move(history, done_notes[-1].seq if done_notes else finish.seq)
            segs += rest
            # counted as the finish's steps (a rotation's settling swings are part of its step)
            left = sum(sg.step is not None for sg in rest)
            if not left and any(sg.kind == "measure" for sg in rest):
                parts.append(f"the second look and its finish towards P{target}")
            else:
                parts.append(f"{left} of {sum(sg.step is not None for sg in moves)} finishing moves")
    ends = [sg.value for sg in segs if sg.kind == "depth"]
    return Resume(index, step, segs, max([end_mm if split else depth, *ends]),
                  ", then ".join(parts) or "measure at the target")


__all__ = ["RESUMABLE_STATES", "AxisState", "Rebuilt", "RecoveredState", "Resume", "interrupted_step",
           "rebuild", "recover", "rotation_step", "start_of_move"]
