"""Global optimisation of the port, the visiting order and the initial bevel.

1. Every branch (order, initial bevel, centre choices, turning arcs) is evaluated on a grid of
   port positions, depth first with branch and bound: a lane is dropped as soon as its partial
   damage exceeds the best complete plan found so far (plus a margin that covers what the grid may
   miss between two points), or when a condition fails there and cannot be met within a grid step
   of it (``chains.select``, SOFT: a branch that exists only between two grid points is kept).
   From 6 targets on the nodes of each depth are extended together (``frontier``), after a dive for
   an incumbent that the same search on every 8th port then improves (a plan at one of those ports
   is one on the grid).
2. Every surviving branch's domain is found exactly, as intervals of port x whose edges are the
   roots of the conditions that bound it, and its optimum over them (``domains.refine``).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from needlerig.errors import InfeasiblePlanError, ObstacleBlockedError, PlanError
from needlerig.planner import (
    kernels,
    kernels_geometry,  # noqa: F401 (registers prune_keep)
    kernels_search,  # noqa: F401 (registers dfs_soft)
)
from needlerig.planner.chains import (
    BAND_TISSUE,
    CLEAR_EPS_MM,
    REASONS,
    SOFT,
    STRICT,
    Chain,
    Limits,
    Rejections,
    apply_track,
    first_arcs,
    next_arcs,
)
from needlerig.planner.children import first_arcs_soft, folded_rows, next_arcs_all, to_go
from needlerig.planner.domains import (
    BOUND_SLACK_MM,
    X_TOL_MM,
    Branch,
    BranchFunction,
    Optimum,
    lower_bound,
    refine,
)
from needlerig.planner.frontier import level_search
from needlerig.planner.lanes import batched_track, nominal_track
from needlerig.planner.obstacles import _kernel_scene, parse_obstacle

__all__ = ["X_TOL_MM", "Branch", "BranchFunction", "Optimum", "SearchResult", "branch_and_bound",
           "cost_curves", "make_problem", "plan", "refine", "solve"]


@dataclass
class _State:
    """What the depth-first search carries: the best complete damage, the deepest prefix, nodes."""

    best: float = math.inf
    deepest: tuple[int, ...] = ()
    nodes: int = 0
    #: a dive: under each root, stop at the first complete plan or after this many nodes (0: search all)
    dive_nodes: int = 0
    root_nodes: int = 0  # nodes when the current root was entered
    root_best: float = math.inf  # the best when the current root was entered

    def stop(self) -> bool:
        return self.dive_nodes > 0 and (self.best < self.root_best
                                        or self.nodes - self.root_nodes >= self.dive_nodes)


@dataclass
class SearchResult:
    best: Optimum | None
    grid_x: np.ndarray
    rejections: Rejections
    deepest: tuple[int, ...]  # longest visited prefix that had any valid lane
    leaves: list[tuple[Branch, np.ndarray, np.ndarray]] = field(default_factory=list)
    evaluated_nodes: int = 0
    #: the least damage of a grid point that meets every condition (inf: none does)
    incumbent_mm: float = math.inf


#: SOFT branch and bound depth by depth (``frontier``) from this many targets on, after a depth-first
#: dive under each of the DIVE_ROOTS cheapest roots (at most DIVE_NODES_PER_TARGET nodes per target
#: under each) for an incumbent (False: depth first throughout). Measured A/B (benchmarks/planner.py
#: scenes, CPU medians): 7 targets 0.93 s against 1.35 depth first, 6 targets 0.32 against 0.48; with
#: fewer targets or with obstacles depth first is as fast or faster (3 + 5 obstacles 0.031 against
#: 0.037, 5 + 10 obstacles 0.23 against 0.27).
BY_LEVEL = True
BY_LEVEL_TARGETS = 6
#: depth first search without a radius band as one kernel (``kernels_search``; False: the
#: Python search, node by node, also what runs without numba)
COMPILED_SEARCH = True
DIVE_NODES_PER_TARGET = 4
DIVE_ROOTS = 4

#: from this many targets on (free order, with the search by depth), the dive's incumbent is improved
#: by the same search on every COARSE_EVERY-th port first (``_search``): ports that are no neighbours
#: (spread 2), so only plans meeting every condition are kept and the bound has no slack; the plan it
#: finds is a plan on the grid. Measured A/B (CPU, same run): 7 targets, the benchmark's seed-7 scenes
#: 0.95 s median against 1.13 without (0.96 / 0.81 / 1.26 against 1.13 / 0.83 / 1.53), other seed-7
#: scenes 2.6x faster (the dive's incumbents were up to 30 % above the optimum); 6 targets 1.04x;
#: COARSE_EVERY 4 or 16: 5-15 % slower than 8
COARSE_TARGETS = 6
COARSE_EVERY = 8
COARSE_MIN_PORTS = 16

#: the grid of ports: at most this far apart, and at most radius / GRID_PER_RADIUS (the margins of the
#: conditions and the damage are smooth at that scale: the domains between are found exactly; the
#: damage bound's slack, ``domains.BOUND_SLACK_MM``, covers its curvature over a step this long).
#: 1 mm and r / 150 since the compiled kernels (0.5 mm and r / 300 before: 1.3x slower at 3 targets,
#: 1.7x at 7, the same plans)
GRID_STEP_MM = 1.0
GRID_PER_RADIUS = 150.0


def grid_for(lo: float, hi: float, radius_mm: float = math.inf) -> np.ndarray:
    """The grid over the entry range: at most GRID_STEP_MM and radius / GRID_PER_RADIUS apart, 64 to
    16384 points."""
    step = min(GRID_STEP_MM, radius_mm / GRID_PER_RADIUS)
    n = int(min(16384, max(64, math.ceil((hi - lo) / step) + 1)))
    return np.linspace(lo, hi, n)


def branch_and_bound(
    targets: np.ndarray,
    radius_mm: float,
    limits: Limits,
    grid_x: np.ndarray,
    orders: list[tuple[int, ...]] | None,
    bevels: tuple[int, ...],
    margin_mm: float,
    explain: bool = False,
    mode: str = STRICT,
    incumbent_mm: float = math.inf,
    coarse: Callable[[float], float] | None = None,
    spread: int = 1,
) -> SearchResult:
    """Depth-first search over orders and branches on the grid (see module doc).

    With ``explain`` the reasons lanes are dropped are counted (slower; used to word the
    error when no plan exists). ``mode`` SOFT keeps the lanes where a condition may be met between
    grid points (``chains.select``): the leaves then hold every branch that may exist near a lane,
    and only lanes that meet every condition count as plans for the bound. ``incumbent_mm``: the
    damage of a plan at a grid point that meets every condition, known beforehand (the bound starts
    there). ``coarse(best)``: a better incumbent, if any, given the dive's (before the search by depth).
    ``spread``: grid point i is lane i * spread; with 2 no two lanes are neighbours, so SOFT keeps only
    the lanes that meet every condition and the bound is the damage plus what is still to come, less
    ``margin_mm`` (an incumbent search: the leaves are not the branches of the grid's domains).
    """
    n = len(targets)
    if compiled_search(limits, orders, mode, explain, n):
        return _compiled_search(targets, radius_mm, limits, grid_x, orders, bevels, margin_mm, incumbent_mm,
                                spread)
    rej = Rejections() if explain else None
    state = _State(best=incumbent_mm)
    leaves: list[tuple[Branch, np.ndarray, np.ndarray]] = []
    prefixes = None
    if orders is not None:
        prefixes = {o[:k] for o in orders for k in range(1, n + 1)}

    def allowed(prefix: tuple[int, ...]) -> bool:
        return prefixes is None or prefix in prefixes

    def note_depth(chain: Chain) -> None:
        if len(chain.visited) > len(state.deepest):
            state.deepest = chain.visited

    def prune(chain: Chain) -> Chain | None:
        """Drop lanes beyond the bound, then (obstacles, radius band) lanes whose newest arc fails
        the track check: it runs only on what the bound leaves, which is most of its saving."""
        if mode == SOFT and kernels.ENABLED:  # the bound in one kernel call
            todo = [t for t in range(n) if t not in chain.visited]
            keep = kernels.kernel("prune_keep")(
                np.array([(a.cx, a.cy, a.phi0, a.sweep) for a in chain.arcs], dtype=float),
                np.array([float(a.sign) for a in chain.arcs]),
                np.ascontiguousarray(chain.damage, dtype=float),
                np.ascontiguousarray(chain.lane, dtype=np.int64), np.ascontiguousarray(targets[todo, 0]),
                np.ascontiguousarray(targets[todo, 1]), float(radius_mm), float(state.best), float(margin_mm),
                BOUND_SLACK_MM)
        elif mode == SOFT:
            todo = [t for t in range(n) if t not in chain.visited]
            ahead = chain.damage + to_go(chain, todo, targets, radius_mm)
            keep = lower_bound(chain.lane, ahead, margin_mm) <= state.best
        else:
            keep = chain.damage <= state.best + margin_mm
        if not keep.any():
            return None
        chain = chain if keep.all() else chain.take(keep)
        return apply_track(chain, radius_mm, limits, rej, mode)

    def ahead_track(chains: list[Chain]) -> None:
        """The newest arcs' clearance margins of ``chains`` in one pass (``lanes.nominal_track``)."""
        if rej is None and batched_track(limits):
            for c, t in zip(chains, nominal_track([c.arcs[-1] for c in chains], radius_mm, limits)):
                c.track = [t]

    def dfs(chain: Chain, first_bevel: int) -> None:
        state.nodes += 1
        note_depth(chain)
        if len(chain.visited) == n:
            branch = Branch(chain.visited, first_bevel, chain.choices)
            leaves.append((branch, chain.lane.copy(), chain.damage.copy()))
            met = np.all(np.array(chain.margins) >= 0, axis=0) if mode != STRICT and chain.margins else True
            if np.any(met):
                state.best = min(state.best, float(np.min(chain.damage[met])))
            return
        children: list[Chain] = []
        todo = [t for t in range(n) if t not in chain.visited and allowed(chain.visited + (t,))]
        if mode == SOFT:
            children = next_arcs_all(chain, todo, targets, radius_mm, limits, mode, state.best, margin_mm,
                                     BOUND_SLACK_MM, fold_margins=True)
        for t in todo if mode != SOFT else ():
            children.extend(next_arcs(chain, tuple(targets[t]), t, radius_mm, limits, rej, check_track=False,
                                      mode=mode))
        children.sort(key=lambda c: float(c.damage.min()))
        ahead_track(children)
        for child in children:
            if state.stop():
                return
            pruned = prune(child)
            if pruned is not None:
                dfs(pruned, first_bevel)

    lane = np.arange(grid_x.size) * spread
    roots: list[tuple[Chain, int]] = []
    for t in range(n):
        if not allowed((t,)):
            continue
        firsts = (first_arcs_soft(grid_x, lane, tuple(targets[t]), t, radius_mm, limits, bevels)
                  if mode == SOFT and rej is None
                  else first_arcs(grid_x, lane, tuple(targets[t]), t, radius_mm, limits, bevels, rej,
                                  check_track=False, mode=mode))
        for chain in firsts:
            roots.append((chain, chain.bevel))
    roots.sort(key=lambda cb: float(cb[0].damage.min()))
    ahead_track([c for c, _b in roots])
    if mode == SOFT and BY_LEVEL and n >= BY_LEVEL_TARGETS:
        # an incumbent from a depth-first dive, then every depth in one pass (``frontier``)
        state.dive_nodes = DIVE_NODES_PER_TARGET * n
    for i_root, (chain, bevel) in enumerate(roots):
        if state.dive_nodes and i_root >= DIVE_ROOTS:
            break
        state.root_nodes, state.root_best = state.nodes, state.best
        pruned = prune(chain)
        if pruned is not None:
            dfs(pruned, bevel)
    if state.dive_nodes:
        if coarse is not None:
            state.best = min(state.best, coarse(state.best))
        levels = level_search(targets, radius_mm, limits, grid_x, allowed, bevels, margin_mm, state.best,
                              spread)
        leaves, state.best = levels.leaves, levels.best
        state.nodes += levels.nodes
        state.deepest = max(state.deepest, levels.deepest, key=len)
    kept = (_soft_kept(leaves, margin_mm, state.best) if mode == SOFT
            else [(b, l_, d) for b, l_, d in leaves if float(d.min()) <= state.best + margin_mm])
    return SearchResult(None, grid_x, rej or Rejections(), state.deepest, kept, state.nodes,
                        state.best)


def compiled_search(limits: Limits, orders: list[tuple[int, ...]] | None, mode: str, explain: bool,
                    n: int) -> bool:
    """Whether ``branch_and_bound`` runs as one kernel (``kernels_search.dfs_soft``): SOFT, kernels
    enabled, no radius band (obstacles or not), free order or one order, depth first, no reasons
    wanted."""
    return (COMPILED_SEARCH and mode == SOFT and not explain
            and (not limits.checks_track or batched_track(limits))
            and (orders is None or len(orders) == 1) and not (BY_LEVEL and n >= BY_LEVEL_TARGETS)
            and kernels.ENABLED)


def _compiled_search(targets: np.ndarray, radius_mm: float, limits: Limits, grid_x: np.ndarray,
                     orders: list[tuple[int, ...]] | None, bevels: tuple[int, ...], margin_mm: float,
                     incumbent_mm: float, spread: int) -> SearchResult:
    """``branch_and_bound`` by ``kernels_search.dfs_soft``: the same leaves, incumbent, nodes and deepest
    prefix."""
    n = len(targets)
    order = np.array(orders[0] if orders else range(n), dtype=np.int64)
    paths, offsets, lanes, damage, best, nodes, deepest = kernels.kernel("dfs_soft")(
        np.ascontiguousarray(grid_x, dtype=float), np.arange(grid_x.size, dtype=np.int64) * spread,
        np.ascontiguousarray(targets[:, 0], dtype=float), np.ascontiguousarray(targets[:, 1], dtype=float),
        float(radius_mm), np.array([1.0, -1.0]), np.array(bevels, dtype=float), float(limits.angle_min_rad),
        float(limits.angle_max_rad), float(limits.max_depth_mm), float(limits.min_turn_y_mm),
        np.array(folded_rows(limits), dtype=np.int64), float(margin_mm), BOUND_SLACK_MM, float(incumbent_mm),
        order, orders is not None, bool(limits.obstacles), 2.0 * limits.clearance_mm + 1.0,
        max(limits.clearance_mm, CLEAR_EPS_MM), *_kernel_scene(tuple(limits.obstacles)))
    meta = kernels_search.META
    leaves = []
    for q, path in enumerate(paths.tolist()):
        visited = tuple(path[meta:meta + n])
        choices = tuple(zip(path[meta + n:meta + 2 * n], path[meta + 2 * n:meta + 3 * n]))
        s, e = int(offsets[q]), int(offsets[q + 1])
        leaves.append((Branch(visited, path[1], choices), lanes[s:e], damage[s:e]))
    best = float(best)
    return SearchResult(None, grid_x, Rejections(), tuple(deepest[1:1 + int(deepest[0])].tolist()),
                        _soft_kept(leaves, margin_mm, best), int(nodes), best)


def _soft_kept(leaves: list[tuple[Branch, np.ndarray, np.ndarray]], margin_mm: float,
               best_mm: float) -> list[tuple[Branch, np.ndarray, np.ndarray]]:
    """The SOFT search's leaves whose damage bound may be within ``best_mm``."""
    return [(b, l_, d) for b, l_, d in leaves if float(lower_bound(l_, d, margin_mm).min()) <= best_mm]


def explain_infeasible(result: SearchResult, radius_mm: float, limits: Limits | None = None) -> str:
    """A one-line reason why no plan exists, naming the target that fails (raises
    ObstacleBlockedError, naming the obstacle too, when obstacles removed some of its tracks)."""
    counts = result.rejections.counts
    if not result.deepest:
        # no first arc at all: report the first target (fixed order) or every target
        candidates = [t for (t, _reason) in counts]
        target = min(candidates) if candidates else 0
        reasons = {reason: c for (t, reason), c in counts.items() if t == target}
    else:
        # the failing target is one that could not follow the deepest prefix
        failing = [t for (t, _reason) in counts if t not in result.deepest]
        target = min(failing) if failing else 0
        reasons = {reason: c for (t, reason), c in counts.items()
                   if t == target and not reason.startswith("first_")}
        if not reasons:
            reasons = {reason: c for (t, reason), c in counts.items() if t == target}
    blocked = {reason: c for reason, c in reasons.items() if reason.startswith(("obstacle:", "band:"))}
    if blocked and limits is not None:
        reason = max(blocked, key=lambda k: blocked[k])
        k = int(reason.split(":")[1])
        ob = limits.obstacles[k]
        where = ("first" if not result.deepest
                 else "after " + ", ".join(f"P{t + 1}" for t in result.deepest))
        band = (f" for every radius within {100 * limits.radius_tolerance:g} % of {radius_mm:g} mm"
                if reason.startswith("band:") else "")
        raise ObstacleBlockedError(
            f"target P{target + 1} cannot be reached {where}: obstacle O{k + 1} ({ob.describe()}) is in the "
            f"way (every track comes within {limits.clearance_mm:g} mm of it{band})", target + 1, k + 1)
    if BAND_TISSUE in reasons and limits is not None:
        return (f"target P{target + 1} cannot be reached: with a radius {100 * limits.radius_tolerance:g} % "
                "off the nominal every track would leave the tissue (y < 0)")
    reasons = {k: v for k, v in reasons.items() if k in REASONS} or {"first_far": 1}
    # the condition that stopped the tracks that got farthest (the conditions are checked in the
    # order of REASONS: a port beyond reach says less than one whose track was only too deep)
    stages = list(REASONS)
    reason = max(reasons, key=lambda k: (stages.index(k), reasons[k]))
    text = (REASONS[reason].replace("2r", f"2r = {2 * radius_mm:g} mm")
            .replace("3r", f"3r = {3 * radius_mm:g} mm"))
    if reason in ("depth", "first_depth") and limits is not None:
        text += f" of {limits.max_depth_mm:g} mm"
    if result.deepest:
        after = ", ".join(f"P{t + 1}" for t in result.deepest)
        return f"target P{target + 1} cannot be reached after {after}: {text}"
    return f"target P{target + 1} cannot be reached first: {text}"


def _validate(targets_mm, radius_mm) -> tuple[np.ndarray, float]:
    try:
        r = float(radius_mm)
    except (TypeError, ValueError):
        raise PlanError(f"radius must be a number, got {radius_mm!r}") from None
    if not math.isfinite(r) or r <= 0:
        raise PlanError(f"radius must be a finite number > 0 mm, got {radius_mm!r}")
    try:
        pts = np.array([[float(a), float(b)] for a, b in targets_mm], dtype=float)
    except (TypeError, ValueError):
        raise PlanError(f"targets must be (x, y) pairs in mm, got {targets_mm!r}") from None
    if not 1 <= len(pts) <= 8:
        raise PlanError(f"need 1 to 8 targets, got {len(pts)}")
    for i, (x, y) in enumerate(pts):
        if not (math.isfinite(x) and math.isfinite(y)):
            raise PlanError(f"target P{i + 1} = ({x}, {y}) is not finite")
        if y <= 0:
            raise PlanError(f"target P{i + 1} = ({x:g}, {y:g}) is not inside the tissue (y must be > 0)")
    for i in range(len(pts)):
        for j in range(i):
            if np.hypot(*(pts[i] - pts[j])) < 1e-6:
                raise PlanError(f"targets P{j + 1} and P{i + 1} coincide")
    return pts, r


def _range(name: str, value, default: tuple[float, float]) -> tuple[float, float]:
    if value is None:
        return default
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise PlanError(f"{name} must be two numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or not lo <= hi:
        raise PlanError(f"{name} must be finite with min <= max, got {value!r}")
    return lo, hi


def obstacles_of(constraints) -> tuple:
    """The validated obstacles, clearance and radius tolerance of ``constraints``."""
    if constraints is None:
        return (), 0.0, 0.0
    try:
        obstacles = tuple(parse_obstacle(o) for o in (constraints.obstacles or ()))
    except TypeError:
        raise PlanError(f"obstacles must be a list, got {constraints.obstacles!r}") from None
    try:
        clearance = float(constraints.clearance_mm)
        tol = float(constraints.radius_tolerance)
    except (TypeError, ValueError):
        raise PlanError(f"clearance and radius tolerance must be numbers, got {constraints.clearance_mm!r}, "
                        f"{constraints.radius_tolerance!r}") from None
    if not math.isfinite(clearance) or clearance < 0:
        raise PlanError(f"clearance must be a finite number >= 0 mm, got {constraints.clearance_mm!r}")
    if not math.isfinite(tol) or not 0 <= tol < 0.5:
        raise PlanError("radius tolerance must be a fraction in [0, 0.5), "
                        f"got {constraints.radius_tolerance!r}")
    return obstacles, clearance, tol


def check_targets_clear(targets: np.ndarray, obstacles: tuple, clearance_mm: float) -> None:
    """PlanError when a target lies inside an obstacle or within its clearance."""
    for i, (x, y) in enumerate(targets):
        for k, ob in enumerate(obstacles):
            d = float(ob.point_distance(x, y))
            if d <= 0 or d < clearance_mm:
                where = "inside" if d <= 0 else f"within the {clearance_mm:g} mm clearance of"
                raise PlanError(f"target P{i + 1} = ({x:g}, {y:g}) lies {where} obstacle O{k + 1} "
                                f"({ob.describe()})")


def _limits(constraints, angle_range) -> Limits:
    lo_deg, hi_deg = angle_range
    max_depth = (math.inf if constraints is None or constraints.max_depth_mm is None
                 else float(constraints.max_depth_mm))
    min_turn = (-math.inf if constraints is None or constraints.min_turn_depth_mm is None
                else float(constraints.min_turn_depth_mm))
    if not max_depth > 0:
        raise PlanError(f"max depth must be > 0 mm, got {max_depth!r}")
    obstacles, clearance, tol = obstacles_of(constraints)
    return Limits(math.radians(lo_deg), math.radians(hi_deg), max_depth, min_turn, obstacles, clearance, tol)


def _orders(order, n: int) -> list[tuple[int, ...]] | None:
    if order == "best" or order is None:
        return None
    try:
        seq = tuple(int(i) for i in order)
    except (TypeError, ValueError):
        raise PlanError(f"order must be 'best' or a list of target numbers, got {order!r}") from None
    if sorted(seq) != list(range(1, n + 1)):
        raise PlanError(f"order {list(seq)} must list each target number 1..{n} once")
    return [tuple(i - 1 for i in seq)]


def _bevels(bevel: str) -> tuple[int, ...]:
    if bevel == "any":
        return (1, -1)
    if bevel == "left":
        return (1,)
    if bevel == "right":
        return (-1,)
    raise PlanError(f"bevel must be 'any', 'left' or 'right', got {bevel!r}")


@dataclass(frozen=True)
class Problem:
    """A validated planning problem (internal)."""

    targets: np.ndarray
    radius_mm: float
    entry_range_mm: tuple[float, float]
    limits: Limits
    orders: list[tuple[int, ...]] | None
    bevels: tuple[int, ...]

    def grid(self) -> np.ndarray:
        """The dense grid of candidate ports over the entry range."""
        lo, hi = self.entry_range_mm
        return grid_for(lo, hi, self.radius_mm) if hi > lo else np.array([lo])


def make_problem(targets_mm, radius_mm, *, entry_range_mm=None, order="best", bevel="any",
                 constraints=None) -> Problem:
    targets, r = _validate(targets_mm, radius_mm)
    default_range = (float(targets[:, 0].min() - 2 * r), float(targets[:, 0].max() + 2 * r))
    if entry_range_mm is None and constraints is not None:
        entry_range_mm = constraints.entry_range_mm
    entry = _range("entry range", entry_range_mm, default_range)
    angle = _range("angle range", None if constraints is None else constraints.angle_range_deg, (0.0, 180.0))
    limits = _limits(constraints, angle)
    check_targets_clear(targets, limits.obstacles, limits.clearance_mm)
    return Problem(targets, r, entry, limits, _orders(order, len(targets)), _bevels(bevel))


def _search(problem: Problem, grid: np.ndarray, margin_mm: float) -> SearchResult:
    """``branch_and_bound`` (SOFT) on ``grid``; from COARSE_TARGETS targets (free order) with an
    incumbent from the same search on every COARSE_EVERY-th port first (and so on down to
    COARSE_MIN_PORTS ports): a plan at one of them that meets every condition is a plan on the grid,
    and with its damage the bound prunes from the start (the search's own first incumbents, found by
    a short dive, are poor)."""
    coarse = None
    if (len(problem.targets) >= COARSE_TARGETS and problem.orders is None
            and grid.size >= COARSE_EVERY * COARSE_MIN_PORTS):
        def coarse(best: float) -> float:
            return branch_and_bound(problem.targets, problem.radius_mm, problem.limits, grid[::COARSE_EVERY],
                                    problem.orders, problem.bevels, 0.0, mode=SOFT, incumbent_mm=best,
                                    spread=2).incumbent_mm
    return branch_and_bound(problem.targets, problem.radius_mm, problem.limits, grid, problem.orders,
                            problem.bevels, margin_mm, mode=SOFT, coarse=coarse)


def solve(problem: Problem, *, margin_mm: float | None = None) -> tuple[SearchResult, Optimum | None]:
    """Branch and bound on the grid, then refinement of every candidate minimum."""
    lo, hi = problem.entry_range_mm
    grid = problem.grid()
    spacing = (hi - lo) / max(grid.size - 1, 1)
    if margin_mm is None:
        margin_mm = max(0.5, 20.0 * spacing)
    result = _search(problem, grid, margin_mm)
    best: Optimum | None = None
    leaves = [(float(lower_bound(lanes, damage, margin_mm).min()), branch, lanes)
              for branch, lanes, damage in result.leaves]
    for low, branch, lanes in sorted(leaves, key=lambda item: item[0]):
        bound = best.damage_mm if best is not None else result.incumbent_mm
        if low > bound:
            continue
        fun = BranchFunction(branch, problem.targets, problem.radius_mm, problem.limits)
        opt = (refine(fun, grid, lanes, threshold_mm=bound, margin_mm=margin_mm) if grid.size > 1
               else Optimum(branch, lo, fun.scalar(lo), 0.0))
        if opt is not None and (best is None or opt.damage_mm < best.damage_mm):
            best = opt
    result.best = best
    return result, best


def plan(targets_mm, radius_mm, *, entry_range_mm=None, order="best", bevel="any", constraints=None):
    """The minimum-damage plan reaching every target from one port (see the package doc).

    ``targets_mm``: (x, y) pairs in the tissue frame, numbered from 1; ``radius_mm``: the
    needle's radius of curvature; ``entry_range_mm``: allowed port x (default: every x from
    which some target is within 2r); ``order``: "best" or a permutation of target numbers;
    ``bevel``: "any", "left" or "right" (initial curving side); ``constraints``: Constraints.
    Raises PlanError when the input is invalid or no feasible plan exists.
    """
    from needlerig.planner.steps import build_plan

    problem = make_problem(targets_mm, radius_mm, entry_range_mm=entry_range_mm, order=order, bevel=bevel,
                           constraints=constraints)
    lim = problem.limits
    # with a radius tolerance the search checks the band at BAND_SAMPLES radii (+ zoom); the plan
    # found is re-checked densely (clearance.band_clearance) and, should that find a violation the
    # search missed, searched again with a denser band
    for samples in ((lim.band_samples,) if lim.radius_tolerance <= 0 else (lim.band_samples, 33, 129)):
        problem = replace(problem, limits=replace(lim, band_samples=samples))
        result, best = solve(problem)
        if best is None:
            _depth_bound(problem)
            why = branch_and_bound(problem.targets, problem.radius_mm, problem.limits, problem.grid(),
                                   problem.orders, problem.bevels, math.inf, explain=True)
            raise InfeasiblePlanError(explain_infeasible(why, problem.radius_mm, problem.limits))
        b = best.branch
        built = build_plan(problem.targets, problem.radius_mm, problem.limits, b.visited, b.first_bevel,
                           b.choices, best.x_mm, reorder=problem.orders is None)
        built = with_clearance(built, lim)
        if lim.radius_tolerance <= 0 or band_ok(built, lim):
            break
    else:
        raise InfeasiblePlanError("no plan found whose track stays clear over the whole radius band "
                                  "(the dense re-check rejected the search's best)")
    built.extras.update({"x_precision_mm": float(best.x_bracket_mm), "grid_points": int(result.grid_x.size),
                         "nodes": result.evaluated_nodes, "band_samples": problem.limits.band_samples})
    return built


def _depth_bound(problem: Problem) -> None:
    """InfeasiblePlanError saying so when only the maximum depth stands in the way: without it a plan
    exists (how deep its needle goes is said)."""
    from needlerig.planner.clearance import max_depth_of
    from needlerig.planner.steps import build_plan

    lim = problem.limits
    if not math.isfinite(lim.max_depth_mm):
        return
    free = replace(problem, limits=replace(lim, max_depth_mm=math.inf))
    _result, best = solve(free)
    if best is None:
        return
    b = best.branch
    built = build_plan(free.targets, free.radius_mm, free.limits, b.visited, b.first_bevel, b.choices,
                       best.x_mm, reorder=free.orders is None)
    raise InfeasiblePlanError("every plan needs the needle deeper than the maximum depth of "
                              f"{lim.max_depth_mm:g} mm (the least-damage plan without it goes "
                              f"{max_depth_of(built.steps):.0f} mm deep)")


#: how far (mm) the dense re-check may find a track inside the clearance or above y = 0 before the
#: plan is searched again with a denser band
BAND_SLACK_MM = 1e-6


def with_clearance(built, limits: Limits):
    """``built`` with min_clearance_mm / worst_clearance_mm filled in (None without obstacles);
    ``extras["band_min_y_mm"]``: the lowest track point over the radius band."""
    from needlerig.planner.clearance import band_clearance, track_clearance

    args = (built.entry_mm, built.insertion_angle_deg, built.initial_bevel, built.steps, built.radius_mm)
    nominal, _k, low = track_clearance(limits.obstacles, *args)
    worst = nominal
    if limits.radius_tolerance > 0:  # without a band, band_clearance is this same track_clearance
        worst, _r, low = band_clearance(limits.obstacles, *args, limits.radius_tolerance)
    built.extras["band_min_y_mm"] = low
    if not limits.obstacles:
        return built
    return replace(built, min_clearance_mm=nominal, worst_clearance_mm=min(worst, nominal))


def band_ok(built, limits: Limits) -> bool:
    low_ok = built.extras["band_min_y_mm"] >= -BAND_SLACK_MM
    return low_ok and (built.worst_clearance_mm is None
                       or built.worst_clearance_mm >= limits.clearance_mm - BAND_SLACK_MM)


def cost_curves(problem: Problem,
                max_orders: int = 24) -> tuple[np.ndarray, dict[tuple[tuple[int, ...], int], np.ndarray]]:
    """Damage against port x on the grid for every (order, initial bevel): min over branches.

    Orders are 1-based in the keys. With more than ``max_orders`` orders only the best ones
    (by their grid minimum) are returned. Costs are inf where no branch exists.
    """
    grid = problem.grid()
    result = branch_and_bound(problem.targets, problem.radius_mm, problem.limits, grid, problem.orders,
                              problem.bevels, math.inf)
    curves: dict[tuple[tuple[int, ...], int], np.ndarray] = {}
    for branch, lanes, damage in result.leaves:
        key = (tuple(t + 1 for t in branch.visited), branch.first_bevel)
        curve = curves.setdefault(key, np.full(grid.size, np.inf))
        np.minimum.at(curve, lanes, damage)
    if len(curves) > max_orders:
        keep = sorted(curves, key=lambda k: float(curves[k].min()))[:max_orders]
        curves = {k: curves[k] for k in keep}
    return grid, curves
