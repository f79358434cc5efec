"""The process-level crash sweep (issue 13): kill -9 the daemon at every kind of point and restart it.

Each crash point runs on a fresh emulator (``needlerig sim-firmware --pty --camera-http``, scaled
clock) and daemon (``needlerig daemon``), each in its own process, with the issue's three targets
(70,40) (85,55) (100,45) mm. The daemon is killed (SIGKILL) right after a journal record of each
type, at a seeded early and late moment of each kind of move (calibration, the split insertion and
its mid-course finish, the rotations, the insertions, the retractions, the withdrawal), during a
measurement, and a second time during the recovery's own first move or its start-up. After each
kill it is restarted at once and checked: the journal before the kill is an unchanged prefix,
nothing moves without a trigger, the plan is kept; then the offered triggers are fired to ``done``
and every target must be within 0.5 mm of the emulator's true tip. See tests/support/crash.py.

    .venv/bin/python benchmarks/crash_sweep.py               # every point (~15 min on 2 cores)
    .venv/bin/python benchmarks/crash_sweep.py --quick       # the pytest subset (~40 s)
    .venv/bin/python benchmarks/crash_sweep.py --list        # the points and their moments
    .venv/bin/python benchmarks/crash_sweep.py --only retract --keep out/crash   # keep journals, logs
    .venv/bin/python benchmarks/crash_sweep.py --only 'insert' --repeat 5         # seeds 1..5: races
    .venv/bin/python benchmarks/crash_sweep.py --settle      # restart once the drives rest (by hand)

Prints a table (crash point, the record it matched, the fraction of the move or the records written
after it, the journal's state, the state the restarted daemon came up in, completed, worst true
error), the failures with their details, and "completed N/M" and "passed N/M". Exits 1 unless
every point passed.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.support.crash import (  # noqa: E402
    DEFAULT_FACTOR,
    QUICK,
    TOLERANCE_MM,
    Point,
    PointResult,
    build_points,
    failures,
    notes,
    run_point,
    table,
)


def _run(args: tuple[str, int, float, str | None, bool, bool]) -> PointResult:
    name, seed, factor, keep, settle, tag = args
    point = build_points(seed)[name]
    point = Point(f"{name} [seed {seed}]" if tag else name, point.moments, factor)
    return run_point(point, keep=None if keep is None else Path(keep), settle=settle)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="only the pytest subset")
    ap.add_argument("--only", metavar="REGEX", help="only the points whose name matches")
    ap.add_argument("--seed", type=int, default=1, help="seed of the moments (fractions, delays)")
    ap.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="run each point N times, with seeds SEED..SEED+N-1 (races show up)")
    ap.add_argument("--settle", action="store_true",
                    help="restart once the drives are at rest (as by hand), not at once (as a supervisor)")
    ap.add_argument("--factor", type=float, default=DEFAULT_FACTOR, help="the emulator's time factor")
    ap.add_argument("--jobs", type=int, default=1, help="points run at once (each: 2 processes)")
    ap.add_argument("--keep", metavar="DIR", help="copy each point's journal, config and logs here")
    ap.add_argument("--json", metavar="FILE", help="write the results as JSON")
    ap.add_argument("--list", action="store_true", help="list the points and exit")
    args = ap.parse_args(argv)

    points = build_points(args.seed)
    names = list(QUICK) if args.quick else list(points)
    if args.only:
        names = [n for n in names if re.search(args.only, n)]
    if args.list:
        for n in names:
            print(f"{n:55s} " + " ; then ".join(m.label for m in points[n].moments))
        return 0
    if not names:
        print("no crash point matches", file=sys.stderr)
        return 2
    if args.keep:
        Path(args.keep).mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    seeds = range(args.seed, args.seed + max(1, args.repeat))
    work = [(n, s, args.factor, args.keep, args.settle, args.repeat > 1) for n in names for s in seeds]
    results: list[PointResult] = []
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            for r in pool.map(_run, work):
                results.append(r)
                print(f"  {r.name}: {'ok' if r.passed else 'FAIL'} ({r.seconds:.1f} s)", file=sys.stderr)
    else:
        for w in work:
            r = _run(w)
            results.append(r)
            print(f"  {r.name}: {'ok' if r.passed else 'FAIL'} ({r.seconds:.1f} s)", file=sys.stderr)
    print(f"crash sweep: {len(results)} runs, seed {args.seed}"
          + (f"..{args.seed + args.repeat - 1}" if args.repeat > 1 else "")
          + f", emulator time x{args.factor:g}, restart {'at rest' if args.settle else 'at once'}, "
          f"tolerance {TOLERANCE_MM} mm (true tip), {time.monotonic() - t0:.0f} s")
    print()
    for line in table(results):
        print(line)
    bad = [r for r in results if not r.passed]
    if bad:
        print()
        for line in failures(results):
            print(line)
    extra = list(notes(results))
    if extra:
        print()
        print("\n".join(extra))
    print()
    completed = sum(r.completed for r in results)
    passed = sum(r.passed for r in results)
    print(f"completed {completed}/{len(results)}")
    print(f"passed {passed}/{len(results)} (completed, and the prefix, stillness and plan checks held)")
    if args.json:
        Path(args.json).write_text(json.dumps([r.to_dict() for r in results], indent=1))
    return 0 if passed == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
