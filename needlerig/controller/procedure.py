"""What each phase of the procedure does with the rig, the camera, vision and the planner.

Interface (for the daemon, ``needlerig ctl``/``menu`` and the demo) -- stable::

    from needlerig.controller.procedure import Procedure
    from needlerig.controller.rig_config import RigConfig, load_rig_config

    proc = Procedure(config,                      # RigConfig (load_rig_config(path))
                     bus=None,                    # injected TmclBus (tests); else opened from config.bus
                     camera=None,                 # injected FrameSource; else opened from config.camera
                     clock=None,                  # Clock for every wait/poll (default MonotonicClock)
                     journal=None,                # injected Journal; else Journal.open(config.journal.path)
                                                  # (no journal when that path is None)
                     sim=None,                    # the SimRig when emulated (align places the needle)
                     out_dir=None,                # where overlays/plots are saved (None: not saved)
                     initial=State.disconnected,  # a restarted daemon passes the recovered state ...
                     fault_reason=None)           # ... and the reason when that is State.fault
    proc.machine            # the ProcedureMachine (its listeners, options(), to_mermaid())
    proc.rig                # the Rig (depth_mm / bevel_deg, stop_all, read_usteps, boot markers);
                            # None until connect
    proc.status() -> dict   # JSON-able: {"state", "fault_reason", "depth_mm", "bevel_deg" (read from
                            #  the drives, None when the bus is closed), "moving", "target" (number of
                            #  the current/next target or None), "next_trigger", "targets_mm", "plan"
                            #  (dict or None), "next_steps", "radius_mm", "closed_loop",
                            #  "measurements" [list of dicts], "bus" (BusCounters as dict),
                            #  "last_error", "phases"}
    proc.triggers() -> list[str]   # operator triggers allowed now (guards probed)
    proc.trigger(name, **kwargs) -> State
                            # fire one operator trigger; phases that move the needle run until
                            # their completion event (reached/measured), polling the drives through
                            # the clock every config.procedure.poll_s. Raises TriggerError /
                            # GuardRefused (nothing happened); errors during motion end in fault.
    proc.set_targets(targets_mm: list[tuple[float, float]]) -> State   # = trigger("set_targets", ...)
    proc.abort() -> None    # thread-safe, callable while trigger() runs in another thread: stops
                            # both axes at once (MST on each), then the machine goes to stopping;
                            # the running motion wait ends within one poll period.
    proc.add_listener(callback) -> unsubscribe   # callback(StateChange | Refusal), see machine.py
    proc.next_trigger() -> str | None             # what the plan does next (for run_all / a menu hint)
    proc.run_all(progress=None) -> ProcedureReport   # every phase automatically (demo, tests)
    proc.report() -> ProcedureReport               # needlerig.controller.report
    proc.restore(recovered, records=None)          # after a restart (build with initial = the start
                                                   # state): plan, progress, measurements, body fit
                                                   # from the journal; reopens the bus and adopts
                                                   # the drives' positions; an interrupted step
                                                   # (controller.restore.interrupted_step(recovered)
                                                   #  -> (index, op))
                                                   # stays next and its trigger runs what is left
    proc.close()            # stop the axes if moving, close bus, camera and journal (idempotent)

Journal: every transition (machine listener), every commanded absolute target (before it is
sent, by :class:`~needlerig.controller.rig.Rig`), every confirmed position (after a stop: once
the axes are at rest, waited for through the clock up to ``procedure.stop_timeout_s``),
measurements, plans (also at align: the aimed first insertion) and step progress, and before
any move of an insertion step its absolute targets (``insert segments`` note) and of its
mid-course finish (``mid-course finish`` note): after a crash :meth:`Procedure.restore`
rebuilds the rest of an interrupted step from them, so the operator's next trigger repeats
the interrupted move with the same absolute target, never a relative one.

Motion: a phase that moves the needle queues *segments* (absolute depth or bevel targets, and
measurements between them) and returns; :meth:`Procedure.trigger` then runs them outside the
machine's lock, polling position and the position-reached flag every ``poll_s`` on the clock,
with a stall detector (no progress for ``stall_s``) and a move timeout, and fires the
completion trigger. :meth:`Procedure.abort` can therefore always get in.

Closed loop (``procedure.closed_loop``): after every measurement the port, insertion angle and
radius are re-estimated from the observed track (a least-squares fit of the arc chain the
executed steps make, seeded by a circle fit), and the remaining steps are re-planned on that
body (``planner.replan``); the initial plan keeps its turning points PLAN_TURN_MARGIN_MM deeper
than ``min_turn_depth_mm`` so that the real body's turning points stay within it. With ``procedure.correction.enabled`` every insertion long enough
stops ``lead_mm`` before its target, measures, and finishes on the measured state: straight on
if the target lies on the continuation, else with one flip (an S-curve: the flip can only
turn outwards, so insertions aim ``margin_mm`` to the inner side of their target). The extra
turns are counted in the report. The geometry (body fit, finishes, biased aims, re-plan with
extension) is pure and lives in :mod:`needlerig.controller.closed_loop`; this module decides
when to use it.

Elsewhere: :mod:`~needlerig.controller.restore` reads which step a restart interrupted from the
journal; :mod:`~needlerig.controller.sim_link` reaches an emulator in another process
(``camera.place_url``).

The machine table is :data:`PROCEDURE_TRANSITIONS`: machine.TRANSITIONS plus ``insert`` from
``at_target`` (a plan may reach a target on the way to the next one: insert, insert) and the
guard ``follows_plan`` on insert/retract/rotate (the operator cannot skip a plan step).
"""
from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from needlerig.clock import Clock, MonotonicClock
from needlerig.controller.closed_loop import (BodyEstimate, bias_targets, biased_first_arc, finish_options, fit_body,
                                              replan_or_extend, z_options)
from needlerig.controller.journal import Journal
from needlerig.controller.machine import (PROCEDURE_TRANSITIONS, Firing, ProcedureMachine, State,
                                          StateChange, TriggerError)
from needlerig.controller.report import PhaseTime, ProcedureReport, TargetResult
from needlerig.controller.rig import INSERTION, ROTATION, Rig
from needlerig.controller.restore import interrupted_step, start_of_move
from needlerig.controller.rig_config import RigConfig
from needlerig.controller.sim_link import HttpSimLink
from needlerig.errors import MoveTimeout, NotReadyError, PlanError, RigError, VisionError
from needlerig.planner import Constraints, Plan, Step
from needlerig.planner.geometry import Pose
from needlerig.planner.plan import Bevel, flip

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
#: journal notes (before any move) with the absolute targets of an insertion step and of its
#: mid-course finish: a restarted controller finishes an interrupted step from them
INSERT_NOTE = "insert segments"
FINISH_NOTE = "mid-course finish"


class StallError(MoveTimeout):
    """An axis made no progress towards its target for ``stall_s`` (it is stalled)."""


# ====================================================================== values
@dataclass(frozen=True)
class Measurement:
    """One vision measurement (tissue mm). ``true_tip_mm`` only on the emulated rig."""

    kind: str  # "calibration" | "midcourse" | "target"
    target: int | None
    depth_mm: float
    tip_mm: tuple[float, float]
    track_points: int
    confidence: float
    true_tip_mm: tuple[float, float] | None = None
    fit: dict[str, float] | None = None
    time_s: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "target": self.target, "depth_mm": self.depth_mm, "tip_mm": list(self.tip_mm),
                "track_points": self.track_points, "confidence": self.confidence,
                "true_tip_mm": None if self.true_tip_mm is None else list(self.true_tip_mm),
                "fit": self.fit, "time_s": self.time_s}

    @classmethod
    def from_dict(cls, d: Any) -> "Measurement":
        """Inverse of :meth:`to_dict` (a journaled measurement's values; missing fields default)."""
        tip = d.get("tip_mm")
        true = d.get("true_tip_mm")
        return cls(str(d.get("kind", "target")), d.get("target"), float(d.get("depth_mm", 0.0)),
                   (float(tip[0]), float(tip[1])), int(d.get("track_points", 0)), float(d.get("confidence", 0.0)),
                   None if true is None else (float(true[0]), float(true[1])), d.get("fit"),
                   float(d.get("time_s", 0.0)))


@dataclass
class _Segment:
    kind: str  # "depth" | "bevel" | "call"
    value: float = 0.0
    fn: Callable[[], None] | None = None
    step: Step | None = None  # the executed step this segment makes (insert/retract/rotate)
    label: str = ""
    start_mm: float | None = None  # depth where the step began (a continued step: its length counts from there)

    def to_dict(self) -> dict[str, Any]:
        """A journal-able form of a depth/bevel segment (absolute target ``value``, mm or deg)."""
        return {"kind": self.kind, "value": self.value, "start_mm": self.start_mm,
                "step": None if self.step is None else self.step.to_dict()}

    @classmethod
    def from_dict(cls, d: Any) -> "_Segment":
        step = d.get("step")
        start = d.get("start_mm")
        return cls(str(d["kind"]), float(d["value"]), step=None if step is None else Step.from_dict(step),
                   start_mm=None if start is None else float(start))


@dataclass
class _Resume:
    """The rest of plan step ``index`` that a controller restart interrupted (see Procedure.restore):
    the operator's ``insert`` runs ``segments`` (absolute targets) instead of a fresh step."""

    index: int
    step: Step
    segments: list[_Segment]
    end_depth_mm: float
    what: str


# ====================================================================== the procedure
class Procedure:
    """The machine's phases against a Rig, a frame source, vision and the planner (module doc)."""

    def __init__(self, config: RigConfig, *, bus: Any = None, camera: Any = None, clock: Clock | None = None,
                 journal: Journal | None = None, sim: Any = None, out_dir: str | Path | None = None,
                 initial: State = State.disconnected, fault_reason: str | None = None,
                 on_progress: Callable[[str], None] | None = None) -> None:
        self.config = config
        self.p = config.procedure
        self.clock: Clock = clock or MonotonicClock()
        self._injected_bus = bus
        self._bus = None
        self._camera = camera
        self._own_camera = camera is None
        self.sim = sim if sim is not None else (HttpSimLink(config.camera.place_url) if config.camera.place_url else None)
        self.out_dir = Path(out_dir) if out_dir is not None else None
        if self.out_dir is not None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        self._own_journal = journal is None and config.journal.path is not None
        self.journal = journal if journal is not None else (Journal.open(config.journal.path) if config.journal.path else None)
        self.rig: Rig | None = None
        self._progress = on_progress
        # procedure state
        self.closed_loop = self.p.closed_loop
        self.radius_mm: float | None = None
        self.calibration = None  # CameraCalibration
        self.targets_mm: tuple[tuple[float, float], ...] | None = None
        self.plan: Plan | None = None
        self.aim_angle_deg: float | None = None
        self.queue: list[Step] = []
        self.executed: list[Step] = []
        self.executed_start_bevel: Bevel | None = None
        self.body: BodyEstimate | None = None
        self.measurements: list[Measurement] = []
        self.reached: dict[int, Measurement] = {}
        self.placement: Any = None
        self.extra_turns = 0
        self.replans = 0
        self.last_error: str | None = None
        self.phase_times: list[PhaseTime] = []
        self._phase_start: tuple[str, str, float, float] | None = None
        self._reference = None  # vision reference frame (needle outside)
        self._port_mm: tuple[float, float] | None = None
        self._segments: deque[_Segment] | None = None
        self._completion: str | None = None
        self._abort = threading.Event()
        self._busy = threading.Lock()
        self._moving_flag = False
        self._overlay_index = 0
        self._current_target: int | None = None
        self._step_index = 0
        self._active_step: int | None = None
        self._journaled_steps: list[Step] = []
        self._resume: _Resume | None = None
        self._closed = False
        self.machine = ProcedureMachine(self, initial=initial, fault_reason=fault_reason, table=PROCEDURE_TRANSITIONS)
        if self.journal is not None:
            self.machine.add_listener(self.journal.record_event)
        self.machine.add_listener(self._time_phases)

    # ------------------------------------------------------------------ public API
    def add_listener(self, callback: Callable[[Any], None]) -> Callable[[], None]:
        return self.machine.add_listener(callback)

    @property
    def state(self) -> State:
        return self.machine.state

    def triggers(self) -> list[str]:
        """Operator triggers allowed now, guards probed (for a menu)."""
        return [o.trigger for o in self.machine.options(by="operator") if o.allowed]

    def next_trigger(self) -> str | None:
        """The operator trigger the procedure would fire next (None when there is nothing to do)."""
        s = self.machine.state
        nxt = {State.disconnected: "connect", State.idle: "setup", State.ready: "calibrate",
               State.planned: "align", State.aligned: "insert", State.aligned_for_next: "insert",
               State.stopping: "withdraw"}
        if s in nxt:
            return nxt[s]
        if s is State.calibrated:
            return "set_targets" if (self.targets_mm or self.p.targets_mm) else None
        if s is State.targeted:
            return "plan"
        if s is State.at_target:
            return self.queue[0].op if self.queue else "withdraw"
        return None

    def trigger(self, name: str, **kwargs: Any) -> State:
        """Fire operator trigger ``name`` and run the motion it starts to completion (module doc)."""
        if not self._busy.acquire(blocking=False):
            raise NotReadyError(f"cannot fire {name!r}: a phase is running (abort is always possible)")
        try:
            self._abort.clear()
            self.machine.fire(name, **kwargs)
            self._drive()
            return self.machine.state
        finally:
            self._busy.release()

    def set_targets(self, targets_mm: Any) -> State:
        return self.trigger("set_targets", targets_mm=[(float(x), float(y)) for x, y in targets_mm])

    def abort(self) -> None:
        """Stop both axes now (any thread), then take the machine to stopping."""
        self._abort.set()
        if self.rig is not None:
            problems = self.rig.stop_all()
            if problems:
                self.last_error = "; ".join(problems)
        try:
            self.machine.fire("abort")
        except TriggerError:
            pass

    def run_all(self, progress: Callable[[str], None] | None = None) -> ProcedureReport:
        """Run every phase automatically from the current state to done (or fault/stopping)."""
        if progress is not None:
            self._progress = progress
        if self.machine.state is State.calibrated and not self.targets_mm and not self.p.targets_mm:
            raise PlanError("no targets: give them in procedure.targets_mm or with set_targets")
        while self.machine.state not in (State.done, State.fault):
            name = self.next_trigger()
            if name is None:
                break
            if name == "set_targets":
                self.set_targets(self.targets_mm or self.p.targets_mm)
            else:
                self.trigger(name)
            if self.machine.state is State.stopping and name != "withdraw":
                break
        if self.machine.state is State.fault:
            self._say(f"fault: {self.machine.fault_reason}")
        return self.report()

    def status(self) -> dict[str, Any]:
        depth = bevel = None
        moving = None
        if self.rig is not None:
            try:
                pos = self.rig.position()
                depth, bevel = pos.depth_mm, pos.bevel_deg
                moving = self.rig.is_moving()
            except RigError as exc:
                self.last_error = str(exc)
        if self.machine.state in (State.inserting, State.measuring, State.at_target) and self._current_target:
            nxt = self._current_target
        else:
            nxt = next((s.target for s in self.queue if s.op == "insert" and s.target is not None), None)
        return {
            "state": self.machine.state.value, "fault_reason": self.machine.fault_reason,
            "depth_mm": depth, "bevel_deg": bevel, "moving": moving,
            "target": nxt, "next_trigger": self.next_trigger(),
            "targets_mm": None if self.targets_mm is None else [list(t) for t in self.targets_mm],
            "plan": None if self.plan is None else self.plan.to_dict(),
            "next_steps": [s.to_dict() for s in self.queue],
            "radius_mm": self.radius_mm, "closed_loop": self.closed_loop,
            "measurements": [m.to_dict() for m in self.measurements],
            "bus": None if self._bus is None else dict(vars(self._bus.counters)),
            "last_error": self.last_error,
            "phases": [t.to_dict() for t in self.phase_times],
        }

    def report(self) -> ProcedureReport:
        targets = self.targets_mm or ()
        rows = []
        for k, t in enumerate(targets, start=1):
            m = self.reached.get(k)
            rows.append(TargetResult(k, (float(t[0]), float(t[1])), None if m is None else m.tip_mm,
                                     None if m is None else m.true_tip_mm))
        damage = float(sum(s.length_mm or 0.0 for s in self.executed if s.op == "insert"))
        turns = sum(1 for s in self.executed if s.op == "rotate")
        return ProcedureReport(
            targets=tuple(rows), closed_loop=self.closed_loop, radius_estimate_mm=self.radius_mm,
            tissue_damage_mm=damage, planned_damage_mm=None if self.plan is None else self.plan.tissue_damage_mm,
            turns=turns, planned_turns=None if self.plan is None else self.plan.turns, extra_turns=self.extra_turns,
            phases=tuple(self.phase_times), state=self.machine.state.value, fault_reason=self.machine.fault_reason,
            entry_mm=None if self.plan is None else self.plan.entry_mm,
            true_entry_mm=None if self.placement is None else self._placement_entry(),
            replans=self.replans)

    def executed_plan(self) -> Plan:
        """The executed steps as a Plan on the best estimate of the real port, angle and radius
        (for drawing what the needle did; mid-course and extension steps included)."""
        assert self.plan is not None
        est = self.body
        x = est.entry_x_mm if est else self.plan.entry_mm[0]
        angle = est.angle_deg if est else (self.aim_angle_deg or self.plan.insertion_angle_deg)
        r = est.radius_mm if est else (self.radius_mm or self.plan.radius_mm)
        steps = tuple(self.executed)
        order = tuple(s.target for s in steps if s.op == "insert" and s.target is not None)
        return Plan(r, self.plan.targets_mm, order, (x, 0.0), angle, self.executed_start_bevel or self.plan.initial_bevel,
                    (), steps, float(sum(s.length_mm or 0.0 for s in steps if s.op == "insert")))

    def restore(self, recovered: Any, records: Any = None) -> None:
        """After a controller restart: rebuild what the procedure knew from the journal's
        :class:`~needlerig.controller.journal.RecoveredState` (the last plan record, its step
        progress, measurements) and reopen the bus, adopting the drives' positions (boot markers
        checked) when the axes had been set up. Build the Procedure with ``initial`` = the
        recovered state first; this never moves anything.

        With the journal's ``records``: the executed steps (mid-course ones included) are
        replayed from ``executed`` notes, the latest body fit from the measurements, and an
        insertion step the restart interrupted (:func:`~needlerig.controller.restore.interrupted_insert`)
        is rebuilt from its journaled absolute targets (``insert segments`` / ``mid-course finish``
        notes): when the machine starts at rest (aligned, aligned_for_next, at_target) that step stays at the
        head of the queue and the operator's ``insert`` runs only what is left of it -- the same
        absolute targets (a move already made is a move to where the axis is), the mid-course
        measurement if it had not been taken, the rest of the finish -- then measures."""
        state = self.machine.state
        if state is not State.disconnected:
            self.on_enter_idle(Firing("connect", State.disconnected, State.idle))
            if state not in (State.idle, State.fault) or recovered.plan is not None:
                self.rig.adopt_positions()
        for m in recovered.measurements:
            if m.get("kind") == "calibration" and isinstance(m.get("values"), dict):
                fit = m["values"].get("fit") or {}
                if "radius_mm" in fit:
                    self.radius_mm = float(fit["radius_mm"])
        self.measurements = []
        for m in recovered.measurements:
            try:
                self.measurements.append(Measurement.from_dict(m["values"]))
            except (KeyError, TypeError, ValueError, IndexError):
                _LOG.warning("journal measurement %r not restored", m.get("kind"))
        self.calibration = self._make_calibration() if self.radius_mm is not None or recovered.plan else None
        d = recovered.plan
        if d is None:
            return
        steps = [Step.from_dict(x) for x in d["steps"]]
        self.plan = Plan.from_dict({**d, "steps": d.get("original_steps", d["steps"])})
        self.targets_mm = self.plan.targets_mm
        self.radius_mm = float(d.get("calibrated_radius_mm") or self.radius_mm or self.plan.radius_mm)
        self.executed = [Step.from_dict(x) for x in d.get("executed_steps", [])]
        self.executed_start_bevel = d.get("executed_start_bevel")
        self.aim_angle_deg = d.get("aim_angle_deg") or self.plan.insertion_angle_deg
        self.extra_turns = int(d.get("extra_turns", 0))
        body = d.get("body")
        self.body = None if not body else BodyEstimate.from_dict(body)
        self.reached = {}
        for k, md in (d.get("reached") or {}).items():
            self.reached[int(k)] = Measurement.from_dict(md)
        for m in recovered.measurements:
            if m.get("kind") == "target" and m.get("target") is not None:
                self.reached[int(m["target"])] = Measurement.from_dict(m["values"])
        done_upto = recovered.next_step or 0
        running = recovered.step_in_progress
        first_open = running if running is not None else done_upto
        after: list[Any] | None = None
        if records is not None:
            recs = list(records)
            last_plan = max((r.seq for r in recs if r.type == "plan"), default=0)
            after = [r for r in recs if r.seq > last_plan]
            for r in after:
                if r.type == "note" and r.get("text") == "executed":
                    self.executed.append(Step.from_dict(r["step"]))
                    if self.executed_start_bevel is None:
                        self.executed_start_bevel = r.get("start_bevel")
                elif r.type == "note" and r.get("text") == FINISH_NOTE:
                    self.extra_turns += int(r.get("flips", 0))
                elif r.type == "measurement" and isinstance(r["values"].get("fit"), dict) \
                        and "entry_x_mm" in r["values"]["fit"]:
                    self.body = BodyEstimate.from_dict(r["values"]["fit"])  # the latest fit of the needle body
        else:  # the plan's steps stand for what was executed
            self.executed += [st for st in steps[:first_open]]
            if running is not None:
                self.executed.append(steps[running])
        self._journaled_steps = steps
        interrupted = interrupted_step(recovered)
        self._resume = None
        if interrupted is not None and after is not None and \
                state in (State.aligned, State.aligned_for_next, State.at_target):
            k, op = interrupted
            self.queue = steps[k:]
            self._step_index, self._active_step = k, None
            if op == "insert":
                self._resume = self._resume_from(k, steps[k], after, measured_only=recovered.state is State.measuring)
                self._current_target = steps[k].target
            else:
                if op == "retract":
                    self._resume = self._resume_retract(k, steps[k], after)
                last = next((st for st in reversed(steps[:k]) if st.op == "insert"), None)
                self._current_target = None if last is None else last.target
        else:
            self.queue = steps[first_open + (1 if running is not None else 0):]
            self._step_index = first_open + (1 if running is not None else 0)
            self._active_step = running
            if running is not None and steps[running].op == "insert":
                self._current_target = steps[running].target
            else:
                last = next((st for st in reversed(steps[:first_open]) if st.op == "insert"), None)
                self._current_target = None if last is None else last.target
        self._port_mm = (self.plan.entry_mm[0], 0.0)
        ref = self._reference_path()
        if ref is not None and ref.exists():
            from needlerig.vision.camera import read_image

            self._reference = read_image(ref)

    def _resume_retract(self, index: int, step: Step, after: list[Any]) -> _Resume | None:
        """What is left of retraction step ``index``: the move to its journaled absolute target
        (None if it had not been commanded: it runs as a fresh step)."""
        started = next((r for r in after if r.type == "step" and r["index"] == index and r["status"] == "started"),
                       None)
        if started is None:
            return None
        recs = [r for r in after if r.seq > started.seq]
        cmd = next((r for r in recs if r.type == "commanded" and r["axis"] == INSERTION), None)
        if cmd is None:
            return None
        to = float(cmd["target_units"])
        seg = _Segment("depth", to, step=step, start_mm=start_of_move(recs, started.seq))
        return _Resume(index, step, [seg], to, f"to depth {to:.3f} mm")

    def _resume_from(self, index: int, step: Step, after: list[Any], *, measured_only: bool) -> _Resume | None:
        """What is left of insertion step ``index`` after a restart, from the journal records
        ``after`` the last plan record (None: nothing of it moved, it runs as a fresh step)."""
        started = next((r for r in after if r.type == "step" and r["index"] == index and r["status"] == "started"),
                       None)
        if started is None:
            return None
        recs = [r for r in after if r.seq > started.seq]
        seg = next((r for r in recs if r.type == "note" and r.get("text") == INSERT_NOTE
                    and r.get("index") == index), None)
        if seg is None:
            return None
        depth = self._depth_now()
        done = measured_only or any(r.type == "step" and r["index"] == index and r["status"] == "done" for r in recs)
        if done:
            return _Resume(index, step, [], depth, "its moves were complete: measure at the target")
        executed = [r for r in recs if r.type == "note" and r.get("text") == "executed"]
        start_mm, target = float(seg["start_depth_mm"]), seg.get("target")
        end_mm, split = float(seg["end_depth_mm"]), bool(seg.get("split"))
        segs: list[_Segment] = []
        parts: list[str] = []
        if not executed:
            if seg.get("bevel_deg") is not None:
                segs.append(_Segment("bevel", float(seg["bevel_deg"])))
            to = float(seg["first_depth_mm"]) if split else end_mm
            segs.append(_Segment("depth", to, step=Step("insert", length_mm=to - start_mm,
                                                        target=None if split else target), start_mm=start_mm))
            parts.append(f"to depth {to:.3f} mm" + (" (the first part)" if split else ""))
        if split:
            finish = next((r for r in recs if r.type == "note" and r.get("text") == FINISH_NOTE
                           and r.get("index") == index), None)
            if finish is None:
                segs.append(_Segment("call", fn=lambda: self._midcourse(target)))
                parts.append(f"the mid-course measurement and finish towards P{target}")
            else:
                done_notes = [r for r in executed if r.seq > finish.seq]
                n_done = len(done_notes)
                rest = [_Segment.from_dict(x) for x in finish["segments"][n_done:]]
                if rest and rest[0].kind == "depth":  # it may have moved: its length counts from its start
                    rest[0].start_mm = start_of_move(recs, done_notes[-1].seq if done_notes else finish.seq)
                segs += rest
                parts.append(f"{len(rest)} of {len(finish['segments'])} finishing moves")
        ends = [sg.value for sg in segs if sg.kind == "depth"]
        return _Resume(index, step, segs, max([end_mm if split else depth, *ends]),
                       ", then ".join(parts) or "measure at the target")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            if self._bus is not None and self.rig is not None and self._moving_flag:
                self.rig.stop_all()
        finally:
            if self._bus is not None and self._injected_bus is None:
                self._bus.close()
            if self._camera is not None and self._own_camera:
                try:
                    self._camera.close()
                except Exception:  # closing a camera must not hide the real outcome
                    _LOG.exception("closing the camera")
            if self.journal is not None and self._own_journal:
                self.journal.close()

    def __enter__(self) -> "Procedure":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ motion driver
    def _drive(self) -> None:
        """Run queued segments of the current phase, then fire its completion trigger."""
        while self._segments is not None:
            segments, completion = self._segments, self._completion
            self._segments, self._completion = None, None
            state = self.machine.state
            try:
                done = self._run_segments(segments)
            except Exception as exc:  # any error during motion: stop both axes, fault with the reason
                reason = f"{type(exc).__name__}: {exc}"
                self.last_error = reason
                if self.rig is not None:
                    self.rig.stop_all()
                self._moving_flag = False
                if self.machine.state is not State.fault:
                    try:
                        self.machine.fire("fault", reason=reason)
                    except TriggerError:
                        pass
                return
            self._moving_flag = False
            if not done or self._abort.is_set():
                return
            if completion is not None and self.machine.state is state:
                try:
                    self.machine.fire(completion)
                except TriggerError:
                    if not self._abort.is_set():
                        raise

    def _run_segments(self, segments: deque[_Segment]) -> bool:
        assert self.rig is not None
        while segments:
            if self._abort.is_set():
                return False
            seg = segments.popleft()
            if seg.kind == "call":
                assert seg.fn is not None
                seg.fn()
                continue
            name = INSERTION if seg.kind == "depth" else ROTATION
            axis = self.rig.axis(name)
            start = axis.position_usteps()
            self._moving_flag = True
            target = self.rig.move_depth(seg.value) if name == INSERTION else self.rig.move_bevel(seg.value)
            ok = self._wait(name, start, target)
            if not ok:  # aborted: the stopping phase (or the stop_all action) journals where the axes rest
                return False
            pos = self.rig.confirm(name)
            if seg.step is not None:
                self._record_step(seg.step, pos.depth_mm if name == INSERTION else None, start, name,
                                  start_mm=seg.start_mm)
        return True

    def _confirm_at_rest(self, name: str | None = None) -> bool:
        """Wait (polling through the clock, at most ``procedure.stop_timeout_s``) until both axes
        are at rest, then journal their positions as confirmed. A stopped axis decelerates: a
        position read at once is not where it ends (a restart would call that a lost position).
        False, with ``last_error`` set and nothing journaled, if they do not come to rest."""
        if self.rig is None:
            return False
        deadline = self.clock.now() + self.p.stop_timeout_s
        try:
            while self.rig.is_moving():
                if self.clock.now() >= deadline:
                    self.last_error = (f"axes still moving {self.p.stop_timeout_s:g} s after the stop: "
                                       "positions not confirmed")
                    _LOG.error("%s", self.last_error)
                    return False
                self.clock.sleep(self.p.poll_s)
            self.rig.confirm(name)
        except RigError as exc:
            self.last_error = f"cannot confirm the positions after a stop: {exc}"
            _LOG.warning("%s", self.last_error)
            return False
        return True

    def _record_step(self, step: Step, depth_after_mm: float | None, start_usteps: int, name: str, *,
                     start_mm: float | None = None) -> None:
        if step.op in ("insert", "retract") and depth_after_mm is not None:
            assert self.rig is not None
            start = self.rig.insertion.units.from_usteps(start_usteps) if start_mm is None else start_mm
            step = replace(step, length_mm=abs(depth_after_mm - start))
        if step.op == "insert" and self.executed_start_bevel is None:
            self.executed_start_bevel = self._current_bevel()
        self.executed.append(step)
        if self.journal is not None:
            self.journal.note("executed", step=step.to_dict(), start_bevel=self.executed_start_bevel)

    def _wait(self, name: str, start_usteps: int, target_usteps: int) -> bool:
        """Poll until ``target_usteps`` is reached (True) or an abort (False); stall/timeout raise."""
        assert self.rig is not None
        axis = self.rig.axis(name)
        cfg = self.config.axes.insertion if name == INSERTION else self.config.axes.rotation
        distance = abs(target_usteps - start_usteps)
        v, a = float(cfg.max_speed_usteps_s), float(cfg.max_accel_usteps_s2)
        expected_s = distance / v + 2.0 * v / a
        now = self.clock.now()
        deadline = now + 2.0 * expected_s + self.p.move_timeout_margin_s
        last_pos, last_change = start_usteps, now
        while True:
            if self._abort.is_set():
                return False
            pos = axis.position_usteps()
            if pos == target_usteps and axis.is_reached():
                return True
            now = self.clock.now()
            if pos != last_pos:
                last_pos, last_change = pos, now
            elif now - last_change >= self.p.stall_s:
                raise StallError(f"{name} axis stalled at {axis.units.from_usteps(pos):.3f} {axis.units.name} "
                                 f"(target {axis.units.from_usteps(target_usteps):.3f} {axis.units.name}, "
                                 f"no progress for {now - last_change:.2f} s)")
            if now >= deadline:
                raise MoveTimeout(f"{name} axis did not reach {axis.units.from_usteps(target_usteps):.3f} "
                                  f"{axis.units.name} in time (at {axis.units.from_usteps(pos):.3f})")
            self.clock.sleep(self.p.poll_s)

    def _start(self, segments: list[_Segment], completion: str | None) -> None:
        self._segments = deque(segments)
        self._completion = completion

    # ------------------------------------------------------------------ helpers
    def _say(self, text: str) -> None:
        _LOG.info("%s", text)
        if self._progress is not None:
            self._progress(text)

    def _time_phases(self, event: Any) -> None:
        if not isinstance(event, StateChange) or event.internal:
            return
        now, wall = self.clock.now(), time.monotonic()
        if self._phase_start is not None:
            state, trig, t0, w0 = self._phase_start
            self.phase_times.append(PhaseTime(state, trig, t0, now - t0, wall - w0))
        self._phase_start = (event.dest.value, event.trigger, now, wall)

    def _note(self, text: str, **fields: Any) -> None:
        if self.journal is not None:
            self.journal.note(text, **fields)

    def _pop_step(self) -> Step:
        """Take the next plan step, journaling it as started (index into the last journaled plan)."""
        step = self.queue.pop(0)
        self._active_step = self._step_index
        self._step_index += 1
        if self.journal is not None:
            self.journal.step(self._active_step, step.op, "started")
        return step

    def _finish_step(self) -> None:
        if self._active_step is not None and self.journal is not None:
            op = "insert"
            steps = self._journaled_steps
            if 0 <= self._active_step < len(steps):
                op = steps[self._active_step].op
            self.journal.step(self._active_step, op, "done")
        self._active_step = None

    def _plan_record(self, steps: Any) -> dict[str, Any]:
        """A plan record for the journal: the plan with ``steps`` = what is to run from now on,
        plus what a restarted controller needs (see :meth:`restore`)."""
        assert self.plan is not None
        self._journaled_steps = list(steps)
        d = self.plan.to_dict()
        d["steps"] = [s.to_dict() for s in steps]
        d["original_steps"] = [s.to_dict() for s in self.plan.steps]
        d["executed_steps"] = [s.to_dict() for s in self.executed]
        d["executed_start_bevel"] = self.executed_start_bevel
        d["aim_angle_deg"] = self.aim_angle_deg
        d["calibrated_radius_mm"] = self.radius_mm
        d["body"] = None if self.body is None else self.body.to_dict()
        d["reached"] = {str(k): m.to_dict() for k, m in self.reached.items()}
        d["extra_turns"] = self.extra_turns
        return d

    def _current_bevel(self) -> Bevel:
        assert self.rig is not None
        angle = self.rig.bevel_deg()
        left = self.config.axes.rotation.left_bevel_deg
        return "left" if math.cos(math.radians(angle - left)) > 0 else "right"

    def _bevel_angle(self, bevel: Bevel) -> float:
        return self.config.axes.rotation.bevel_deg(bevel)

    def _depth_now(self) -> float:
        assert self.rig is not None
        return self.rig.depth_mm()

    def _constraints(self) -> Constraints:
        return Constraints(entry_range_mm=tuple(self.p.entry_range_mm), max_depth_mm=self.p.max_depth_mm,
                           min_turn_depth_mm=self.p.min_turn_depth_mm)

    def _placement_entry(self) -> tuple[float, float] | None:
        pl = self.placement
        if pl is None:
            return None
        x = pl["entry_x_mm"] if isinstance(pl, dict) else getattr(pl, "entry_x_mm", None)
        return None if x is None else (float(x), 0.0)

    def _frame(self):
        return self._camera_source().read().image

    def _camera_source(self):
        if self._camera is None:
            from needlerig.vision.camera import ImageFolderSource, SimulatedSource, VideoCaptureSource, open_source

            c = self.config.camera
            if c.source == "sim":
                if self.sim is None or not hasattr(self.sim, "camera"):
                    raise VisionError("camera.source sim needs the emulated rig in this process")
                self._camera = SimulatedSource(self.sim.camera, timeout_s=c.timeout_s, clock=self.clock)
            elif c.source == "device":
                self._camera = VideoCaptureSource(c.device, timeout_s=c.timeout_s)
            elif c.source == "folder":
                self._camera = ImageFolderSource(c.folder, timeout_s=c.timeout_s)
            else:
                self._camera = open_source(c.url, timeout_s=c.timeout_s)
        return self._camera

    def _true_tip(self) -> tuple[float, float] | None:
        if self.sim is None:
            return None
        try:
            if hasattr(self.sim, "truth"):
                t = self.sim.truth().needle.tip_mm
                return float(t[0]), float(t[1])
            return self.sim.true_tip_mm()
        except Exception as exc:  # the truth is for the report only
            _LOG.warning("no true tip from the emulator: %s", exc)
            return None

    def _reference_path(self) -> Path | None:
        if self.journal is None:
            return None
        jp = Path(self.journal.path)
        return jp.with_name(jp.stem + ".reference.png")

    def _save_reference(self) -> None:
        """Keep the needle-free reference frame next to the journal (a restart cannot retake it)."""
        path = self._reference_path()
        if path is not None and self._reference is not None:
            import cv2

            cv2.imwrite(str(path), self._reference)

    def _save(self, name: str, image) -> None:
        if self.out_dir is None:
            return
        import cv2

        self._overlay_index += 1
        cv2.imwrite(str(self.out_dir / f"{self._overlay_index:02d}_{name}.png"), image)

    # ------------------------------------------------------------------ vision
    def _make_calibration(self):
        from needlerig.vision.calibrate import CameraCalibration
        from needlerig.vision.camera import read_image

        c = self.config.camera.calibration
        if c.kind == "scale":
            return CameraCalibration.from_scale(c.mm_per_px, tuple(c.origin_px), x_axis_angle_deg=c.x_axis_angle_deg,
                                                flip_y=c.flip_y)
        if c.kind == "points":
            return CameraCalibration.from_points(np.array(c.px_points), np.array(c.mm_points))
        if c.kind == "file":
            return CameraCalibration.load_yaml(c.file)
        return CameraCalibration.from_checkerboard(read_image(c.image), tuple(c.pattern), c.square_mm)

    def _detect(self, port_x_mm: float):
        """Detect the needle in a new frame; returns (detection, track_mm (N,2), tip_mm, frame)."""
        from needlerig.vision.needle import detect_needle

        if self._reference is None or self.calibration is None:
            raise VisionError("no reference frame (align first)")
        frame = self._frame()
        cal = self.calibration
        det = detect_needle(frame, self._reference, cal.port_px(port_x_mm), into_tissue_px=cal.into_tissue_px(port_x_mm))
        track_mm = cal.px_to_mm(np.asarray(det.track_px, dtype=float))
        tip = cal.px_to_mm(np.asarray(det.tip_px, dtype=float))
        return det, track_mm, (float(tip[0]), float(tip[1])), frame

    def _measure(self, kind: str, target: int | None) -> tuple[Measurement, np.ndarray]:
        assert self._port_mm is not None
        det, track, tip, frame = self._detect(self._port_mm[0])
        true_tip = self._true_tip()
        m = Measurement(kind, target, self._depth_now(), tip, int(len(track)), float(det.confidence), true_tip,
                        time_s=self.clock.now())
        if self.out_dir is not None:
            from needlerig.vision.overlay import draw_detection, draw_tips

            img = draw_detection(frame, det)
            if target is not None and self.targets_mm:
                img = draw_tips(img, [det.tip_px], self.calibration, expected_mm=[self.targets_mm[target - 1]])
            self._save(f"{kind}_{target or 0}", img)
        return m, track

    def _record_measurement(self, m: Measurement) -> None:
        self.measurements.append(m)
        if self.journal is not None:
            self.journal.measurement(m.kind, m.to_dict(), target=m.target, step=len(self.executed))

    # ------------------------------------------------------------------ phases
    def on_enter_disconnected(self, firing: Firing) -> None:
        if self._bus is not None and self._injected_bus is None:
            self._bus.close()
        self._bus, self.rig = None, None

    def on_enter_idle(self, firing: Firing) -> None:
        if firing.trigger == "connect" or self.rig is None:
            from needlerig.protocol.bus import TmclBus

            b = self.config.bus
            self._bus = self._injected_bus or TmclBus(b.port, baudrate=b.baud, echo=b.echo, timeout_s=b.timeout_s,
                                                      retries=b.retries, host_address=b.host_address, clock=self.clock)
            self.rig = Rig(self._bus, self.config.axes, clock=self.clock, journal=self.journal)
            self._say(f"connect: bus {getattr(self._bus, 'port_name', self.config.bus.port)}")

    def on_enter_ready(self, firing: Firing) -> None:
        assert self.rig is not None
        info = self.rig.setup()
        self._note("setup done", firmware=info.firmware)
        self._say("setup: firmware " + ", ".join(f"{k} {v}" for k, v in info.firmware.items())
                  + "; speeds, currents, 256 microsteps configured and read back; axes zeroed")

    def on_enter_calibrating(self, firing: Firing) -> None:
        assert self.rig is not None
        self.calibration = self._make_calibration()
        p = self.p
        x, a = p.calibration_entry_x_mm, p.calibration_angle_deg
        if self.sim is not None and hasattr(self.sim, "place"):
            self.sim.place(x, a)
        self._port_mm = (x, 0.0)
        self._reference = self._frame()
        left = self._bevel_angle("left")
        self._say(f"calibrate: camera mapping ({self.calibration.kind}); calibration insertion to "
                  f"{p.calibration_depth_mm:g} mm at port x {x:g} mm")
        self._start([_Segment("bevel", left), _Segment("depth", p.calibration_depth_mm),
                     _Segment("call", fn=self._calibration_fit), _Segment("depth", 0.0)], "reached")

    def _calibration_fit(self) -> None:
        from needlerig.vision.circle import fit_circle

        m, track = self._measure("calibration", None)
        pts = track[track[:, 1] > 2.0]  # away from the sheath at the port
        if len(pts) < 10:
            raise VisionError(f"calibration track too short ({len(pts)} points)")
        circle = fit_circle(pts, ordered=True)
        h = math.radians(self.p.calibration_angle_deg)
        to_centre = (circle.center[0] - self._port_mm[0], circle.center[1])
        # the left normal of the insertion heading points to the centre of a left (CCW) curve
        side = "left" if -math.sin(h) * to_centre[0] + math.cos(h) * to_centre[1] > 0 else "right"
        r0 = self.p.nominal_radius_mm
        if side != "left":
            raise RigError(f"calibration: the needle curved {side} with the bevel at "
                           f"{self._bevel_angle('left'):g} deg (axes.rotation.left_bevel_deg is wrong?)")
        if abs(circle.radius - r0) > self.p.radius_tolerance_rel * r0:
            raise RigError(f"calibration: radius {circle.radius:.1f} mm is more than "
                           f"{100 * self.p.radius_tolerance_rel:.0f}% from the nominal {r0:g} mm")
        self.radius_mm = float(circle.radius)
        m = replace(m, fit={"radius_mm": circle.radius, "radius_stderr_mm": circle.radius_stderr, "rms_mm": circle.rms})
        self._record_measurement(m)
        self._say(f"calibrate: radius {circle.radius:.2f} mm (+- {circle.radius_stderr:.2f}) from "
                  f"{len(pts)} track points; nominal was {r0:g} mm")

    def on_enter_calibrated(self, firing: Firing) -> None:
        self._note("calibrated", radius_mm=self.radius_mm)

    def on_enter_targeted(self, firing: Firing) -> None:
        targets = firing.kwargs.get("targets_mm")
        self.targets_mm = tuple((float(x), float(y)) for x, y in (targets if targets is not None else self.p.targets_mm))
        self.plan, self.queue, self._resume = None, [], None
        self._say("targets: " + ", ".join(f"P{i} ({x:g}, {y:g})" for i, (x, y) in enumerate(self.targets_mm, 1)))

    def on_enter_planned(self, firing: Firing) -> None:
        from needlerig.planner import plan as make_plan

        assert self.targets_mm and self.radius_mm
        self.plan = self._robust_plan(make_plan)
        self.queue = list(self.plan.steps)
        self._resume = None
        self.executed, self.executed_start_bevel, self.reached = [], None, {}
        self.aim_angle_deg = self.plan.insertion_angle_deg
        if self.journal is not None:
            self.journal.plan(self._plan_record(self.plan.steps), first_step=0)
        self._step_index, self._active_step = 0, None
        pl = self.plan
        self._say(f"plan: port x {pl.entry_mm[0]:.2f} mm, angle {pl.insertion_angle_deg:.2f} deg, bevel "
                  f"{pl.initial_bevel}, order {'-'.join(f'P{k}' for k in pl.order)}, damage "
                  f"{pl.tissue_damage_mm:.2f} mm, {pl.turns} turn(s); steps: "
                  + ", ".join(_step_text(s) for s in pl.steps))
        if self.out_dir is not None:
            from needlerig.plots import plot_plan
            from needlerig.vision.overlay import draw_plan

            plot_plan(pl, self.out_dir / "plan.png")
            self._save("plan", draw_plan(self._frame(), pl, self.calibration))

    def _robust_plan(self, make_plan: Callable[..., Plan]) -> Plan:
        """The plan to execute. In closed loop, turning points are first kept PLAN_TURN_MARGIN_MM
        deeper than the configured ``min_turn_depth_mm``: an optimal plan often turns exactly at
        that limit near the port, and the real body (aimed inside for the correction, placed with
        an error) then needs its turning point shallower than any re-plan may use. Falls back to
        the configured constraints when the stricter ones leave no plan."""
        cons = self._constraints()
        kwargs = dict(entry_range_mm=tuple(self.p.entry_range_mm))
        if self.closed_loop and cons.min_turn_depth_mm is not None and PLAN_TURN_MARGIN_MM > 0:
            strict = replace(cons, min_turn_depth_mm=cons.min_turn_depth_mm + PLAN_TURN_MARGIN_MM)
            try:
                return make_plan(list(self.targets_mm), self.radius_mm, constraints=strict, **kwargs)
            except PlanError:
                pass
        return make_plan(list(self.targets_mm), self.radius_mm, constraints=cons, **kwargs)

    def on_enter_aligned(self, firing: Firing) -> None:
        assert self.plan is not None
        pl = self.plan
        angle = pl.insertion_angle_deg
        corr = self.p.correction
        if self.closed_loop and corr.enabled and self.queue and self.queue[0].op == "insert" \
                and (self.queue[0].length_mm or 0.0) >= corr.lead_mm + corr.min_first_mm + 5.0:
            angle, first_len = biased_first_arc(pl.entry_mm, angle, pl.initial_bevel, self.radius_mm,
                                                 pl.targets_mm[self.queue[0].target - 1], self.p.correction.margin_mm)
            self.queue[0] = replace(self.queue[0], length_mm=first_len)
        self.aim_angle_deg = angle
        self._resume = None
        if self.journal is not None:  # what is to run now: the aimed angle and first length included
            self.journal.plan(self._plan_record(self.queue), first_step=0)
        self._step_index, self._active_step = 0, None
        if self.sim is not None and hasattr(self.sim, "place"):
            self.placement = self.sim.place(pl.entry_mm[0], angle)
        self._port_mm = (pl.entry_mm[0], 0.0)
        self._reference = self._frame()
        self._save_reference()
        if self.out_dir is not None:
            from needlerig.vision.overlay import draw_plan

            guide = replace(pl, insertion_angle_deg=angle)
            self._save("align_guide", draw_plan(self._reference, guide, self.calibration, guide_length_mm=40.0))
        self._say(f"align: needle at port x {pl.entry_mm[0]:.2f} mm, angle {angle:.2f} deg"
                  + (f" (aimed {angle - pl.insertion_angle_deg:+.2f} deg for the correction)" if angle != pl.insertion_angle_deg else "")
                  + "; operator confirmed")

    def _take_resume(self) -> _Resume | None:
        """The rest of an interrupted step if it is the queue's next step (it is used up)."""
        resume, self._resume = self._resume, None
        if resume is not None and resume.index == self._step_index and self.queue and self.queue[0] == resume.step:
            return resume
        return None

    def on_enter_inserting(self, firing: Firing) -> None:
        resume = self._take_resume()
        if resume is not None:
            step = self._pop_step()
            self._current_target = step.target
            self._say(f"insert: continuing step {resume.index} ({resume.what})")
            self._start(resume.segments, "reached")
            return
        step = self._pop_step()
        depth = self._depth_now()
        bevel = self.plan.initial_bevel if not self.executed else self._current_bevel()
        segs: list[_Segment] = []
        bevel_deg = None
        if not self.executed:  # outside the tissue: set the initial bevel first
            bevel_deg = self._bevel_angle(bevel)
            segs.append(_Segment("bevel", bevel_deg))
        length = float(step.length_mm or 0.0)
        corr = self.p.correction
        split = self.closed_loop and corr.enabled and step.target is not None \
            and length >= corr.lead_mm + corr.min_first_mm
        self._current_target = step.target
        first_depth = None
        if split:
            first = length - corr.lead_mm
            first_depth = depth + first
            segs.append(_Segment("depth", first_depth, step=Step("insert", length_mm=first, target=None)))
            segs.append(_Segment("call", fn=lambda: self._midcourse(step.target)))
        else:
            segs.append(_Segment("depth", depth + length, step=Step("insert", length_mm=length, target=step.target)))
        # before any move: the absolute targets of this step, so that a restarted controller
        # can finish it (Procedure.restore) with the same absolute moves
        self._note(INSERT_NOTE, index=self._active_step, target=step.target, start_depth_mm=depth,
                   bevel_deg=bevel_deg, first_depth_mm=first_depth, end_depth_mm=depth + length, split=split)
        self._say(f"insert: {length:.2f} mm " + (f"towards P{step.target}" if step.target else "past the target, to turn")
                  + (f" (stopping {corr.lead_mm:g} mm before it to "
                                                                        f"measure)" if split else ""))
        self._start(segs, "reached")

    def _midcourse(self, target: int) -> None:
        """Measure part way, re-estimate the body, and finish the insertion on the real state."""
        m, track = self._measure("midcourse", target)
        est = self._estimate_body(track, m.tip_mm)
        m = replace(m, fit=est.to_dict())
        self._record_measurement(m)
        pose, bevel = self._model_tip(est)
        finish = self._choose_finish(est, pose, bevel, target)
        last = max(i for i, st in enumerate(finish) if st.op == "insert")
        finish[last] = replace(finish[last], target=target)  # the finish ends at the target
        depth = self._depth_now()
        segs: list[_Segment] = []
        for st in finish:
            if st.op in ("insert", "retract"):
                depth += st.length_mm if st.op == "insert" else -st.length_mm
                segs.append(_Segment("depth", depth, step=st))
            else:
                ang = self._bevel_angle(flip(self._bevel_after(segs, bevel)))
                segs.append(_Segment("bevel", ang, step=Step("rotate", angle_deg=180.0)))
        flips = sum(1 for s in finish if s.op == "rotate")
        self.extra_turns += flips
        self._note(FINISH_NOTE, index=self._active_step, target=target, flips=flips,
                   segments=[sg.to_dict() for sg in segs])
        self._say(f"  mid-course: tip ({m.tip_mm[0]:.2f}, {m.tip_mm[1]:.2f}) mm, fit port x {est.entry_x_mm:.2f} "
                  f"angle {est.angle_deg:.2f} r {est.radius_mm:.2f} (rms {est.rms_mm:.3f} mm); finish "
                  + ", ".join(_step_text(s) for s in finish) + (f" (+{flips} turn)" if flips else ""))
        assert self._segments is None
        # run the finishing segments now, within this phase
        self._run_segments(deque(segs))

    def _choose_finish(self, est: BodyEstimate, pose: Pose, bevel: Bevel, target: int) -> list[Step]:
        """The finishing steps that pay: the smallest miss first, then the least damage for this and
        the remaining targets (each option is tried by re-planning the rest on its body)."""
        from needlerig.planner.replan import replan

        last = self.executed[-1] if self.executed and self.executed[-1].op == "insert" else None
        options = finish_options(pose, bevel, est.radius_mm, self.targets_mm[target - 1],
                                 max_back_mm=0.0 if last is None else max(0.0, (last.length_mm or 0.0) - 1.0))
        options += [(0.0, steps) for _dh, steps in z_options(pose, bevel, est.radius_mm, self.targets_mm[target - 1])]
        tol = self.p.correction.continue_tolerance_mm
        if not options or min(m for m, _ in options) > REBRANCH_MISS_MM:
            options += self._rebranch_options(est, target, tol)
        if not options:
            raise PlanError(f"P{target} cannot be reached from the measured needle state")
        rest = {k: self.targets_mm[k - 1] for k in range(1, len(self.targets_mm) + 1)
                if k not in self.reached and k != target}
        bevel0 = self.executed_start_bevel or self.plan.initial_bevel
        best = None
        for miss, steps in options:
            cost = 1000.0 * (0.0 if miss <= tol else miss) + sum(st.length_mm or 0.0 for st in steps if st.op == "insert") \
                + TURN_COST_MM * sum(1 for st in steps if st.op == "rotate")
            if rest:
                try:
                    _, added = replan_or_extend(((est.entry_x_mm, 0.0), est.angle_deg, bevel0, self.executed + steps,
                                                 est.radius_mm), rest, self._constraints())
                    cost += added
                except (PlanError, ValueError):
                    cost += 1e6  # the rest would be unreachable from this body
            _LOG.debug("finish option %s: miss %.3f cost %.2f", [_step_text(x) for x in steps], miss, cost)
            if best is None or cost < best[0]:
                best = (cost, steps)
        assert best is not None
        miss = next(m for m, st in options if st is best[1])
        if miss > self.p.tolerance_mm:
            raise PlanError(f"P{target} cannot be reached from the measured needle state (the best finish "
                            f"misses it by {miss:.2f} mm)")
        return best[1]

    def _rebranch_options(self, est: BodyEstimate, target: int, tol_mm: float) -> list[tuple[float, list[Step]]]:
        """When no finish from the tip reaches ``target`` (it lies inside the present arc, where
        no flip can turn), the re-planned way there on the fitted body: retract along the track
        to a branch point, [rotate,] insert to the target. (miss 0, steps) or nothing."""
        from needlerig.planner.replan import replan

        bevel0 = self.executed_start_bevel or self.plan.initial_bevel
        try:
            rp = replan((est.entry_x_mm, 0.0), est.angle_deg, bevel0, list(self.executed), est.radius_mm,
                        {target: self.targets_mm[target - 1]}, constraints=self._constraints(), approach_tol_mm=tol_mm)
        except (PlanError, ValueError):
            return []
        steps = list(rp.steps)
        end = next((i for i, st in enumerate(steps) if st.op == "insert" and st.target == target), None)
        if end is None or not steps or steps[0].op != "retract":
            return []
        return [(0.0, steps[:end + 1])]

    def _bevel_after(self, segs: list[_Segment], bevel: Bevel) -> Bevel:
        for s in segs:
            if s.kind == "bevel":
                bevel = flip(bevel)
        return bevel

    def on_enter_measuring(self, firing: Firing) -> None:
        target = self._current_target
        self._finish_step()
        m, track = self._measure("target" if target is not None else "waypoint", target)
        if self.closed_loop:
            est = self._estimate_body(track, m.tip_mm)
            m = replace(m, fit=est.to_dict())
        self._record_measurement(m)
        if target is None:  # an insertion past a target, to turn where the rest can be reached
            self._say(f"measure: tip ({m.tip_mm[0]:.2f}, {m.tip_mm[1]:.2f}) mm past the target")
            if self.closed_loop:
                self._replan_remaining()
            self.machine.fire("measured")
            return
        self.reached[target] = m
        t = self.targets_mm[target - 1]
        err = math.hypot(m.tip_mm[0] - t[0], m.tip_mm[1] - t[1])
        true_txt = ""
        if m.true_tip_mm is not None:
            true_txt = f", true tip error {math.hypot(m.true_tip_mm[0] - t[0], m.true_tip_mm[1] - t[1]):.3f} mm"
        self._say(f"measure: P{target} tip ({m.tip_mm[0]:.2f}, {m.tip_mm[1]:.2f}) mm, measured error {err:.3f} mm"
                  + true_txt)
        if self.closed_loop:
            self._replan_remaining()
        self.machine.fire("measured")

    def on_enter_at_target(self, firing: Firing) -> None:
        pass

    def on_enter_retracting(self, firing: Firing) -> None:
        resume = self._take_resume()
        step = self._pop_step()
        if resume is not None:
            self._say(f"retract: continuing step {resume.index} ({resume.what})")
            self._start(resume.segments, "reached")
            return
        depth = self._depth_now() - float(step.length_mm or 0.0)
        self._say(f"retract: {step.length_mm:.2f} mm to depth {depth:.2f} mm")
        self._start([_Segment("depth", depth, step=step)], "reached")

    def on_enter_rotating(self, firing: Firing) -> None:
        self._finish_step()
        if self.queue and self.queue[0].op == "rotate":
            step = self._pop_step()
            new = flip(self._current_bevel())
            self._say(f"rotate: 180 deg (bevel {new})")
            self._start([_Segment("bevel", self._bevel_angle(new), step=step)], "reached")
        else:  # a plan may retract without flipping: nothing to turn
            self._start([], "reached")

    def on_enter_aligned_for_next(self, firing: Firing) -> None:
        self._finish_step()

    def on_enter_withdrawing(self, firing: Firing) -> None:
        self._resume = None
        self._say("withdraw: back to the port")
        depth = self._depth_now()
        self._start([_Segment("depth", 0.0, step=Step("retract", length_mm=depth) if depth > 0 else None)], "reached")

    def on_enter_done(self, firing: Firing) -> None:
        self.queue = []
        self._say("done: needle withdrawn")
        if self.out_dir is not None and self.plan is not None:
            from needlerig.plots import plot_plan

            tips = [self.reached[k].tip_mm for k in sorted(self.reached)]
            plot_plan(self.executed_plan(), self.out_dir / "result.png", measured_mm=tips or None,
                      title=f"{'closed' if self.closed_loop else 'open'} loop: executed steps (model) and measured tips")

    def on_enter_fault(self, firing: Firing) -> None:
        self._stop_quietly()
        self._say(f"FAULT: {self.machine.fault_reason} (both axes stopped)")

    def on_enter_stopping(self, firing: Firing) -> None:
        self._abort.set()
        self._stop_quietly()
        self._say("abort: both axes stopped")

    def _stop_quietly(self) -> None:
        """Stop both axes, wait until they are at rest (bounded) and journal where they stopped."""
        self._segments = None
        if self.rig is not None:
            problems = self.rig.stop_all()
            if problems:
                self.last_error = "; ".join(problems)
            self._confirm_at_rest()

    # ------------------------------------------------------------------ actions
    def jog(self, firing: Firing) -> None:
        assert self.rig is not None
        axis, step = firing.kwargs["axis"], float(firing.kwargs["step"])
        now = self.rig.depth_mm() if axis == INSERTION else self.rig.bevel_deg()
        self._say(f"jog: {axis} by {step:+g} to {now + step:g}")
        self._start([_Segment("depth" if axis == INSERTION else "bevel", now + step)], None)

    def stop_all(self, firing: Firing) -> None:
        """``abort`` where the state stays (fault, disconnected): stop, journal the rest positions."""
        if self.rig is not None:
            problems = self.rig.stop_all()
            if problems:
                self.last_error = "; ".join(problems)
            self._confirm_at_rest()

    # ------------------------------------------------------------------ guards
    def at_rest(self, firing: Firing) -> bool:
        if self._moving_flag:
            return False
        if self.rig is None:
            return True
        try:
            return not self.rig.is_moving()
        except RigError:
            return False

    def radius_calibrated(self, firing: Firing) -> bool:
        return self.radius_mm is not None

    def targets_valid(self, firing: Firing) -> bool:
        targets = firing.kwargs.get("targets_mm") if firing.trigger == "set_targets" else self.targets_mm
        if targets is None and firing.trigger == "set_targets":
            targets = self.p.targets_mm if not firing.probe else (self.p.targets_mm or [(1.0, 1.0)])
        return self.target_problem(targets) is None

    def target_problem(self, targets: Any) -> str | None:
        """Why ``targets`` are not acceptable (None when they are)."""
        try:
            pts = [(float(x), float(y)) for x, y in targets]
        except (TypeError, ValueError):
            return f"targets must be (x, y) pairs in mm, got {targets!r}"
        if not pts:
            return "no targets"
        ph, (lo, hi) = self.p.phantom, self.p.entry_range_mm
        r = self.radius_mm or self.p.nominal_radius_mm
        for i, (x, y) in enumerate(pts, 1):
            if not (math.isfinite(x) and math.isfinite(y)):
                return f"P{i} ({x}, {y}) is not finite"
            if not (ph.xmin_mm <= x <= ph.xmax_mm and 0 < y <= ph.depth_mm):
                return f"P{i} ({x:g}, {y:g}) mm lies outside the phantom"
            if not (lo - 2 * r <= x <= hi + 2 * r) or y > 2 * r:
                return f"P{i} ({x:g}, {y:g}) mm cannot be reached from the entry range {lo:g}..{hi:g} mm"
        return None

    def depth_within_limits(self, firing: Firing) -> bool:
        if not self.queue or self.queue[0].op != "insert":
            return False
        if self.rig is None:
            return False
        r = self._resume
        try:
            if r is not None and r.index == self._step_index and self.queue[0] == r.step:
                depth = r.end_depth_mm  # the rest of an interrupted step: its absolute targets
            else:
                depth = self._depth_now() + float(self.queue[0].length_mm or 0.0)
        except RigError:
            return False
        return 0.0 <= depth <= min(self.p.max_depth_mm, self.config.axes.insertion.max_mm)

    def retract_not_past_port(self, firing: Firing) -> bool:
        if not self.queue or self.queue[0].op != "retract" or self.rig is None:
            return False
        r = self._resume
        try:
            if r is not None and r.index == self._step_index and self.queue[0] == r.step:
                return r.end_depth_mm > 1e-6  # the rest of an interrupted retraction: its absolute target
            return self._depth_now() - float(self.queue[0].length_mm or 0.0) > 1e-6
        except RigError:
            return False

    def plan_complete(self, firing: Firing) -> bool:
        return bool(self.targets_mm) and all(k in self.reached for k in range(1, len(self.targets_mm) + 1)) \
            and not self.queue

    def jog_within_limits(self, firing: Firing) -> bool:
        if firing.probe:
            return self.rig is not None and self.rig.is_set_up
        if self.rig is None or not self.rig.is_set_up:
            return False
        axis, step = firing.kwargs.get("axis"), firing.kwargs.get("step")
        if axis not in (INSERTION, ROTATION) or isinstance(step, bool) or not isinstance(step, (int, float)):
            return False
        try:
            now = self.rig.depth_mm() if axis == INSERTION else self.rig.bevel_deg()
            self.rig.axis(axis).units.check(now + float(step))
        except RigError:
            return False
        return True

    def follows_plan(self, firing: Firing) -> bool:
        """The trigger is the plan's next step (insert/retract/rotate)."""
        return bool(self.queue) and self.queue[0].op == firing.trigger

    # ------------------------------------------------------------------ closed loop
    def _estimate_body(self, track_mm: np.ndarray, tip_mm: tuple[float, float]) -> BodyEstimate:
        assert self.plan is not None and self.radius_mm is not None
        prior = self.body or BodyEstimate(self.plan.entry_mm[0], self.aim_angle_deg or self.plan.insertion_angle_deg,
                                          self.radius_mm, 0.0, 0)
        est = fit_body(track_mm, tip_mm, self.executed, self.executed_start_bevel or self.plan.initial_bevel, prior,
                       radius_prior_mm=self.radius_mm)
        self.body = est
        return est

    def _model_tip(self, est: BodyEstimate) -> tuple[Pose, Bevel]:
        from needlerig.planner.steps import simulate

        bevel0 = self.executed_start_bevel or self.plan.initial_bevel
        poses = simulate((est.entry_x_mm, 0.0), est.angle_deg, bevel0, self.executed, est.radius_mm)
        return poses[-1]

    def _replan_remaining(self) -> None:
        """Re-plan the remaining targets on the body the needle really made (closed loop)."""
        from needlerig.planner.replan import replan

        remaining = {k: self.targets_mm[k - 1] for k in range(1, len(self.targets_mm) + 1) if k not in self.reached}
        if not remaining or self.body is None:
            self.queue = [] if not remaining else self.queue
            return
        est = self.body
        bevel0 = self.executed_start_bevel or self.plan.initial_bevel
        args = ((est.entry_x_mm, 0.0), est.angle_deg, bevel0, list(self.executed), est.radius_mm)
        try:
            try:
                steps, _ = replan_or_extend(args, remaining, self._constraints())
            except PlanError:
                # turning points may have moved towards the surface on the real body: allow them
                # down to RELAXED_TURN_DEPTH_MM (still inside the tissue) before giving up
                relaxed = replace(self._constraints(), min_turn_depth_mm=min(RELAXED_TURN_DEPTH_MM,
                                                                            self.p.min_turn_depth_mm or 0.0))
                steps, _ = replan_or_extend(args, remaining, relaxed)
                self._say(f"  re-plan: turning point allowed down to y = {relaxed.min_turn_depth_mm:g} mm")
            corr = self.p.correction
            if corr.enabled and corr.margin_mm > 0 and len(steps) >= 3 and steps[0].op == "retract" \
                    and steps[1].op == "rotate" and steps[2].op == "insert":
                biased = bias_targets(args, steps, remaining, corr.margin_mm)
                if biased is not None:
                    try:
                        rb = replan(*args, biased, constraints=self._constraints())
                        ins = next((st for st in rb.steps if st.op == "insert"), None)
                        if rb.steps and rb.steps[0].op == "retract" and ins is not None and ins.target == steps[2].target \
                                and ins is not None and (ins.length_mm or 0.0) >= corr.lead_mm + corr.min_first_mm:
                            steps = list(rb.steps)
                    except PlanError:
                        pass
        except PlanError as exc:
            _LOG.debug("re-plan failed from %r for %r", args, remaining)
            raise PlanError(f"re-plan from the measured needle body failed: {exc}") from None
        self.queue = steps
        self.replans += 1
        if self.journal is not None:
            self.journal.note("re-plan", steps=[s.to_dict() for s in steps], entry_x_mm=est.entry_x_mm,
                              angle_deg=est.angle_deg, radius_mm=est.radius_mm)
            self.journal.plan(self._plan_record(steps), first_step=0)
        self._step_index, self._active_step = 0, None
        self.radius_mm = est.radius_mm
        self._say("  re-plan on the measured body (port x %.2f, angle %.2f deg, r %.2f mm): %s"
                  % (est.entry_x_mm, est.angle_deg, est.radius_mm, ", ".join(_step_text(s) for s in steps)))


def _step_text(s: Step) -> str:
    if s.op == "insert":
        return f"insert {s.length_mm:.2f}" + (f" (P{s.target})" if s.target else "")
    if s.op == "retract":
        return f"retract {s.length_mm:.2f}"
    return "rotate 180"


__all__ = ["FINISH_NOTE", "INSERT_NOTE", "Measurement", "PROCEDURE_TRANSITIONS", "Procedure", "StallError"]
