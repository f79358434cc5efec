"""Planner benchmark: our planner beside the previous planner and an independent exhaustive grid
search (the paper's method), all in the same run on the same scenes.

1. Aims: 3 targets free order; 3 targets + 5 obstacles; 5 targets + 10 obstacles; 7 targets (free
   order, any bevel, 400 mm entry range, clearance 1 mm, obstacles circles and simple polygons,
   convex or not, between the targets): the median time per plan (wall and CPU), the previous
   planner's on the same scenes (timed alternately with ours, so both see the same load), the aim,
   the precision of the port reached, and how the damage compares with the previous planner and the
   grid search. With obstacles every track is checked by the independent integrator (every 0.05 mm).
2. Growth: the median time against the number of targets (1..8, empty tissue) and of obstacles
   (0..20, 3 targets), ours and the previous planner's (CPU time: on a shared machine the wall time
   is mostly other processes'), as a table and a log-log plot
   (``--plot``, default docs/planner-growth.png) with the fitted exponents.
3. Radius tolerance: the damage paid for --radius-tolerance 5 against 0 on the obstacle scenes,
   each tolerant plan run by the independent integrator at 11 radii across the band.

The previous planner is the package ``needlerig/planner`` at ``--old REV`` (default: the commit
before the exact domains), read from git into a temporary directory (``--old none``: without it).
The baseline is ``tests/support/grid_search.grid_search_obstacles``: numpy over the port grid,
every order and branch of the paper's method (turning points on the most recent arc only, a subset
of the planner's), obstacles checked by sampling each arc conservatively (clearance + half the
sample spacing), and nothing of ``needlerig.planner`` in it: a planner missing a branch would be
worse than it. Grid step 0.01 mm in empty tissue and 0.05 mm with obstacles (0.1 / 0.2 with
--quick); for 7 targets only the planner's order and 30 random others are searched (stated).

    .venv/bin/python benchmarks/planner.py [--quick] [--seed N] [--old REV|none] [--plot PNG]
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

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


OLD_REV = "8c892d4"  # the planner before its domains were found exactly (issue 23)


def load_old(rev: str):
    """The package needlerig/planner at git revision ``rev`` as module ``oldplanner`` (None if git or
    the revision is not there): its files copied to a temporary directory, imports renamed."""
    import importlib
    import subprocess
    import tempfile

    root = ROOT
    try:
        names = subprocess.run(["git", "-C", str(root), "ls-tree", "--name-only", rev, "needlerig/planner/"],
                               capture_output=True, text=True, check=True).stdout.split()
        out = Path(tempfile.mkdtemp(prefix="oldplanner-"))
        pkg = out / "oldplanner"
        pkg.mkdir()
        for name in names:
            if name.endswith(".py"):
                src = subprocess.run(["git", "-C", str(root), "show", f"{rev}:{name}"], capture_output=True,
                                     text=True, check=True).stdout
                (pkg / Path(name).name).write_text(src.replace("needlerig.planner", "oldplanner"))
    except (OSError, subprocess.CalledProcessError):
        return None
    sys.path.insert(0, str(out))
    return importlib.import_module("oldplanner")


def file_form(obstacles) -> tuple:
    return tuple({"circle": [*o.center_mm, o.radius_mm]} if isinstance(o, Circle)
                 else {"polygon": [list(v) for v in o.vertices_mm]} for o in obstacles)


def timed_plan(targets, obstacles=(), tolerance=0.0, planner=None):
    """(plan or None, wall s, CPU s) with ``planner`` (a module with plan and Constraints; ours if
    None). The previous planner gets the obstacles in their file form."""
    mod_plan, mod_cons = (plan, Constraints) if planner is None else (planner.plan, planner.Constraints)
    obs = obstacles if planner is None else file_form(obstacles)
    cons = mod_cons(obstacles=obs, clearance_mm=CLEARANCE_MM, radius_tolerance=tolerance)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        p = mod_plan(targets, RADIUS_MM, entry_range_mm=RANGE_MM, constraints=cons)
    except InfeasiblePlanError:
        p = None
    return p, time.perf_counter() - t0, time.process_time() - c0


def orders_for(rng, n: int, p, sample: bool):
    all_orders = list(itertools.permutations(range(n)))
    if not sample:
        return all_orders, "all"
    chosen = [tuple(t - 1 for t in p.order)] if p is not None else []
    picks = rng.choice(len(all_orders), size=min(len(all_orders), 30), replace=False)
    orders = chosen + [all_orders[i] for i in picks]
    return orders, f"{len(orders)}/{len(all_orders)}"


def med(values) -> float:
    return statistics.median(values) if values else float("nan")


def aims_table(rng, old, cases, free_step, obstacle_step, grid: bool):
    """Section 1; returns the 3-targets + 5-obstacles scenes for the tolerance section."""
    aims = {(3, 0): 0.005, (3, 5): 0.020, (5, 10): 0.2, (7, 0): 0.5}
    print(f"{'targets':>7} {'obst':>4} {'plans':>5} {'new s':>8} {'new cpu':>8} {'old s':>8} {'old cpu':>8} "
          f"{'old/new':>7} {'aim s':>6} {'met':>4} {'x bracket':>9} {'vs old':>11} {'grid s':>7} "
          f"{'orders':>7} {'>grid':>5} {'viol':>4}")
    scenes = []
    for (n, m), count in cases.items():
        tn, cn, to, co, brackets, grid_t = [], [], [], [], [], []
        better = same = worse_old = worse_grid = violations = 0
        used = "-"
        for _ in range(count):
            targets = random_targets(rng, n)
            obstacles = random_obstacles(rng, targets, m) if m else ()
            p, w, c = timed_plan(targets, obstacles)
            tn.append(w)
            cn.append(c)
            damage = p.tissue_damage_mm if p is not None else math.inf
            if old is not None:
                q, w, c = timed_plan(targets, obstacles, planner=old)
                to.append(w)
                co.append(c)
                old_damage = q.tissue_damage_mm if q is not None else math.inf
                better += damage < old_damage - 1e-6
                worse_old += damage > old_damage + 1e-6
                same += abs(damage - old_damage) <= 1e-6 or damage == old_damage
            if p is not None:
                brackets.append(p.extras["x_precision_mm"])
                if obstacles:
                    clear, _low = sampled_clearance(p.to_dict(), obstacles, spacing_mm=0.05)
                    violations += clear < CLEARANCE_MM - 1e-6
            if grid:
                orders, used = orders_for(rng, n, p, sample=n >= 7)
                t0 = time.perf_counter()
                step = free_step if not m else obstacle_step
                best = grid_search_obstacles(targets, RADIUS_MM, *RANGE_MM, step, obstacles=obstacles,
                                             clearance_mm=CLEARANCE_MM if m else 0.0, orders=orders,
                                             sample_mm=0.1)[0]
                grid_t.append(time.perf_counter() - t0)
                worse_grid += damage > best + 1e-9
            if m == 5 and n == 3:
                scenes.append((targets, obstacles, p))
        aim = aims[(n, m)]
        ratio = med(to) / med(tn) if to else float("nan")
        vs_old = f"{better}<{same}={worse_old}>" if old is not None else "-"
        print(f"{n:>7} {m:>4} {count:>5} {med(tn):>8.4f} {med(cn):>8.4f} {med(to):>8.4f} {med(co):>8.4f} "
              f"{ratio:>7.2f} {aim:>6} {'yes' if med(tn) <= aim else 'no':>4} "
              f"{max(brackets) if brackets else float('nan'):>9.1e} {vs_old:>11} {med(grid_t):>7.2f} "
              f"{used:>7} {worse_grid if grid else '-':>5} {violations if m else '-':>4}")
    print("vs old: scenes where the new plan has less < equal = more > damage than the previous planner's; "
          ">grid: scenes where it has more than the independent grid search's (never expected)")
    return scenes


def fit_exponent(xs, ys) -> float:
    """The slope of log(time) against log(size) by least squares (sizes >= 1, finite times)."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x >= 1 and y > 0 and math.isfinite(y)]
    if len(pts) < 2:
        return float("nan")
    return float(np.polyfit([a for a, _ in pts], [b for _, b in pts], 1)[0])


def growth(rng, old, targets_counts, obstacle_counts, per_size: int, old_max_targets: int, plot_path):
    """Section 2: median time against the number of targets and of obstacles, a table and a plot."""
    rows_t, rows_o = [], []
    for n in targets_counts:
        tn, to = [], []
        for _ in range(per_size if n < 8 else max(1, per_size // 2)):
            targets = random_targets(rng, n)
            tn.append(timed_plan(targets)[2])
            if old is not None and n <= old_max_targets:
                to.append(timed_plan(targets, planner=old)[2])
        rows_t.append((n, med(tn), med(to)))
    for m in obstacle_counts:
        tn, to = [], []
        for _ in range(per_size):
            targets = random_targets(rng, 3)
            obstacles = random_obstacles(rng, targets, m) if m else ()
            tn.append(timed_plan(targets, obstacles)[2])
            if old is not None:
                to.append(timed_plan(targets, obstacles, planner=old)[2])
        rows_o.append((m, med(tn), med(to)))
    print(f"growth (median CPU s over {per_size} scenes per size, each timed alternately with the previous "
          f"planner, up to {old_max_targets} targets; CPU time: the machine is shared)")
    print(f"{'targets':>7} {'new s':>8} {'old s':>8}        {'obstacles':>9} {'new s':>8} {'old s':>8}")
    for i in range(max(len(rows_t), len(rows_o))):
        left = f"{rows_t[i][0]:>7} {rows_t[i][1]:>8.4f} {rows_t[i][2]:>8.4f}" if i < len(rows_t) else " " * 25
        right = (f"{rows_o[i][0]:>9} {rows_o[i][1]:>8.4f} {rows_o[i][2]:>8.4f}" if i < len(rows_o) else "")
        print(f"{left}        {right}")
    ks = [r[0] for r in rows_t]
    print(f"fitted exponent (time ~ size^k): targets new {fit_exponent(ks, [r[1] for r in rows_t]):.2f}, "
          f"old {fit_exponent(ks, [r[2] for r in rows_t]):.2f}; obstacles (1..20, on top of the empty-tissue "
          f"time) new {fit_exponent([r[0] for r in rows_o], [r[1] for r in rows_o]):.2f}, "
          f"old {fit_exponent([r[0] for r in rows_o], [r[2] for r in rows_o]):.2f}")
    if plot_path:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
        ax1.loglog(ks, [r[1] for r in rows_t], "o-", label="new")
        ax1.loglog(ks, [r[2] for r in rows_t], "s--", label="previous")
        ax1.set_xlabel("targets (empty tissue)")
        ax1.set_ylabel("median CPU time per plan (s)")
        ms = [max(r[0], 0.5) for r in rows_o]  # 0 obstacles drawn at 0.5 on the log axis
        ax2.loglog(ms, [r[1] for r in rows_o], "o-", label="new")
        ax2.loglog(ms, [r[2] for r in rows_o], "s--", label="previous")
        ax2.set_xlabel("obstacles (3 targets; 0 drawn at 0.5)")
        for ax in (ax1, ax2):
            ax.grid(True, which="both", alpha=0.3)
            ax.legend()
        fig.suptitle("needlerig planner: time against problem size (benchmarks/planner.py)")
        fig.tight_layout()
        Path(plot_path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(plot_path, dpi=90)
        print(f"plot: {plot_path}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer inputs, coarser grid search")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--old", default=OLD_REV, help="git revision of the previous planner, or 'none'")
    ap.add_argument("--plot", default=str(ROOT / "docs" / "planner-growth.png"),
                    help="where the growth plot goes ('' for none)")
    ap.add_argument("--no-grid", action="store_true", help="without the grid search (faster)")
    ap.add_argument("--sections", default="aims,growth,tolerance", help="which sections to run")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    old = None if args.old == "none" else load_old(args.old)
    sections = set(args.sections.split(","))
    # one untimed plan each first (its own rng: the scenes are those of the seed): the planner's
    # compiled kernels load (or, after an edit, compile) on the first plan of a process
    warm = random_targets(np.random.default_rng(12345), 3)
    timed_plan(warm)
    if old is not None:
        timed_plan(warm, planner=old)
    cases = ({(3, 0): 10, (3, 5): 10, (5, 10): 5, (7, 0): 3} if not args.quick
             else {(3, 0): 3, (3, 5): 4, (5, 10): 2, (7, 0): 1})
    free_step = 0.01 if not args.quick else 0.1
    obstacle_step = 0.05 if not args.quick else 0.2
    print(f"radius {RADIUS_MM} mm, entry range {RANGE_MM} mm, free order, any bevel, seed {args.seed}; "
          f"clearance {CLEARANCE_MM} mm; previous planner: "
          f"{'git ' + args.old if old is not None else 'not loaded'}")
    if not args.no_grid:
        print(f"baseline: independent grid search, step {free_step} mm (empty tissue), {obstacle_step} mm "
              "(obstacles, arcs sampled every 0.1 mm)")
    scenes = (aims_table(rng, old, cases, free_step, obstacle_step, not args.no_grid) if "aims" in sections
              else [])
    if "growth" in sections:
        growth(rng, old, range(1, 9), (0, 1, 2, 5, 10, 15, 20), 3 if args.quick else 5, 7,
               args.plot or None)
    if "tolerance" in sections:
        tolerance_sections(rng, scenes, 6 if not args.quick else 3)
    return 0


def tolerance_sections(rng, tolerant_scenes, tight_count: int) -> None:
    # the damage paid for a radius tolerance of 5 %
    paid, paid_pct, t_tol, lost, band_viol, band_worst = [], [], [], 0, 0, []
    for targets, obstacles, p0 in tolerant_scenes:
        if p0 is None:
            continue
        p5, dt, _c = timed_plan(targets, obstacles, tolerance=0.05)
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
    tolerance_tight(rng, tight_count)


def tolerance_tight(rng, count: int) -> None:
    """Scenes where the tolerance must act: a 3 mm disc 0.3 mm outside the clearance of the empty-tissue
    optimum's longest arc (at 60 % of its length, on its outer side): the nominal optimum may keep its
    track, a needle 5 % off would not."""
    paid, pct, viol, lost = [], [], 0, 0
    while len(paid) + lost < count:
        targets = random_targets(rng, 3)
        p_free = timed_plan(targets)[0]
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
        p0 = timed_plan(targets, (disc,))[0]
        p5 = timed_plan(targets, (disc,), tolerance=0.05)[0]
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
