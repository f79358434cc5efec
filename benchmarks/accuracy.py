"""Accuracy of the whole procedure on the emulated rig: open loop vs closed loop.

N seeded procedures (default 100), each with a random set of 3 targets and disturbances like
the paper's rig: the true radius 5 to 10 % off the nominal value (either way), port placement
error sigma 0.5 mm, insertion angle error sigma 0.33 deg, curvature noise. Each seed runs twice
on an identical emulator, open loop (the paper's procedure) and closed loop (re-planning and
mid-course correction), through the real serial client code (tmclsim://) on a stepped clock.
Errors are distances from each target to the TRUE tip when the needle stopped there.

    .venv/bin/python benchmarks/accuracy.py            # 100 procedures x 2
    .venv/bin/python benchmarks/accuracy.py --quick    # 5 procedures x 2, a few seconds
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

NOMINAL_RADIUS_MM = 60.0
PAPER_OPEN_LOOP_MM = (0.43, 2.73)


def random_case(seed: int, nominal_mm: float = NOMINAL_RADIUS_MM) -> dict:
    """Targets and disturbances of procedure ``seed`` (deterministic)."""
    from needlerig.errors import PlanError
    from needlerig.planner import Constraints, plan

    rng = np.random.default_rng(10_000 + seed)
    off = rng.uniform(0.05, 0.10) * rng.choice([-1.0, 1.0])
    while True:
        targets = [(float(rng.uniform(70.0, 150.0)), float(rng.uniform(35.0, 95.0))) for _ in range(3)]
        if min(math.dist(a, b) for i, a in enumerate(targets) for b in targets[i + 1:]) < 8.0:
            continue
        try:
            plan(targets, nominal_mm * (1 + off), entry_range_mm=(20.0, 230.0),
                 constraints=Constraints(entry_range_mm=(20.0, 230.0), max_depth_mm=140.0,
                                         min_turn_depth_mm=2.0))
        except PlanError:
            continue
        return {"targets": targets, "true_radius_mm": nominal_mm * (1 + off), "nominal_radius_mm": nominal_mm,
                "seed": seed}


def run_case(case: dict, closed_loop: bool) -> dict:
    from needlerig.procedure.emulated import Disturbances, apply_disturbances, run_on_emulator
    from needlerig.rig_config import load_rig_config

    config = load_rig_config(Path(__file__).resolve().parents[1] / "examples" / "sim.yaml")
    config = apply_disturbances(config, Disturbances(true_radius_mm=case["true_radius_mm"],
                                                     placement_sigma_mm=0.5, angle_sigma_deg=0.33,
                                                     curvature_noise=0.01, seed=case["seed"]))
    config = config.with_procedure(closed_loop=closed_loop, nominal_radius_mm=case["nominal_radius_mm"])
    config = config.with_sim(replace(config.sim, faults=replace(config.sim.faults, seed=case["seed"])))
    t0 = time.perf_counter()
    try:
        report, _, _ = run_on_emulator(config, targets_mm=case["targets"], transport="inprocess")
    except Exception as exc:  # a failed procedure is a result, not a crash of the benchmark
        return {"ok": False, "reason": f"{type(exc).__name__}: {exc}", "errors": [],
                "wall_s": time.perf_counter() - t0}
    errors = [e for e in report.errors_mm if e is not None]
    return {"ok": report.complete, "reason": report.fault_reason, "errors": errors, "turns": report.turns,
            "extra_turns": report.extra_turns, "damage_mm": report.tissue_damage_mm,
            "planned_damage_mm": report.planned_damage_mm, "wall_s": time.perf_counter() - t0}


def _job(args: tuple[dict, bool]) -> dict:
    return run_case(*args)


def summarise(name: str, results: list[dict]) -> str:
    errs = [e for r in results for e in r["errors"]]
    ok = sum(1 for r in results if r["ok"])
    if not errs:
        return f"{name:<12} no target reached ({len(results) - ok} procedures failed)"
    per_max = [max(r["errors"]) for r in results if r["errors"]]
    extra = sum(r.get("extra_turns", 0) for r in results if r["ok"])
    dmg = [r["damage_mm"] - r["planned_damage_mm"] for r in results if r["ok"] and r.get("planned_damage_mm")]
    return (f"{name:<12} {ok:>3}/{len(results)} complete  error max {max(errs):6.3f} mm  median "
            f"{statistics.median(errs):6.3f} mm  mean {statistics.fmean(errs):6.3f}  p95 "
            f"{float(np.percentile(errs, 95)):6.3f}  worst-per-procedure median "
            f"{statistics.median(per_max):6.3f}  "
            f"turns {statistics.fmean([r['turns'] for r in results if r['ok']]):.2f} "
            f"(+{extra / max(ok, 1):.2f} by correction)  extra damage "
            f"{round(statistics.fmean(dmg), 2) + 0.0 if dmg else 0.0:.2f} mm")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5 procedures (a few seconds)")
    ap.add_argument("-n", type=int, default=None, help="number of procedures (default 100)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--nominal-radius", type=float, default=NOMINAL_RADIUS_MM,
                    help=f"the needle's nominal radius in mm (default {NOMINAL_RADIUS_MM:g}; "
                         f"the paper's needles: 125-157)")
    args = ap.parse_args(argv)
    n = args.n if args.n is not None else (5 if args.quick else 100)
    cases = [random_case(seed, args.nominal_radius) for seed in range(n)]
    jobs = [(c, loop) for c in cases for loop in (False, True)]
    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(args.jobs) as pool:
            results = list(pool.map(_job, jobs))
    else:
        results = [_job(j) for j in jobs]
    wall = time.perf_counter() - t0
    open_r, closed_r = results[0::2], results[1::2]
    print(f"accuracy on the emulated rig: {n} procedures x 3 targets, "
          f"true radius 5-10% off {args.nominal_radius:g} mm, "
          f"placement sigma 0.5 mm / 0.33 deg, curvature noise 0.01 (errors: target to true tip)")
    print(summarise("open loop", open_r))
    print(summarise("closed loop", closed_r))
    print(f"paper's open-loop experiments: {PAPER_OPEN_LOOP_MM[0]}..{PAPER_OPEN_LOOP_MM[1]} mm; "
          f"aim closed loop max <= 0.5 mm, median <= 0.2 mm")
    failed = [(c["seed"], r["reason"]) for c, r in zip(cases, closed_r) if not r["ok"]]
    failed += [(c["seed"], "open: " + str(r["reason"])) for c, r in zip(cases, open_r) if not r["ok"]]
    for seed, reason in failed[:10]:
        print(f"  seed {seed}: {reason}")
    worst = sorted(((max(r["errors"]), c["seed"]) for c, r in zip(cases, closed_r) if r["errors"]),
                   reverse=True)[:3]
    print("closed loop, worst procedures: " + ", ".join(f"seed {s} {e:.3f} mm" for e, s in worst))
    print(f"wall time {wall:.1f} s ({wall / len(jobs):.2f} s per procedure, {args.jobs} worker(s))")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
