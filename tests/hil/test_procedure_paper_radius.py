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


@pytest.mark.parametrize("reenter", [False, True])
def test_without_margin_the_plan_turns_at_the_limit_and_the_re_plan_fails(monkeypatch, reenter):
    """The cause, kept visible: with no margin the optimal plan turns exactly at min_turn_depth_mm,
    and after the first target no re-plan from the real track reaches the rest. Without re-entry it
    faults; with it (the default) the needle is withdrawn and enters again for the rest, at the cost
    of the withdrawn insertion, which the margin saves."""
    monkeypatch.setattr(correction, "PLAN_TURN_MARGIN_MM", 0.0)
    plans = []
    initial_plan = correction.Correction.initial_plan

    def recorded(self, *args, **kwargs):
        plans.append(initial_plan(self, *args, **kwargs))
        return plans[-1]

    monkeypatch.setattr(correction.Correction, "initial_plan", recorded)
    config = paper_config()
    config = config.with_procedure(correction=replace(config.procedure.correction, reenter=reenter))
    report, _proc, _ = run_on_emulator(config, targets_mm=TARGETS_MM, transport="inprocess")
    assert min(y for _x, y in plans[0].turning_points_mm) < config.procedure.min_turn_depth_mm + 0.5
    if not reenter:
        assert not report.complete and "re-plan" in (report.fault_reason or "")
    else:
        assert report.complete and report.reentries == 1, report.table()
        assert len(plans) == 2 and len(plans[1].order) < len(TARGETS_MM)  # the rest only


def test_open_loop_plan_is_the_unconstrained_optimum():
    """Open loop (the paper's procedure) plans with the configured constraints as they are."""
    config = paper_config(closed_loop=False)
    report, proc, _ = run_on_emulator(config, targets_mm=TARGETS_MM, transport="inprocess")
    assert report.complete
    assert min(y for _x, y in proc.plan.turning_points_mm) < config.procedure.min_turn_depth_mm + 0.5
