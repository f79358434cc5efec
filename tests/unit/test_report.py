"""The per-target report: errors, JSON keys of `needlerig demo --json`, the table."""
from __future__ import annotations

import json
import math

import pytest

from needlerig.procedure.report import PhaseTime, ProcedureReport, TargetResult

JSON_KEYS = {"targets_mm", "measured_mm", "true_mm", "errors_mm", "tissue_damage_mm", "turns", "closed_loop",
             "radius_estimate_mm", "phases", "min_clearance_mm", "obstacle_contacts", "camera"}


def make(state: str = "done") -> ProcedureReport:
    return ProcedureReport(
        targets=(TargetResult(1, (10.0, 20.0), (10.3, 20.4), (10.0, 20.5)),
                 TargetResult(2, (30.0, 40.0), None, None)),
        closed_loop=True, radius_estimate_mm=61.2, tissue_damage_mm=95.5, turns=3,
        phases=(PhaseTime("inserting", "insert", 1.0, 12.5, 0.2),
                PhaseTime("measuring", "reached", 13.5, 0.0, 0.05),
                PhaseTime("inserting", "insert", 14.0, 2.5, 0.1)),
        planned_damage_mm=92.0, planned_turns=1, extra_turns=2, state=state, entry_mm=(137.0, 0.0))


def test_target_errors() -> None:
    t = TargetResult(1, (10.0, 20.0), (10.3, 20.4), (10.0, 20.5))
    assert t.error_mm == pytest.approx(0.5) and t.measured_error_mm == pytest.approx(0.5)
    assert t.measurement_error_mm == pytest.approx(math.hypot(0.3, 0.1)) and t.reached
    u = TargetResult(2, (1.0, 1.0))
    assert u.error_mm is None and u.measured_error_mm is None and not u.reached


def test_json_has_exactly_the_issue_keys() -> None:
    r = make()
    d = r.to_json_dict()
    assert set(d) == JSON_KEYS and d["camera"] is None  # not measured
    assert d["targets_mm"] == [[10.0, 20.0], [30.0, 40.0]] and d["measured_mm"][1] is None
    assert d["errors_mm"][0] == pytest.approx(0.5) and d["errors_mm"][1] is None
    assert d["turns"] == 3 and d["closed_loop"] is True and d["radius_estimate_mm"] == 61.2
    assert d["phases"][0] == {"state": "inserting", "trigger": "insert", "start_s": 1.0, "duration_s": 12.5,
                              "wall_s": 0.2}
    json.dumps(d)  # JSON-able


def test_completeness_and_totals() -> None:
    assert not make().complete  # target 2 not reached
    full = ProcedureReport((TargetResult(1, (1.0, 2.0), (1.0, 2.1), (1.0, 2.0)),), False, 60.0, 10.0, 0,
                           state="done")
    assert full.complete and full.max_error_mm == pytest.approx(0.0)
    assert not ProcedureReport(full.targets, False, 60.0, 10.0, 0, state="fault").complete
    assert make().max_error_mm is None  # not every target has a true tip
    assert make().phase_totals() == {"inserting": (15.0, pytest.approx(0.3)), "measuring": (0.0, 0.05)}


def test_table() -> None:
    text = make().table()
    lines = text.splitlines()
    assert lines[0] == "closed-loop procedure: done"
    assert any(line.startswith("P1") and "(10.30, 20.40)" in line and "0.500" in line for line in lines)
    assert any(line.startswith("P2") and line.count("-") >= 3 for line in lines)
    assert "tissue damage 95.50 mm (planned 92.00)" in text and "+2 by mid-course" in text
    assert "inserting 15.0/0.30" in text
    assert "fault (stall)" in ProcedureReport((), False, None, 0.0, 0, state="fault",
                                              fault_reason="stall").table()


def test_the_error_is_from_the_true_bead_and_the_camera_is_reported() -> None:
    # the controller believed the target at (10, 20) (a bead it saw); the bead truly is at (10.1, 20)
    t = TargetResult(1, (10.0, 20.0), (10.0, 20.0), (10.1, 20.2), true_target_mm=(10.1, 20.0))
    assert t.error_mm == pytest.approx(0.2) and t.measured_error_mm == pytest.approx(0.0)
    r = ProcedureReport(targets=(t,), closed_loop=True, radius_estimate_mm=60.0, tissue_damage_mm=1.0,
                        turns=0,
                        state="done", camera={"rms_px": 0.07, "rms_mm": 0.03, "poses": 7})
    d = r.to_json_dict()
    assert set(d) == JSON_KEYS and d["errors_mm"] == [pytest.approx(0.2)]
    assert d["camera"] == {"rms_px": 0.07, "rms_mm": 0.03, "poses": 7}
    assert "7 board poses" in r.table()
