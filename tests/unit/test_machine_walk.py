"""A whole 3-target procedure through the machine with the fake phases."""
from __future__ import annotations

import pytest

from needlerig.procedure.machine import Refusal, StateChange
from needlerig.procedure.states import State
from tests.unit.test_machine_fakes import THREE_TARGETS_MM, make

S = State


def _setup_to_aligned(m, fake) -> None:
    m.fire("connect")
    m.fire("setup")
    m.fire("calibrate", radius_mm=52.5)
    assert m.state is S.calibrated and fake.radius_mm == 52.5
    m.fire("set_targets", targets_mm=THREE_TARGETS_MM)
    m.fire("plan")
    m.fire("align")
    assert m.state is S.aligned


EXPECTED_PATH = [
    ("connect", S.disconnected, S.idle), ("setup", S.idle, S.ready),
    ("calibrate", S.ready, S.calibrating), ("reached", S.calibrating, S.calibrated),
    ("set_targets", S.calibrated, S.targeted), ("plan", S.targeted, S.planned),
    ("align", S.planned, S.aligned),
    # target 1
    ("insert", S.aligned, S.inserting), ("reached", S.inserting, S.measuring),
    ("measured", S.measuring, S.at_target),
    ("retract", S.at_target, S.retracting), ("reached", S.retracting, S.rotating),
    ("reached", S.rotating, S.aligned_for_next),
    # target 2
    ("insert", S.aligned_for_next, S.inserting), ("reached", S.inserting, S.measuring),
    ("measured", S.measuring, S.at_target),
    ("retract", S.at_target, S.retracting), ("reached", S.retracting, S.rotating),
    ("reached", S.rotating, S.aligned_for_next),
    # target 3
    ("insert", S.aligned_for_next, S.inserting), ("reached", S.inserting, S.measuring),
    ("measured", S.measuring, S.at_target),
    ("withdraw", S.at_target, S.withdrawing), ("reached", S.withdrawing, S.done),
]


def test_operator_driven_three_target_walk_with_manual_completions() -> None:
    m, fake = make(auto=False)
    events: list = []
    m.add_listener(events.append)
    m.fire("connect")
    m.fire("setup")
    assert m.fire("calibrate", radius_mm=52.5) is S.calibrating
    assert fake.moving and m.allowed_triggers(by="procedure") == ("reached", "fault")
    fake.complete()
    m.fire("set_targets", targets_mm=THREE_TARGETS_MM)
    m.fire("plan")
    m.fire("align")
    depths = []
    for target in range(3):
        assert m.fire("insert") is S.inserting
        assert fake.moving
        fake.complete()
        assert m.state is S.measuring
        fake.complete("measured")
        assert m.state is S.at_target
        depths.append(fake.depth_mm)
        if target < 2:
            m.fire("retract")
            fake.complete()
            assert m.state is S.rotating
            fake.complete()
            assert m.state is S.aligned_for_next
    m.fire("withdraw")
    fake.complete()
    assert m.state is S.done
    assert depths == [40.0, 45.0, 49.0]
    assert fake.bevel_deg == 0.0  # flipped twice
    assert fake.depth_mm == 0.0 and fake.next_step == 7
    changes = [(e.trigger, e.source, e.dest) for e in events if isinstance(e, StateChange)]
    assert changes == EXPECTED_PATH
    assert not [e for e in events if isinstance(e, Refusal)]


def test_auto_completions_are_queued_and_run_in_order() -> None:
    m, fake = make(auto=True)
    events: list = []
    m.add_listener(events.append)
    _setup_to_aligned(m, fake)
    # one operator trigger runs insertion, completion and measurement (queued from the phases)
    assert m.fire("insert") is S.at_target
    assert [e.dest for e in events[-3:]] == [S.inserting, S.measuring, S.at_target]
    assert fake.measurements == [(40.0, 1)]


def test_auto_advance_runs_the_whole_plan_from_one_insert() -> None:
    m, fake = make(auto=True, auto_advance=True)
    events: list = []
    m.add_listener(events.append)
    _setup_to_aligned(m, fake)
    assert m.fire("insert") is S.done
    assert [(e.trigger, e.source, e.dest) for e in events] == EXPECTED_PATH
    assert [d for d, _ in fake.measurements] == [40.0, 45.0, 49.0]


def test_listener_sees_the_transition_before_the_phase_runs() -> None:
    m, fake = make(auto=False)
    seen = []
    m.add_listener(lambda e: seen.append((e.dest, len(fake.calls))))
    m.fire("connect")
    # the phase call was not yet recorded when the listener ran
    assert seen == [(S.idle, 0)] and fake.phase_calls() == ["on_enter_idle"]


def test_unsubscribed_listener_hears_nothing() -> None:
    m, _ = make()
    seen: list = []
    remove = m.add_listener(seen.append)
    m.fire("connect")
    remove()
    m.fire("setup")
    assert [e.dest for e in seen] == [S.idle]


def test_kwargs_reach_the_phase_and_the_listener_as_a_readonly_mapping() -> None:
    m, fake = make(initial=S.calibrated)
    fake.radius_mm = 50.0
    seen: list = []
    m.add_listener(seen.append)
    m.fire("set_targets", targets_mm=[[1.0, 2.0]])
    assert fake.targets_mm == ((1.0, 2.0),)
    assert seen[0].kwargs["targets_mm"] == [[1.0, 2.0]]
    with pytest.raises(TypeError):
        seen[0].kwargs["x"] = 1  # type: ignore[index]
    assert seen[0].to_dict() == {"event": "transition", "trigger": "set_targets", "from": "calibrated",
                                 "to": "targeted", "internal": False, "kwargs": {"targets_mm": [[1.0, 2.0]]}}


def test_jog_is_internal_and_journaled_as_a_change() -> None:
    m, fake = make(initial=S.at_target)
    seen: list = []
    m.add_listener(seen.append)
    assert m.fire("jog", axis="insertion", step=1.0) is S.at_target
    assert fake.jogs == [("insertion", 1.0)] and fake.depth_mm == 1.0
    assert seen[0].internal and seen[0].source is seen[0].dest is S.at_target
    # no on_enter phase ran for an internal transition
    assert "on_enter_at_target" not in fake.phase_calls()


def test_initial_state_does_not_run_its_phase() -> None:
    m, fake = make(initial=S.at_target)
    assert m.state is S.at_target and fake.calls == []
