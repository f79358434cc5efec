"""Random trigger sequences against the machine with a fake rig whose guards and faults vary."""
from __future__ import annotations

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from needlerig.errors import GuardRefused, RigError, TriggerError
from needlerig.procedure.machine import StateChange
from needlerig.procedure.states import GUARDS, REST_STATES, TRANSITIONS, State
from tests.unit.test_machine_fakes import THREE_TARGETS_MM, FakePhases

TRIGGERS = sorted({spec.trigger for spec in TRANSITIONS})
PHASE_METHODS = sorted([f"on_enter_{s.value}" for s in State] + ["jog", "stop_all"])
ROWS = {(spec.trigger, src): spec.dest_for(src) for spec in TRANSITIONS for src in spec.sources}


class RecordingFake(FakePhases):
    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.guard_results: list[tuple[str, str, bool]] = []

    def _guard(self, name, f, value):
        result = super()._guard(name, f, value)
        self.guard_results.append((f.trigger, name, result))
        return result


fire = st.tuples(st.just("fire"), st.sampled_from(TRIGGERS),
                 st.sampled_from([{}, {"axis": "insertion", "step": 1.0},
                                  {"axis": "insertion", "step": 500.0},
                                  {"targets_mm": THREE_TARGETS_MM}, {"reason": "injected"}]))
set_guard = st.tuples(st.just("guard"), st.sampled_from(sorted(GUARDS)), st.sampled_from([True, False, None]))
inject = st.tuples(st.just("raise"), st.sampled_from(PHASE_METHODS), st.booleans())
moving = st.tuples(st.just("moving"), st.booleans(), st.just(None))
actions = st.lists(st.one_of(fire, fire, fire, set_guard, inject, moving), max_size=60)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(start=st.sampled_from(list(State)), auto=st.booleans(), advance=st.booleans(), script=actions)
def test_random_sequences_respect_the_table(start, auto, advance, script) -> None:
    fake = RecordingFake(auto=auto, auto_advance=advance)
    fake.radius_mm = 50.0
    fake.targets_mm = THREE_TARGETS_MM
    fake.steps = tuple(fake.default_steps)
    from needlerig.procedure.machine import ProcedureMachine
    m = fake.bind(ProcedureMachine(fake, initial=start))
    violations: list[str] = []

    def check(event) -> None:
        if not isinstance(event, StateChange):
            return
        if ROWS.get((event.trigger, event.source)) is not event.dest:
            violations.append(f"edge not in table: {event}")
        if event.dest is State.inserting:
            if event.source not in (State.aligned, State.aligned_for_next):
                violations.append(f"entered inserting from {event.source}")
            last = {name: ok for trig, name, ok in fake.guard_results[-2:] if trig == "insert"}
            if last != {"at_rest": True, "depth_within_limits": True}:
                violations.append(f"inserting without both guards true: {fake.guard_results[-2:]}")
        if event.trigger == "jog" and event.source not in REST_STATES:
            violations.append(f"jog in {event.source}")
        if event.source is State.fault and event.dest is not State.fault and event.trigger != "reset":
            violations.append(f"left fault by {event.trigger}")
    m.add_listener(check)

    for kind, a, b in script:
        if kind == "guard":
            if b is None:
                fake.overrides.pop(a, None)
            else:
                fake.overrides[a] = b
        elif kind == "raise":
            if b:
                fake.raise_in[a] = RigError(f"injected in {a}")
            else:
                fake.raise_in.pop(a, None)
        elif kind == "moving":
            fake.moving = a
        else:
            before = m.state
            try:
                after = m.fire(a, **b)
            except (GuardRefused, TriggerError):
                assert m.state is before  # a refusal changes nothing
                continue
            assert isinstance(after, State) and after is m.state
            if after is State.fault:
                assert m.fault_reason
        assert m.state in set(State)
    assert not violations, violations
