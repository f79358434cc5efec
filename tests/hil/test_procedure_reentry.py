"""Issue 21: a needle that entered off its plan (placed at another angle than set) leaves its first
target inside its arc's circle, where no flip turns: no finish from its track reaches it. The
closed loop withdraws it, plans the targets again and the operator aligns once more
(``correction.reenter``); the withdrawn insertion's damage counts. A controller killed at every kind
of point of the re-entry restarts and completes it. The serial code path against the emulator on
a pty, with a stepped clock; the operator's hands place the needle 3 deg off at the plan's
alignment (the emulator's truth, which the controller learns only from the frames)."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import pytest

from needlerig.clock import FakeClock
from needlerig.procedure.journal import REENTRY_NOTE, Journal, read_journal
from needlerig.procedure.procedure import Procedure
from needlerig.sim_firmware import SimRig
from tests.hil.test_procedure_crash import _die, _restart, run_out
from tests.hil.test_procedure_walk import CLOSED_TOLERANCE_MM, TARGET_SETS, sim_config
from tests.support.crashing import Crash, CrashingClock, CrashingJournal

pytestmark = pytest.mark.hil

#: the angle (deg) the operator's hands are off at the plan's (first) alignment: the second call of
#: the emulator's place (the first is the calibration insertion's)
OFF_DEG = -3.0


def off_at_alignments(sim: SimRig, offs_deg: tuple[float, ...]) -> None:
    """The hands ``offs_deg[i]`` off at the plan's alignment i (the emulator's place call i + 2:
    the first is the calibration insertion's), on the plan's angle after the last."""
    calls: list[tuple[float, float]] = []
    place = sim.place

    def placed(x_mm: float, angle_deg: float) -> Any:
        calls.append((x_mm, angle_deg))
        i = len(calls) - 2
        return place(x_mm, angle_deg + (offs_deg[i] if 0 <= i < len(offs_deg) else 0.0))

    sim.place = placed  # type: ignore[method-assign]


def _to_aligned(proc: Procedure) -> None:
    for name in ("connect", "setup", "calibrate"):
        proc.trigger(name)
    proc.set_targets(TARGET_SETS[2])
    proc.trigger("plan")
    proc.trigger("align")


def _entries(records: list) -> list[float]:
    """The damage (mm) of each insertion the journal says was withdrawn for a re-entry."""
    return [float(r["damage_mm"]) for r in records if r.type == "note" and r.get("text") == REENTRY_NOTE]


def _assert_complete(report: Any, records: list) -> None:
    assert report.state == "done" and report.complete, report.table()
    for t in report.targets:
        assert t.error_mm is not None and t.error_mm <= CLOSED_TOLERANCE_MM, report.table()
    withdrawn = _entries(records)
    assert withdrawn and withdrawn[-1] > 20.0  # the first insertion went in part way before the look
    assert report.reentries == 1 and "re-entries 1" in report.table()
    # the damage counts the withdrawn insertion and every insertion since the last plan
    last_plan = max(r.seq for r in records if r.type == "plan" and not r["plan"]["executed_steps"]
                    and r["plan"]["earlier_damage_mm"] > 0)
    since = sum(r["step"]["length_mm"] for r in records if r.seq > last_plan and r.type == "note"
                and r.get("text") == "executed" and r["step"]["op"] == "insert")
    assert report.tissue_damage_mm == pytest.approx(withdrawn[-1] + since, abs=1e-6)


def reentry_config(**correction: Any) -> Any:
    """The closed loop on the emulator, ``correction`` overriding its settings."""
    config = sim_config(closed_loop=True)
    return config.with_procedure(correction=replace(config.procedure.correction, **correction))


def run_off(tmp_path: Path, offs_deg: tuple[float, ...], prepare: Callable[[Procedure], None] | None = None,
            **correction: Any) -> tuple[Any, list, list[str]]:
    """The procedure with the hands ``offs_deg`` off at the plan's alignments (``off_at_alignments``),
    ``prepare`` run on the controller before it starts: (report, journal records, what it said)."""
    config = reentry_config(**correction)
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "journal.jsonl"
    said: list[str] = []
    sim = SimRig.start(config.sim, transport="pty", clock=FakeClock())
    try:
        off_at_alignments(sim, offs_deg)
        proc = Procedure(config.with_port(sim.url), clock=sim.clock, sim=sim, journal=Journal.open(path),
                         on_progress=said.append)
        if prepare is not None:
            prepare(proc)
        _to_aligned(proc)
        report = proc.run_all()
        proc.close()
    finally:
        sim.stop()
    return report, list(read_journal(path).records), said


def _run(tmp_path: Path, off_deg: float, alignments: int = 1,
         **correction: Any) -> tuple[Any, list, list[str]]:
    """The hands ``off_deg`` off at the first ``alignments`` alignments (``run_off``)."""
    return run_off(tmp_path, (off_deg,) * alignments, **correction)


def test_a_needle_aligned_off_its_angle_is_withdrawn_and_enters_again(tmp_path: Path) -> None:
    report, records, _ = _run(tmp_path, OFF_DEG)
    _assert_complete(report, records)
    moves = [(r["trigger"], r["from"], r["to"]) for r in records if r.type == "transition"]
    assert ("reenter", "measuring", "withdrawing") in moves and ("replan", "done", "planned") in moves
    assert sum(1 for m in moves if m[2] == "aligned") == 2  # the operator aligned twice
    i = moves.index(("reenter", "measuring", "withdrawing"))
    assert moves[i + 1] == ("reached", "withdrawing", "done")
    # the withdrawal ended at the port: what went in came out before the second alignment
    note = next(r for r in records if r.type == "note" and r.get("text") == REENTRY_NOTE)
    assert "cannot be reached" in note["reason"]
    # the body fitted at the look found the angle the hands really set (the aim, OFF_DEG off)
    aim = next(r for r in records if r.type == "plan")["plan"]["aim_angle_deg"]
    assert note["angle_deg"] == pytest.approx(aim + OFF_DEG, abs=0.5)
    assert not any(r.type == "measurement" and r["kind"] == "target" and r.seq < note.seq for r in records)


def test_the_new_entry_is_planned_on_the_radius_the_withdrawn_track_showed(tmp_path: Path) -> None:
    _, records, _ = _run(tmp_path, OFF_DEG)
    note = next(r for r in records if r.type == "note" and r.get("text") == REENTRY_NOTE)
    plans = [r["plan"] for r in records if r.type == "plan" and r.seq > note.seq]
    assert plans and plans[0]["radius_mm"] == pytest.approx(note["radius_mm"])
    assert plans[0]["reentries"] == 1 and plans[0]["earlier_damage_mm"] == pytest.approx(note["damage_mm"])


def test_a_needle_off_again_at_its_new_entry_faults_after_max_reentries(tmp_path: Path) -> None:
    """The hands off again at the second alignment: one re-entry (max_reentries 1), then the miss is
    taken (within the tolerance) or the target faults, not a loop of entries (a cause the new entry
    meets again, as the gel's curvature along the same way, would repeat it without end)."""
    report, records, _ = _run(tmp_path, OFF_DEG, alignments=2)
    assert len(_entries(records)) == 1
    assert sum(1 for r in records if r.type == "transition" and r["to"] == "aligned") == 2
    if report.state == "fault":
        assert "cannot be reached" in (report.fault_reason or ""), report.fault_reason
    else:  # gone on at the second entry (planned on the radius the first one showed)
        assert report.complete and all(t.error_mm < 1.0 for t in report.targets), report.table()


def test_without_reentry_the_same_needle_faults(tmp_path: Path) -> None:
    report, _, _ = _run(tmp_path, OFF_DEG, reenter=False)
    assert report.state == "fault" and "cannot be reached" in (report.fault_reason or ""), report.table()


@pytest.mark.parametrize("limit_mm", [0.5, 5.0])
def test_a_first_target_the_finish_would_miss_by_more_than_the_limit_is_entered_again(
        tmp_path: Path, limit_mm: float) -> None:
    """2 deg off: the best finish from the track would miss the first target by about 0.6 mm, within
    the tolerance (1 mm) but beyond ``reenter_miss_mm`` (0.5): entered again; with a limit of 5 mm
    it goes on and arrives that far off."""
    report, records, _ = _run(tmp_path, -2.0, reenter_miss_mm=limit_mm)
    if limit_mm < 1.0:
        _assert_complete(report, records)
        note = next(r for r in records if r.type == "note" and r.get("text") == REENTRY_NOTE)
        assert "reenter_miss_mm" in note["reason"] and "misses it by" in note["reason"]
    else:
        assert not _entries(records) and report.complete, report.table()
        assert max(t.error_mm for t in report.targets) > 0.4, report.table()


def test_a_target_just_inside_the_arc_after_another_is_reached_by_going_on_from_the_tip(
        tmp_path: Path) -> None:
    """1.7 deg off: after P2, P1 (planned on the same arc) lies a little inside the needle's circle;
    no re-plan from the track reaches it (no flip turns inwards, no branch point behind the tip),
    and going on from the tip does, within the tolerance (Correction.go_on)."""
    report, records, said = _run(tmp_path, -1.7)
    assert report.state == "done" and report.complete, report.table()
    assert not _entries(records)
    assert any("going on from the tip to P1" in line for line in said), said
    for t in report.targets:
        assert t.error_mm is not None and t.error_mm <= CLOSED_TOLERANCE_MM, report.table()


def _note(text: str) -> Callable[[Any], bool]:
    return lambda r: r.type == "note" and r.get("text") == text


#: the kinds of point of a re-entry at which the controller dies: right after a journal record
#: ("journal", predicate of the record) or while the insertion axis moves ("clock", predicate of
#: the journal so far); the state the restart resumes in
POINTS: dict[str, tuple[str, Callable[..., bool], str]] = {
    # the re-entry decided at the mid-course look (still in inserting, the needle at rest in the gel)
    "decided": ("journal", _note(REENTRY_NOTE), "aligned_for_next"),
    # right after reenter entered withdrawing (the withdrawal not yet commanded): as for any
    # withdrawal that had not started, the restart stops and the operator withdraws
    "into-withdrawing": ("journal", lambda r: r.type == "transition" and r["trigger"] == "reenter",
                         "stopping"),
    # while the withdrawal moves
    "withdrawing": ("clock", lambda records: (
        bool(records) and any(r.type == "transition" and r["trigger"] == "reenter" for r in records)
        and records[-1].type == "commanded" and records[-1]["axis"] == "insertion"), "withdrawing"),
    # out at the port, right after done was entered (replan not yet fired)
    "done": ("journal", lambda r: (r.type == "transition" and r["to"] == "done"), "targeted"),
    # right after replan entered planned, before the new plan was journaled
    "replanned": ("journal", lambda r: r.type == "transition" and r["trigger"] == "replan", "targeted"),
    # right after the new plan was journaled
    "new-plan": ("journal", lambda r: r.type == "plan" and r["plan"].get("earlier_damage_mm", 0) > 0,
                 "planned"),
}


def crash_and_restart(tmp_path: Path, config: Any, offs_deg: tuple[float, ...], kind: str,
                      when: Callable[..., bool], resume_in: str,
                      prepare: Callable[[Procedure], None] | None = None) -> tuple[Any, list]:
    """The procedure killed at the point ``when`` picks (``kind`` "journal": right after that record;
    "clock": while the journal so far is such), restarted as the daemon does it, and run to the end;
    ``prepare`` run on both controllers (the same needle in the same gel). Checks that it resumed in
    ``resume_in`` and lost nothing of the journal. Returns (report, journal records)."""
    path = tmp_path / "journal.jsonl"
    sim = SimRig.start(config.sim, transport="pty", clock=FakeClock())
    try:
        off_at_alignments(sim, offs_deg)
        armed = {"on": False}
        journal: Any = Journal.open(path)
        clock: Any = sim.clock
        if kind == "clock":
            clock = CrashingClock(sim.clock, lambda: armed["on"] and when(list(read_journal(path).records)))
        else:
            journal = CrashingJournal(journal, lambda r: armed["on"] and when(r))
        proc = Procedure(config.with_port(sim.url), clock=clock, sim=sim, journal=journal)
        if prepare is not None:
            prepare(proc)
        _to_aligned(proc)
        armed["on"] = True
        with pytest.raises(Crash):
            proc.run_all()
        _die(proc, proc._bus, sim)  # the controller is gone; the drives finish the move they were given
        before = path.read_bytes()
        # the restart, as the daemon does it (build_service, then Restarted.complete_move)
        restarted, bus, d, _ = _restart(config, sim, path)
        if prepare is not None:
            prepare(restarted)
        assert d.positions_trusted and not d.position_lost, d.reason
        assert d.state == resume_in, d.reason
        if d.complete_move:
            restarted.complete_move()
        report, after = run_out(restarted, bus, path)
    finally:
        sim.stop()
    assert after.startswith(before)  # nothing lost: the old journal is a prefix of the new one
    return report, list(read_journal(path).records)


@pytest.mark.parametrize("point", list(POINTS))
def test_a_crash_in_a_reentry_restarts_and_completes_it(point: str, tmp_path: Path) -> None:
    kind, when, resume_in = POINTS[point]
    report, records = crash_and_restart(tmp_path, reentry_config(), (OFF_DEG,), kind, when, resume_in)
    _assert_complete(report, records)
