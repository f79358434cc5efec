"""The table as data: allowed triggers per state, validation, menu options, Mermaid and the CLI."""
from __future__ import annotations

import re

import pytest

from needlerig.cli import main
from needlerig.errors import TriggerError
from needlerig.procedure.machine import ProcedureMachine
from needlerig.procedure.states import (
    GUARDS,
    MOTION_STATES,
    REST_STATES,
    TRANSITIONS,
    State,
    TransitionSpec,
    to_mermaid,
    validate_table,
)
from tests.unit.test_machine_fakes import FakePhases, make

S = State
COMMON = ("abort", "fault")

ALLOWED = {
    S.disconnected: ("connect", "abort", "fault"),
    S.idle: ("setup", "abort", "fault"),
    S.ready: ("calibrate_camera", "calibrate", "set_obstacles", "withdraw", "jog", "abort", "fault"),
    S.calibrating: ("reached", "abort", "fault"),
    S.calibrated: ("calibrate_camera", "calibrate", "set_targets", "set_obstacles", "jog", "abort", "fault"),
    S.targeted: ("calibrate_camera", "calibrate", "set_targets", "set_obstacles", "plan", "jog", "abort",
                 "fault"),
    S.planned: ("calibrate_camera", "calibrate", "set_targets", "set_obstacles", "plan", "align", "jog",
                "abort", "fault"),
    S.aligned: ("set_targets", "set_obstacles", "align", "insert", "jog", "abort", "fault"),
    S.inserting: ("reached", "abort", "fault"),
    S.measuring: ("measured", "reenter", "abort", "fault"),
    S.at_target: ("retract", "rotate", "withdraw", "jog", "abort", "fault"),
    S.retracting: ("reached", "abort", "fault"),
    S.rotating: ("reached", "abort", "fault"),
    S.aligned_for_next: ("insert", "jog", "abort", "fault"),
    S.withdrawing: ("reached", "abort", "fault"),
    S.done: ("calibrate_camera", "calibrate", "set_targets", "set_obstacles", "replan", "jog", "abort",
             "fault"),
    S.fault: ("jog", "abort", "reset"),
    S.stopping: ("withdraw", "release", "jog", "abort", "fault"),
}


def test_allowed_triggers_cover_every_state() -> None:
    assert set(ALLOWED) == set(State)


@pytest.mark.parametrize("state", list(State), ids=lambda s: s.value)
def test_allowed_triggers_per_state(state: State) -> None:
    m, _ = make(initial=state)
    assert m.allowed_triggers() == ALLOWED[state]
    operator = m.allowed_triggers(by="operator")
    assert "reached" not in operator and "measured" not in operator and "fault" not in operator
    assert set(m.allowed_triggers(by="procedure")) | set(operator) == set(ALLOWED[state])
    # every trigger not listed is refused with a clear error and leaves the state alone
    for trigger in m.triggers:
        if trigger not in ALLOWED[state]:
            with pytest.raises(TriggerError, match=f"'{trigger}' is not allowed in state {state.value}"):
                m.fire(trigger)
            assert m.state is state


def test_jog_only_at_rest_and_never_during_a_step() -> None:
    jog = [s for s in TRANSITIONS if s.trigger == "jog"]
    assert len(jog) == 1 and set(jog[0].sources) == REST_STATES
    assert not REST_STATES & MOTION_STATES and State.measuring not in REST_STATES


def test_insert_enters_only_from_the_aligned_states() -> None:
    into = {s for spec in TRANSITIONS if spec.dest is State.inserting for s in spec.sources}
    assert into == {State.aligned, State.aligned_for_next}
    assert {spec.trigger for spec in TRANSITIONS if spec.dest is State.inserting} == {"insert"}


def test_only_reset_leaves_fault() -> None:
    leaving = [spec for spec in TRANSITIONS
               if State.fault in spec.sources and spec.dest not in (None, State.fault)]
    assert [(s.trigger, s.dest) for s in leaving] == [("reset", State.idle)]


def test_unknown_trigger_names_the_known_ones() -> None:
    m, _ = make()
    with pytest.raises(TriggerError, match=r"unknown trigger 'instert' \(known: connect, setup"):
        m.fire("instert")


def test_options_probe_the_guards_without_side_effects() -> None:
    m, fake = make(initial=S.at_target)
    fake.steps, fake.next_step = (("insert", 5.0), ("retract", 2.0)), 1
    fake.depth_mm = 5.0
    opts = {o.trigger: o for o in m.options()}
    assert list(opts) == ["retract", "rotate", "withdraw", "jog", "abort"]
    assert opts["retract"].allowed and opts["rotate"].allowed and opts["jog"].allowed
    assert not opts["withdraw"].allowed and opts["withdraw"].failed_guard == "plan_complete"
    fake.raise_in["at_rest"] = OSError("bus gone")
    opts = {o.trigger: o for o in m.options()}
    assert opts["rotate"].error == "OSError: bus gone" and not opts["rotate"].allowed
    assert m.state is S.at_target and fake.depth_mm == 5.0  # probing never faults or moves
    assert [o.trigger for o in m.options(by=None)][-1] == "fault"


def test_phases_missing_methods_are_listed() -> None:
    class Partial(FakePhases):
        on_enter_rotating = None  # type: ignore[assignment]
        plan_complete = None  # type: ignore[assignment]
    with pytest.raises(TypeError, match="lacks: on_enter_rotating, plan_complete"):
        ProcedureMachine(Partial())


@pytest.mark.parametrize(("table", "message"), [
    ((TransitionSpec("go", (S.idle,), S.ready), TransitionSpec("go", (S.idle,), S.done)),
     "two rows from state idle"),
    ((TransitionSpec("go", (), S.ready),), "no source"),
    ((TransitionSpec("go", (S.idle,), None),), "needs an action"),
    ((TransitionSpec("go-on", (S.idle,), S.ready),), "not an identifier"),
    ((TransitionSpec("go", ("idle",), S.ready),), "is not a State"),  # type: ignore[arg-type]
])
def test_bad_tables_are_rejected(table, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        validate_table(table)


EDGE = re.compile(r"^    (\w+) --> (\w+) : (\w+)(?: \[([\w, ]+)\])?$")


def test_mermaid_lists_every_edge_of_the_table() -> None:
    text = to_mermaid()
    lines = text.splitlines()
    assert lines[0] == "stateDiagram-v2" and lines[1] == "    [*] --> disconnected"
    edges = []
    for line in lines[2:]:
        match = EDGE.match(line)
        assert match, f"not an edge line: {line!r}"
        a, b, trigger, guards = match.groups()
        edges.append((State(a), State(b), trigger, tuple(guards.split(", ")) if guards else ()))
    expected = [(src, spec.dest_for(src), spec.trigger, spec.guards)
                for spec in TRANSITIONS for src in spec.sources]
    assert edges == expected
    assert {g for *_, gs in edges for g in gs} == GUARDS
    assert {s for e in edges for s in e[:2]} == set(State)


def test_states_command_prints_the_diagram(capsys) -> None:
    from needlerig.procedure.states import PROCEDURE_TRANSITIONS

    assert main(["states"]) == 0
    out = capsys.readouterr().out
    assert out == to_mermaid(PROCEDURE_TRANSITIONS)
    assert "at_target --> inserting : insert" in out
    assert main(["states", "--markdown", "--no-guards"]) == 0
    out = capsys.readouterr().out
    assert (out.startswith("```mermaid\nstateDiagram-v2\n") and out.endswith("```\n")
            and "[" not in out.replace("[*]", ""))
