"""Issue 21: after a target is reached, a way on that reaches none of the rest (no plan from the
track, no finish from the tip) ends in a re-entry for the targets not yet reached: the needle is
withdrawn, those targets are planned again under their own numbers, the operator aligns once more;
the reached target stays reached (its measurement is the report's) and the withdrawn insertion's
damage counts. Before, the procedure faulted there (held-out harsh seed 5017: P2 reached, P1 then
39.7 mm out of reach of any finish).

The serial code path against the emulator on a pty, with a stepped clock. The operator's hands
place the needle 1.7 deg off at the plan's alignment (the emulator's truth, which the controller
learns only from the frames): after P2, P1 lies a little inside the needle's circle, and no re-plan
from the track reaches it. Going on from the tip does in this world; the world where it does not
is made by failing the re-plan and the tip's way on (``Correction.replan``, ``Correction.go_on``)
with the errors they raise there (harsh tuning seed 279 meets it in the accuracy benchmark's world)."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

import pytest

from needlerig.errors import PlanError
from needlerig.procedure.journal import REENTRY_NOTE
from needlerig.procedure.procedure import Procedure
from tests.hil.test_procedure_reentry import _entries, crash_and_restart, reentry_config, run_off
from tests.hil.test_procedure_walk import CLOSED_TOLERANCE_MM

pytestmark = pytest.mark.hil

#: the hands' angle (deg) off the plan's at the first alignment: P2 is reached, P1 then lies inside
#: the needle's circle (tests/hil/test_procedure_reentry.py goes on from the tip there)
OFF_DEG = -1.7


def _no_way_on_from_the_tip(proc: Procedure) -> None:
    """Nothing from the needle's track reaches the rest after a target: no re-plan (as
    Correction.replan says it) and no finish from the tip (as Correction.go_on says it)."""
    def replan(*_args: Any, **_kw: Any) -> Any:
        raise PlanError("no remaining plan reaches targets P1 from the needle's real track (beyond 3r of "
                        "its arcs, or turning points off the track)")

    def go_on(*_args: Any, **_kw: Any) -> Any:
        raise PlanError("no finish from the tip either: P1 cannot be reached from the measured needle "
                        "state (the best finish misses it by 39.69 mm)")

    proc.correction.replan = replan  # type: ignore[method-assign]
    proc.correction.go_on = go_on  # type: ignore[method-assign]


def _run(tmp_path: Path, *, offs_deg: tuple[float, ...] = (OFF_DEG,),
         **correction: Any) -> tuple[Any, list, list[str]]:
    return run_off(tmp_path, offs_deg, _no_way_on_from_the_tip, **correction)


def _note(records: list) -> Any:
    return next(r for r in records if r.type == "note" and r.get("text") == REENTRY_NOTE)


def _assert_complete(report: Any, records: list) -> None:
    assert report.state == "done" and report.complete, report.table()
    for t in report.targets:
        assert t.error_mm is not None and t.error_mm <= CLOSED_TOLERANCE_MM, report.table()
    note = _note(records)
    assert note["reached"] == [2] and "no finish from the tip either" in note["reason"]
    # P2 was reached by the first entry only, P1 by the second only
    hits = [(r["target"], r.seq > note.seq) for r in records
            if r.type == "measurement" and r["kind"] == "target"]
    assert {t for t, after in hits if not after} == {2} and {t for t, after in hits if after} == {1}, hits
    # the new plan: P1 alone, under its own number, the withdrawn insertion's damage counted
    new = [r["plan"] for r in records if r.type == "plan" and r.seq > note.seq][0]
    assert new["order"] == [1] and len(new["targets_mm"]) == 2
    assert {s["target"] for s in new["steps"] if s["op"] == "insert" and s.get("target")} == {1}
    assert new["reached"].keys() == {"2"} and new["reentries"] == report.reentries >= 1
    assert new["earlier_damage_mm"] == pytest.approx(sum(_entries(records)))
    since = sum(r["step"]["length_mm"] for r in records if r.seq > note.seq and r.type == "note"
                and r.get("text") == "executed" and r["step"]["op"] == "insert")
    assert report.tissue_damage_mm == pytest.approx(sum(_entries(records)) + since, abs=1e-6)
    # planned: the last plan for both targets (the new one plans P1 alone)
    full = [r["plan"] for r in records if r.type == "plan" and r.seq < note.seq][-1]
    assert report.planned_damage_mm == pytest.approx(full["tissue_damage_mm"])
    assert new["tissue_damage_mm"] < full["tissue_damage_mm"] == new["planned_damage_mm"]


def test_no_way_on_after_a_target_enters_again_for_the_rest(tmp_path: Path) -> None:
    report, records, said = _run(tmp_path)
    _assert_complete(report, records)
    assert report.reentries == 1 and "re-entries 1" in report.table()
    moves = [(r["trigger"], r["from"], r["to"]) for r in records if r.type == "transition"]
    i = moves.index(("reenter", "measuring", "withdrawing"))
    assert moves[i + 1:i + 4] == [("reached", "withdrawing", "done"), ("replan", "done", "planned"),
                                  ("align", "planned", "aligned")], moves[i:]
    assert _entries(records)[0] > 40.0  # P2 lies some 45 mm along the first entry's track
    assert any("withdrawing it to enter again for P1" in line for line in said), said
    assert any(line.startswith("re-entry:") and "P1 planned again" in line and "P2 reached" in line
               for line in said), said


def _p1_finish_fails_once(proc: Procedure) -> None:
    """P1's first mid-course finish (after P2, going on from the tip) finds none within the
    tolerance (as Correction.finish_and_miss says it); the later ones are the controller's own. The
    first finish for P1 is the way on's (Correction.go_on, at P2), the second the mid-course's."""
    finish_and_miss = proc.correction.finish_and_miss
    calls: list[int] = []

    def once(body: Any, course: Any, pose: Any, bevel: Any, target: int, *args: Any) -> Any:
        calls.extend([target] if target == 1 else [])
        if target == 1 and len(calls) == 2:
            raise PlanError("P1 cannot be reached from the measured needle state (the best finish misses "
                            "it by 1.69 mm)")
        return finish_and_miss(body, course, pose, bevel, target, *args)

    proc.correction.finish_and_miss = once  # type: ignore[method-assign]


def test_a_mid_course_finish_after_a_target_that_reaches_nothing_enters_again_for_the_rest(
        tmp_path: Path) -> None:
    """After P2 the controller goes on from the tip to P1; P1's mid-course finish then reaches it
    within no tolerance (the realistic world without torsion compensation, held-out seed 5026, faults
    so): entered again for P1, as after a target with no way on."""
    report, records, said = run_off(tmp_path, (OFF_DEG,), _p1_finish_fails_once)
    assert report.state == "done" and report.complete and report.reentries == 1, report.table()
    note = _note(records)
    assert note["reached"] == [2] and "misses it by 1.69 mm" in note["reason"]
    assert any("mid-course" in line and "withdrawing it to enter again for P1" in line for line in said), said
    # no P1 measurement before the re-entry: the look was part way, the target not reached there
    hits = [(r["target"], r.seq > note.seq) for r in records
            if r.type == "measurement" and r["kind"] == "target"]
    assert hits == [(2, False), (1, True)], hits
    for t in report.targets:
        assert t.error_mm is not None and t.error_mm <= CLOSED_TOLERANCE_MM, report.table()


def test_without_reentry_it_faults_as_before(tmp_path: Path) -> None:
    report, records, _ = _run(tmp_path, reenter=False)
    assert report.state == "fault" and "no finish from the tip either" in (report.fault_reason or "")
    assert not _entries(records)


def test_each_reentry_counts_against_max_reentries(tmp_path: Path) -> None:
    """3 deg off at the first alignment, 1.7 at the second: the first entry is withdrawn before P2
    (its target out of reach), the second reaches P2 and has no way on to P1. One re-entry allowed:
    it faults there; two: it enters a third time, for P1."""
    offs = (-3.0, OFF_DEG)
    one, records, _ = _run(tmp_path / "1", offs_deg=offs)
    assert one.state == "fault" and "no finish from the tip either" in (one.fault_reason or ""), one.table()
    assert len(_entries(records)) == 1 and one.reentries == 1
    two, records, _ = _run(tmp_path / "2", offs_deg=offs, max_reentries=2)
    assert two.state == "done" and two.complete and two.reentries == 2, two.table()
    assert len(_entries(records)) == 2 and _note(records)["reached"] == []


def _when_note(r: Any) -> bool:
    return r.type == "note" and r.get("text") == REENTRY_NOTE


#: the kinds of point of a re-entry for the rest at which the controller dies (as in
#: test_procedure_reentry.POINTS, the decision now at the target's measurement)
POINTS: dict[str, tuple[str, Callable[..., bool], str]] = {
    # decided at P2's measurement, the needle at rest at P2: the step's rest is continued (nothing
    # left of it), and measuring then withdraws for the re-entry the journal holds
    "decided": ("journal", _when_note, "aligned_for_next"),
    "into-withdrawing": ("journal", lambda r: r.type == "transition" and r["trigger"] == "reenter",
                         "stopping"),
    "withdrawing": ("clock", lambda records: (
        any(r.type == "transition" and r["trigger"] == "reenter" for r in records)
        and records[-1].type == "commanded" and records[-1]["axis"] == "insertion"), "withdrawing"),
    "done": ("journal", lambda r: r.type == "transition" and r["to"] == "done", "targeted"),
    "replanned": ("journal", lambda r: r.type == "transition" and r["trigger"] == "replan", "targeted"),
    "new-plan": ("journal", lambda r: r.type == "plan" and r["plan"].get("earlier_damage_mm", 0) > 0,
                 "planned"),
}


@pytest.mark.parametrize("point", list(POINTS))
def test_a_crash_in_a_reentry_for_the_rest_restarts_and_completes_it(point: str, tmp_path: Path) -> None:
    kind, when, resume_in = POINTS[point]
    report, records = crash_and_restart(tmp_path, reentry_config(), (OFF_DEG,), kind, when, resume_in,
                                        prepare=_no_way_on_from_the_tip)
    _assert_complete(report, records)
