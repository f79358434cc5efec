"""Bus throughput: GAP actual position through the real serial code path (pyserial on a pty)
against a fake TMCL module replying at RS-485 wire timing, beside the wire limit and PyTrinamic.

Wire limit: one transaction moves 18 bytes (9 request + 9 reply) of 10 bits each, so at
115200 baud it takes at least 18 * 10 / 115200 s = 1.5625 ms (640 transactions/s).
The fake peer runs in a separate process so that it does not share the GIL with the client.

    .venv/bin/python benchmarks/bus.py [--quick] [--count N] [--baud 115200]
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path
from typing import Callable

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from needlerig.protocol.bus import TmclBus  # noqa: E402
from needlerig.protocol.tmcl import AxisParameter  # noqa: E402
from tests.support.fake_tmcl_peer import FakeTmclPeer  # noqa: E402

POSITION_USTEPS = 123456


def _serve(conn, baud: int | None, echo: bool) -> None:
    with FakeTmclPeer((1,), baud=baud, echo=echo) as peer:
        peer.modules[1].params[(0, AxisParameter.ACTUAL_POSITION)] = POSITION_USTEPS
        conn.send(peer.path)
        conn.recv()  # until told to stop


class PeerProcess:
    """A FakeTmclPeer in a child process; ``path`` is its pty."""

    def __init__(self, baud: int | None, echo: bool = False) -> None:
        ctx = mp.get_context("fork")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, baud, echo), daemon=True)
        self._proc.start()
        self.path: str = self._conn.recv()

    def __enter__(self) -> "PeerProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self._conn.send("stop")
        self._proc.join(timeout=5)


def measure(call: Callable[[], int], count: int, rounds: int = 5) -> dict[str, float]:
    """Rates over ``rounds`` rounds of ``count / rounds`` calls: the best round (least disturbed
    by other load on the machine) and the whole run; latency median and 99th percentile."""
    for _ in range(min(50, count)):  # warm up
        assert call() == POSITION_USTEPS
    times: list[float] = []
    rates: list[float] = []
    per_round = max(1, count // rounds)
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(per_round):
            t = time.perf_counter()
            value = call()
            times.append(time.perf_counter() - t)
            if value != POSITION_USTEPS:
                raise SystemExit(f"wrong value {value} (expected {POSITION_USTEPS})")
        rates.append(per_round / (time.perf_counter() - start))
    times.sort()
    return {"tps": max(rates), "tps_all": len(times) / sum(times),
            "median_ms": statistics.median(times) * 1e3,
            "p99_ms": times[int(0.99 * (len(times) - 1))] * 1e3}


def ours(path: str, echo: str) -> tuple[Callable[[], int], Callable[[], None]]:
    bus = TmclBus(path, echo=echo, timeout_s=0.2)
    return (lambda: bus.get_axis_parameter(1, AxisParameter.ACTUAL_POSITION)), bus.close


def pytrinamic(path: str) -> tuple[Callable[[], int], Callable[[], None]]:
    from pytrinamic.connections.serial_tmcl_interface import SerialTmclInterface

    iface = SerialTmclInterface(path, timeout_s=0.2)
    return (lambda: iface.get_axis_parameter(AxisParameter.ACTUAL_POSITION, 0, module_id=1,
                                             signed=True)), iface.close


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="few transactions (a few seconds)")
    ap.add_argument("--count", type=int, default=None, help="transactions per measurement")
    ap.add_argument("--baud", type=int, default=115200)
    args = ap.parse_args(argv)
    count = args.count or (300 if args.quick else 3000)
    wire_s = 18 * 10 / args.baud
    limit = 1 / wire_s
    print(f"GAP actual position, {count} transactions each, fake peer at {args.baud} baud wire timing "
          f"(separate process, pty)")
    print("tx/s: best of 5 rounds; all: whole run (includes disturbances from other load)")
    print(f"{'':34s} {'tx/s':>8s} {'% wire':>7s} {'all tx/s':>9s} {'median ms':>10s} {'p99 ms':>8s}")
    print(f"{'wire limit (18 bytes * 10 bits)':34s} {limit:8.1f} {100.0:6.1f}% {limit:9.1f} "
          f"{wire_s * 1e3:10.3f} {wire_s * 1e3:8.3f}")
    rows = [
        ("needlerig TmclBus (echo auto)", False, lambda p: ours(p, "auto")),
        ("needlerig TmclBus (echo off)", False, lambda p: ours(p, "off")),
        ("needlerig TmclBus, echoing adapter", True, lambda p: ours(p, "auto")),
        ("PyTrinamic SerialTmclInterface", False, pytrinamic),
    ]
    results = {}
    for name, echo, make in rows:
        with PeerProcess(args.baud, echo=echo) as peer:
            call, close = make(peer.path)
            try:
                r = measure(call, count)
            finally:
                close()
        results[name] = r
        print(f"{name:34s} {r['tps']:8.1f} {100 * r['tps'] / limit:6.1f}% {r['tps_all']:9.1f} "
              f"{r['median_ms']:10.3f} {r['p99_ms']:8.3f}")
    with PeerProcess(None) as peer:
        call, close = ours(peer.path, "auto")
        try:
            r = measure(call, count)
        finally:
            close()
    print(f"{'needlerig TmclBus, no wire delay':34s} {r['tps']:8.1f} {'':7s} {r['tps_all']:9.1f} "
          f"{r['median_ms']:10.3f} {r['p99_ms']:8.3f}"
          "   (code path + pty overhead)")
    best = results["needlerig TmclBus (echo auto)"]["tps"] / limit
    print(f"needlerig at {100 * best:.1f}% of the wire limit (aim >= 90%)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
