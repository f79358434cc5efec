"""A restart that finds the insertion drive still finishing its journaled move waits for it and resumes
as if it had watched it -- whatever moment of the drive's last bus reads the arrival falls between.

The drive is modelled on the bus's clock: every read (positions, boot markers, moving flags) is one
tick, and the axis arrives at its target at tick ``arrive``. The old start-up read the positions,
then the markers, then the moving flags: an arrival between the first and the last read gave a
position short of the target with "not moving", i.e. "stopped half way", and the daemon came up in
``stopping`` (issue 13, defect 2)."""
from __future__ import annotations

from pathlib import Path

import pytest

from tests.hil.test_daemon_recovery import INS, INSERTING, ROT, _Axis, decide, mm

pytestmark = pytest.mark.hil


class ArrivingRig:
    """An insertion drive moving from 20 mm towards its journaled 40 mm, arriving at tick ``arrive``."""

    def __init__(self, arrive: int) -> None:
        self.arrive = arrive
        self.ticks = 0
        self.stops = 0

    def _tick(self) -> int:
        t = self.ticks
        self.ticks += 1
        return t

    def read_usteps(self) -> dict[str, int]:
        t = self._tick()
        there = t >= self.arrive
        return {"insertion": mm(40.0) if there else mm(20.0 + 0.5 * t), "rotation": 0}

    def boot_markers_present(self) -> dict[str, bool]:
        self._tick()
        return {"insertion": True, "rotation": True}

    def moving(self) -> dict[str, bool]:
        return {"insertion": self._tick() < self.arrive, "rotation": False}

    def axis(self, name: str) -> _Axis:
        return _Axis(INS if name == "insertion" else ROT)

    def stop_all(self) -> list[str]:
        self.stops += 1
        return []


@pytest.mark.parametrize("arrive", range(0, 9))
def test_an_arrival_during_the_start_up_reads_is_waited_for(tmp_path: Path, arrive: int) -> None:
    rig = ArrivingRig(arrive)
    d, records = decide(tmp_path, INSERTING, rig)
    assert (d.state, d.resume_step, d.positions_trusted) == ("aligned_for_next", 0, True), d.reason
    assert rig.stops == 0  # nothing was stopped: the drive finished its own move
    confirmed = [r for r in records if r.type == "confirmed" and r["axis"] == "insertion"]
    assert confirmed[-1]["position_usteps"] == mm(40.0)  # journaled where it came to rest
