"""On the emulated rig: a trigger with a bad argument, or a trigger only the procedure may fire, is
refused by the Procedure before anything moves or is journaled."""
from __future__ import annotations

from pathlib import Path

import pytest

from needlerig.errors import TriggerArgumentError, TriggerError
from needlerig.procedure.emulated import start_on_emulator
from needlerig.procedure.journal import read_journal
from needlerig.procedure.states import State
from tests.hil.test_procedure_interface import sim_config

pytestmark = pytest.mark.hil


def test_refused_before_anything_moves(tmp_path: Path) -> None:
    path = tmp_path / "j.jsonl"
    proc, sim = start_on_emulator(sim_config(), transport="inprocess", journal_path=path)
    try:
        proc.trigger("connect")
        proc.trigger("setup")
        before = len(read_journal(path).records)
        where = sim.truth().axes
        for name, kwargs, error in (("calibrate", {"depth_mm": "x"}, TriggerArgumentError),
                                    ("jog", {"axis": "insertion", "step": 1.0, "speed": 99.0},
                                     TriggerArgumentError),
                                    ("reached", {}, TriggerError), ("fault", {"reason": "x"}, TriggerError)):
            with pytest.raises(error):
                proc.trigger(name, **kwargs)
        assert proc.state is State.ready and "fault" not in proc.triggers()
        assert len(read_journal(path).records) == before  # nothing journaled
        assert [a.counter_usteps for a in sim.truth().axes] == [a.counter_usteps for a in where]
    finally:
        proc.close()
        sim.stop()
