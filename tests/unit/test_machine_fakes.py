"""A fake Phases object: a tiny rig model (depth in mm, bevel in deg) behind the machine.

Shared by the machine's unit and property tests. Guards are computed from the model and can
be forced with ``overrides``; any method can be made to raise with ``raise_in``. With
``auto=True`` every motion completes at once (the completion trigger is fired from inside
the phase, so it is queued); otherwise the test calls :meth:`FakePhases.complete`.
"""
from __future__ import annotations

from typing import Any

import pytest

from needlerig.procedure.machine import Firing, ProcedureMachine, callbacks_of, phase_name
from needlerig.procedure.states import GUARDS, State

#: a 3-target plan: insert to t1, retract, flip, insert to t2, retract, flip, insert to t3
THREE_TARGET_STEPS: tuple[tuple[str, float], ...] = (
    ("insert", 40.0), ("retract", 10.0), ("rotate", 180.0),
    ("insert", 15.0), ("retract", 8.0), ("rotate", 180.0),
    ("insert", 12.0),
)
THREE_TARGETS_MM = ((5.0, 38.0), (9.0, 44.0), (2.0, 47.0))


class FakePhases:
    def __init__(self, *, auto: bool = True, auto_advance: bool = False, max_depth_mm: float = 80.0,
                 steps: tuple[tuple[str, float], ...] = THREE_TARGET_STEPS) -> None:
        self.machine: ProcedureMachine | None = None
        self.auto = auto
        self.auto_advance = auto_advance
        self.max_depth_mm = max_depth_mm
        self.default_steps = steps
        self.calls: list[tuple[str, str, State, State]] = []
        self.overrides: dict[str, bool] = {}
        self.raise_in: dict[str, BaseException] = {}
        self.depth_mm = 0.0
        self.bevel_deg = 0.0
        self.moving = False
        self.radius_mm: float | None = None
        self.targets_mm: tuple[tuple[float, float], ...] | None = None
        self.steps: tuple[tuple[str, float], ...] = ()
        self.next_step = 0
        self.measurements: list[tuple[float, int]] = []
        self.stops = 0
        self.jogs: list[tuple[str, float]] = []
        self.obstacles: tuple[Any, ...] = ()
        self.board_poses = 3  # calibration board poses configured (0: none)
        self.needs_camera = False  # calibration kind board: calibrate needs calibrate_camera first
        self.camera_poses: list[Any] = []  # poses captured by calibrate_camera

    # ------------------------------------------------------------ helpers
    def bind(self, machine: ProcedureMachine) -> ProcedureMachine:
        self.machine = machine
        return machine

    def _call(self, name: str, f: Firing) -> None:
        self.calls.append((name, f.trigger, f.source, f.dest))
        exc = self.raise_in.get(name)
        if exc is not None:
            raise exc

    def _motion_started(self) -> None:
        self.moving = True
        if self.auto:
            self.complete()

    def complete(self, trigger: str = "reached") -> None:
        """The motion (or measurement) finished: fire its completion trigger."""
        self.moving = False
        assert self.machine is not None
        self.machine.fire(trigger)

    def _step(self, op: str) -> float:
        kind, value = self.steps[self.next_step]
        assert kind == op, f"plan step {self.next_step} is {kind}, phase wants {op}"
        self.next_step += 1
        return value

    def _peek(self) -> tuple[str, float] | None:
        return self.steps[self.next_step] if self.next_step < len(self.steps) else None

    def phase_calls(self) -> list[str]:
        return [c[0] for c in self.calls]

    # ------------------------------------------------------------ phases
    def on_enter_disconnected(self, f: Firing) -> None:
        self._call("on_enter_disconnected", f)

    def on_enter_idle(self, f: Firing) -> None:
        self._call("on_enter_idle", f)

    def on_enter_ready(self, f: Firing) -> None:
        self._call("on_enter_ready", f)
        self.depth_mm = 0.0
        self.bevel_deg = 0.0

    def on_enter_calibrating(self, f: Firing) -> None:
        self._call("on_enter_calibrating", f)
        self.radius_mm = float(f.kwargs.get("radius_mm", 50.0))
        self._motion_started()

    def on_enter_calibrated(self, f: Firing) -> None:
        self._call("on_enter_calibrated", f)

    def on_enter_targeted(self, f: Firing) -> None:
        self._call("on_enter_targeted", f)
        if f.trigger == "set_obstacles":  # the same targets, the plan void
            self.obstacles = tuple(f.kwargs.get("obstacles", ()))
            self.steps, self.next_step = (), 0
            return
        self.targets_mm = tuple(tuple(t) for t in f.kwargs["targets_mm"])

    def on_enter_planned(self, f: Firing) -> None:
        self._call("on_enter_planned", f)
        self.steps = tuple(f.kwargs.get("steps", self.default_steps))
        self.next_step = 0

    def on_enter_aligned(self, f: Firing) -> None:
        self._call("on_enter_aligned", f)

    def on_enter_inserting(self, f: Firing) -> None:
        self._call("on_enter_inserting", f)
        self.depth_mm += self._step("insert")
        self._motion_started()

    def on_enter_measuring(self, f: Firing) -> None:
        self._call("on_enter_measuring", f)
        self.measurements.append((self.depth_mm, self.next_step))
        if self.auto:
            self.complete("measured")

    def on_enter_at_target(self, f: Firing) -> None:
        self._call("on_enter_at_target", f)
        if self.auto_advance:
            assert self.machine is not None
            nxt = self._peek()
            self.machine.fire("withdraw" if nxt is None
                              else {"retract": "retract", "rotate": "rotate"}[nxt[0]])

    def on_enter_retracting(self, f: Firing) -> None:
        self._call("on_enter_retracting", f)
        self.depth_mm -= self._step("retract")
        self._motion_started()

    def on_enter_rotating(self, f: Firing) -> None:
        self._call("on_enter_rotating", f)
        self.bevel_deg = (self.bevel_deg + self._step("rotate")) % 360.0
        self._motion_started()

    def on_enter_aligned_for_next(self, f: Firing) -> None:
        self._call("on_enter_aligned_for_next", f)
        if self.auto_advance:
            assert self.machine is not None
            self.machine.fire("insert")

    def on_enter_withdrawing(self, f: Firing) -> None:
        self._call("on_enter_withdrawing", f)
        self.depth_mm = 0.0
        self._motion_started()

    def on_enter_done(self, f: Firing) -> None:
        self._call("on_enter_done", f)

    def on_enter_fault(self, f: Firing) -> None:
        self._call("on_enter_fault", f)
        self.moving = False
        self.stops += 1

    def on_enter_stopping(self, f: Firing) -> None:
        self._call("on_enter_stopping", f)
        self.moving = False
        self.stops += 1

    # ------------------------------------------------------------ actions
    def jog(self, f: Firing) -> None:
        self._call("jog", f)
        axis, step = str(f.kwargs["axis"]), float(f.kwargs["step"])
        self.jogs.append((axis, step))
        if axis == "insertion":
            self.depth_mm += step
        else:
            self.bevel_deg = (self.bevel_deg + step) % 360.0

    def calibrate_camera(self, f: Firing) -> None:
        self._call("calibrate_camera", f)
        self.camera_poses.append(f.kwargs.get("pose", "all"))

    def stop_all(self, f: Firing) -> None:
        self._call("stop_all", f)
        self.moving = False
        self.stops += 1

    def set_obstacles_now(self, f: Firing) -> None:
        self._call("set_obstacles_now", f)
        self.obstacles = tuple(f.kwargs.get("obstacles", ()))

    # ------------------------------------------------------------ guards
    def _guard(self, name: str, f: Firing, value: bool) -> bool:
        self.calls.append((f"guard:{name}", f.trigger, f.source, f.dest))
        exc = self.raise_in.get(name)
        if exc is not None:
            raise exc
        return self.overrides.get(name, value)

    def at_rest(self, f: Firing) -> bool:
        return self._guard("at_rest", f, not self.moving)

    def needle_outside(self, f: Firing) -> bool:
        return self._guard("needle_outside", f, self.depth_mm <= 0.0)

    def board_configured(self, f: Firing) -> bool:
        return self._guard("board_configured", f, self.board_poses >= 3)

    def camera_calibrated(self, f: Firing) -> bool:
        measured = "all" in self.camera_poses or len(set(self.camera_poses)) >= self.board_poses
        return self._guard("camera_calibrated", f, measured or not self.needs_camera)

    def radius_calibrated(self, f: Firing) -> bool:
        return self._guard("radius_calibrated", f, self.radius_mm is not None and self.radius_mm > 0)

    def targets_valid(self, f: Firing) -> bool:
        targets: Any = f.kwargs.get("targets_mm", self.targets_mm)
        ok = bool(targets) and all(len(t) == 2 and t[1] > 0 for t in targets)
        return self._guard("targets_valid", f, ok)

    def plan_possible(self, f: Firing) -> bool:
        return self._guard("plan_possible", f, True)

    def needle_inside(self, f: Firing) -> bool:
        return self._guard("needle_inside", f, self.depth_mm > 0.0)

    def reentering(self, f: Firing) -> bool:
        return self._guard("reentering", f, False)

    def obstacles_valid(self, f: Firing) -> bool:
        shapes = f.kwargs.get("obstacles", ())
        ok = all(("circle" in o and o["circle"][2] > 0) or "polygon" in o for o in shapes)
        return self._guard("obstacles_valid", f, ok)

    def depth_within_limits(self, f: Firing) -> bool:
        nxt = self._peek()
        ok = nxt is not None and nxt[0] == "insert" and 0.0 <= self.depth_mm + nxt[1] <= self.max_depth_mm
        return self._guard("depth_within_limits", f, ok)

    def retract_not_past_port(self, f: Firing) -> bool:
        nxt = self._peek()
        ok = nxt is not None and nxt[0] == "retract" and self.depth_mm - nxt[1] >= 0.0
        return self._guard("retract_not_past_port", f, ok)

    def plan_complete(self, f: Firing) -> bool:
        return self._guard("plan_complete", f, bool(self.steps) and self.next_step >= len(self.steps))

    def jog_within_limits(self, f: Firing) -> bool:
        if f.probe:
            return self._guard("jog_within_limits", f, True)
        axis, step = f.kwargs.get("axis"), f.kwargs.get("step")
        if axis == "insertion" and isinstance(step, (int, float)):
            ok = 0.0 <= self.depth_mm + step <= self.max_depth_mm
        else:
            ok = axis == "rotation" and isinstance(step, (int, float))
        return self._guard("jog_within_limits", f, ok)


def make(initial: State = State.disconnected, **kwargs: Any) -> tuple[ProcedureMachine, FakePhases]:
    fake = FakePhases(**kwargs)
    machine = fake.bind(ProcedureMachine(fake, initial=initial))
    return machine, fake


def test_fake_gives_every_callback_the_machine_calls() -> None:
    calls = callbacks_of(FakePhases())
    assert set(calls) >= {phase_name(s) for s in State} | set(GUARDS) | {"jog", "stop_all"}
    ProcedureMachine(calls)  # a mapping is what the machine takes
    with pytest.raises(TypeError, match="lacks: on_enter_disconnected"):
        ProcedureMachine(object())
