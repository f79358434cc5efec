"""Clocks: every sleep and timeout in needlerig goes through one of these.

``MonotonicClock`` is real time. ``FakeClock`` is simulated time that only moves when a
test calls :meth:`FakeClock.advance` (or when code sleeps on it, which advances it at once).
``ScaledClock`` runs simulated time faster than real time by a factor.
All times are in seconds.
"""
from __future__ import annotations

import os
import signal
import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Current time in seconds (monotonic)."""

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds`` of this clock's time."""


class MonotonicClock:
    """Real time from ``time.monotonic``."""

    def now(self) -> float:
        return time.monotonic()

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)


class ScaledClock:
    """Simulated time running ``factor`` times faster than real time (factor > 0)."""

    def __init__(self, factor: float) -> None:
        if not factor > 0:
            raise ValueError(f"clock factor must be > 0, got {factor!r}")
        self.factor = float(factor)
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.factor

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds / self.factor)


class FakeClock:
    """Steppable simulated time. ``sleep`` advances the clock instead of waiting."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError(f"cannot advance a clock by a negative time, got {seconds!r}")
        with self._lock:
            self._t += seconds

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self.advance(seconds)


class SignalStop:
    """Sets ``stop`` (a threading.Event) when one of ``signals`` arrives, without a lock in the handler.

    A Python signal handler runs between two bytecodes of the main thread, which may hold the lock of
    the Event's Condition at that moment (Event.wait takes it again when a timed wait ends), and
    Event.set takes the same lock: a handler that sets the Event itself can hang the process for ever
    (``needlerig rig`` was found so after SIGTERM, its daemon and emulator still running). Here the
    handler only records the signal (``caught``) and writes a byte to a pipe; a thread that reads the
    pipe sets the Event. ``install`` (main thread only) and ``restore``, or use it as a context."""

    def __init__(self, stop: threading.Event, signals: tuple[int, ...] | None = None) -> None:
        self.stop = stop
        self.signals = signals if signals is not None else (signal.SIGINT, signal.SIGTERM)
        self.caught: list[int] = []
        self._previous: dict[int, object] = {}
        self._pipe: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None

    def install(self) -> "SignalStop":
        r, w = os.pipe()
        os.set_blocking(w, False)
        self._pipe = (r, w)
        self._thread = threading.Thread(target=self._watch, args=(r,), name="signal-stop", daemon=True)
        self._thread.start()
        self._previous = {sig: signal.signal(sig, self._handle) for sig in self.signals}
        return self

    def _handle(self, signum: int, _frame: object) -> None:
        self.caught.append(signum)
        if self._pipe is not None:
            try:
                os.write(self._pipe[1], b"s")
            except OSError:  # full (a byte already waits) or closed (restoring)
                pass

    def _watch(self, r: int) -> None:
        while True:
            try:
                data = os.read(r, 64)
            except OSError:
                return
            if not data:
                return
            self.stop.set()

    def restore(self) -> None:
        """The previous handlers back; the pipe and its thread closed."""
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)  # type: ignore[arg-type]
        self._previous = {}
        if self._pipe is not None:
            r, w = self._pipe
            self._pipe = None
            os.close(w)  # the thread reads the end
            if self._thread is not None:
                self._thread.join(1.0)
            os.close(r)

    def __enter__(self) -> "SignalStop":
        return self.install()

    def __exit__(self, *exc: object) -> None:
        self.restore()
