"""Every guard of the table refuses its trigger; the semantic guards refuse for the right reason."""
from __future__ import annotations

import pytest

from needlerig.errors import GuardError, GuardRefused, TriggerError
from needlerig.procedure.machine import Refusal
from needlerig.procedure.states import TRANSITIONS, State
from tests.unit.test_machine_fakes import THREE_TARGETS_MM, make

S = State

GUARDED = [(spec.trigger, source, guard)
           for spec in TRANSITIONS for source in spec.sources for guard in spec.guards]


def test_every_guard_of_the_table_is_exercised_below() -> None:
    assert {g for _, _, g in GUARDED} == {"at_rest", "radius_calibrated", "targets_valid",
                                          "depth_within_limits", "retract_not_past_port", "plan_complete",
                                          "jog_within_limits", "needle_outside", "obstacles_valid",
                                          "board_configured", "camera_calibrated", "plan_possible",
                                          "needle_inside", "reentering"}


def test_a_guard_s_reason_is_in_the_refusal() -> None:
    """With the guards' explanations, a refusal names the value and the rule, not only the guard."""
    from needlerig.procedure.machine import ProcedureMachine
    from tests.unit.test_machine_fakes import FakePhases

    fake = FakePhases(auto=True)
    m = fake.bind(ProcedureMachine(fake, reasons={
        "targets_valid": lambda f: (f"target P1 = {tuple(f.kwargs['targets_mm'][0])} mm is not inside "
                                    "the tissue (y must be > 0)")}))
    m.fire("connect")
    m.fire("setup")
    m.fire("calibrate")
    events: list = []
    m.add_listener(events.append)
    with pytest.raises(GuardRefused) as info:
        m.fire("set_targets", targets_mm=[(89.1, -5.0)])
    assert str(info.value) == ("'set_targets' refused in state calibrated: target P1 = (89.1, -5.0) mm is "
                               "not inside the tissue (y must be > 0) (guard targets_valid)")
    assert events[-1].reason.startswith("target P1 = (89.1, -5.0) mm") and events[-1].guard == "targets_valid"


def test_set_obstacles_before_a_plan_stays_and_after_one_voids_it() -> None:
    m, fake = _at(S.targeted)
    m.fire("set_obstacles", obstacles=[{"circle": [5.0, 20.0, 1.0]}])
    assert m.state is S.targeted and fake.obstacles == ({"circle": [5.0, 20.0, 1.0]},)
    m.fire("plan")
    m.fire("align")
    m.fire("set_obstacles", obstacles=[])
    assert m.state is S.targeted  # the plan was made without knowing them: plan again
    with pytest.raises(GuardRefused, match="obstacles_valid"):
        m.fire("set_obstacles", obstacles=[{"circle": [5.0, 20.0, -1.0]}])
    with pytest.raises(TriggerError, match="not allowed in state inserting"):
        m.fire("plan")
        m.fire("align")
        fake.auto = False
        m.fire("insert")
        m.fire("set_obstacles", obstacles=[])


@pytest.mark.parametrize(("trigger", "source", "guard"), GUARDED,
                         ids=[f"{t}-{s.value}-{g}" for t, s, g in GUARDED])
def test_each_guard_refuses_and_nothing_happens(trigger: str, source: State, guard: str) -> None:
    m, fake = make(initial=source, auto=False)
    spec = m.spec(trigger)
    fake.overrides = {g: True for g in spec.guards}
    fake.overrides[guard] = False
    events: list = []
    m.add_listener(events.append)
    with pytest.raises(GuardRefused) as info:
        m.fire(trigger, axis="insertion", step=1.0, targets_mm=THREE_TARGETS_MM)
    err = info.value
    assert isinstance(err, GuardError)
    assert err.guard == guard and err.trigger == trigger and err.state is source
    assert guard in str(err) and trigger in str(err)
    assert m.state is source
    assert not [c for c in fake.calls if not c[0].startswith("guard:")]  # no phase, no action ran
    assert events == [Refusal(trigger, source, guard, queued=False)]


def _at(state: State, **kw):
    m, fake = make(auto=True, **kw)
    m.fire("connect")
    m.fire("setup")
    m.fire("calibrate")
    m.fire("set_targets", targets_mm=THREE_TARGETS_MM)
    return m, fake


def test_insert_beyond_the_depth_limit_is_refused() -> None:
    m, fake = _at(S.targeted, max_depth_mm=30.0)  # the first insertion is 40 mm
    m.fire("plan")
    m.fire("align")
    with pytest.raises(GuardRefused, match="depth_within_limits"):
        m.fire("insert")
    assert m.state is S.aligned and fake.depth_mm == 0.0


def test_insert_is_refused_while_an_axis_moves() -> None:
    m, fake = _at(S.targeted)
    m.fire("plan")
    m.fire("align")
    fake.moving = True  # e.g. a jog still running
    with pytest.raises(GuardRefused, match="at_rest"):
        m.fire("insert")


def test_insert_before_alignment_is_not_allowed() -> None:
    m, _ = _at(S.targeted)
    m.fire("plan")
    with pytest.raises(TriggerError, match="not allowed in state planned"):
        m.fire("insert")


def test_retract_past_the_port_is_refused() -> None:
    m, fake = _at(S.targeted)
    m.fire("plan", steps=(("insert", 5.0), ("retract", 6.0), ("rotate", 180.0), ("insert", 3.0)))
    m.fire("align")
    m.fire("insert")
    assert m.state is S.at_target
    with pytest.raises(GuardRefused, match="retract_not_past_port"):
        m.fire("retract")
    assert fake.depth_mm == 5.0


def test_rotate_refused_while_moving_and_allowed_at_rest() -> None:
    m, fake = _at(S.targeted)
    m.fire("plan", steps=(("insert", 5.0), ("rotate", 180.0), ("insert", 3.0)))
    m.fire("align")
    m.fire("insert")
    fake.moving = True
    with pytest.raises(GuardRefused, match="at_rest"):
        m.fire("rotate")
    fake.moving = False
    assert m.fire("rotate") is S.aligned_for_next and fake.bevel_deg == 180.0


def test_plan_needs_a_calibrated_radius_and_valid_targets() -> None:
    m, fake = make(initial=S.targeted)
    fake.targets_mm = THREE_TARGETS_MM
    with pytest.raises(GuardRefused, match="radius_calibrated"):
        m.fire("plan")
    fake.radius_mm = 50.0
    fake.targets_mm = ((1.0, -2.0),)  # outside the tissue
    with pytest.raises(GuardRefused, match="targets_valid"):
        m.fire("plan")
    fake.targets_mm = THREE_TARGETS_MM
    assert m.fire("plan") is S.planned


def test_set_targets_validates_the_given_targets() -> None:
    m, _ = make(initial=S.calibrated)
    with pytest.raises(GuardRefused, match="targets_valid"):
        m.fire("set_targets", targets_mm=[])
    assert m.fire("set_targets", targets_mm=[(1.0, 3.0)]) is S.targeted


def test_withdraw_before_the_last_target_is_refused() -> None:
    m, _ = _at(S.targeted)
    m.fire("plan")
    m.fire("align")
    m.fire("insert")
    with pytest.raises(GuardRefused, match="plan_complete"):
        m.fire("withdraw")


def test_jog_outside_the_soft_limits_is_refused() -> None:
    m, fake = make(initial=S.ready, max_depth_mm=20.0)
    with pytest.raises(GuardRefused, match="jog_within_limits"):
        m.fire("jog", axis="insertion", step=-0.1)  # behind the loaded position
    with pytest.raises(GuardRefused, match="jog_within_limits"):
        m.fire("jog", axis="sideways", step=1.0)
    m.fire("jog", axis="insertion", step=10.0)
    m.fire("jog", axis="rotation", step=180.0)
    assert fake.jogs == [("insertion", 10.0), ("rotation", 180.0)]


def test_queued_refusal_reaches_listeners_without_raising() -> None:
    m, fake = _at(S.targeted, max_depth_mm=44.0)
    m.fire("plan")
    m.fire("align")
    fake.auto_advance = True  # aligned_for_next fires insert itself; 30 + 15 > 44 is refused
    events: list = []
    m.add_listener(events.append)
    assert m.fire("insert") is S.aligned_for_next
    refusals = [e for e in events if isinstance(e, Refusal)]
    assert refusals == [Refusal("insert", S.aligned_for_next, "depth_within_limits", queued=True)]
    assert refusals[0].to_dict()["guard"] == "depth_within_limits"


def test_calibrate_camera_is_in_place_and_needs_the_needle_outside() -> None:
    m, fake = make(initial=S.ready, auto=True)
    events: list = []
    m.add_listener(events.append)
    assert m.fire("calibrate_camera") is S.ready
    assert fake.camera_poses == ["all"] and events[-1].internal and events[-1].trigger == "calibrate_camera"
    fake.depth_mm = 5.0  # the needle inside: refused, nothing ran
    with pytest.raises(GuardRefused, match="needle_outside"):
        m.fire("calibrate_camera", pose=1)
    assert fake.camera_poses == ["all"] and m.state is S.ready


def test_calibrate_camera_needs_board_poses() -> None:
    m, fake = make(initial=S.ready, auto=True)
    fake.board_poses = 0
    with pytest.raises(GuardRefused, match="board_configured"):
        m.fire("calibrate_camera")
    assert not fake.camera_poses


def test_calibrate_needs_the_camera_when_the_calibration_is_measured() -> None:
    m, fake = make(initial=S.ready, auto=True)
    fake.needs_camera = True
    with pytest.raises(GuardRefused, match="camera_calibrated"):
        m.fire("calibrate")
    assert m.state is S.ready and fake.radius_mm is None
    for pose in (0, 1):  # one pose per trigger: not all in yet
        m.fire("calibrate_camera", pose=pose)
    with pytest.raises(GuardRefused, match="camera_calibrated"):
        m.fire("calibrate")
    m.fire("calibrate_camera", pose=2)
    assert m.fire("calibrate") is S.calibrated


@pytest.mark.parametrize("state", [S.calibrated, S.targeted, S.planned, S.done])
def test_the_camera_can_be_calibrated_again_from_the_rest_states(state: State) -> None:
    m, fake = make(initial=state, auto=True)
    assert m.fire("calibrate_camera") is state and fake.camera_poses == ["all"]


@pytest.mark.parametrize("state", [S.aligned, S.at_target, S.aligned_for_next, S.inserting, S.idle])
def test_the_camera_is_not_calibrated_with_the_needle_placed_or_moving(state: State) -> None:
    m, _ = make(initial=state, auto=False)
    with pytest.raises(TriggerError, match="not allowed"):
        m.fire("calibrate_camera")
