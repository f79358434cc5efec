"""A flood of clients for a daemon under test: read-only request loops and the seeded fuzzer.

Each flood client and the fuzzer run in their own process (forked), so that they neither share
the GIL with the measuring process nor with each other. The fuzzer is the HIL test's
(tests/hil/test_daemon_faults.py: :func:`malformed_requests` sent by :func:`_fuzz`), run in
rounds until stopped.

    with Flood(socket_path, clients=8, fuzzer_seed=1) as flood:
        ...                        # measure
    stats = flood.stats            # requests, errors, fuzz lines, seconds (after the with block)
"""
from __future__ import annotations

import multiprocessing as mp
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from needlerig.clients.connection import ControlClient
from needlerig.errors import ControlError
from tests.hil.test_daemon_faults import _fuzz, malformed_requests

#: the read-only requests a flood client sends, in turn (both read the drives over the bus)
FLOOD_REQUESTS = ("status", "triggers")
#: arguments of the requests a flood may send; ``auth`` on a Unix socket is answered without the rig
#: (a control flood that loads the daemon's connections but not the bus)
REQUEST_ARGS: dict[str, dict[str, Any]] = {"auth": {"token": "flood"}}


@dataclass
class FloodStats:
    requests: int = 0  # answered requests from the flood clients (ok or error)
    refused: int = 0  # of which answered with an error
    reconnects: int = 0  # connections lost (and made again)
    fuzz_lines: int = 0  # malformed lines the fuzzer sent and had answered
    fuzz_errors: int = 0  # fuzz rounds that failed (connection lost, an answer missing)
    seconds: float = 0.0

    @property
    def rate(self) -> float:
        """Flood requests answered per second (fuzzer lines not counted)."""
        return self.requests / self.seconds if self.seconds > 0 else 0.0

    @property
    def fuzz_rate(self) -> float:
        return self.fuzz_lines / self.seconds if self.seconds > 0 else 0.0


def _client_loop(socket_path: str, stop: Any, out: Any, index: int, names: tuple[str, ...]) -> None:
    requests = refused = reconnects = 0
    client = ControlClient(socket_path, timeout_s=10.0)
    k = index
    try:
        while not stop.is_set():
            try:
                if not client.connected:
                    client.connect()
                name = names[k % len(names)]
                client.request(name, **REQUEST_ARGS.get(name, {}))
                requests += 1
            except ControlError as exc:
                if exc.code in ("unreachable", "timeout"):
                    reconnects += 1
                    client.close()
                    time.sleep(0.01)
                else:
                    requests += 1
                    refused += 1
            k += 1
    finally:
        client.close()
        out.put(("client", requests, refused, reconnects))


def _fuzz_loop(socket_path: str, stop: Any, out: Any, seed: int, lines_per_round: int, rate: float) -> None:
    lines = errors = 0
    path = Path(socket_path)
    r = 0
    t0 = time.monotonic()
    try:
        while not stop.is_set():
            if rate > 0:  # paced: no more than rate lines/s on average
                ahead = t0 + r * lines_per_round / rate - time.monotonic()
                if ahead > 0:
                    stop.wait(ahead)
                    continue
            batch = malformed_requests(lines_per_round, seed=seed + r)
            r += 1
            try:
                replies = _fuzz(path, batch)
            except (OSError, AssertionError, ValueError):
                errors += 1
                time.sleep(0.01)
                continue
            lines += len(replies)
            if any(rep.get("ok") is not False for rep in replies):
                errors += 1  # a malformed line was accepted: the fuzzer's point is that none is
    finally:
        out.put(("fuzz", lines, errors))


class Flood:
    """``clients`` processes each sending ``requests`` (``status``/``triggers``) in turn as fast as
    the daemon answers, and (``fuzzer_seed`` not None) one process sending the seeded fuzzer's
    malformed lines, as fast as they are answered or (``fuzz_rate`` > 0) about that many a second."""

    def __init__(self, socket_path: str | os.PathLike[str], *, clients: int = 8,
                 fuzzer_seed: int | None = 20261213, fuzz_lines_per_round: int = 250,
                 fuzz_rate: float = 0.0, requests: tuple[str, ...] = FLOOD_REQUESTS) -> None:
        ctx = mp.get_context("fork")
        self._stop = ctx.Event()
        self._out = ctx.Queue()
        path = os.fspath(socket_path)
        names = tuple(requests)
        self._procs = [ctx.Process(target=_client_loop, args=(path, self._stop, self._out, i, names),
                                   name=f"flood-{i}", daemon=True) for i in range(clients)]
        if fuzzer_seed is not None:
            args = (path, self._stop, self._out, fuzzer_seed, fuzz_lines_per_round, fuzz_rate)
            self._procs.append(ctx.Process(target=_fuzz_loop, args=args, name="fuzzer", daemon=True))
        self.stats = FloodStats()
        self._t0 = 0.0

    def start(self) -> "Flood":
        self._t0 = time.monotonic()
        for p in self._procs:
            p.start()
        return self

    def stop(self, timeout_s: float = 15.0) -> FloodStats:
        """Stop every process (each finishes the request under way) and sum their counts."""
        if not self._procs:
            return self.stats
        self._stop.set()
        self.stats.seconds = time.monotonic() - self._t0
        deadline = time.monotonic() + timeout_s
        for _ in range(len(self._procs)):
            try:
                item = self._out.get(timeout=max(0.1, deadline - time.monotonic()))
            except Exception:  # queue.Empty: a process did not report (killed below)
                break
            if item[0] == "client":
                self.stats.requests += item[1]
                self.stats.refused += item[2]
                self.stats.reconnects += item[3]
            else:
                self.stats.fuzz_lines += item[1]
                self.stats.fuzz_errors += item[2]
        for p in self._procs:
            p.join(max(0.1, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
                p.join(2.0)
        self._procs = []
        return self.stats

    def __enter__(self) -> "Flood":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


__all__ = ["FLOOD_REQUESTS", "REQUEST_ARGS", "Flood", "FloodStats"]
