"""The process-level crash sweep (issue 13): kill -9 the daemon at every kind of point, restart it, check.

The emulator (``needlerig sim-firmware --pty --camera-http``) and the daemon run as their own
processes (:class:`tests.hil.test_daemon_process.Rigged`). The operator (this process) fires the
procedure's next triggers; a :class:`Killer` thread watches the daemon's journal file and the
emulator's ``GET /truth`` and kills the daemon (SIGKILL) at the point's :class:`Moment`:

* right after the n-th journal record of a kind (``commanded``, ``confirmed``, ``measurement``,
  ``plan``, ``step``, ``note`` "insert segments" / "mid-course finish" / "executed", ``transition``
  ...), optionally a seeded delay after it (a measurement under way);
* once the n-th move of a kind (calibration in/out, the split insertion's first part, the mid-course
  finish, the bevel rotation and the finish's flip, an insertion, a retraction, the withdrawal) has
  covered a seeded fraction of its way: the emulator's insertion/rotation counter against the
  journal's last confirmed position and the journaled commanded target;
* during the restart itself (right after the new daemon's ``session`` record, ...), or during the
  first move the restarted daemon makes (a second kill: ``Point.moments`` has two moments).

After each kill the daemon is restarted at once (as a supervisor would; the drives finish the move
they were given) and checked: the journal before the kill is an unchanged prefix of the journal
after the restart (bytes), nothing moves without a trigger (the emulator's counters and speeds for
``STILL_S`` after the daemon serves, and no ``commanded`` record), and the restarted daemon keeps
the plan (its targets, and its next steps are the journaled plan from the interrupted or next step
on, in a state that continues it: not ``stopping``/``fault``/``ready``). Then the offered triggers
are fired (``next_trigger``) until ``done``; each time the daemon is ``at_target`` the true tip
(``/truth``) is compared with that target. A point completes when the procedure ends ``done`` with
every target reached within ``TOLERANCE_MM``; it passes when it completes and every check held.

Kills are asynchronous: a kill "right after" a record lands before the daemon wrote the next one or
a record or two later (``KillInfo.lag`` lists what it wrote in between); a fraction is the one last
read from ``/truth`` before the kill. ``benchmarks/crash_sweep.py`` runs :data:`POINTS` and prints
the table; tests/hil/test_crash_sweep.py runs a few of them.
"""
from __future__ import annotations

import math
import os
import random
import shutil
import signal
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from needlerig.errors import ControlError
from needlerig.procedure.journal import (
    EXECUTED_NOTE,
    FINISH_NOTE,
    INSERT_NOTE,
    Record,
    parse_journal,
    tail,
)
from needlerig.procedure.recovery.resume import RecoveredState, recover
from needlerig.procedure.states import State
from tests.hil.test_daemon_process import Rigged, fire

#: the issue's three targets (tissue frame, mm); the default emulated rig (needlerig/data/sim.yaml,
#: examples/sim.yaml: true radius 60 mm) reaches them: P3, then P2 and P1 after the re-plans
SWEEP_TARGETS_MM: tuple[tuple[float, float], ...] = ((70.0, 40.0), (85.0, 55.0), (100.0, 45.0))
TOLERANCE_MM = 0.5
#: the emulator's time factor: long enough moves to hit 10 % of a 180 deg rotation (~80 ms real)
DEFAULT_FACTOR = 10.0
#: seeded moments of a move, as fractions of its way
EARLY = (0.10, 0.30)
LATE = (0.70, 0.95)
#: how long nothing may move after a restart (s), sampled every STILL_EVERY_S
STILL_S = 0.3
STILL_EVERY_S = 0.05
#: a commanded move shorter than this (usteps) is no move (e.g. the bevel re-commanded where it is)
MIN_MOVE_USTEPS = 50
ADDRESS = {"insertion": 1, "rotation": 2}
MAX_TRIGGERS = 40
#: states from which a restarted daemon no longer continues a plan it had
LOST_STATES = frozenset({"stopping", "fault", "disconnected", "idle", "ready", "calibrated", "targeted"})


# ---------------------------------------------------------------- the journal as the daemon writes it
class JournalTail:
    """The complete lines appended to a journal file since the last read, as Records."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self._buffer = b""
        self._line = 0

    def read_new(self) -> list[Record]:
        read = tail(self.path, self._offset, self._buffer)
        self._offset, self._buffer = read.offset, read.partial
        out = []
        for raw in read.lines:
            self._line += 1
            out.append(Record.from_line(raw, self._line))
        return out


@dataclass(frozen=True)
class Mark:
    """A journal record in context: the machine state it was written in, the kind of move it belongs
    to (``move``: for a ``commanded`` record the move it commands, for a ``confirmed`` record the last
    move commanded on that axis, else the last move commanded), where that axis started (usteps, the
    last confirmed position) and the session number (1 = the first daemon)."""

    record: Record
    state: str | None
    move: str | None
    start_usteps: int | None
    session: int

    @property
    def distance_usteps(self) -> int | None:
        if self.record.type != "commanded" or self.start_usteps is None:
            return None
        return abs(int(self.record["target_usteps"]) - self.start_usteps)


def move_kind(state: str | None, axis: str, target_units: float, split: bool, finishing: bool) -> str:
    """The kind of a move commanded in ``state`` (see :class:`Mark`)."""
    if state == "calibrating":
        if axis == "rotation":
            return "calibrate-rotate"
        return "calibrate-in" if target_units > 0 else "calibrate-out"
    if state == "inserting":
        if axis == "rotation":
            return "rotate-flip" if finishing else "rotate-bevel"
        if finishing:
            return "finish"
        return "insert-first-part" if split else "insert-next"
    if state == "retracting" and axis == "insertion":
        return "retract"
    if state == "withdrawing" and axis == "insertion":
        return "withdraw"
    if state == "rotating":
        return "rotate"
    return f"{state}-{axis}"


class Annotator:
    """Feeds records one by one and returns their :class:`Mark`."""

    def __init__(self) -> None:
        self.state: str | None = None
        self.split = False
        self.finishing = False
        self.confirmed: dict[str, int] = {}
        self.axis_move: dict[str, str] = {}
        self.last_move: str | None = None
        self.session = 0

    def feed(self, r: Record) -> Mark:
        start = None
        move = self.last_move
        if r.type == "session":
            self.session += 1
        elif r.type == "transition":
            if not (r.get("internal") and r["from"] == r["to"]):
                self.state = r["to"]
        elif r.type == "note" and r["text"] == INSERT_NOTE:
            self.split, self.finishing = bool(r.get("split")), False
        elif r.type == "note" and r["text"] == FINISH_NOTE:
            self.finishing = True
        elif r.type == "commanded":
            axis = r["axis"]
            start = self.confirmed.get(axis)
            move = move_kind(self.state, axis, float(r["target_units"]), self.split, self.finishing)
            self.axis_move[axis] = self.last_move = move
        elif r.type == "confirmed":
            self.confirmed[r["axis"]] = int(r["position_usteps"])
            move = self.axis_move.get(r["axis"])
        return Mark(r, self.state, move, start, self.session)


def marks_of(records: Iterable[Record]) -> list[Mark]:
    a = Annotator()
    return [a.feed(r) for r in records]


# ---------------------------------------------------------------- when to kill
@dataclass(frozen=True)
class Moment:
    """When to kill the daemon: at the ``nth`` record of type ``type`` whose fields (and the
    :class:`Mark`'s ``state``/``move``) equal ``where``, counted from the last (re)start on
    (``fresh``) or from the beginning; then at once, ``delay_s`` later, or - for a ``commanded``
    record (a move of at least MIN_MOVE_USTEPS) - once it has covered ``fraction`` of its way.
    ``phase`` "restart": armed before the daemon is restarted (a kill during its start-up)."""

    label: str
    type: str
    where: tuple[tuple[str, Any], ...] = ()
    nth: int = 1
    fraction: float | None = None
    delay_s: float = 0.0
    fresh: bool = False
    phase: str = "run"

    def matches(self, m: Mark) -> bool:
        r = m.record
        if r.type != self.type:
            return False
        for key, value in self.where:
            got = m.state if key == "state" else m.move if key == "move" else r.get(key)
            if got != value:
                return False
        if self.fraction is not None:
            d = m.distance_usteps
            return d is not None and d >= MIN_MOVE_USTEPS
        return True


@dataclass(frozen=True)
class Point:
    """A crash point: its name and the moments of its kills (a second one: during the recovery)."""

    name: str
    moments: tuple[Moment, ...]
    factor: float = DEFAULT_FACTOR


def _rng(seed: int, name: str) -> random.Random:
    return random.Random(f"crash-sweep:{seed}:{name}")


def move_moment(move: str, nth: int, when: str, seed: int, *, fresh: bool = False, name: str = "") -> Moment:
    lo, hi = EARLY if when == "early" else LATE
    f = round(_rng(seed, name or f"{move}#{nth}@{when}").uniform(lo, hi), 3)
    where = () if move == "any" else (("move", move),)
    what = "the restarted daemon's first move" if move == "any" else f"{move} #{nth}"
    return Moment(f"{what} at {f:.0%}", "commanded", where, nth, fraction=f, fresh=fresh)


def after(record_type: str, nth: int = 1, *, label: str | None = None, delay_s: float = 0.0,
          fresh: bool = False, phase: str = "run", **where: Any) -> Moment:
    what = label or " ".join([record_type] + [f"{v}" for v in where.values()])
    suffix = f" #{nth}" if nth > 1 and label is None else ""
    when = f"{delay_s * 1000:.0f} ms after" if delay_s else "right after"
    return Moment(f"{when} {what}{suffix}", record_type, tuple(where.items()), nth, delay_s=delay_s,
                  fresh=fresh, phase=phase)


#: (move kind, nth): moves of the procedure on the sweep's targets. Kinds (:func:`move_kind`):
#: calibrate-in/-out, rotate-bevel (the bevel set before the first part), insert-first-part (of the
#: split first insertion, to its mid-course measurement), finish (any insertion of a mid-course
#: finish, a second look's or an insertion measured before it moves), rotate-flip (a finish's
#: turn), retract, rotate (a planned turn), withdraw. The realistic world's uninterrupted run (git
#: d7c7d82) commands, in order: insert-first-part, finish #1, rotate-flip, finish #2 and #3, retract,
#: finish #4, rotate-flip, finish #5, rotate, finish #6, rotate-flip, finish #7 and #8, withdraw
#: (a finish stopped for its second look makes two commands). With the torsion compensation
#: (issue 21) a rotation in the gel is a series of settling swings (17-18 here), each a commanded
#: move of its kind: "rotate-flip #2" is then the first flip's second swing
MOVES: tuple[tuple[str, int], ...] = (
    ("calibrate-in", 1), ("calibrate-out", 1), ("rotate-bevel", 1), ("insert-first-part", 1), ("finish", 1),
    ("rotate-flip", 1), ("finish", 2), ("retract", 1), ("finish", 3), ("rotate", 1),
    ("finish", 4), ("rotate-flip", 2), ("finish", 5),
    ("withdraw", 1),
)

#: (name, moment): right after each record type, at each phase of the procedure
RECORDS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("calibrating", dict(record_type="transition", to="calibrating")),
    ("calibrate-in commanded", dict(record_type="commanded", move="calibrate-in")),
    ("calibrate-in confirmed", dict(record_type="confirmed", axis="insertion", move="calibrate-in")),
    ("calibration measurement", dict(record_type="measurement", kind="calibration")),
    ("calibrate-out commanded", dict(record_type="commanded", move="calibrate-out")),
    ("calibrated", dict(record_type="transition", to="calibrated")),
    ("calibrated note", dict(record_type="note", text="calibrated")),
    ("targeted", dict(record_type="transition", to="targeted")),
    ("planned", dict(record_type="transition", to="planned")),
    ("plan", dict(record_type="plan", state="planned")),
    ("aligned", dict(record_type="transition", to="aligned")),
    ("aligned plan", dict(record_type="plan", state="aligned")),
    ("inserting", dict(record_type="transition", to="inserting")),
    ("insert step started", dict(record_type="step", op="insert", status="started")),
    ("insert segments", dict(record_type="note", text=INSERT_NOTE)),
    ("bevel commanded", dict(record_type="commanded", move="rotate-bevel")),
    ("bevel confirmed", dict(record_type="confirmed", axis="rotation", move="rotate-bevel")),
    ("first part commanded", dict(record_type="commanded", move="insert-first-part")),
    ("first part confirmed", dict(record_type="confirmed", axis="insertion", move="insert-first-part")),
    ("first part executed", dict(record_type="note", text=EXECUTED_NOTE, move="insert-first-part")),
    ("midcourse measurement", dict(record_type="measurement", kind="midcourse")),
    ("mid-course finish", dict(record_type="note", text=FINISH_NOTE)),
    ("finish commanded", dict(record_type="commanded", move="finish")),
    ("finish executed", dict(record_type="note", text=EXECUTED_NOTE, move="finish")),
    ("flip commanded", dict(record_type="commanded", move="rotate-flip")),
    ("flip executed", dict(record_type="note", text=EXECUTED_NOTE, move="rotate-flip")),
    ("last finish confirmed", dict(record_type="confirmed", axis="insertion", move="finish", nth=2)),
    ("measuring", dict(record_type="transition", to="measuring")),
    ("insert step done", dict(record_type="step", op="insert", status="done")),
    ("target measurement", dict(record_type="measurement", kind="target")),
    ("re-plan note", dict(record_type="note", text="re-plan")),
    ("re-plan", dict(record_type="plan", state="measuring")),
    ("at_target", dict(record_type="transition", to="at_target")),
    ("retracting", dict(record_type="transition", to="retracting")),
    ("retract step started", dict(record_type="step", op="retract", status="started")),
    ("retract commanded", dict(record_type="commanded", move="retract")),
    ("retract confirmed", dict(record_type="confirmed", axis="insertion", move="retract")),
    ("retract executed", dict(record_type="note", text=EXECUTED_NOTE, move="retract")),
    ("rotating", dict(record_type="transition", to="rotating")),
    ("retract step done", dict(record_type="step", op="retract", status="done")),
    ("aligned_for_next", dict(record_type="transition", to="aligned_for_next")),
    ("inserting #2", dict(record_type="transition", to="inserting", nth=2)),
    ("insert segments #2", dict(record_type="note", text=INSERT_NOTE, nth=2)),
    ("midcourse measurement at the turning point", dict(record_type="measurement", kind="midcourse", nth=2)),
    ("turning point's finish", dict(record_type="note", text=FINISH_NOTE, nth=2)),
    ("turning point's finish commanded", dict(record_type="commanded", move="finish", nth=3)),
    ("measuring #2", dict(record_type="transition", to="measuring", nth=2)),
    ("target measurement #2", dict(record_type="measurement", kind="target", nth=2)),
    ("re-plan #2", dict(record_type="plan", state="measuring", nth=2)),
    ("rotate commanded", dict(record_type="commanded", move="rotate")),
    ("inserting #3", dict(record_type="transition", to="inserting", nth=3)),
    ("insert segments #3", dict(record_type="note", text=INSERT_NOTE, nth=3)),
    ("midcourse measurement #3", dict(record_type="measurement", kind="midcourse", nth=3)),
    ("mid-course finish #3", dict(record_type="note", text=FINISH_NOTE, nth=3)),
    ("target measurement #3", dict(record_type="measurement", kind="target", nth=3)),
    ("withdrawing", dict(record_type="transition", to="withdrawing")),
    ("withdraw commanded", dict(record_type="commanded", move="withdraw")),
    ("withdraw executed", dict(record_type="note", text=EXECUTED_NOTE, move="withdraw")),
    ("done", dict(record_type="transition", to="done")),
)


def build_points(seed: int = 1) -> dict[str, Point]:
    """Every crash point of the sweep (name -> Point); the fractions and delays are drawn from ``seed``."""
    points: dict[str, Point] = {}

    def add(name: str, *moments: Moment) -> None:
        points[name] = Point(name, moments)

    for move, nth in MOVES:
        for when in ("early", "late"):
            name = f"{move}{'' if nth == 1 else f'#{nth}'} {when}"
            add(name, move_moment(move, nth, when, seed, name=name))
    for name, spec in RECORDS:
        spec = dict(spec)
        add(f"after {name}", after(spec.pop("record_type"), label=name, **spec))
    # during a measurement (the camera and vision run in real time: ~80-130 ms)
    first_part = dict(text=EXECUTED_NOTE, move="insert-first-part")
    for name, kind, spec in (("measure", "transition", dict(to="measuring")),
                             ("midcourse measure", "note", first_part)):
        for when, (lo, hi) in (("early", (0.005, 0.03)), ("late", (0.04, 0.08))):
            point = f"{name} {when}"
            delay = round(_rng(seed, point).uniform(lo, hi), 3)
            add(point, after(kind, label=f"{'measuring' if kind == 'transition' else 'first part executed'}",
                             delay_s=delay, **spec))
    # a second kill during the recovery's own first move, or during the restart itself (none for the
    # withdrawal: its restart fires the completion, as if watched; the recovery makes no move)
    for move, nth, when, again in (("insert-first-part", 1, "early", "early"),
                                   ("insert-first-part", 1, "late", "late"),
                                   ("finish", 1, "early", "late"), ("rotate-bevel", 1, "late", "early"),
                                   ("retract", 1, "early", "early"), ("retract", 1, "late", "late"),
                                   ("finish", 3, "late", "early"), ("finish", 4, "early", "late"),
                                   ("calibrate-in", 1, "late", "early")):
        name = f"{move}{'' if nth == 1 else f'#{nth}'} {when} + 2nd kill {again}"
        add(name, move_moment(move, nth, when, seed, name=name),
            move_moment("any", 1, again, seed, fresh=True, name=name + "/2"))
    add("after measuring + 2nd kill", after("transition", label="measuring", to="measuring"),
        move_moment("any", 1, "late", seed, fresh=True, name="after measuring + 2nd kill"))
    add("retract early + kill in restart (session)", move_moment("retract", 1, "early", seed, name="rks"),
        after("session", label="the restart's session", fresh=True, phase="restart"))
    add("insert-first-part late + kill in restart (decision)",
        move_moment("insert-first-part", 1, "late", seed, name="ikd"),
        after("note", label="the restart's start decision", fresh=True, phase="restart",
              text="daemon start decision"))
    return points


#: a short, representative subset (the pytest subset and ``crash_sweep.py --quick``)
QUICK = ("insert-first-part early", "retract early", "after retract commanded", "after retract executed")


# ---------------------------------------------------------------- the killer
class Killer(threading.Thread):
    """Watches the journal (and /truth for a move) and kills the daemon at ``moment``."""

    def __init__(self, rig: Rigged, moment: Moment, *, from_seq: int = 1, timeout_s: float = 120.0) -> None:
        super().__init__(name=f"killer:{moment.label}", daemon=True)
        self.rig, self.moment, self.from_seq, self.timeout_s = rig, moment, from_seq, timeout_s
        self.stop = threading.Event()
        self.killed = threading.Event()
        self.hit: Mark | None = None
        self.fraction: float | None = None
        self.missed: str | None = None
        self.lag: list[str] = []
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # reported by the caller
            self.error = exc

    def _run(self) -> None:
        tail, annot = JournalTail(self.rig.journal), Annotator()
        seen = 0
        deadline = time.monotonic() + self.timeout_s
        later: list[Record] = []  # read with the hit, after it
        while self.hit is None:
            if self.stop.is_set() or time.monotonic() > deadline:
                return
            batch = tail.read_new()
            for i, r in enumerate(batch):
                m = annot.feed(r)
                if r.seq >= self.from_seq and self.moment.matches(m):
                    seen += 1
                    if seen == self.moment.nth:
                        self.hit, later = m, batch[i + 1:]
                        break
            else:
                time.sleep(0.0005)
        hit = self.hit
        if self.moment.fraction is not None:
            if not self._wait_for_fraction(hit):
                return
        elif self.moment.delay_s:
            time.sleep(self.moment.delay_s)
        self._kill()
        self.lag = [describe(r) for r in later + tail.read_new()]

    def _wait_for_fraction(self, hit: Mark) -> bool:
        """Until the move commanded by ``hit`` has covered the moment's fraction (True: kill now;
        False: stopped, the operator is done). A move that ends first is noted as missed."""
        r = hit.record
        axis, target = r["axis"], int(r["target_usteps"])
        start = hit.start_usteps
        assert start is not None
        deadline = time.monotonic() + 60.0
        while True:
            counter = int(self.rig.sim.axis(ADDRESS[axis])["counter_usteps"])
            self.fraction = (counter - start) / (target - start)
            if self.fraction >= self.moment.fraction:
                return True
            if abs(counter - target) <= 1:
                self.missed = f"the move had ended before {self.moment.fraction:.0%}"
                return True
            if self.stop.is_set():
                return False
            if time.monotonic() > deadline:
                self.missed = f"the move did not reach {self.moment.fraction:.0%} in 60 s"
                return True

    def _kill(self) -> None:
        daemon = self.rig.daemon
        assert daemon is not None
        self.killed.set()
        os.kill(daemon.proc.pid, signal.SIGKILL)
        daemon.kill9()


def describe(r: Record) -> str:
    """A record in a few words: ``commanded insertion 45.000``, ``transition -> measuring``..."""
    if r.type == "transition":
        return f"transition -> {r['to']}"
    if r.type in ("commanded", "confirmed"):
        value = r["target_units"] if r.type == "commanded" else r["position_units"]
        return f"{r.type} {r['axis']} {value:.3f}"
    if r.type == "note":
        return f"note {r['text']!r}"
    if r.type == "step":
        return f"step {r['index']} {r['op']} {r['status']}"
    if r.type == "measurement":
        return f"measurement {r['kind']}"
    return r.type


# ---------------------------------------------------------------- results
@dataclass
class KillInfo:
    """One kill and the restart after it."""

    moment: str
    at: str = ""  # the record the moment matched
    fraction: float | None = None  # of the move, read just before the kill
    missed: str | None = None
    lag: list[str] = field(default_factory=list)  # records the daemon wrote after ``at``
    journal_state: str | None = None  # the state the journal was in (recover)
    resumed: str | None = None  # the state the restarted daemon came up in
    reason: str = ""  # the restarted daemon's start decision
    problems: list[str] = field(default_factory=list)

    def where(self) -> str:
        if self.fraction is not None:
            return f"{self.fraction:.0%}"
        return f"+{len(self.lag)}" if self.lag else "+0"


@dataclass
class PointResult:
    name: str
    factor: float
    kills: list[KillInfo] = field(default_factory=list)
    final_state: str | None = None
    errors_mm: dict[int, float] = field(default_factory=dict)  # per target, its last visit (true tip)
    triggers: list[str] = field(default_factory=list)  # the operator's triggers, in order ("|": a restart)
    problems: list[str] = field(default_factory=list)  # checks that failed, and why it did not complete
    seconds: float = 0.0
    prefixes: list[bytes] = field(default_factory=list, repr=False)  # the journal at each kill
    notes: list[str] = field(default_factory=list)  # what the operator did beyond next_trigger
    redo_calibration: bool = False  # a start decision asked to calibrate again

    @property
    def worst_mm(self) -> float | None:
        return max(self.errors_mm.values()) if self.errors_mm else None

    @property
    def completed(self) -> bool:
        """``done`` with every target reached within TOLERANCE_MM (true tip)."""
        n = len(SWEEP_TARGETS_MM)
        return (self.final_state == "done" and set(self.errors_mm) == set(range(1, n + 1))
                and all(e <= TOLERANCE_MM for e in self.errors_mm.values()))

    @property
    def all_problems(self) -> list[str]:
        return [p for k in self.kills for p in k.problems] + self.problems

    @property
    def passed(self) -> bool:
        return self.completed and not self.all_problems

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "factor": self.factor, "passed": self.passed, "completed": self.completed,
                "final_state": self.final_state, "worst_mm": self.worst_mm,
                "errors_mm": {str(k): v for k, v in sorted(self.errors_mm.items())},
                "kills": [vars(k) for k in self.kills], "triggers": self.triggers,
                "problems": self.all_problems, "notes": self.notes, "seconds": self.seconds}


# ---------------------------------------------------------------- the checks
def still_problem(rig: Rigged, seconds: float = STILL_S) -> str | None:
    """None if neither drive moves for ``seconds`` (counters, physical positions and speeds)."""
    first = {a["address"]: a for a in rig.sim.truth()["axes"]}
    t_end = time.monotonic() + seconds
    samples = [first]
    while time.monotonic() < t_end:
        time.sleep(STILL_EVERY_S)
        samples.append({a["address"]: a for a in rig.sim.truth()["axes"]})
    for axes in samples:
        for address, a in axes.items():
            a0 = first[address]
            if (a["counter_usteps"] != a0["counter_usteps"] or a["speed_usteps_s"] != 0
                    or abs(a["physical_usteps"] - a0["physical_usteps"]) > 0.5):
                return (f"axis {address} moved after the restart without a trigger: counter "
                        f"{a0['counter_usteps']} -> {samples[-1][address]['counter_usteps']} usteps in "
                        f"{seconds:g} s, speed {a['speed_usteps_s']:g} usteps/s")
    return None


def journaled_targets(records: Iterable[Record]) -> list[list[float]] | None:
    """The targets set since the last setup (the set_targets transition's arguments), or None."""
    targets = None
    for r in records:
        if r.type == "transition" and r["to"] == "ready":
            targets = None
        elif r.type == "transition" and r["trigger"] == "set_targets" and r["to"] == "targeted":
            targets = [list(map(float, t)) for t in (r.get("kwargs") or {}).get("targets_mm", [])]
    return targets


def plan_problem(recovered: RecoveredState, records: list[Record], st: dict[str, Any]) -> str | None:
    """None if the restarted daemon (status ``st``) keeps what the journal says: the targets, and
    the journaled plan from the interrupted or the next step on, in a state that continues it."""
    state = st["state"]
    why = (st.get("recovery") or {}).get("reason") or st.get("fault_reason") or ""
    if state == "fault":
        return f"resumed in fault: {why}"
    targets = journaled_targets(records)
    if targets is not None and [list(map(float, t)) for t in (st.get("targets_mm") or [])] != targets:
        return f"targets lost: journal {targets}, daemon {st.get('targets_mm')}"
    plan = recovered.plan
    if plan is None or recovered.state is None:
        return None
    steps = list(plan.get("steps", []))
    if recovered.state.value == "done":
        return None if state == "done" else f"the journal says done, resumed in {state}"
    if state in LOST_STATES:
        return f"the plan is no longer continued: resumed in {state} ({why})"
    if st.get("plan") is None:
        return f"resumed in {state} without the plan"
    starts = set()
    if recovered.step_in_progress is not None:
        starts.add(recovered.step_in_progress)
        if recovered.state is State.rotating:
            starts.add(recovered.step_in_progress + 1)  # the retraction had ended: the next step is next
    if recovered.next_step is not None:
        starts.add(recovered.next_step)
        if recovered.state is State.measuring and recovered.step_in_progress is None:
            starts.add(recovered.next_step - 1)  # measured again
    if not any(st["next_steps"] == steps[k:] for k in starts if k >= 0):
        return (f"next steps differ from the journaled plan from step {sorted(starts)} on: "
                f"{_steps(st['next_steps'])} vs {_steps(steps)}")
    return None


def _steps(steps: list[dict[str, Any]]) -> str:
    return "[" + ", ".join(f"{s['op']} {s.get('length_mm') or s.get('angle_deg') or 0:.1f}"
                           + (f" P{s['target']}" if s.get("target") else "") for s in steps) + "]"


# ---------------------------------------------------------------- the operator
class Killed(Exception):
    """The daemon was killed while the operator fired its triggers."""


def observe(rig: Rigged, st: dict[str, Any], result: PointResult) -> None:
    """At a target: the true tip's distance to it (the last visit counts)."""
    if st["state"] != "at_target":
        return
    k = st.get("target")
    if k is None:
        targets = [m["target"] for m in st.get("measurements") or [] if m.get("kind") == "target"]
        k = targets[-1] if targets else None
    if k is None:
        return
    tip = rig.sim.truth()["needle"]["tip_mm"]
    result.errors_mm[int(k)] = math.dist(tip, SWEEP_TARGETS_MM[int(k) - 1])


def operate(rig: Rigged, result: PointResult, killer: Killer | None) -> dict[str, Any]:
    """Fire the offered triggers until ``done``; Killed when ``killer`` killed the daemon.
    Stops (returns) at done, in fault, or when nothing is offered."""
    try:
        with rig.client(timeout_s=30.0) as op:
            op.request("subscribe")
            st = op.request("status")
            if "calibrate again" in ((st.get("recovery") or {}).get("reason") or ""):
                result.redo_calibration = True  # (kept over a second kill)
            for _ in range(MAX_TRIGGERS):
                observe(rig, st, result)
                name = st.get("next_trigger")
                if st["state"] == "fault" or not name:
                    return st  # done offers nothing more (or calibrate, after an interrupted calibration)
                if st["state"] == "done" and result.redo_calibration:
                    result.redo_calibration = False
                    result.notes.append("calibrated again in done, as the start decision said")
                result.triggers.append(name)
                if name == "set_targets":
                    st = fire(op, name, targets_mm=[list(t) for t in SWEEP_TARGETS_MM])
                else:
                    st = fire(op, name)
            return st
    except (ControlError, AssertionError, OSError) as exc:
        if killer is not None:
            killer.join(10.0)
            if killer.killed.is_set():
                raise Killed() from exc
        raise


#: the crash sweep runs in issue 21's realistic world: the gel (torsion, curvature field) and a camera
#: drawn by benchmarks/accuracy.py's ranges for this seed (one never used while writing the sweep),
#: which the daemon measures from the board
WORLD_SEED = 5100


def realistic_world(seed: int = WORLD_SEED) -> dict[str, Any]:
    """{"gel", "camera"} of the realistic world of ``seed`` (see
    :func:`tests.hil.test_daemon_process.rig_yaml`)."""
    import dataclasses

    from needlerig.sim_firmware.config import CameraConfig, camera_with_errors, realistic_gel

    rng = random.Random(f"crash-world:{seed}")
    cam = camera_with_errors(CameraConfig(), rng.uniform(0.0, 3.0), rng.uniform(-1.5, 1.5),
                             rng.uniform(-0.12, 0.03), rng.uniform(-2.0, 2.0))
    keys = ("tilt_x_deg", "tilt_y_deg", "rotation_deg", "k1", "mm_per_px")
    return {"gel": dataclasses.asdict(realistic_gel(seed)), "camera": {k: getattr(cam, k) for k in keys}}


def run_point(point: Point, *, keep: Path | None = None, settle: bool = False) -> PointResult:
    """Run one crash point on a fresh emulator and daemon (see the module doc). ``settle``: restart
    only once the drives have finished the move they were given (as a restart by hand would),
    instead of at once (as a supervisor would). ``keep``: copy the point's directory (config,
    journal, daemon logs) there."""
    t0 = time.monotonic()
    result = PointResult(point.name, point.factor)
    rig = Rigged(factor=point.factor, world=realistic_world())
    pending = list(point.moments)
    try:
        rig.start_daemon()
        while True:
            moment = pending[0] if pending and pending[0].phase == "run" else None
            killer = _arm(rig, moment)
            try:
                st = operate(rig, result, killer)
            except Killed:
                pending.pop(0)
                assert killer is not None
                st = _restart(rig, result, killer, pending, settle=settle)
                if st is None:
                    break
                continue
            except (ControlError, AssertionError, OSError) as exc:
                result.problems.append(f"the operator failed: {exc}")
                try:
                    with rig.client(timeout_s=10.0) as c:
                        result.final_state = c.request("status")["state"]
                except ControlError:
                    pass
                break
            finally:
                if killer is not None:
                    killer.stop.set()
                    killer.join(10.0)
            result.final_state = st["state"]
            if st["state"] == "fault":
                result.problems.append(f"fault: {st.get('fault_reason')}")
            elif st["state"] != "done":
                result.problems.append(f"stuck in {st['state']}: no trigger offered "
                                       f"({st.get('last_error') or ''})")
            if moment is not None:
                result.problems.append(f"the moment never came: {moment.label}")
            _final_checks(rig, result, st)
            break
    finally:
        if keep is not None:
            where = keep / point.name.replace(" ", "_").replace("/", "_")
            shutil.copytree(rig.dir, where, dirs_exist_ok=True, ignore=shutil.ignore_patterns("*.sock"))
        rig.close()
        result.seconds = time.monotonic() - t0
    return result


def _arm(rig: Rigged, moment: Moment | None) -> Killer | None:
    if moment is None:
        return None
    records = parse_journal(rig.journal.read_bytes()).records if rig.journal.exists() else ()
    killer = Killer(rig, moment, from_seq=(records[-1].seq + 1 if records and moment.fresh else 1))
    killer.start()
    return killer


def _kill_info(killer: Killer) -> KillInfo:
    if killer.error is not None:
        raise killer.error
    hit = killer.hit
    assert hit is not None
    info = KillInfo(killer.moment.label, at=f"{hit.record.seq}: {describe(hit.record)}",
                    fraction=killer.fraction, missed=killer.missed, lag=killer.lag)
    if killer.missed:
        info.problems.append(f"moment missed: {killer.missed}")
    return info


def _restart(rig: Rigged, result: PointResult, killer: Killer, pending: list[Moment], *,
             settle: bool = False) -> dict[str, Any] | None:
    """After a kill: restart (possibly killed again during the restart), check; the status, or None
    when the restart failed."""
    infos = [_kill_info(killer)]
    while True:
        if settle:
            _wait_at_rest(rig)
        before = rig.journal.read_bytes()
        contents = parse_journal(before)
        recovered = recover(contents.records)
        infos[-1].journal_state = None if recovered.state is None else recovered.state.value
        again = pending[0] if pending and pending[0].phase == "restart" else None
        rk = _arm(rig, again)
        try:
            st = rig.start_daemon()
        except AssertionError as exc:
            if rk is not None:
                rk.join(10.0)
                if rk.killed.is_set():
                    pending.pop(0)
                    infos.append(_kill_info(rk))
                    continue
            infos[-1].problems.append(f"the restart failed: {exc}")
            result.kills.extend(infos)
            return None
        finally:
            if rk is not None:
                rk.stop.set()
                rk.join(10.0)
        break
    info = infos[-1]
    info.resumed = st["state"]
    info.reason = (st.get("recovery") or {}).get("reason") or ""
    problem = still_problem(rig)
    if problem:
        info.problems.append(problem)
    after_bytes = rig.journal.read_bytes()
    if contents.torn_tail:
        info.problems.append(f"the kill left a torn last line ({len(contents.torn_tail)} bytes)")
    prefix_kept = after_bytes.startswith(before[:contents.good_length])
    if not prefix_kept:
        info.problems.append("the journal before the kill is not an unchanged prefix after the restart")
    new = parse_journal(after_bytes[contents.good_length:]).records if prefix_kept else ()
    sent = [describe(r) for r in new if r.type == "commanded"]
    if sent:
        info.problems.append(f"the restart commanded a move on its own: {sent}")
    problem = plan_problem(recovered, list(contents.records), st)
    if problem:
        info.problems.append(problem)
    result.kills.extend(infos)
    result.prefixes.append(before[:contents.good_length])
    result.triggers.append("|")
    return st


def _wait_at_rest(rig: Rigged, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not all(a["position_reached"] and a["speed_usteps_s"] == 0 for a in rig.sim.truth()["axes"]):
        assert time.monotonic() < deadline, "the drives did not come to rest"
        time.sleep(0.02)


def _final_checks(rig: Rigged, result: PointResult, st: dict[str, Any]) -> None:
    final = rig.journal.read_bytes()
    for k, prefix in enumerate(result.prefixes, start=1):
        if not final.startswith(prefix):
            result.problems.append(f"the journal before kill {k} is not a prefix of the final journal")
    n = len(SWEEP_TARGETS_MM)
    for m in st.get("measurements") or []:  # a target the operator never saw at_target: the daemon's own
        k, true = m.get("target"), m.get("true_tip_mm")
        if m.get("kind") == "target" and k and true and int(k) not in result.errors_mm:
            result.errors_mm[int(k)] = math.dist(true, SWEEP_TARGETS_MM[int(k) - 1])
    if result.final_state == "done":
        missing = sorted(set(range(1, n + 1)) - set(result.errors_mm))
        if missing:
            result.problems.append(f"done without reaching {', '.join(f'P{k}' for k in missing)}")
        far = {k: e for k, e in sorted(result.errors_mm.items()) if e > TOLERANCE_MM}
        if far:
            result.problems.append("beyond the tolerance: "
                                   + ", ".join(f"P{k} {e:.2f} mm" for k, e in far.items()))


# ---------------------------------------------------------------- the table
def table(results: Iterable[PointResult]) -> Iterator[str]:
    """The sweep's table, one line per crash point, then a line per failure."""
    rows = [("crash point", "killed at", "where", "journal", "resumed", "completed", "worst mm", "checks")]
    results = list(results)
    for r in results:
        rows.append((r.name, " | ".join(k.at for k in r.kills) or "-",
                     " ".join(k.where() for k in r.kills) or "-",
                     " / ".join(k.journal_state or "-" for k in r.kills) or "-",
                     " / ".join(k.resumed or "-" for k in r.kills) or "-",
                     f"{'yes' if r.completed else 'NO'} ({r.final_state or '-'})",
                     "-" if r.worst_mm is None else f"{r.worst_mm:.3f}",
                     "ok" if not r.all_problems else "FAIL"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    for i, row in enumerate(rows):
        yield "  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip()
        if i == 0:
            yield "  ".join("-" * w for w in widths)


def failures(results: Iterable[PointResult]) -> Iterator[str]:
    for r in results:
        if r.passed:
            continue
        yield f"FAIL {r.name}: completed={'yes' if r.completed else 'no'} final={r.final_state} " \
              f"worst={'-' if r.worst_mm is None else f'{r.worst_mm:.3f} mm'} " \
              f"errors={ {f'P{k}': round(v, 3) for k, v in sorted(r.errors_mm.items())} }"
        for k in r.kills:
            then = "; then " + ", ".join(k.lag) if k.lag else ""
            yield f"    kill: {k.moment} at {k.at} ({k.where()}{then})"
            yield f"      journal state {k.journal_state}, resumed in {k.resumed}: {k.reason}"
        for p in r.all_problems:
            yield f"    - {p}"
        for n in r.notes:
            yield f"    note: {n}"
        yield f"    triggers ('|': a restart): {' '.join(r.triggers)}"


def notes(results: Iterable[PointResult]) -> Iterator[str]:
    """What the operator did beyond the offered next triggers, per point that passed."""
    for r in results:
        if r.passed:
            for n in r.notes:
                yield f"note {r.name}: {n}"
