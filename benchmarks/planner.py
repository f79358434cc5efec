"""Planner benchmark: our planner beside a plain exhaustive grid search (the paper's method).

For 2, 3, 5 and 7 random targets (free order, any bevel, 400 mm entry range) prints the
median time per plan, the precision of the port reached (final bracket), and the grid
search's time and damage on the same inputs in the same run. The grid search is vectorised
over the grid (0.01 mm) and enumerates every order and branch (about 10 minutes in all for
the full run); with --quick it uses a 0.1 mm grid and, for 7 targets, a sample of the orders
(stated in the output).

    .venv/bin/python benchmarks/planner.py [--quick] [--seed N]
"""
from __future__ import annotations

import argparse
import itertools
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from needlerig.errors import InfeasiblePlanError  # noqa: E402
from needlerig.planner import plan  # noqa: E402
from needlerig.planner.chains import Limits, first_arcs, next_arcs  # noqa: E402

RADIUS_MM = 150.0
RANGE_MM = (-100.0, 300.0)


def grid_search(targets: np.ndarray, step_mm: float, orders) -> tuple[float, float]:
    """Exhaustive: every order, every branch, damage on a 0.01 mm grid (no pruning)."""
    x = np.arange(RANGE_MM[0], RANGE_MM[1] + step_mm / 2, step_mm)
    lane = np.arange(x.size)
    limits = Limits()
    best = math.inf
    for order in orders:
        level = first_arcs(x, lane, tuple(targets[order[0]]), order[0], RADIUS_MM, limits, (1, -1))
        for t in order[1:]:
            level = [c for ch in level for c in next_arcs(ch, tuple(targets[t]), t, RADIUS_MM, limits)]
        for ch in level:
            best = min(best, float(ch.damage.min()))
    return best, step_mm


def random_targets(rng, n: int) -> np.ndarray:
    while True:
        t = np.column_stack([rng.uniform(50, 150, n), rng.uniform(20, 100, n)])
        d = np.hypot(*(t[:, None, :] - t[None, :, :]).transpose(2, 0, 1))
        if n == 1 or d[np.triu_indices(n, 1)].min() > 5.0:
            return t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer inputs, coarser grid search")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    cases = {2: 10, 3: 10, 5: 5, 7: 3} if not args.quick else {2: 3, 3: 3, 5: 2, 7: 1}
    grid_step = 0.01 if not args.quick else 0.1
    aims = {3: 0.020, 5: 0.5, 7: 10.0}
    print(f"radius {RADIUS_MM} mm, entry range {RANGE_MM} mm, free order, any bevel; "
          f"grid search step {grid_step} mm")
    print(f"{'n':>2} {'plans':>5} {'median s':>9} {'max s':>7} {'aim s':>6} {'x bracket mm':>12} "
          f"{'grid s':>8} {'grid orders':>11} {'worse than grid':>15}")
    for n, count in cases.items():
        times, brackets, grid_times, worse, orders_used = [], [], [], 0, ""
        for _ in range(count):
            targets = random_targets(rng, n)
            t0 = time.perf_counter()
            try:
                p = plan(targets, RADIUS_MM, entry_range_mm=RANGE_MM)
                damage = p.tissue_damage_mm
                brackets.append(p.extras["x_precision_mm"])
            except InfeasiblePlanError:
                damage = math.inf
            times.append(time.perf_counter() - t0)
            all_orders = list(itertools.permutations(range(n)))
            if n <= 5 or not args.quick:
                orders = all_orders
                orders_used = "all"
            else:
                # the full exhaustive search is out of reach: compare on the orders our optimum
                # uses plus random others (the comparison is then a lower bound on grid quality)
                chosen = [tuple(t - 1 for t in p.order)] if math.isfinite(damage) else []
                picks = rng.choice(len(all_orders), size=min(len(all_orders), 30), replace=False)
                orders = chosen + [all_orders[i] for i in picks]
                orders_used = f"{len(orders)}/{len(all_orders)}"
            t0 = time.perf_counter()
            grid_best, _ = grid_search(targets, grid_step, orders)
            grid_times.append(time.perf_counter() - t0)
            if damage > grid_best + 1e-9:
                worse += 1
        med = statistics.median(times)
        bracket = max(brackets) if brackets else float("nan")
        print(f"{n:>2} {count:>5} {med:>9.4f} {max(times):>7.3f} {aims.get(n, float('nan')):>6} "
              f"{bracket:>12.1e} {statistics.median(grid_times):>8.2f} {orders_used:>11} {worse:>15}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
