"""Append-only JSON-lines journal with fsync, and recovery of where the needle is after a crash.

One record per line, ASCII JSON, keys ``seq`` (1, 2, 3, ... without gaps), ``wall_time_s``
(wall-clock seconds since the epoch), ``type`` and the type's fields:

=============  ==============================================================================
session        ``config_digest`` (+ free info): a daemon started
transition     ``trigger``, ``from``, ``to``, ``internal``, ``kwargs``, ``reason``: a machine step
commanded      ``axis``, ``target_usteps``, ``target_units``, ``unit``: an absolute move, written
               BEFORE the request is sent
confirmed      ``axis``, ``position_usteps``, ``position_units``, ``unit``: a position read back
measurement    ``kind``, ``values`` (+ ``target``, ``step``): e.g. a tip or a radius from vision
plan           ``plan`` (Plan.to_dict()), ``first_step``: a plan (or re-plan) to execute
step           ``index``, ``op``, ``status`` ("started" | "done"): progress through the plan
note / fault   ``text`` / ``reason``
=============  ==============================================================================

Writing: :meth:`Journal.open` opens with ``O_APPEND``, takes an exclusive ``flock`` (one
writer), fsyncs the directory when it creates the file, and cuts a torn tail left by a power
loss (noting what it cut) so that new lines never glue onto a partial one. Each append writes
one full line and fsyncs before returning: a caller that sends a move only after
:meth:`Journal.commanded` returned can rely on the journal knowing about it.

Reading: :func:`parse_journal` ignores a torn last line (no newline, or an undecodable last
line) and raises :class:`JournalCorrupt` naming the line number for anything wrong earlier.

Recovery is pure: :func:`recover` derives the last confirmed state from the records, and
:func:`check_against_drives` compares it with the drives' counters and boot markers and
decides to resume, wait or fault. Neither ever moves anything.

Daemon usage::

    journal = Journal.open(path)                 # raises JournalCorrupt on mid-file damage
    recovered = recover(journal.existing.records)
    decision = check_against_drives(recovered, rig.read_usteps(), rig.boot_markers_present(),
                                    moving_by_axis=rig.moving())
    journal.session_start(config_digest(config))
    machine = ProcedureMachine(phases, initial=decision.state, fault_reason=decision.reason)
    machine.add_listener(journal.record_event)
"""
from __future__ import annotations

import dataclasses
import enum
import errno
import fcntl
import hashlib
import json
import math
import os
import threading
import time
import types
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from needlerig.controller.machine import MOTION_STATES, REST_STATES, Refusal, State, StateChange
from needlerig.errors import RigError

__all__ = [
    "JournalError", "JournalCorrupt", "Record", "JournalContents", "Journal", "parse_journal", "read_journal",
    "config_digest", "AxisState", "RecoveredState", "recover", "RecoveryDecision", "check_against_drives",
    "RECORD_TYPES",
]


class JournalError(RigError):
    """The journal cannot be opened, written or interpreted."""


class JournalCorrupt(JournalError):
    """A line before the last one is damaged; ``.line`` is its 1-based number."""

    def __init__(self, message: str, line: int) -> None:
        self.line = line
        super().__init__(message)


_NUM = (int, float)
#: required fields per record type -> accepted types (bool is never accepted as a number)
_SCHEMA: dict[str, dict[str, tuple[type, ...]]] = {
    "session": {"config_digest": (str,)},
    "transition": {"trigger": (str,), "from": (str,), "to": (str,)},
    "commanded": {"axis": (str,), "target_usteps": (int,), "target_units": _NUM, "unit": (str,)},
    "confirmed": {"axis": (str,), "position_usteps": (int,), "position_units": _NUM, "unit": (str,)},
    "measurement": {"kind": (str,), "values": (dict,)},
    "plan": {"plan": (dict,), "first_step": (int,)},
    "step": {"index": (int,), "op": (str,), "status": (str,)},
    "note": {"text": (str,)},
    "fault": {"reason": (str,)},
}
RECORD_TYPES: tuple[str, ...] = tuple(_SCHEMA)
_RESERVED = ("seq", "wall_time_s", "type")
_STEP_STATUS = ("started", "done")


def _check_fields(kind: str, fields: Mapping[str, Any]) -> str | None:
    """None if ``fields`` fit record type ``kind``, else what is wrong."""
    schema = _SCHEMA.get(kind)
    if schema is None:
        return f"unknown record type {kind!r}"
    for name, types_ in schema.items():
        if name not in fields:
            return f"{kind} record lacks {name!r}"
        value = fields[name]
        if isinstance(value, bool) or not isinstance(value, types_):
            return f"{kind} record: {name!r} has the wrong type ({type(value).__name__})"
    if kind == "step" and fields["status"] not in _STEP_STATUS:
        return f"step record: status must be one of {_STEP_STATUS}, got {fields['status']!r}"
    if kind in ("commanded", "confirmed") and not fields["axis"]:
        return f"{kind} record: empty axis name"
    return None


def _jsonable(value: Any) -> Any:
    """A JSON-safe copy: tuples -> lists, Enums -> value, dataclasses -> dicts, non-finite floats -> text."""
    if isinstance(value, enum.Enum):
        return _jsonable(value.value)
    if isinstance(value, bool) or value is None or isinstance(value, (str, int)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else repr(value)
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return _jsonable(dataclasses.asdict(value))
    if hasattr(value, "to_dict"):
        return _jsonable(value.to_dict())
    if hasattr(value, "tolist") and callable(value.tolist):  # numpy arrays and scalars
        return _jsonable(value.tolist())
    return repr(value)


@dataclass(frozen=True)
class Record:
    """One journal record. ``line`` is its 1-based line number when read from a file (0 if new)."""

    seq: int
    wall_time_s: float
    type: str
    fields: Mapping[str, Any]
    line: int = field(default=0, compare=False)

    def __getitem__(self, name: str) -> Any:
        return self.fields[name]

    def get(self, name: str, default: Any = None) -> Any:
        return self.fields.get(name, default)

    def to_line(self) -> bytes:
        obj = {"seq": self.seq, "wall_time_s": self.wall_time_s, "type": self.type, **self.fields}
        return (json.dumps(obj, separators=(",", ":"), ensure_ascii=True, allow_nan=False) + "\n").encode("ascii")

    @classmethod
    def from_line(cls, raw: bytes, line: int) -> "Record":
        """Decode one line (without its newline); ValueError says why it is not a record."""
        try:
            obj = json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise ValueError(f"not UTF-8 ({exc.reason} at byte {exc.start})") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"not JSON ({exc.msg} at column {exc.colno})") from None
        if not isinstance(obj, dict):
            raise ValueError(f"not a JSON object ({type(obj).__name__})")
        seq, wall, kind = obj.get("seq"), obj.get("wall_time_s"), obj.get("type")
        if isinstance(seq, bool) or not isinstance(seq, int):
            raise ValueError("no integer 'seq'")
        if isinstance(wall, bool) or not isinstance(wall, _NUM):
            raise ValueError("no numeric 'wall_time_s'")
        if not isinstance(kind, str):
            raise ValueError("no string 'type'")
        fields = {k: v for k, v in obj.items() if k not in _RESERVED}
        problem = _check_fields(kind, fields)
        if problem:
            raise ValueError(problem)
        return cls(seq, float(wall), kind, types.MappingProxyType(fields), line)


@dataclass(frozen=True)
class JournalContents:
    """The decoded records, the length of the valid prefix in bytes, and any torn tail cut off."""

    records: tuple[Record, ...]
    good_length: int
    torn_tail: bytes = b""

    @property
    def last_seq(self) -> int:
        return self.records[-1].seq if self.records else 0


class _Undecodable(ValueError):
    pass


def parse_journal(data: bytes, *, source: str = "journal") -> JournalContents:
    """Decode a whole journal. A torn last line is ignored; earlier damage raises JournalCorrupt."""
    records: list[Record] = []
    offset = 0
    lines = data.split(b"\n")
    fragment = lines.pop()  # b"" when the data ends with a newline
    for index, raw in enumerate(lines):
        number = index + 1
        is_last = index == len(lines) - 1 and not fragment
        try:
            try:
                record = Record.from_line(raw, number)
            except ValueError as exc:
                text = str(exc)
                undecodable = text.startswith(("not UTF-8", "not JSON", "not a JSON object"))
                raise (_Undecodable if undecodable else ValueError)(text) from None
            expected = records[-1].seq + 1 if records else None
            if expected is not None and record.seq != expected:
                raise ValueError(f"sequence number {record.seq} follows {records[-1].seq}")
            if expected is None and record.seq < 1:
                raise ValueError(f"sequence number {record.seq} < 1")
        except _Undecodable as exc:
            if is_last:  # power loss: the last line was never completely written
                return JournalContents(tuple(records), offset, raw + b"\n")
            raise JournalCorrupt(f"{source}: line {number}: {exc}", number) from None
        except ValueError as exc:
            raise JournalCorrupt(f"{source}: line {number}: {exc}", number) from None
        records.append(record)
        offset += len(raw) + 1
    return JournalContents(tuple(records), offset, fragment)


def read_journal(path: str | Path) -> JournalContents:
    """Read a journal file without modifying it (for tools, status and tests)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise JournalError(f"{path}: cannot read journal: {exc.strerror or exc}") from None
    return parse_journal(data, source=str(path))


def config_digest(config: Any) -> str:
    """``sha256:<hex>`` of a config (bytes, a mapping or a dataclass) in canonical JSON."""
    if isinstance(config, (bytes, bytearray)):
        data = bytes(config)
    else:
        data = json.dumps(_jsonable(config), sort_keys=True, separators=(",", ":")).encode("utf-8")
    return "sha256:" + hashlib.sha256(data).hexdigest()


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Journal:
    """The single writer of a journal file (see module doc). Thread-safe; use as a context manager."""

    def __init__(self, path: Path, fd: int, existing: JournalContents, size: int,
                 wall_clock: Callable[[], float]) -> None:
        self.path = path
        self._fd: int | None = fd
        self.existing = existing
        self._size = size
        self._next_seq = existing.last_seq + 1
        self._wall_clock = wall_clock
        self._lock = threading.Lock()

    @classmethod
    def open(cls, path: str | Path, *, wall_clock: Callable[[], float] = time.time) -> "Journal":
        """Open (creating with mode 0600 if needed) for appending; cut a torn tail, noting it."""
        path = Path(path)
        flags = os.O_RDWR | os.O_APPEND | getattr(os, "O_CLOEXEC", 0)
        try:
            try:
                fd = os.open(path, flags | os.O_CREAT | os.O_EXCL, 0o600)
                created = True
            except FileExistsError:
                fd = os.open(path, flags)
                created = False
        except OSError as exc:
            raise JournalError(f"{path}: cannot open journal: {exc.strerror or exc}") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise JournalError(f"{path}: journal is in use by another process") from None
            if created:
                os.fsync(fd)
                _fsync_dir(path.parent if str(path.parent) else Path("."))
            size = os.fstat(fd).st_size
            data = os.pread(fd, size, 0) if size else b""
            contents = parse_journal(data, source=str(path))
            journal = cls(path, fd, contents, contents.good_length, wall_clock)
            if contents.torn_tail:
                os.ftruncate(fd, contents.good_length)
                os.fsync(fd)
                tail = contents.torn_tail
                journal.note("discarded a torn last line (power loss?)", offset=contents.good_length,
                             length=len(tail), fragment=tail[:200].decode("ascii", "backslashreplace"))
            return journal
        except BaseException:
            os.close(fd)
            raise

    # ------------------------------------------------------------- writing
    def append(self, record_type: str, /, **fields: Any) -> Record:
        """Write one record and fsync it; returns it. Fields are made JSON-safe first."""
        clash = [k for k in fields if k in _RESERVED]
        if clash:
            raise JournalError(f"record field {clash[0]!r} is reserved")
        safe = _jsonable(fields)
        problem = _check_fields(record_type, safe)
        if problem:
            raise JournalError(problem)
        with self._lock:
            if self._fd is None:
                raise JournalError(f"{self.path}: journal is closed")
            record = Record(self._next_seq, float(self._wall_clock()), record_type, types.MappingProxyType(safe))
            line = record.to_line()
            try:
                view = memoryview(line)
                while view:
                    written = os.write(self._fd, view)
                    view = view[written:]
                os.fsync(self._fd)
            except OSError as exc:
                try:  # never leave a partial line for the next record to glue onto
                    os.ftruncate(self._fd, self._size)
                except OSError:
                    pass
                raise JournalError(f"{self.path}: cannot write journal: {exc.strerror or exc}") from None
            self._size += len(line)
            self._next_seq += 1
            return record

    def session_start(self, config_digest: str, **info: Any) -> Record:
        return self.append("session", config_digest=config_digest, pid=os.getpid(), **info)

    def transition(self, source: State | str, dest: State | str, trigger: str, *,
                   kwargs: Mapping[str, Any] | None = None, internal: bool = False,
                   reason: str | None = None) -> Record:
        extra = {} if reason is None else {"reason": reason}
        return self.append("transition", trigger=trigger, **{"from": _state_name(source), "to": _state_name(dest)},
                           internal=internal, kwargs=dict(kwargs or {}), **extra)

    def commanded(self, axis: str, target_usteps: int, target_units: float, unit: str) -> Record:
        """Journal an absolute target BEFORE sending it."""
        return self.append("commanded", axis=axis, target_usteps=int(target_usteps),
                           target_units=float(target_units), unit=unit)

    def confirmed(self, axis: str, position_usteps: int, position_units: float, unit: str) -> Record:
        """Journal a position read back from a drive (a move reached or stopped, setup zeroed...)."""
        return self.append("confirmed", axis=axis, position_usteps=int(position_usteps),
                           position_units=float(position_units), unit=unit)

    def measurement(self, kind: str, values: Mapping[str, Any], *, target: int | None = None,
                    step: int | None = None) -> Record:
        return self.append("measurement", kind=kind, values=dict(values), target=target, step=step)

    def plan(self, plan: Any, *, first_step: int = 0) -> Record:
        """Journal a plan (a Plan or its dict); execution starts at step ``first_step``."""
        data = plan.to_dict() if hasattr(plan, "to_dict") else dict(plan)
        return self.append("plan", plan=data, first_step=int(first_step))

    def step(self, index: int, op: str, status: Literal["started", "done"]) -> Record:
        return self.append("step", index=int(index), op=op, status=status)

    def note(self, text: str, **fields: Any) -> Record:
        return self.append("note", text=text, **fields)

    def fault(self, reason: str, **fields: Any) -> Record:
        """A fault decided outside the machine (e.g. "position lost" at start-up)."""
        return self.append("fault", reason=reason, **fields)

    def record_event(self, event: StateChange | Refusal) -> None:
        """A ProcedureMachine listener: transitions become ``transition``, refusals ``note`` records."""
        if isinstance(event, StateChange):
            self.transition(event.source, event.dest, event.trigger, kwargs=event.kwargs,
                            internal=event.internal, reason=event.reason)
        elif isinstance(event, Refusal):
            self.note(event.message, trigger=event.trigger, state=event.state.value, guard=event.guard,
                      queued=event.queued)

    # ------------------------------------------------------------- lifetime
    @property
    def next_seq(self) -> int:
        return self._next_seq

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.close(self._fd)  # also releases the flock
                self._fd = None

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _state_name(state: State | str) -> str:
    return state.value if isinstance(state, State) else str(state)


# ====================================================================== recovery
@dataclass(frozen=True)
class AxisState:
    """What the journal knows about one axis (positions are absolute drive counts)."""

    axis: str
    unit: str
    confirmed_usteps: int | None = None
    confirmed_units: float | None = None
    commanded_usteps: int | None = None  # the last commanded target (absolute)
    commanded_units: float | None = None
    pending_usteps: tuple[int, ...] = ()  # targets commanded since the last confirmation

    @property
    def command_confirmed(self) -> bool:
        """False if a move was commanded and no position was read back since."""
        return not self.pending_usteps

    def possible_range_usteps(self) -> tuple[int, int] | None:
        """Where the axis may be: the confirmed position, or anywhere between it and pending targets."""
        points = [p for p in (self.confirmed_usteps, *self.pending_usteps) if p is not None]
        return (min(points), max(points)) if points else None


@dataclass(frozen=True)
class RecoveredState:
    """The last confirmed state derived from the journal (see :func:`recover`)."""

    state: State | None = None  # None: the journal holds no transition
    previous_state: State | None = None
    last_trigger: str | None = None
    fault_reason: str | None = None
    config_digest: str | None = None
    axes: Mapping[str, AxisState] = field(default_factory=lambda: types.MappingProxyType({}))
    plan: Mapping[str, Any] | None = None
    next_step: int | None = None  # index into plan["steps"] of the next step to run
    step_in_progress: int | None = None  # started and not done
    measurements: tuple[Mapping[str, Any], ...] = ()  # since the last setup (entering ready)
    axes_moved_in_state: tuple[str, ...] = ()  # axes commanded since the last transition
    last_seq: int = 0

    @property
    def unconfirmed_axes(self) -> tuple[str, ...]:
        return tuple(name for name, a in self.axes.items() if not a.command_confirmed)


def _to_state(name: Any, record: Record) -> State:
    try:
        return State(name)
    except ValueError:
        raise JournalError(f"journal record {record.seq} (line {record.line}): unknown state {name!r}") from None


def recover(records: Iterable[Record]) -> RecoveredState:
    """Replay records into the last confirmed state (pure; no I/O)."""
    state: State | None = None
    previous: State | None = None
    last_trigger = fault_reason = digest = None
    axes: dict[str, AxisState] = {}
    plan = None
    next_step = in_progress = None
    measurements: list[Mapping[str, Any]] = []
    moved: list[str] = []
    last_seq = 0
    for r in records:
        last_seq = r.seq
        kind = r.type
        if kind == "session":
            digest = r["config_digest"]
        elif kind == "transition":
            source, dest = _to_state(r["from"], r), _to_state(r["to"], r)
            last_trigger = r["trigger"]
            if r.get("internal") and source is dest:
                continue  # jog / abort in place: the state did not change
            previous, state = source, dest
            moved = []
            if dest is State.fault:
                fault_reason = str(r.get("reason") or "fault (no reason given)")
            elif source is State.fault:
                fault_reason = None
            if dest is State.ready:
                measurements = []
        elif kind == "fault":
            if state is not State.fault:
                previous, state = state, State.fault
            fault_reason = r["reason"]
            moved = []
        elif kind == "commanded":
            name = r["axis"]
            old = axes.get(name, AxisState(name, r["unit"]))
            axes[name] = dataclasses.replace(old, unit=r["unit"], commanded_usteps=r["target_usteps"],
                                             commanded_units=float(r["target_units"]),
                                             pending_usteps=(*old.pending_usteps, r["target_usteps"]))
            if name not in moved:
                moved.append(name)
        elif kind == "confirmed":
            name = r["axis"]
            old = axes.get(name, AxisState(name, r["unit"]))
            axes[name] = dataclasses.replace(old, unit=r["unit"], confirmed_usteps=r["position_usteps"],
                                             confirmed_units=float(r["position_units"]), pending_usteps=())
        elif kind == "measurement":
            measurements.append(types.MappingProxyType(dict(r.fields)))
        elif kind == "plan":
            plan = r["plan"]
            next_step, in_progress = r["first_step"], None
        elif kind == "step":
            if r["status"] == "started":
                in_progress = r["index"]
            else:
                next_step = r["index"] + 1
                if in_progress == r["index"]:
                    in_progress = None
    return RecoveredState(state=state, previous_state=previous, last_trigger=last_trigger,
                          fault_reason=fault_reason if state is State.fault else None, config_digest=digest,
                          axes=types.MappingProxyType(axes), plan=plan, next_step=next_step,
                          step_in_progress=in_progress, measurements=tuple(measurements),
                          axes_moved_in_state=tuple(moved), last_seq=last_seq)


@dataclass(frozen=True)
class RecoveryDecision:
    """What a restarted daemon should do (see :func:`check_against_drives`).

    ``action``: "resume" - build the machine in ``state`` (after journaling ``confirm_usteps``
    as confirmed positions); "wait" - an axis may still be moving: read again when it is at
    rest; "fault" - start in fault with ``reason`` (``position_lost`` if a drive rebooted or
    a counter disagrees). ``last_move_complete``: the recovered motion state's move reached
    its target while the daemon was down: fire its completion trigger (``reached``).
    """

    action: Literal["resume", "wait", "fault"]
    state: State
    reason: str
    position_lost: bool = False
    positions_usteps: Mapping[str, int] = field(default_factory=lambda: types.MappingProxyType({}))
    confirm_usteps: Mapping[str, int] = field(default_factory=lambda: types.MappingProxyType({}))
    last_move_complete: bool = False


_UNSET_STATES = (None, State.disconnected, State.idle)


def _per_axis(value: Any, axis: str, default: Any) -> Any:
    if isinstance(value, Mapping):
        return value.get(axis, default)
    return value


def check_against_drives(recovered: RecoveredState, actual_usteps_by_axis: Mapping[str, int],
                         boot_marker_present: bool | Mapping[str, bool], *, tolerance_usteps: int | Mapping[str, int] = 1,
                         moving_by_axis: Mapping[str, bool] | None = None,
                         config_digest: str | None = None) -> RecoveryDecision:
    """Compare the journal's state with the drives and decide (pure; never moves anything).

    ``boot_marker_present`` (one flag or per axis) is False when a drive lost the marker setup
    wrote into its user variable, i.e. it rebooted and its counter restarted. ``moving_by_axis``
    None means unknown. ``config_digest``, if given, must match the journal's last session.
    """
    positions = types.MappingProxyType({k: int(v) for k, v in actual_usteps_by_axis.items()})
    state = recovered.state

    def decide(action: str, to: State, reason: str, **kw: Any) -> RecoveryDecision:
        return RecoveryDecision(action, to, reason, positions_usteps=positions, **kw)  # type: ignore[arg-type]

    if state in _UNSET_STATES:
        return decide("resume", state or State.disconnected,
                      f"resumed in {(state or State.disconnected).value}: the axes had not been set up")
    assert state is not None
    if config_digest is not None and recovered.config_digest not in (None, config_digest):
        return decide("fault", State.fault, f"configuration changed since the journal was written "
                      f"({recovered.config_digest} -> {config_digest}): check it, then reset")

    def tol_of(name: str) -> int:
        return int(_per_axis(tolerance_usteps, name, 1))

    lost: list[str] = []
    classes: dict[str, str] = {}
    for name, axis in recovered.axes.items():
        tol = tol_of(name)
        if not _per_axis(boot_marker_present, name, False):
            lost.append(f"{name} drive rebooted (boot marker gone)")
            continue
        if name not in positions:
            lost.append(f"no position read for {name}")
            continue
        actual = positions[name]
        conf, pending = axis.confirmed_usteps, axis.pending_usteps
        if not pending:
            if conf is not None and abs(actual - conf) > tol:
                lost.append(f"{name} counter at {actual} usteps, journal confirmed {conf}")
            else:
                classes[name] = "agree"
            continue
        target = pending[-1]
        lo, hi = axis.possible_range_usteps() or (target, target)
        if abs(actual - target) <= tol:
            classes[name] = "complete"
        elif conf is not None and abs(actual - conf) <= tol:
            classes[name] = "not_started"
        elif conf is not None and lo - tol <= actual <= hi + tol:
            moving = None if moving_by_axis is None else moving_by_axis.get(name)
            classes[name] = "interrupted" if moving is False else "maybe_moving"
        else:
            where = f"between {conf} and {target}" if conf is not None else f"at {target}"
            lost.append(f"{name} counter at {actual} usteps, journal says {where}")
    if lost:
        return decide("fault", State.fault, "position lost: " + "; ".join(lost), position_lost=True)

    resolved = {n: positions[n] for n, c in classes.items() if c != "agree"}
    confirm = types.MappingProxyType(resolved)
    if "maybe_moving" in classes.values():
        axes = ", ".join(n for n, c in classes.items() if c == "maybe_moving")
        return decide("wait", state, f"{axes} between the confirmed position and the commanded target: "
                      "read again when the axes are at rest")
    moving_now = [n for n in recovered.axes if moving_by_axis and moving_by_axis.get(n)]
    if moving_now:
        return decide("wait", state, f"{', '.join(moving_now)} moving: read again when the axes are at rest")
    values = set(classes.values())

    def describe(kind: str) -> str:
        return ", ".join(f"{n} at {positions[n]} usteps (commanded {recovered.axes[n].commanded_usteps})"
                         for n, c in classes.items() if c == kind)

    if state is State.fault:
        return decide("resume", state, recovered.fault_reason or "fault (no reason given)", confirm_usteps=confirm)
    if state is State.stopping:
        return decide("resume", state, "resumed in stopping", confirm_usteps=confirm)
    if "interrupted" in values:
        return decide("resume", State.stopping, f"step interrupted in {state.value}: {describe('interrupted')}; "
                      "the operator decides (withdraw, release or jog)", confirm_usteps=confirm)
    if state is State.measuring:
        return decide("resume", State.inserting, "measurement interrupted: measure again",
                      confirm_usteps=confirm, last_move_complete=True)
    if state in MOTION_STATES:
        return _motion_decision(recovered, state, positions, classes, confirm, decide, tol_of)
    return decide("resume", state, f"resumed in {state.value}", confirm_usteps=confirm)


def _motion_decision(recovered: RecoveredState, state: State, positions: Mapping[str, int],
                     classes: Mapping[str, str], confirm: Mapping[str, int],
                     decide: Callable[..., RecoveryDecision], tol_of: Callable[[str], int]) -> RecoveryDecision:
    """The daemon died in a motion state: did that state's moves complete, not start, or stop short?"""
    outcome: dict[str, str] = {}
    for name in recovered.axes_moved_in_state:
        axis = recovered.axes[name]
        kind = classes.get(name, "agree")
        if kind == "agree":  # confirmed since the command: at the target, or stopped short of it
            assert axis.confirmed_usteps is not None and axis.commanded_usteps is not None
            near = abs(axis.confirmed_usteps - axis.commanded_usteps) <= tol_of(name)
            kind = "complete" if near else "short"
        outcome[name] = kind
    kinds = set(outcome.values())
    if not kinds or kinds == {"not_started"}:
        back, trigger = recovered.previous_state, recovered.last_trigger
        if back in REST_STATES:
            return decide("resume", back, f"the {state.value} step had not started: resumed in {back.value}",
                          confirm_usteps=confirm)
        if back in MOTION_STATES and trigger == "reached":  # entered on the previous move's completion
            return decide("resume", back, f"the {state.value} step had not started: resumed in {back.value} "
                          "whose move had completed", confirm_usteps=confirm, last_move_complete=True)
        return decide("resume", State.stopping, f"the {state.value} step had not started",
                      confirm_usteps=confirm)
    if kinds == {"complete"} and state is not State.calibrating:
        return decide("resume", state, f"the {state.value} move completed while the daemon was down",
                      confirm_usteps=confirm, last_move_complete=True)
    detail = ", ".join(f"{n} at {positions.get(n)} usteps ({k}, commanded {recovered.axes[n].commanded_usteps})"
                       for n, k in outcome.items())
    what = "calibration interrupted: withdraw and calibrate again" if state is State.calibrating else (
        f"step interrupted in {state.value}")
    return decide("resume", State.stopping, f"{what}: {detail}; the operator decides (withdraw, release or jog)",
                  confirm_usteps=confirm)
