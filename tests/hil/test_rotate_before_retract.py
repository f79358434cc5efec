"""Issue 21: a compensated rotation that follows a retraction is made before it, where the
retraction starts (``correction.rotate_before_retract``): the settling swings, then the retraction,
then the rotation step finds the hub on its angle and sends nothing more than that angle. Off, the
rotation is made at the turning point, after the retraction. The serial code path against the
emulator on a pty, on the paper's Example 1 (a retraction, then a rotation)."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from needlerig.clock import FakeClock
from needlerig.procedure.journal import Journal, read_journal
from needlerig.procedure.procedure import Procedure
from needlerig.sim_firmware import SimRig
from tests.hil.test_procedure_walk import CLOSED_TOLERANCE_MM, TARGET_SETS, sim_config

pytestmark = pytest.mark.hil


def _run(tmp_path: Path, before: bool) -> list:
    config = sim_config(closed_loop=True)
    corr = replace(config.procedure.correction, rotate_before_retract=before)
    config = config.with_procedure(correction=corr)
    path = tmp_path / "journal.jsonl"
    sim = SimRig.start(config.sim, transport="pty", clock=FakeClock())
    try:
        proc = Procedure(config.with_port(sim.url), clock=sim.clock, sim=sim, journal=Journal.open(path))
        for name in ("connect", "setup", "calibrate"):
            proc.trigger(name)
        proc.set_targets(TARGET_SETS[2])
        proc.trigger("plan")
        proc.trigger("align")
        report = proc.run_all()
        proc.close()
    finally:
        sim.stop()
    assert report.state == "done" and report.complete, report.table()
    for t in report.targets:
        assert t.error_mm is not None and t.error_mm <= CLOSED_TOLERANCE_MM, report.table()
    return read_journal(path).records


def _step_moves(records: list, op: str) -> list[list]:
    """The commanded moves of each ``op`` step of the procedure (after the plan), in order."""
    out, current = [], None
    for r in records:
        if r.type == "step" and r["op"] == op and r["status"] == "started":
            current = []
        elif r.type == "step" and r["op"] == op and r["status"] == "done" and current is not None:
            out.append(current)
            current = None
        elif r.type == "commanded" and current is not None:
            current.append(r)
    return out


@pytest.mark.parametrize("before", [True, False])
def test_the_rotation_after_a_retraction(tmp_path: Path, before: bool) -> None:
    records = _run(tmp_path, before)
    retracts = [m for m in _step_moves(records, "retract") if m]
    rotates = _step_moves(records, "rotate")
    assert retracts and rotates
    moves, turn = retracts[0], rotates[0]
    axes = [r["axis"] for r in moves]
    if before:
        # swings (at least two, about the new angle), the new angle, then the one retraction
        assert axes[-1] == "insertion" and set(axes[:-1]) == {"rotation"} and len(axes) >= 4, axes
        new = moves[-2]["target_units"]
        assert abs(moves[0]["target_units"] - new) > 1.0  # the first swing goes past it
        # the rotation step: the hub is there already (one move to where it is, or none)
        assert all(abs(r["target_units"] - new) < 1e-6 for r in turn), turn
    else:
        assert axes == ["insertion"], axes  # the retraction alone; the swings come in its rotation step
        assert len(turn) >= 3 and {r["axis"] for r in turn} == {"rotation"}
