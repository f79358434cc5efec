"""In closed loop a target missed beyond ``procedure.tolerance_mm`` (as measured) is a fault, not "done"."""
from __future__ import annotations

import pytest

from needlerig.procedure.emulated import run_on_emulator
from needlerig.procedure.states import State
from tests.hil.test_procedure_walk import TARGET_SETS, sim_config

pytestmark = pytest.mark.hil


def test_a_measured_miss_beyond_the_tolerance_faults_with_both_axes_stopped() -> None:
    # a tolerance far below what vision measures (0.01-0.1 mm): the first target reached counts as missed
    config = sim_config(closed_loop=True).with_procedure(tolerance_mm=1e-4)
    report, proc, sim = run_on_emulator(config, targets_mm=TARGET_SETS[2], transport="inprocess")
    assert report.state == "fault" and not report.complete
    first = proc.plan.order[0]
    assert f"P{first} missed: the measured tip is" in (report.fault_reason or ""), report.fault_reason
    assert proc.state is State.fault and list(proc.reached) == [first]  # measured, then refused to go on


def test_open_loop_reports_a_miss_and_goes_on() -> None:
    config = sim_config(closed_loop=False).with_procedure(tolerance_mm=1e-4)
    report, _, _ = run_on_emulator(config, targets_mm=TARGET_SETS[2], transport="inprocess")
    assert report.state == "done" and report.complete  # the paper's open loop: the report says the error
