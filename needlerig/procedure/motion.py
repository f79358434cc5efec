"""The motion executor: a phase's moves as a queue of segments, run outside the machine's lock.

A phase that moves the needle queues *segments* with :meth:`Motion.start` and returns: absolute
depth (mm) or bevel (deg) targets, and measurements between them (``measure`` segments, run by
the procedure's handler). :meth:`Motion.run` then sends each move (the :class:`~.rig.Rig`
journals its target first), waits for it through the clock -- position and position-reached
flag every ``procedure.poll_s``, a stall detector (no progress for ``stall_s``) and a move
timeout -- and confirms where the axis ended. :meth:`Motion.abort` may be called from any thread:
the running wait ends within one poll period. After a stop, :meth:`Motion.confirm_at_rest` waits
(bounded) until both axes are at rest and journals their positions.
"""
from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any, Literal

from needlerig.clock import Clock
from needlerig.errors import RigError
from needlerig.planner import Step
from needlerig.procedure.rig import INSERTION, ROTATION, Rig, RigPosition
from needlerig.rig_config import AxesSection, ProcedureSection

_LOG = logging.getLogger(__name__)

#: a move may take this many times its expected duration (trapezoid ramp at full speed) ...
MOVE_TIME_FACTOR = 2.0
#: ... plus ``procedure.move_timeout_margin_s``

SegmentKind = Literal["depth", "bevel", "measure"]


@dataclass
class Segment:
    """One part of a phase: an absolute move (``depth`` mm or ``bevel`` deg to ``value``) or a
    ``measure`` (``label`` "calibration", "torsion", "midcourse" or "second look", towards ``target``).

    ``step`` is the executed plan step a move makes (journaled as an ``executed`` note when it
    ends); ``start_mm`` the depth where that step began (a continued step's length counts from
    there, not from where this move starts)."""

    kind: SegmentKind
    value: float = 0.0
    step: Step | None = None
    start_mm: float | None = None
    label: str = ""
    target: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """The journal form of a move (absolute target ``value``)."""
        out: dict[str, Any] = {"kind": self.kind, "value": self.value, "start_mm": self.start_mm,
                               "step": None if self.step is None else self.step.to_dict()}
        if self.kind == "measure":
            out.update(label=self.label, target=self.target)
        return out

    @classmethod
    def from_dict(cls, d: Any) -> "Segment":
        step = d.get("step")
        start = d.get("start_mm")
        target = d.get("target")
        return cls(str(d["kind"]), float(d["value"]), step=None if step is None else Step.from_dict(step),  # type: ignore[arg-type]
                   start_mm=None if start is None else float(start), label=str(d.get("label") or ""),
                   target=None if target is None else int(target))


StepDone = Callable[[Segment, RigPosition, int], None]
MeasureHandler = Callable[[Segment], None]


class Motion:
    """Runs queued segments on the rig (see module doc).

    ``rig`` is asked for at every use (None until the bus is open); ``on_step(segment, position,
    start_usteps)`` is told of every move that made a plan step, ``on_measure(segment)`` runs a
    ``measure`` segment.
    """

    def __init__(self, rig: Callable[[], Rig | None], *, clock: Clock, settings: ProcedureSection,
                 axes: AxesSection, on_step: StepDone, on_measure: MeasureHandler) -> None:
        self._rig = rig
        self.clock = clock
        self.settings = settings
        self.axes = axes
        self._on_step = on_step
        self._on_measure = on_measure
        #: when the last move ended (at its target, confirmed), on ``clock``; None before the first
        self.ended_s: float | None = None
        self._queued: deque[Segment] | None = None
        self._completion: str | None = None
        self._abort = threading.Event()
        self.moving = False  # a move was sent and has not been seen to end

    # ------------------------------------------------------------------ the queue
    def start(self, segments: Iterable[Segment], completion: str | None) -> None:
        """Queue a phase's segments; ``completion`` is the trigger to fire once they all ran."""
        self._queued = deque(segments)
        self._completion = completion

    def take(self) -> tuple[deque[Segment], str | None] | None:
        """The queued segments and their completion trigger (they are taken), or None."""
        if self._queued is None:
            return None
        job = (self._queued, self._completion)
        self._queued, self._completion = None, None
        return job

    def clear(self) -> None:
        """Drop what is queued (a stop)."""
        self._queued, self._completion = None, None

    @property
    def has_queued(self) -> bool:
        return self._queued is not None

    # ------------------------------------------------------------------ abort
    def reset_abort(self) -> None:
        self._abort.clear()

    def abort(self) -> None:
        """End the running wait (any thread); the caller stops the axes."""
        self._abort.set()

    @property
    def aborted(self) -> bool:
        return self._abort.is_set()

    # ------------------------------------------------------------------ running
    def run(self, segments: deque[Segment]) -> bool:
        """Run ``segments`` in order; False when an abort ended them. Errors propagate."""
        rig = self._need_rig()
        while segments:
            if self._abort.is_set():
                return False
            seg = segments.popleft()
            if seg.kind == "measure":
                self._on_measure(seg)
                continue
            name = INSERTION if seg.kind == "depth" else ROTATION
            axis = rig.axis(name)
            start = axis.position_usteps()
            self.moving = True
            target = rig.move_depth(seg.value) if name == INSERTION else rig.move_bevel(seg.value)
            if self._wait(name, start, target) is None:
                return False  # aborted: the stop that follows journals where the axes rest
            pos = rig.confirm(name)
            self.ended_s = self.clock.now()
            if seg.step is not None:
                self._on_step(seg, pos, start)
        return True

    def _wait(self, name: str, start_usteps: int, target_usteps: int) -> int | None:
        """Until the axis is at ``target_usteps`` (its position) or an abort (None); stall and
        timeout raise."""
        rig = self._need_rig()
        v, a = rig.realized_usteps(name)  # as the drive realizes them (read back at setup)
        expected_s = abs(target_usteps - start_usteps) / v + 2.0 * v / a  # cruise + ramp up and down
        timeout_s = MOVE_TIME_FACTOR * expected_s + self.settings.move_timeout_margin_s
        return rig.axis(name).wait_reached(timeout_s, self.settings.poll_s, target_usteps=target_usteps,
                                           stall_s=self.settings.stall_s, should_stop=self._abort.is_set)

    def settle(self) -> None:
        """Let the gel settle after a move, before a measurement frame (``procedure.settle_s``)."""
        if self.settings.settle_s > 0:
            self.clock.sleep(self.settings.settle_s)

    # ------------------------------------------------------------------ stopping
    def stop(self) -> list[str]:
        """MST to both axes now; drop the queue. Returns the failures' texts."""
        self.clear()
        rig = self._rig()
        return [] if rig is None else rig.stop_all()

    def confirm_at_rest(self, name: str | None = None) -> str | None:
        """Wait (through the clock, at most ``procedure.stop_timeout_s``) until both axes are at
        rest, then journal their positions as confirmed. A stopped axis decelerates: a position
        read at once is not where it ends (a restart would call that a lost position). Returns
        None, or why nothing was journaled."""
        rig = self._rig()
        if rig is None:
            return "no bus"
        deadline = self.clock.now() + self.settings.stop_timeout_s
        try:
            while rig.is_moving():
                if self.clock.now() >= deadline:
                    return (f"axes still moving {self.settings.stop_timeout_s:g} s after the stop: "
                            "positions not confirmed")
                self.clock.sleep(self.settings.poll_s)
            rig.confirm(name)
        except RigError as exc:
            return f"cannot confirm the positions after a stop: {exc}"
        return None

    def _need_rig(self) -> Rig:
        rig = self._rig()
        if rig is None:
            raise RigError("the bus is not open (connect first)")
        return rig


__all__ = ["MOVE_TIME_FACTOR", "Motion", "Segment"]
