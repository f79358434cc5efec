"""Closed loop with the paper's needle radius (150 mm nominal) on the emulator: the initial plan keeps
its turning points PLAN_TURN_MARGIN_MM deeper than ``min_turn_depth_mm``, so that the re-plan on the
real (aimed-inside, misplaced) body still finds its turning point near the port within the allowed
depth. Case: benchmarks/accuracy.py ``random_case(29, 150.0)``, which faulted without the margin
(the plan turned exactly at y = 2 mm and the real body needed y ~ 0.35 mm)."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

import needlerig.procedure.correction as correction
from needlerig.procedure.emulated import Disturbances, apply_disturbances, run_on_emulator
from needlerig.rig_config import load_rig_config

pytestmark = pytest.mark.hil

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "sim.yaml"
SEED = 29
TARGETS_MM = ((88.57930744934428, 71.58326904821071), (141.5956882095121, 54.397906377354275),
              (94.49186650498831, 85.04327493337675))
TRUE_RADIUS_MM = 157.88750363824644
NOMINAL_RADIUS_MM = 150.0


def paper_config(closed_loop: bool = True):
    config = load_rig_config(EXAMPLES)
    config = apply_disturbances(config, Disturbances(true_radius_mm=TRUE_RADIUS_MM, placement_sigma_mm=0.5,
                                                     angle_sigma_deg=0.33, curvature_noise=0.01, seed=SEED))
    config = config.with_procedure(closed_loop=closed_loop, nominal_radius_mm=NOMINAL_RADIUS_MM)
    return config.with_sim(replace(config.sim, faults=replace(config.sim.faults, seed=SEED)))


def test_closed_loop_paper_radius_completes_within_half_a_millimetre():
    config = paper_config()
    report, proc, _ = run_on_emulator(config, targets_mm=TARGETS_MM, transport="inprocess")
    assert report.complete, report.fault_reason
    assert len(report.errors_mm) == 3 and all(e is not None and e <= 0.5 for e in report.errors_mm)
    # the executed plan's turning points keep the margin from the configured limit
    min_turn = config.procedure.min_turn_depth_mm
    assert min_turn is not None
    turning = proc.plan.turning_points_mm
    assert turning and min(y for _x, y in turning) >= min_turn + correction.PLAN_TURN_MARGIN_MM - 1e-6


def test_without_margin_the_plan_turns_at_the_limit_and_the_re_plan_faults(monkeypatch):
    """The cause, kept visible: with no margin the optimal plan turns exactly at min_turn_depth_mm."""
    monkeypatch.setattr(correction, "PLAN_TURN_MARGIN_MM", 0.0)
    config = paper_config()
    report, proc, _ = run_on_emulator(config, targets_mm=TARGETS_MM, transport="inprocess")
    assert min(y for _x, y in proc.plan.turning_points_mm) < config.procedure.min_turn_depth_mm + 0.5
    assert not report.complete and "re-plan" in (report.fault_reason or "")


def test_open_loop_plan_is_the_unconstrained_optimum():
    """Open loop (the paper's procedure) plans with the configured constraints as they are."""
    config = paper_config(closed_loop=False)
    report, proc, _ = run_on_emulator(config, targets_mm=TARGETS_MM, transport="inprocess")
    assert report.complete
    assert min(y for _x, y in proc.plan.turning_points_mm) < config.procedure.min_turn_depth_mm + 0.5
