"""Axis.wait_reached, the one wait every move uses: reached, stalled, aborted (fake peer, fake clock)."""
from __future__ import annotations

import pytest

from needlerig.clock import FakeClock
from needlerig.errors import MoveTimeout, StallError
from needlerig.protocol.bus import TmclBus
from needlerig.protocol.drive import Axis, AxisUnits
from tests.support.fake_tmcl_peer import FakeTmclPeer

pytestmark = pytest.mark.hil

INSERTION = AxisUnits.insertion(lead_mm=2.0, min_mm=0.0, max_mm=120.0)


@pytest.fixture
def stopped_short():
    """An axis told to go to 50 mm and stopped at once: its position no longer changes."""
    with FakeTmclPeer((1,), move_s=5.0) as peer, TmclBus(peer.path, timeout_s=0.1) as bus:
        clock = FakeClock()
        axis = Axis(bus, 1, 0, INSERTION, clock=clock, name="insertion")
        axis.zero()
        target = axis.move_to(50.0)
        axis.stop()
        yield axis, clock, target


def test_a_stopped_axis_is_a_stall_before_the_timeout(stopped_short) -> None:
    axis, clock, target = stopped_short
    with pytest.raises(StallError, match=r"insertion axis stalled at .* \(target 50\.000 mm, no progress"):
        axis.wait_reached(10.0, 0.1, target_usteps=target, stall_s=0.5)
    assert 0.5 <= clock.now() < 1.0  # the stall, well before the 10 s timeout


def test_without_stall_detection_the_timeout_names_the_target(stopped_short) -> None:
    axis, clock, target = stopped_short
    with pytest.raises(MoveTimeout, match=r"target 50\.000 mm not reached within 2 s"):
        axis.wait_reached(2.0, 0.1, target_usteps=target)
    assert clock.now() >= 2.0


def test_should_stop_ends_the_wait_with_none_before_any_error(stopped_short) -> None:
    axis, clock, target = stopped_short
    asked: list[float] = []

    def stop() -> bool:
        asked.append(clock.now())
        return len(asked) > 3

    assert axis.wait_reached(10.0, 0.1, target_usteps=target, stall_s=5.0, should_stop=stop) is None
    assert len(asked) == 4 and clock.now() == pytest.approx(0.3)  # asked before every poll


def test_a_reached_target_returns_its_position() -> None:
    with FakeTmclPeer((1,), move_s=0.0) as peer, TmclBus(peer.path, timeout_s=0.1) as bus:
        axis = Axis(bus, 1, 0, INSERTION, clock=FakeClock())
        axis.zero()
        target = axis.move_to(10.0)
        assert axis.wait_reached(5.0, 0.1, target_usteps=target, stall_s=0.5) == target == 256000
