"""Planner benchmark: our planner beside an independent exhaustive grid search (the paper's method).

1. Empty tissue: 2, 3, 5 and 7 random targets (free order, any bevel, 400 mm entry range): the
   median time per plan, the precision of the port reached (final bracket), and the grid
   search's time and damage on the same inputs in the same run.
2. Obstacles: 3 targets with 5 obstacles and 5 targets with 10 (circles and simple polygons,
   convex or not, between the targets; clearance 1 mm): the same figures, and every plan's track
   checked by the independent integrator (sampled every 0.05 mm) against the clearance.
3. Radius tolerance: the damage paid for --radius-tolerance 5 against 0 on the obstacle scenes,
   each tolerant plan run by the independent integrator at 11 radii across the band.

The baseline is ``tests/support/grid_search.grid_search_obstacles``: numpy over the port grid,
every order and branch of the paper's method (turning points on the most recent arc only, a subset
of the planner's), obstacles checked by sampling each arc conservatively (clearance + half the
sample spacing), and nothing of ``needlerig.planner`` in it: a planner missing a branch would be
worse than it. Grid step 0.01 mm in empty tissue and 0.05 mm with obstacles (0.1 / 0.2 with
--quick); for 7 targets only the planner's order and 30 random others are searched (stated).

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

from needlerig.errors import InfeasiblePlanError, PlanError  # noqa: E402
from needlerig.planner import Constraints, plan  # noqa: E402
from needlerig.planner.obstacles import Circle, Polygon  # noqa: E402
from tests.support.grid_search import grid_search_obstacles  # noqa: E402
from tests.support.needle_model import sampled_clearance  # noqa: E402

RADIUS_MM = 150.0
RANGE_MM = (-100.0, 300.0)
CLEARANCE_MM = 1.0


def random_targets(rng, n: int) -> np.ndarray:
    while True:
        t = np.column_stack([rng.uniform(50, 150, n), rng.uniform(20, 100, n)])
        d = np.hypot(*(t[:, None, :] - t[None, :, :]).transpose(2, 0, 1))
        if n == 1 or d[np.triu_indices(n, 1)].min() > 5.0:
            return t


def random_obstacles(rng, targets: np.ndarray, m: int) -> tuple:
    """``m`` obstacles, circles and polygons alternately (radius 2-6 mm, polygons 4-6 vertices of
    radius 3-8 mm, some not convex), centred between the targets, none within the clearance + 1 mm
    of a target."""
    out: list = []
    while len(out) < m:
        c = np.array([rng.uniform(30, 170), rng.uniform(10, 110)])
        if len(out) % 2 == 0:
            ob = Circle((float(c[0]), float(c[1])), float(rng.uniform(2, 6)))
        else:
            k = int(rng.integers(4, 7))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = rng.uniform(3, 8, k)
            try:
                ob = Polygon(tuple((float(c[0] + a * math.cos(b)), float(c[1] + a * math.sin(b)))
                                   for a, b in zip(rad, ang)))
            except PlanError:
                continue
        if min(float(ob.point_distance(x, y)) for x, y in targets) >= CLEARANCE_MM + 1.0:
            out.append(ob)
    return tuple(out)


def timed_plan(targets, obstacles=(), tolerance=0.0):
    cons = Constraints(obstacles=obstacles, clearance_mm=CLEARANCE_MM, radius_tolerance=tolerance)
    t0 = time.perf_counter()
    try:
        p = plan(targets, RADIUS_MM, entry_range_mm=RANGE_MM, constraints=cons)
    except InfeasiblePlanError:
        p = None
    return p, time.perf_counter() - t0


def orders_for(rng, n: int, p, sample: bool):
    all_orders = list(itertools.permutations(range(n)))
    if not sample:
        return all_orders, "all"
    chosen = [tuple(t - 1 for t in p.order)] if p is not None else []
    picks = rng.choice(len(all_orders), size=min(len(all_orders), 30), replace=False)
    orders = chosen + [all_orders[i] for i in picks]
    return orders, f"{len(orders)}/{len(all_orders)}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer inputs, coarser grid search")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    free_cases = {2: 10, 3: 10, 5: 5, 7: 3} if not args.quick else {2: 3, 3: 3, 5: 2, 7: 1}
    obstacle_cases = {(3, 5): 10, (5, 10): 5} if not args.quick else {(3, 5): 4, (5, 10): 2}
    free_step = 0.01 if not args.quick else 0.1
    obstacle_step = 0.05 if not args.quick else 0.2
    aims = {3: 0.020, 5: 0.5, 7: 10.0, (3, 5): 0.030, (5, 10): 1.0}
    print(f"radius {RADIUS_MM} mm, entry range {RANGE_MM} mm, free order, any bevel, seed {args.seed}; "
          f"clearance {CLEARANCE_MM} mm")
    print(f"baseline: independent grid search, step {free_step} mm (empty tissue), {obstacle_step} mm "
          "(obstacles, arcs sampled every 0.1 mm)")
    head = (f"{'targets':>7} {'obst':>4} {'plans':>5} {'median s':>9} {'max s':>7} {'aim s':>6} "
            f"{'x bracket mm':>12} {'grid s':>8} {'grid orders':>11} {'worse than grid':>15} "
            f"{'clear viol':>10}")
    print(head)
    tolerant_scenes = []
    for key, count in list(free_cases.items()) + list(obstacle_cases.items()):
        n, m = (key, 0) if isinstance(key, int) else key
        times, brackets, grid_times, worse, violations, used = [], [], [], 0, 0, ""
        for _ in range(count):
            targets = random_targets(rng, n)
            obstacles = random_obstacles(rng, targets, m) if m else ()
            p, dt = timed_plan(targets, obstacles)
            times.append(dt)
            damage = p.tissue_damage_mm if p is not None else math.inf
            if p is not None:
                brackets.append(p.extras["x_precision_mm"])
                if obstacles:
                    clear, _low = sampled_clearance(p.to_dict(), obstacles, spacing_mm=0.05)
                    violations += clear < CLEARANCE_MM - 1e-6
            orders, used = orders_for(rng, n, p, sample=n >= 7)
            t0 = time.perf_counter()
            step = free_step if not m else obstacle_step
            grid_best = grid_search_obstacles(targets, RADIUS_MM, *RANGE_MM, step, obstacles=obstacles,
                                              clearance_mm=CLEARANCE_MM if m else 0.0, orders=orders,
                                              sample_mm=0.1)[0]
            grid_times.append(time.perf_counter() - t0)
            worse += damage > grid_best + 1e-9
            if m and n == 3:
                tolerant_scenes.append((targets, obstacles, p))
        bracket = max(brackets) if brackets else float("nan")
        print(f"{n:>7} {m:>4} {count:>5} {statistics.median(times):>9.4f} {max(times):>7.3f} "
              f"{aims.get(key, float('nan')):>6} {bracket:>12.1e} {statistics.median(grid_times):>8.2f} "
              f"{used:>11} {worse:>15} {violations if m else '-':>10}")
    # the damage paid for a radius tolerance of 5 %
    paid, paid_pct, t_tol, lost, band_viol, band_worst = [], [], [], 0, 0, []
    for targets, obstacles, p0 in tolerant_scenes:
        if p0 is None:
            continue
        p5, dt = timed_plan(targets, obstacles, tolerance=0.05)
        t_tol.append(dt)
        if p5 is None:
            lost += 1
            continue
        paid.append(p5.tissue_damage_mm - p0.tissue_damage_mm)
        paid_pct.append(100.0 * paid[-1] / p0.tissue_damage_mm)
        band_worst.append(p5.worst_clearance_mm)
        d = p5.to_dict()
        for r in np.linspace(RADIUS_MM * 0.95, RADIUS_MM * 1.05, 11):
            clear, low = sampled_clearance(d, obstacles, radius_mm=float(r), spacing_mm=0.05)
            band_viol += (clear < CLEARANCE_MM - 1e-6) or (low < -1e-6)
    if paid:
        print(f"radius tolerance 5 % vs 0 on {len(paid)} scenes of 3 targets + 5 obstacles: damage paid "
              f"median {statistics.median(paid):.2f} mm ({statistics.median(paid_pct):.1f} %), max "
              f"{max(paid):.2f} mm ({max(paid_pct):.1f} %); infeasible with the tolerance {lost}; "
              f"median time {statistics.median(t_tol):.3f} s; worst band clearance min "
              f"{min(band_worst):.3f} mm; violations at 11 radii by the independent integrator {band_viol}")
    tolerance_tight(rng, 6 if not args.quick else 3)
    return 0


def tolerance_tight(rng, count: int) -> None:
    """Scenes where the tolerance must act: a 3 mm disc 0.3 mm outside the clearance of the empty-tissue
    optimum's longest arc (at 60 % of its length, on its outer side): the nominal optimum may keep its
    track, a needle 5 % off would not."""
    paid, pct, viol, lost = [], [], 0, 0
    while len(paid) + lost < count:
        targets = random_targets(rng, 3)
        p_free, _ = timed_plan(targets)
        if p_free is None:
            continue
        arc = max(p_free.arcs(), key=lambda a: a.length_mm)
        px, py = arc.point_at(0.6 * arc.length_mm)
        cx, cy = arc.center_mm
        u = np.array([px - cx, py - cy]) / math.hypot(px - cx, py - cy)
        off = CLEARANCE_MM + 0.3 + 3.0
        disc = Circle((float(px + off * u[0]), float(py + off * u[1])), 3.0)
        if min(float(disc.point_distance(x, y)) for x, y in targets) < CLEARANCE_MM + 1.0:
            continue
        p0, _ = timed_plan(targets, (disc,))
        p5, _ = timed_plan(targets, (disc,), tolerance=0.05)
        if p0 is None or p5 is None:
            lost += p0 is not None
            continue
        paid.append(p5.tissue_damage_mm - p0.tissue_damage_mm)
        pct.append(100.0 * paid[-1] / p0.tissue_damage_mm)
        for r in np.linspace(RADIUS_MM * 0.95, RADIUS_MM * 1.05, 11):
            clear, low = sampled_clearance(p5.to_dict(), (disc,), radius_mm=float(r), spacing_mm=0.05)
            viol += (clear < CLEARANCE_MM - 1e-6) or (low < -1e-6)
    print(f"radius tolerance 5 % vs 0, {count} tight scenes (a disc just outside the clearance of the "
          f"empty-tissue optimum): damage paid median {statistics.median(paid):.2f} mm "
          f"({statistics.median(pct):.1f} %), max {max(paid):.2f} mm ({max(pct):.1f} %); infeasible with "
          f"the tolerance {lost}; violations at 11 radii {viol}")


if __name__ == "__main__":
    sys.exit(main())
