"""Axis against the fake TMCL peer on a pty: configure + read-back, setup gate, units, soft limits, motion."""
from __future__ import annotations

import pytest

from needlerig.clock import FakeClock
from needlerig.errors import ConfigError, LimitError, MoveTimeout, NotReadyError, TmclStatusError
from needlerig.protocol.bus import TmclBus
from needlerig.protocol.drive import DEG_PER_USTEP, Axis, AxisMotion, AxisUnits, microstep_code
from needlerig.protocol.tmcl import AxisParameter as AP
from needlerig.protocol.tmcl import Command, MoveType
from tests.support.fake_tmcl_peer import FakeTmclPeer

pytestmark = pytest.mark.hil

INSERTION = AxisUnits.insertion(lead_mm=2.0, min_mm=0.0, max_mm=120.0)
ROTATION = AxisUnits.rotation(min_deg=-720.0, max_deg=720.0)


@pytest.fixture
def rig():
    with FakeTmclPeer((1, 2), move_s=0.0) as peer, TmclBus(peer.path, timeout_s=0.1) as bus:
        yield peer, bus


def test_units() -> None:
    assert DEG_PER_USTEP == 0.00703125
    assert ROTATION.to_usteps(180.0) == 25600 and ROTATION.from_usteps(25600) == 180.0
    assert INSERTION.units_per_ustep == 2.0 / 51200
    assert INSERTION.to_usteps(10.0) == 256000
    with pytest.raises(ValueError):
        AxisUnits("inch", 1.0, 0.0, 1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        AxisUnits("mm", 0.0, 0.0, 1.0)
    with pytest.raises(ValueError):
        AxisUnits("mm", 1e-3, 5.0, 5.0)
    assert [microstep_code(n) for n in (1, 16, 256)] == [0, 4, 8]
    with pytest.raises(LimitError):
        microstep_code(3)


def test_configure_writes_and_reads_back(rig) -> None:
    peer, bus = rig
    axis = Axis(bus, 1, 0, INSERTION)
    axis.configure(max_speed=25600, max_accel=12800, run_current=100, standby_current=20, microsteps=256)
    p = peer.modules[1].params
    assert [p[(0, k)] for k in (AP.MAX_POSITIONING_SPEED, AP.MAX_ACCELERATION, AP.MAX_CURRENT,
                                AP.STANDBY_CURRENT, AP.MICROSTEP_RESOLUTION)] == [25600, 12800, 100, 20, 8]
    assert peer.request_count(Command.SAP) == 5 and peer.request_count(Command.GAP) == 5
    axis.configure_motion(AxisMotion(1000, 2000, 50, 10, 16))
    assert p[(0, AP.MICROSTEP_RESOLUTION)] == 4


def test_configure_read_back_mismatch_names_the_parameter(rig) -> None:
    peer, bus = rig
    peer.modules[1].clamp[AP.MAX_POSITIONING_SPEED] = (0, 2047)
    with pytest.raises(ConfigError, match=r"max_positioning_speed \(4\) read back 2047, wrote 25600"):
        Axis(bus, 1, 0, INSERTION).configure(25600, 12800, 100, 20)


def test_configure_refused_value_is_a_status_error(rig) -> None:
    peer, bus = rig
    before = peer.bytes_received
    with pytest.raises(LimitError, match="currents must be 0..255"):
        Axis(bus, 1, 0, INSERTION).configure(25600, 12800, 256, 20)
    assert peer.bytes_received == before
    with pytest.raises(TmclStatusError, match="INVALID_VALUE"):
        bus.set_axis_parameter(1, AP.MICROSTEP_RESOLUTION, 9)


def test_moves_need_setup_and_send_nothing_before(rig) -> None:
    peer, bus = rig
    axis = Axis(bus, 1, 0, INSERTION)
    before = peer.bytes_received
    with pytest.raises(NotReadyError, match="run setup first"):
        axis.move_to(5.0)
    with pytest.raises(NotReadyError, match="run setup first"):
        axis.move_to_usteps(100)
    assert peer.bytes_received == before
    peer.modules[1].params[(0, AP.ACTUAL_POSITION)] = 999
    axis.zero()
    assert axis.is_zeroed and axis.position_usteps() == 0


def test_soft_limits_are_checked_before_any_byte(rig) -> None:
    peer, bus = rig
    axis = Axis(bus, 1, 0, INSERTION)
    axis.zero()
    before = peer.bytes_received
    with pytest.raises(LimitError, match=r"120.5 mm is above the soft limit 120 mm"):
        axis.move_to(120.5)
    with pytest.raises(LimitError, match=r"below the soft limit 0 mm"):
        axis.move_to(-0.01)
    with pytest.raises(LimitError, match="above the soft limit"):
        axis.move_to_usteps(INSERTION.to_usteps(120.0) + 1)
    with pytest.raises(LimitError, match="finite"):
        axis.move_to(float("nan"))
    assert peer.bytes_received == before
    assert axis.move_to(120.0) == 3_072_000  # the limit itself is reachable


def test_move_position_and_rotation(rig) -> None:
    peer, bus = rig
    ins, rot = Axis(bus, 1, 0, INSERTION), Axis(bus, 2, 0, ROTATION)
    ins.zero()
    rot.zero()
    assert ins.move_to(12.5) == 320000
    assert ins.wait_reached(timeout_s=1.0) == 320000
    assert ins.position() == pytest.approx(12.5)
    assert rot.move_to(180.0) == 25600 and rot.wait_reached(1.0) == 25600
    assert rot.position() == 180.0
    assert rot.move_to(-180.0) == -25600
    mvps = [r for r in peer.requests if r.command == Command.MVP]
    assert mvps and all(r.type == MoveType.ABSOLUTE for r in mvps)
    assert rot.firmware_version() == "1160V130"


def test_is_moving_stop_and_move_timeout() -> None:
    with FakeTmclPeer((1,), move_s=5.0) as peer, TmclBus(peer.path, timeout_s=0.1) as bus:
        clock = FakeClock()
        axis = Axis(bus, 1, 0, INSERTION, clock=clock)
        axis.zero()
        axis.move_to(50.0)
        assert axis.is_moving() and not axis.is_reached()
        with pytest.raises(MoveTimeout, match=r"not reached within 0.5 s"):
            axis.wait_reached(timeout_s=0.5, poll_s=0.1)  # fake time: no real waiting
        assert clock.now() >= 0.5
        axis.stop()
        assert not axis.is_moving()
        stopped = axis.position_usteps()
        assert 0 <= stopped < INSERTION.to_usteps(50.0)
        assert axis.target_usteps() == stopped


def test_wait_reached_after_a_short_move() -> None:
    with FakeTmclPeer((1,), move_s=0.05) as peer, TmclBus(peer.path, timeout_s=0.1) as bus:
        axis = Axis(bus, 1, 0, ROTATION)
        axis.zero(at_usteps=100)
        assert axis.position_usteps() == 100
        axis.move_to(90.0)
        assert axis.wait_reached(timeout_s=2.0, poll_s=0.005) == 12800
