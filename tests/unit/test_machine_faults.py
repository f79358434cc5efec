"""Abort from every state, exceptions routed to fault, and fault left only by reset."""
from __future__ import annotations

import pytest

from needlerig.errors import TmclTimeout, TriggerError, VisionError
from needlerig.procedure.machine import StateChange
from needlerig.procedure.states import State
from tests.unit.test_machine_fakes import THREE_TARGETS_MM, make

S = State
IN_PLACE = (S.disconnected, S.fault)


@pytest.mark.parametrize("state", list(State), ids=lambda s: s.value)
def test_abort_from_every_state_stops_the_axes(state: State) -> None:
    m, fake = make(initial=state, auto=False)
    fake.moving = True
    assert "abort" in m.allowed_triggers()
    result = m.fire("abort")
    assert fake.stops == 1 and not fake.moving
    if state in IN_PLACE:
        # nothing to leave (disconnected) / fault is left only by reset: stop in place
        assert result is state
        assert fake.phase_calls() == ["stop_all"]
    else:
        assert result is S.stopping
        assert fake.phase_calls() == ["on_enter_stopping"]


def test_after_abort_the_operator_chooses_idle_or_withdrawing() -> None:
    m, fake = make(initial=S.inserting, auto=False)
    fake.depth_mm = 12.0
    m.fire("abort")
    assert set(m.allowed_triggers(by="operator")) == {"withdraw", "release", "jog", "abort"}
    m.fire("withdraw")
    fake.complete()
    assert m.state is S.done and fake.depth_mm == 0.0
    m2, _ = make(initial=S.stopping)
    assert m2.fire("release") is S.idle


def test_abort_during_a_queued_chain_wins_over_the_rest_of_the_chain() -> None:
    # a phase that aborts (e.g. an emergency button polled in the phase) after queuing completion
    m, fake = make(initial=S.aligned, auto=False)
    fake.steps, fake.next_step = (("insert", 5.0),), 0
    fake.overrides = {"depth_within_limits": True}
    original = fake.on_enter_inserting

    def inserting_then_abort(f):
        original(f)
        m.fire("abort")
    fake.on_enter_inserting = inserting_then_abort  # type: ignore[method-assign]
    assert m.fire("insert") is S.stopping


def test_exception_in_a_phase_goes_to_fault_with_the_reason() -> None:
    m, fake = make(initial=S.aligned, auto=True)
    fake.steps, fake.next_step = (("insert", 5.0),), 0
    fake.raise_in["on_enter_measuring"] = VisionError("no needle found in frame 7")
    events: list = []
    m.add_listener(events.append)
    assert m.fire("insert") is S.fault
    assert "VisionError: no needle found in frame 7" in m.fault_reason
    assert "'reached'" in m.fault_reason  # names the trigger being processed
    last = events[-1]
    assert isinstance(last, StateChange) and last.dest is S.fault and last.source is S.measuring
    assert last.reason == m.fault_reason and last.to_dict()["reason"] == m.fault_reason
    assert fake.stops == 1  # on_enter_fault ran


def test_exception_drops_what_the_failing_phase_had_queued() -> None:
    m, fake = make(initial=S.aligned, auto=False)
    fake.steps, fake.next_step = (("insert", 5.0),), 0
    original = fake.on_enter_inserting

    def queue_then_fail(f):
        original(f)
        m.fire("reached")  # queued ...
        raise TmclTimeout("no reply from address 1")  # ... then the bus fails
    fake.on_enter_inserting = queue_then_fail  # type: ignore[method-assign]
    seen: list = []
    m.add_listener(seen.append)
    assert m.fire("insert") is S.fault
    assert [e.dest for e in seen] == [S.inserting, S.fault]  # never reached measuring
    assert "TmclTimeout" in m.fault_reason


def test_exception_in_a_guard_is_a_fault() -> None:
    m, fake = make(initial=S.at_target)
    fake.raise_in["at_rest"] = TmclTimeout("position read timed out")
    assert m.fire("rotate") is S.fault
    assert "position read timed out" in m.fault_reason


def test_queued_trigger_not_allowed_by_then_is_a_fault() -> None:
    m, fake = make(initial=S.ready)
    fake.on_enter_calibrating = lambda f: m.fire("measured")  # type: ignore[method-assign]
    assert m.fire("calibrate") is S.fault
    assert m.fault_reason == "trigger 'measured' is not allowed in state calibrating"


def test_failing_listener_faults_but_the_stop_still_runs() -> None:
    m, fake = make(initial=S.inserting, auto=False)

    def full_disk(event):
        raise OSError(28, "No space left on device")
    m.add_listener(full_disk)
    assert m.fire("abort") is S.fault
    assert fake.phase_calls() == ["on_enter_stopping", "on_enter_fault"]  # both stops ran
    assert "No space left on device" in m.fault_reason


def test_failing_listener_blocks_a_motion_phase() -> None:
    m, fake = make(initial=S.aligned, auto=False)
    fake.steps, fake.next_step = (("insert", 5.0),), 0
    calls = {"n": 0}

    def fail_once(event):
        calls["n"] += 1
        if calls["n"] == 1:
            raise OSError(5, "I/O error")
    m.add_listener(fail_once)
    assert m.fire("insert") is S.fault
    assert "on_enter_inserting" not in fake.phase_calls()  # no move without its journal record
    assert fake.depth_mm == 0.0


def test_error_while_entering_fault_stays_in_fault_and_keeps_both_reasons() -> None:
    m, fake = make(initial=S.inserting)
    fake.raise_in["on_enter_fault"] = TmclTimeout("stop not acknowledged")
    assert m.fire("fault", reason="stall on insertion axis") is S.fault
    assert m.fault_reason.startswith("stall on insertion axis; then TmclTimeout: stop not acknowledged")


def test_fault_is_left_only_by_reset() -> None:
    m, fake = make(initial=S.fault)
    assert m.fault_reason == "fault (no reason given)"
    assert m.allowed_triggers() == ("jog", "abort", "reset")
    for trigger in m.triggers:
        if trigger in ("jog", "abort", "reset"):
            continue
        with pytest.raises(TriggerError, match="not allowed in state fault"):
            m.fire(trigger)
        assert m.state is S.fault
    m.fire("jog", axis="insertion", step=1.0)  # guided manual recovery
    m.fire("abort")
    assert m.state is S.fault
    fake.moving = True
    with pytest.raises(Exception, match="at_rest"):
        m.fire("reset")
    fake.moving = False
    assert m.fire("reset") is S.idle and m.fault_reason is None


def test_machine_can_start_in_fault_with_a_reason() -> None:
    from needlerig.procedure.machine import ProcedureMachine
    from tests.unit.test_machine_fakes import FakePhases
    m = ProcedureMachine(FakePhases(), initial=S.fault, fault_reason="position lost: drive 1 rebooted")
    assert m.state is S.fault and m.fault_reason == "position lost: drive 1 rebooted"


def test_keyboard_interrupt_is_not_swallowed() -> None:
    m, fake = make(initial=S.idle)
    fake.raise_in["on_enter_ready"] = KeyboardInterrupt()
    with pytest.raises(KeyboardInterrupt):
        m.fire("setup")
    # the machine is usable afterwards (its queue was cleared)
    assert m.state is S.ready
    m.fire("abort")
    assert m.state is S.stopping


def test_fire_from_another_thread_waits_for_the_running_transition() -> None:
    import threading
    m, fake = make(initial=S.calibrated)
    fake.radius_mm = 50.0
    entered, release = threading.Event(), threading.Event()
    order = []

    def slow_targeted(f):
        entered.set()
        release.wait(5)
        order.append("targeted")
    fake.on_enter_targeted = slow_targeted  # type: ignore[method-assign]
    t = threading.Thread(target=lambda: m.fire("set_targets", targets_mm=THREE_TARGETS_MM))
    t.start()
    assert entered.wait(5)
    t2 = threading.Thread(target=lambda: (m.fire("abort"), order.append("abort")))
    t2.start()
    t2.join(0.05)
    assert order == [] and t2.is_alive()  # abort waits on the machine's lock
    release.set()
    t.join(5)
    t2.join(5)
    assert order == ["targeted", "abort"] and m.state is S.stopping
