"""The procedure's journal: append-only JSON lines with fsync, read back after a crash.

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

Notes the procedure writes before any move of an insertion step (:data:`INSERT_NOTE`) and of its
mid-course finish (:data:`FINISH_NOTE`) hold their absolute targets, and every executed step is an
``executed`` note (:data:`EXECUTED_NOTE`): ``needlerig.procedure.recovery.resume`` rebuilds an interrupted
step from them.

Writing: :meth:`Journal.open` opens with ``O_APPEND``, takes an exclusive ``flock`` (one writer),
fsyncs the directory when it creates the file, and cuts a torn tail left by a power loss (noting
what it cut) so that new lines never glue onto a partial one. Each append writes one full line
and fsyncs before returning: a caller that sends a move only after :meth:`Journal.commanded`
returned can rely on the journal knowing about it. Values are made JSON-safe by
:func:`needlerig.jsonable.to_jsonable` (a non-finite float is written as null).

Reading: :func:`parse_journal` ignores a torn last line (no newline, or an undecodable last line)
and raises :class:`~needlerig.errors.JournalCorrupt` naming the line number for anything wrong
earlier. What the records mean after a restart is ``needlerig.procedure.recovery.resume``'s job.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import threading
import time
import types
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from needlerig.errors import JournalCorrupt, JournalError
from needlerig.jsonable import to_jsonable
from needlerig.procedure.machine import Refusal, StateChange
from needlerig.procedure.states import State

__all__ = [
    "CAMERA_NOTE", "EXECUTED_NOTE", "FINISH_NOTE", "INSERT_NOTE", "REENTRY_NOTE", "REFERENCE_NOTE", "Journal",
    "JournalContents", "JournalTail", "Record", "Tail", "config_digest", "parse_journal", "read_journal",
    "tail",
]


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
_RESERVED = ("seq", "wall_time_s", "type")
_STEP_STATUS = ("started", "done")
#: note texts the procedure writes: the absolute targets of an insertion step (before any of its
#: moves), of its mid-course finish, and each executed step (see needlerig.procedure.recovery.resume)
INSERT_NOTE = "insert segments"
FINISH_NOTE = "mid-course finish"
EXECUTED_NOTE = "executed"
#: the note that the needle-free reference frame of an alignment was saved next to the journal
REFERENCE_NOTE = "reference frame saved"
#: the note of a measured camera calibration: ``file`` (camera.yaml), ``rms_px``, ``rms_mm``,
#: ``poses``, ``port_line``: a restarted controller loads the camera from ``file``
CAMERA_NOTE = "camera calibrated"
#: the note of a re-entry decided at a mid-course measurement (``reason``, ``damage_mm`` of the
#: insertion withdrawn): a restarted controller plans again once the needle is out
REENTRY_NOTE = "re-entry"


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
        return (json.dumps(obj, separators=(",", ":"), ensure_ascii=True,
                           allow_nan=False) + "\n").encode("ascii")

    @classmethod
    def from_line(cls, raw: bytes, line: int) -> "Record":
        """Decode one line (without its newline); ValueError says why it is not a record."""
        obj, problem = _decode(raw)
        if obj is None:
            raise ValueError(problem)
        return cls.from_object(obj, line)

    @classmethod
    def from_object(cls, obj: dict[str, Any], line: int) -> "Record":
        """A decoded JSON object as a record; ValueError says why it is not one."""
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


def _decode(raw: bytes) -> tuple[dict[str, Any] | None, str]:
    """(the JSON object of one line, "") or (None, why it cannot be decoded): a line that is not even
    a JSON object is what a torn write leaves; a decodable one that is not a record is damage."""
    try:
        obj = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        return None, f"not UTF-8 ({exc.reason} at byte {exc.start})"
    except json.JSONDecodeError as exc:
        return None, f"not JSON ({exc.msg} at column {exc.colno})"
    if not isinstance(obj, dict):
        return None, f"not a JSON object ({type(obj).__name__})"
    return obj, ""


@dataclass(frozen=True)
class JournalContents:
    """The decoded records, the length of the valid prefix in bytes, and any torn tail cut off."""

    records: tuple[Record, ...]
    good_length: int
    torn_tail: bytes = b""

    @property
    def last_seq(self) -> int:
        return self.records[-1].seq if self.records else 0


def parse_journal(data: bytes, *, source: str = "journal") -> JournalContents:
    """Decode a whole journal. A torn last line is ignored; earlier damage raises JournalCorrupt."""
    records: list[Record] = []
    offset = 0
    lines = data.split(b"\n")
    fragment = lines.pop()  # b"" when the data ends with a newline
    for index, raw in enumerate(lines):
        number = index + 1
        is_last = index == len(lines) - 1 and not fragment
        obj, problem = _decode(raw)
        if obj is None:
            if is_last:  # power loss: the last line was never completely written
                return JournalContents(tuple(records), offset, raw + b"\n")
            raise JournalCorrupt(f"{source}: line {number}: {problem}", number)
        try:
            record = Record.from_object(obj, number)
            expected = records[-1].seq + 1 if records else None
            if expected is not None and record.seq != expected:
                raise ValueError(f"sequence number {record.seq} follows {records[-1].seq}")
            if expected is None and record.seq < 1:
                raise ValueError(f"sequence number {record.seq} < 1")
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


@dataclass(frozen=True)
class Tail:
    """What :func:`tail` read: the complete ``lines`` (without their newline), the ``offset`` to read
    on from and the ``partial`` line after them (give both to the next call)."""

    lines: list[bytes]
    offset: int
    partial: bytes = b""


def tail(path: str | Path, offset: int | None = None, partial: bytes = b"", *,
         back_bytes: int | None = None, max_bytes: int | None = None) -> Tail:
    """The complete lines appended to a journal file since ``offset`` (a reader's view while the
    writer appends: no lock taken). ``offset`` None: from the start, or with ``back_bytes`` from that
    many bytes before the end (the first, cut line skipped); with ``back_bytes``, a file shorter than
    ``offset`` (a new journal) is read afresh the same way. ``max_bytes``: read at most this much at
    a time (the rest comes with the next call). No file: nothing read."""
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            skip_first = False
            if offset is None or (back_bytes is not None and size < offset):
                offset = 0 if back_bytes is None else max(0, size - back_bytes)
                partial = b""
                skip_first = offset > 0
            f.seek(offset)
            data = f.read(-1 if max_bytes is None else max(0, min(size - offset, max_bytes)))
    except FileNotFoundError:
        return Tail([], offset or 0, partial)
    *lines, rest = (partial + data).split(b"\n")
    if skip_first and lines:
        lines.pop(0)
    return Tail(lines, offset + len(data), rest)


class JournalTail:
    """The last ``n`` records of a journal file as dicts, read with :func:`tail` as it grows (from
    ``back_bytes`` before the end at first; never the writer's lock; undecodable lines skipped)."""

    def __init__(self, path: str | Path | None, n: int, *, back_bytes: int = 64 * 1024) -> None:
        self.path = Path(path) if path else None
        self.records: deque[dict[str, Any]] = deque(maxlen=n)
        self.back_bytes = back_bytes
        self._offset: int | None = None
        self._partial = b""

    def poll(self) -> bool:
        """Read what was appended; True if new records came."""
        if self.path is None:
            return False
        try:
            read = tail(self.path, self._offset, self._partial, back_bytes=self.back_bytes,
                        max_bytes=4 * self.back_bytes)
        except OSError:
            return False
        if read.offset == self._offset and not read.lines:
            return False
        self._offset, self._partial = read.offset, read.partial[-self.back_bytes:]
        new = False
        for line in read.lines:
            try:
                rec = json.loads(line)
            except (ValueError, UnicodeDecodeError):
                continue
            if isinstance(rec, dict):
                self.records.append(rec)
                new = True
        return new


def config_digest(config: Any) -> str:
    """``sha256:<hex>`` of a config (bytes, a mapping or a dataclass) in canonical JSON."""
    if isinstance(config, (bytes, bytearray)):
        data = bytes(config)
    else:
        data = json.dumps(to_jsonable(config), sort_keys=True, separators=(",", ":")).encode("utf-8")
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
        safe = to_jsonable(fields)
        problem = _check_fields(record_type, safe)
        if problem:
            raise JournalError(problem)
        with self._lock:
            if self._fd is None:
                raise JournalError(f"{self.path}: journal is closed")
            record = Record(self._next_seq, float(self._wall_clock()), record_type,
                            types.MappingProxyType(safe))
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
        return self.append("transition", trigger=trigger,
                           **{"from": _state_name(source), "to": _state_name(dest)},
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
