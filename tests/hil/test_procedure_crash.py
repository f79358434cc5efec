"""A controller that dies in the middle of a closed-loop insertion (mid-course split), at
several points, on the emulator over a pty with a stepped clock: the drives finish the move
they were given; the restart (the daemon's recover_start + Procedure.restore) resumes at rest
with the interrupted step next, sends nothing on its own, and the operator's ``insert``
finishes that step with the journaled absolute targets; the procedure then completes with
every target within the closed-loop tolerance on the true tip."""
from __future__ import annotations

import re
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable

import pytest

from needlerig.clock import FakeClock
from needlerig.procedure.journal import FINISH_NOTE, INSERT_NOTE, Journal, read_journal
from needlerig.procedure.procedure import Procedure
from needlerig.procedure.recovery.resume import interrupted_step, recover
from needlerig.procedure.recovery.startup import decide_start
from needlerig.procedure.rig import Rig
from needlerig.procedure.states import State
from needlerig.protocol.bus import TmclBus
from needlerig.sim_firmware import SimRig
from tests.hil.test_procedure_walk import CLOSED_TOLERANCE_MM, TARGET_SETS, sim_config
from tests.support.crashing import Crash, CrashingClock, CrashingJournal

pytestmark = pytest.mark.hil


def _records_of(path: Path) -> list:
    return list(read_journal(path).records)


def _second_look_pending(records: list) -> bool:
    """The last finish note ends with a second look and every step of its moves was executed."""
    finishes = [r for r in records if r.type == "note" and r.get("text") == FINISH_NOTE]
    if not finishes or not finishes[-1]["segments"] or finishes[-1]["segments"][-1]["kind"] != "measure":
        return False
    steps = sum(1 for sg in finishes[-1]["segments"] if sg["step"] is not None)
    done = [r for r in records
            if r.seq > finishes[-1].seq and r.type == "note" and r.get("text") == "executed"]
    return len(done) == steps


#: the note text that ``in_step`` waits for to find the second look's finish (see _crash_points)
SECOND_FINISH = "second finish"


def _in_first_step(records: list, op: str) -> list | None:
    """The records after the first ``op`` step of the last plan started (None: not yet)."""
    last_plan = max((r.seq for r in records if r.type == "plan"), default=0)
    started = next((r for r in records if r.seq > last_plan and r.type == "step" and r["op"] == op
                    and r["status"] == "started"), None)
    return None if started is None else [r for r in records if r.seq > started.seq]


def _crash_points(path: Path, sim: SimRig) -> dict[str, tuple[str, Callable[..., bool]]]:
    """name -> ("clock" | "journal", predicate)."""

    def in_step(records: list, index_of_insert: int, after_text: str | None, executed: int = 0) -> bool:
        """While the insertion axis moves in the n-th insertion step (after its ``after_text``
        note and ``executed`` steps since)."""
        starts = [r for r in records if r.type == "note" and r.get("text") == INSERT_NOTE]
        if len(starts) <= index_of_insert:
            return False
        start = starts[index_of_insert].seq
        rest = [r for r in records if r.seq > start]
        if after_text is not None:
            marks = [r for r in rest if r.type == "note" and (
                r.get("text") == FINISH_NOTE and r.get("second_look") if after_text == SECOND_FINISH
                else r.get("text") == after_text)]
            if not marks:
                return False
            rest = [r for r in rest if r.seq > marks[0].seq]
        done = [r for r in rest if r.type == "note" and r.get("text") == "executed"]
        if len(done) < executed:
            return False
        if executed:
            rest = [r for r in rest if r.seq > done[executed - 1].seq]
        return any(r.type == "commanded" and r["axis"] == "insertion" for r in rest) and \
            not any(r.type == "confirmed" and r["axis"] == "insertion" for r in rest)

    def moving_in(records: list, op: str) -> bool:
        """While the insertion axis moves in the first ``op`` step of the last plan."""
        rest = _in_first_step(records, op)
        return rest is not None and any(r.type == "commanded" and r["axis"] == "insertion" for r in rest) \
            and not any(r.type == "confirmed" and r["axis"] == "insertion" for r in rest)

    def swinging_before_retract(records: list) -> bool:
        """While the rotation axis moves on the second (or a later) swing in the first retract step."""
        rest = _in_first_step(records, "retract")
        if rest is None:
            return False
        swings = [r for r in rest if r.type == "commanded" and r["axis"] == "rotation"]
        return (len(swings) >= 2 and not any(r.type == "commanded" and r["axis"] == "insertion" for r in rest)
                and not any(r.type == "confirmed" and r["axis"] == "rotation" and r.seq > swings[-1].seq
                            for r in rest))

    return {
        # while the first part of the first (split) insertion moves
        "first-part": ("clock", lambda: (in_step(_records_of(path), 0, None)
                                         and sim.truth().needle.depth_mm > 10.0)),
        # while a finishing move after the mid-course measurement runs
        "finish": ("clock", lambda: in_step(_records_of(path), 0, FINISH_NOTE)),
        # while the last finishing move of a finish with a flip runs (the earlier ones journaled as
        # executed: the first finish's move to its second look, then the second look's insert and flip)
        "finish-late": ("clock", lambda: in_step(_records_of(path), 0, FINISH_NOTE, executed=2)),
        # right after a second look's measurement was journaled (the first finish's moves
        # executed, the second finish not yet chosen)
        "second-look": ("journal", lambda r: (r.type == "measurement" and r["kind"] == "midcourse"
                                              and _second_look_pending(_records_of(path)))),
        # while the second look's finishing move runs
        "second-finish": ("clock", lambda: in_step(_records_of(path), 0, SECOND_FINISH)),
        # right after the target's measurement was journaled (state measuring, step done)
        "measuring": ("journal", lambda r: r.type == "measurement" and r["kind"] == "target"),
        # while the second target's insertion moves (it goes on from a turning point: measured
        # before it moves, then finished)
        "second-target": ("clock", lambda: in_step(_records_of(path), 1, None)),
        # right after the segments of an insertion measured before it moves (first part 0: it
        # goes on from a reached target) were journaled
        "measure-first": ("journal", lambda r: (r.type == "note" and r.get("text") == INSERT_NOTE
                                                and r.get("split")
                                                and r["first_depth_mm"] == r["start_depth_mm"])),
        # while the retraction to the turning point moves (the hub turned and settled before it)
        "retract": ("clock", lambda: moving_in(_records_of(path), "retract")),
        # while the hub's settling swings run before the retraction (the insertion axis not yet
        # commanded in the retract step)
        "retract-swing": ("clock", lambda: swinging_before_retract(_records_of(path))),
        # right after the rotation step was journaled as started, before its move was commanded
        "rotate": ("journal", lambda r: (r.type == "step" and r["op"] == "rotate"
                                         and r["status"] == "started")),
        # right after the retraction's move was journaled as executed (its step not yet done)
        "retract-executed": ("journal", lambda r: (r.type == "note" and r.get("text") == "executed"
                                                   and r["step"]["op"] == "retract")),
        # right after the retraction's completion entered rotating (no rotation step record yet)
        "into-rotating": ("journal", lambda r: r.type == "transition" and r["to"] == "rotating"),
    }


#: per crash point: the state the restart resumes in, the operator trigger that continues the
#: interrupted step, and what the restored procedure has left to do of it (None: a fresh step)
EXPECT = {
    "first-part": ("aligned_for_next", "insert",
                   r"^to depth [\d.]+ mm \(the first part\), then the mid-course measurement "
                   r"and finish towards P\d$"),
    # the mid-course finish (insert, flip, insert) stops for its second look before its flip
    "finish": ("aligned_for_next", "insert", r"^1 of 1 finishing moves$"),
    "finish-late": ("aligned_for_next", "insert", r"^1 of 3 finishing moves$"),
    "second-look": ("aligned_for_next", "insert", r"^the second look and its finish towards P\d$"),
    "second-finish": ("aligned_for_next", "insert", r"^3 of 3 finishing moves$"),
    "measuring": ("aligned_for_next", "insert", r"^its moves were complete: measure at the target$"),
    # the second insertion is short (a new branch of ~21 mm from a turning point): measured before
    # it moves, then finished (with a second look)
    "second-target": ("aligned_for_next", "insert", r"^\d of \d finishing moves$"),
    "measure-first": ("aligned_for_next", "insert",
                      r"^the mid-course measurement and finish towards P\d$"),
    "retract": ("at_target", "retract", r"^to depth [\d.]+ mm$"),
    "retract-swing": ("at_target", "retract", None),
    "rotate": ("at_target", "rotate", None),
    "retract-executed": ("at_target", "retract", r"^its move was complete$"),
    "into-rotating": ("at_target", "rotate", None),
}


#: the targets of a crash point when not the paper's Example 1 (TARGET_SETS[2]): the crash sweep's,
#: whose last insertion goes on from the second target's tip and is measured before it moves
TARGETS = {"measure-first": ((70.0, 40.0), (85.0, 55.0), (100.0, 45.0)),
           "second-look": ((70.0, 40.0), (85.0, 55.0), (100.0, 45.0)),
           "second-finish": ((70.0, 40.0), (85.0, 55.0), (100.0, 45.0))}


def _calibrate_plan_align(proc: Procedure, targets: Any) -> None:
    for name in ("connect", "setup", "calibrate"):
        proc.trigger(name)
    proc.set_targets(targets)
    proc.trigger("plan")
    proc.trigger("align")


def _run_to_the_crash(proc: Procedure, targets: Any, armed: dict[str, bool]) -> None:
    """Calibrate, plan and align, then arm the crash and fire the offered triggers until it comes."""
    _calibrate_plan_align(proc, targets)
    armed["on"] = True
    with pytest.raises(Crash):
        while True:
            proc.trigger(proc.next_trigger())


def at_the_turning_point(config: Any) -> Any:
    """``config`` with the rotation after a retraction made at the turning point, after it."""
    return config.with_procedure(correction=replace(config.procedure.correction, rotate_before_retract=False))


#: the crash points of the rotation made at the turning point, after the retraction
#: (correction.rotate_before_retract off); with it on the rotation is made before the retraction
AT_TURNING_POINT = {"rotate", "into-rotating", "retract-executed"}


@pytest.mark.parametrize("point", list(EXPECT))
def test_crash_mid_insertion_then_restart_finishes_the_step(point: str, tmp_path: Path) -> None:
    config = sim_config(closed_loop=True)
    if point in AT_TURNING_POINT:
        config = at_the_turning_point(config)
    assert config.procedure.correction.enabled  # the insertions are split for a mid-course measurement
    path = tmp_path / "journal.jsonl"
    sim = SimRig.start(config.sim, transport="pty", clock=FakeClock())
    try:
        kind, when = _crash_points(path, sim)[point]
        journal: Any = Journal.open(path)
        clock: Any = sim.clock
        armed = {"on": False}
        if kind == "clock":
            clock = CrashingClock(sim.clock, lambda: armed["on"] and when())
        else:
            journal = CrashingJournal(journal, lambda r: armed["on"] and when(r))
        proc = Procedure(config.with_port(sim.url), clock=clock, sim=sim, journal=journal)
        _run_to_the_crash(proc, TARGETS.get(point, TARGET_SETS[2]), armed)
        # the controller is gone; the drives finish the move they were given
        proc._bus.close()
        (journal._j if isinstance(journal, CrashingJournal) else journal).close()
        sim.clock.advance(30.0)
        assert all(a.position_reached for a in sim.truth().axes)
        before = path.read_bytes()
        old = read_journal(path)
        recovered = recover(old.records)
        resume_state, trigger, left = EXPECT[point]
        assert recovered.state in (State.inserting, State.measuring, State.retracting, State.rotating)
        k, op = interrupted_step(recovered)
        assert recovered.plan["steps"][k]["op"] == op == trigger

        # --- the restart, as the daemon does it (build_service)
        journal = Journal.open(path)
        journal.session_start("sha256:test")
        bus = TmclBus(sim.url, clock=sim.clock)
        d = decide_start(recovered, Rig(bus, config.axes, journal=journal), clock=sim.clock,
                          journal=journal)
        assert d.resume_step == k and d.positions_trusted and not d.position_lost, d.reason
        assert d.state == resume_state
        restarted = Procedure(config.with_port(sim.url), bus=bus, clock=sim.clock, sim=sim, journal=journal,
                              initial=State(d.state))
        restarted.restore(recovered, journal.existing.records)
        if left is None:
            assert restarted._resume is None
        else:
            assert (restarted._resume is not None
                    and re.search(left, restarted._resume.what)), restarted._resume.what
        truth = sim.truth()
        st = restarted.status()
        ins, rot = truth.axes
        assert st["depth_mm"] == pytest.approx(ins.counter_usteps
                                               * config.axes.insertion.axis_units().units_per_ustep, abs=1e-9)
        assert st["bevel_deg"] == pytest.approx(rot.counter_usteps * 0.00703125, abs=1e-9)
        assert st["depth_mm"] == pytest.approx(truth.needle.depth_mm, abs=1e-6)
        assert st["next_trigger"] == trigger and set(restarted.triggers()) == {trigger, "jog", "abort"}
        assert st["next_steps"] == recovered.plan["steps"][k:]  # the next steps are the journal's
        assert st["target"] == next(s["target"] for s in st["next_steps"] if s.get("target"))
        # the restart journaled the session and the drives' positions, and sent no move
        assert {r.type for r in read_journal(path).records[len(old.records):]} <= {"session", "confirmed"}
        assert sim.truth().needle.depth_mm == truth.needle.depth_mm  # nothing moved on its own

        # --- the operator's trigger finishes the step, then the rest of the procedure
        restarted.trigger(trigger)
        assert restarted.state is (State.at_target if trigger == "insert" else State.aligned_for_next), \
            restarted.machine.fault_reason
        new = read_journal(path).records[len(old.records):]
        steps = [r for r in new if r.type == "step"]
        assert (steps[0]["index"], steps[0]["status"]) == (k, "started")
        assert not any(r.type == "note" and r.get("text") == INSERT_NOTE for r in new)  # no fresh step
        sent = [r for r in new if r.type == "commanded"]
        if point == "measuring":
            assert not sent  # the moves were complete: the insert only measured
        elif point == "retract-executed":  # the retraction is not moved again: the rotation follows
            # (its settling swings about the new angle, issue 21, then the new angle itself)
            assert {r["axis"] for r in sent} == {"rotation"}
            assert abs(sent[-1]["target_units"] - st["bevel_deg"]) == pytest.approx(180.0)
        elif point in ("measure-first", "second-look"):  # nothing moved: it measures first, then finishes
            first_move = next(i for i, r in enumerate(new) if r.type == "commanded")
            assert any(r.type == "measurement" and r["kind"] == "midcourse" for r in new[:first_move])
            assert any(r.type == "note" and r.get("text") == FINISH_NOTE for r in new[:first_move])
        elif point == "retract-swing":  # a fresh retract step: the swings again, then the retraction
            first = next(i for i, r in enumerate(sent) if r["axis"] == "insertion")
            assert first >= 2 and {r["axis"] for r in sent[:first]} == {"rotation"}
            # (the hub was left part way through a swing: they end on a bevel's angle)
            bevels = [config.axes.rotation.bevel_deg(b) for b in ("left", "right")]
            assert min(abs(sent[first - 1]["target_units"] - b) for b in bevels) < 0.01
            length = recovered.plan["steps"][k]["length_mm"]
            assert sent[first]["target_units"] == pytest.approx(st["depth_mm"] - length, abs=1e-3)
        elif point in ("rotate", "into-rotating"):  # a fresh rotation by 180 deg
            turn = sent
            assert turn and {r["axis"] for r in turn} == {"rotation"}
            # the settling swings go on past the new angle first, then end on it
            assert abs(turn[0]["target_units"] - st["bevel_deg"]) >= 180.0
            assert abs(turn[-1]["target_units"] - st["bevel_deg"]) == pytest.approx(180.0)
        else:  # the interrupted move again, with the same absolute target (never a relative one)
            first = next(r for r in sent if r["axis"] == "insertion")
            assert first["target_usteps"] == recovered.axes["insertion"].commanded_usteps
            assert all(r["target_usteps"] == recovered.axes["rotation"].commanded_usteps
                       for r in sent[: sent.index(first)])
        report, after = run_out(restarted, bus, path)
    finally:
        sim.stop()
    assert after.startswith(before)  # nothing lost: the old journal is a prefix of the new one
    assert report.state == "done" and report.complete, report.table()
    for t in report.targets:
        assert t.error_mm is not None and t.error_mm <= CLOSED_TOLERANCE_MM, report.table()
    records = read_journal(path).records
    executed = [r for r in records if r.type == "note" and r.get("text") == "executed"]
    inserts = [r["step"] for r in executed if r["step"]["op"] == "insert"]
    # every executed step has its real length: what went in came out (the withdraw ends at the port)
    moved = [(r["step"]["op"], r["step"]["length_mm"]) for r in executed if r["step"]["op"] != "rotate"]
    assert sum(n if op == "insert" else -n for op, n in moved) == pytest.approx(0.0, abs=1e-3), moved
    n = len(TARGETS.get(point, TARGET_SETS[2]))
    assert {s["target"] for s in inserts if s["target"]} == set(range(1, n + 1))  # each finish ends there
    assert (sum(1 for r in records if r.type == "measurement" and r["kind"] == "target")
            == n + (point == "measuring"))


def run_out(proc: Procedure, bus: Any, path: Path) -> tuple[Any, bytes]:
    """The rest of the procedure after a restart, then the controller closed: (its report, the
    journal's bytes then)."""
    report = proc.run_all()
    proc.close()
    bus.close()
    return report, path.read_bytes()


def _restart(config: Any, sim: SimRig, path: Path, clock: Any = None) -> tuple[Procedure, Any, Any, Any]:
    """What the daemon does at start (build_service): (procedure, bus, decision, recovered)."""
    records = read_journal(path).records
    recovered = recover(records)
    with Journal.open(path) as journal:
        journal.session_start("sha256:test")
        bus = TmclBus(sim.url, clock=sim.clock)
        d = decide_start(recovered, Rig(bus, config.axes, journal=journal), clock=sim.clock, journal=journal)
    proc = Procedure(config.with_port(sim.url).with_journal(str(path)), bus=bus, clock=clock or sim.clock,
                     sim=sim, initial=State(d.state))  # it opens (and owns) the journal, as the daemon's does
    proc.restore(recovered, records)
    return proc, bus, d, recovered


def _die(proc: Procedure, bus: Any, sim: SimRig) -> None:
    """The controller process is gone (bus and journal closed); the drives finish their moves."""
    bus.close()
    proc.journal.close()
    sim.clock.advance(30.0)
    assert all(a.position_reached for a in sim.truth().axes)


def _aligned(config: Any, sim: SimRig, path: Path, targets: Any, crash_when: Callable[[], bool]) -> Procedure:
    """A procedure on ``sim`` taken to ``aligned`` on ``targets``, whose clock raises Crash once
    ``crash_when()`` holds (armed only from here on)."""
    armed = {"on": False}
    proc = Procedure(config.with_port(sim.url), sim=sim, journal=Journal.open(path),
                     clock=CrashingClock(sim.clock, lambda: armed["on"] and crash_when()))
    _calibrate_plan_align(proc, targets)
    armed["on"] = True
    return proc


def _assert_finished(report: Any) -> None:
    assert report.state == "done" and report.complete, report.table()
    for t in report.targets:
        assert t.error_mm is not None and t.error_mm <= CLOSED_TOLERANCE_MM, report.table()


def test_a_second_crash_while_the_step_is_continued_is_continued_too(tmp_path: Path) -> None:
    config = sim_config(closed_loop=True)
    path = tmp_path / "journal.jsonl"
    sim = SimRig.start(config.sim, transport="pty", clock=FakeClock())
    try:
        points = _crash_points(path, sim)
        proc = _aligned(config, sim, path, TARGET_SETS[2], points["first-part"][1])
        with pytest.raises(Crash):
            proc.trigger("insert")
        _die(proc, proc._bus, sim)
        # first restart: the operator's insert continues the step ... and the controller dies again
        # while the finish after the mid-course measurement moves
        proc, bus, d, _ = _restart(config, sim, path, CrashingClock(sim.clock, points["finish"][1]))
        assert (d.state, d.resume_step) == ("aligned_for_next", 0)
        assert proc._resume is not None and "(the first part)" in proc._resume.what
        with pytest.raises(Crash):
            proc.trigger("insert")
        _die(proc, bus, sim)
        before = path.read_bytes()
        proc, bus, d, recovered = _restart(config, sim, path)
        assert (d.state, d.resume_step, recovered.step_in_progress) == ("aligned_for_next", 0, 0)
        assert proc._resume is not None and re.search(r"^\d of \d finishing moves$", proc._resume.what)
        assert not any(r.type == "commanded" for r in read_journal(path).records
                       if r.seq > recovered.last_seq)
        proc.trigger("insert")
        assert proc.state is State.at_target, proc.machine.fault_reason
        report = proc.run_all()
        proc.close()
        bus.close()
        assert path.read_bytes().startswith(before)
    finally:
        sim.stop()
    _assert_finished(report)
    records = read_journal(path).records
    finishes = [r for r in records if r.type == "note" and r.get("text") == FINISH_NOTE and r["target"] == 2]
    # the finish chosen before the second crash was carried out, not re-chosen (its second look's
    # finish, if it stopped for one, comes after it)
    firsts = [r for r in finishes if not r.get("second_look")]
    assert len(firsts) == 1 and len(finishes) - len(firsts) <= 1, finishes
    assert sum(1 for r in records if r.type == "note" and r.get("text") == INSERT_NOTE) == 2  # P2, then P1


@pytest.mark.parametrize("targets", ["retract-rotate", "rotate-at-tip"])
def test_a_rotation_that_completes_while_the_controller_is_down_counts_as_executed(
        targets: str, tmp_path: Path) -> None:
    """The controller dies while a plan's rotation moves (after a retraction, or at the tip between
    two targets); the 180 deg move ends unwatched, the restart fires its completion, and the
    rotation is an executed step: the later fits and finishes use the bevel the needle has (before,
    the model kept the old bevel and the next target was missed by millimetres). The rotation is
    made at the turning point (rotate_before_retract off: with it, "retract-swing" above)."""
    config = at_the_turning_point(sim_config(closed_loop=True))
    path = tmp_path / "journal.jsonl"
    sim = SimRig.start(config.sim, transport="pty", clock=FakeClock())
    chosen = TARGET_SETS[2] if targets == "retract-rotate" else TARGETS["measure-first"]

    def rotating() -> bool:
        records = _records_of(path)
        last = max((r.seq for r in records if r.type == "transition"), default=0)
        into = next((r for r in records if r.seq == last), None)
        rest = [r for r in records if r.seq > last]
        return (into is not None and into["to"] == "rotating"
                and any(r.type == "commanded" and r["axis"] == "rotation" for r in rest)
                and not any(r.type == "confirmed" and r["axis"] == "rotation" for r in rest))

    try:
        proc = _aligned(config, sim, path, chosen, rotating)
        with pytest.raises(Crash):
            while True:
                proc.trigger(proc.next_trigger())
        _die(proc, proc._bus, sim)
        before = path.read_bytes()
        proc, bus, d, recovered = _restart(config, sim, path)
        assert recovered.state is State.rotating and d.complete_move, d.reason
        executed_before = len(proc.executed)
        proc.complete_move()
        assert len(proc.executed) == executed_before + 1 and proc.executed[-1].op == "rotate"
        report = proc.run_all()
        proc.close()
        bus.close()
        assert path.read_bytes().startswith(before)
    finally:
        sim.stop()
    _assert_finished(report)


def _mid_swing(records: list) -> bool:
    """While the rotation axis moves on the second (or a later) settling swing of the last plan's
    first rotation step (issue 21's dither)."""
    rest = _in_first_step(records, "rotate")
    if rest is None:
        return False
    sent = [r for r in rest if r.type == "commanded" and r["axis"] == "rotation"]
    done = [r for r in rest if r.type == "confirmed" and r["axis"] == "rotation"]
    return len(sent) >= 2 and len(done) < len(sent)


def test_a_kill_mid_swing_leaves_the_hub_off_and_the_next_insertion_settles_it_first(tmp_path: Path) -> None:
    """Issue 21: a rotation in the gel is a series of settling swings; a controller killed during one
    of them leaves the hub where its drive finished that swing, and the restart counts the rotation
    as done (its step had started and the rotation axis moved: the journal cannot tell which swing
    was last). The next insertion finds the hub off its bevel's angle and settles it there first.
    The rotation is made at the turning point (rotate_before_retract off)."""
    config = at_the_turning_point(sim_config(closed_loop=True))
    path = tmp_path / "journal.jsonl"
    sim = SimRig.start(config.sim, transport="pty", clock=FakeClock())
    try:
        armed = {"on": False}
        clock = CrashingClock(sim.clock, lambda: armed["on"] and _mid_swing(_records_of(path)))
        journal = Journal.open(path)
        proc = Procedure(config.with_port(sim.url), clock=clock, sim=sim, journal=journal)
        _run_to_the_crash(proc, TARGET_SETS[2], armed)
        assert (proc.ctx.correction.lag_deg_per_mm or 0.0) > 0  # the gel's torsion was measured
        proc._bus.close()
        journal.close()
        sim.clock.advance(30.0)  # the drive finishes the swing it was given
        hub = sim.truth().needle.bevel_deg
        recovered = recover(read_journal(path).records)
        assert recovered.state is State.rotating

        journal = Journal.open(path)
        journal.session_start("sha256:test")
        bus = TmclBus(sim.url, clock=sim.clock)
        d = decide_start(recovered, Rig(bus, config.axes, journal=journal), clock=sim.clock, journal=journal)
        assert d.positions_trusted and not d.position_lost, d.reason
        restarted = Procedure(config.with_port(sim.url), bus=bus, clock=sim.clock, sim=sim, journal=journal,
                              initial=State(d.state))
        restarted.restore(recovered, journal.existing.records)
        if d.complete_move:
            restarted.complete_move()
        want = config.axes.rotation.bevel_deg(restarted.ctx.current_bevel())
        assert abs(hub - want) > 1.0  # left part way through the swings
        start = len(read_journal(path).records)
        report = restarted.run_all()
        restarted.close()
        bus.close()
    finally:
        sim.stop()
    assert report.state == "done" and report.complete, report.table()
    new = read_journal(path).records[start:]
    first_insert = next(i for i, r in enumerate(new) if r.type == "commanded" and r["axis"] == "insertion")
    settle = [r for r in new[:first_insert] if r.type == "commanded" and r["axis"] == "rotation"]
    assert len(settle) >= 2 and settle[-1]["target_units"] == pytest.approx(want, abs=0.01)
    for t in report.targets:
        assert t.error_mm is not None and t.error_mm <= CLOSED_TOLERANCE_MM, report.table()
