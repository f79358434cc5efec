"""Closed loop at the paper's radius: a re-planned insertion without a flip (retract, insert) can
end with its target just INSIDE the present arc, where no mid-course flip can turn; the finish is
then a re-branch (retract along the track to a branch point, re-insert) instead of accepting the
straight-on miss. Case: benchmarks/accuracy.py ``random_case(22, 150.0)``, whose P2 mid-course
finish missed by 0.57 mm in the model (true-tip error 0.59 mm) before."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

import needlerig.procedure.correction as correction
from needlerig.procedure.emulated import Disturbances, apply_disturbances, run_on_emulator
from needlerig.procedure.sensing import Sensing
from needlerig.rig_config import load_rig_config

pytestmark = pytest.mark.hil

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "sim.yaml"
SEED = 22
TARGETS_MM = ((130.48487655816757, 47.11874934934541), (72.26866168751388, 86.93902717593525),
              (144.03132788538596, 45.64252586577953))
TRUE_RADIUS_MM = 137.12072969754183
NOMINAL_RADIUS_MM = 150.0


def paper_config():
    config = load_rig_config(EXAMPLES)
    config = apply_disturbances(config, Disturbances(true_radius_mm=TRUE_RADIUS_MM, placement_sigma_mm=0.5,
                                                     angle_sigma_deg=0.33, curvature_noise=0.01, seed=SEED))
    config = config.with_procedure(closed_loop=True, nominal_radius_mm=NOMINAL_RADIUS_MM)
    # the case as found: no beads in the scene (sim.yaml's two are not at these targets)
    camera = replace(config.sim.camera, show_targets=False, targets_mm=())
    return config.with_sim(replace(config.sim, camera=camera, faults=replace(config.sim.faults, seed=SEED)))


def _finish_retracts(monkeypatch) -> list[bool]:
    """Record, for every mid-course finish chosen, whether it starts by retracting."""
    # the case as found, with the tip detector of then (luma): its measurements lead to the re-branch
    monkeypatch.setattr(Sensing, "GREY", "luma")
    seen: list[bool] = []
    orig = correction.Correction.choose_finish

    def spy(self, *a, **k):
        steps = orig(self, *a, **k)
        seen.append(steps[0].op == "retract")
        return steps

    monkeypatch.setattr(correction.Correction, "choose_finish", spy)
    return seen


def test_target_inside_the_arc_is_reached_by_a_re_branch(monkeypatch):
    seen = _finish_retracts(monkeypatch)
    report, _proc, _ = run_on_emulator(paper_config(), targets_mm=TARGETS_MM, transport="inprocess")
    assert report.complete, report.fault_reason
    assert len(report.errors_mm) == 3 and all(e is not None and e <= 0.2 for e in report.errors_mm)
    assert any(seen)


def test_without_re_branch_the_straight_on_miss_is_accepted(monkeypatch):
    """The cause, kept visible: with the re-branch disabled the P2 finish goes straight on and misses."""
    monkeypatch.setattr(correction, "REBRANCH_MISS_MM", float("inf"))
    seen = _finish_retracts(monkeypatch)
    report, _proc, _ = run_on_emulator(paper_config(), targets_mm=TARGETS_MM, transport="inprocess")
    assert report.complete, report.fault_reason
    assert max(e for e in report.errors_mm if e is not None) > 0.5
    assert not any(seen)
