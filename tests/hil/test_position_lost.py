"""A lost position is a fact the procedure holds (``Procedure.position_lost``), set by the watchdog or
the start decision and cleared by the operator's reset -- not a phrase looked for in the fault reason."""
from __future__ import annotations

from pathlib import Path

import pytest

from needlerig.errors import GuardError
from needlerig.procedure.emulated import start_on_emulator
from needlerig.procedure.journal import read_journal
from needlerig.procedure.states import State
from needlerig.service.rig_service import ProcedureService
from tests.hil.test_procedure_interface import sim_config

pytestmark = pytest.mark.hil


@pytest.fixture
def served(tmp_path: Path):
    proc, sim = start_on_emulator(sim_config(), transport="inprocess", journal_path=tmp_path / "j.jsonl")
    service = ProcedureService(proc, watchdog_s=0)
    yield service, proc, sim
    service.close()
    sim.stop()


def test_a_reboot_is_position_lost_until_reset(served, tmp_path: Path) -> None:
    service, proc, sim = served
    service.trigger("connect")
    service.trigger("setup")
    assert not proc.position_lost and service.check_drives()
    sim.inject("reboot", address=1)
    assert not service.check_drives()
    assert proc.state is State.fault and proc.position_lost and service.position_lost()
    assert "jog" not in service.triggers()
    with pytest.raises(GuardError, match="position lost: jogging is refused"):
        service.trigger("jog", axis="insertion", step=-1.0)
    faults = [r for r in read_journal(tmp_path / "j.jsonl").records
              if r.type == "transition" and r["to"] == "fault" and not r.get("internal")]
    assert len(faults) == 1
    assert faults[0]["reason"] == "position lost: insertion drive rebooted (boot marker gone)"
    service.trigger("reset")  # the operator took the needle out by hand
    assert proc.state is State.idle and not proc.position_lost


def test_a_fault_of_another_kind_is_not_a_lost_position(served) -> None:
    service, proc, _ = served
    service.trigger("connect")
    service.trigger("setup")
    proc.fault("camera unplugged")
    assert proc.state is State.fault and not proc.position_lost and "jog" in service.triggers()
