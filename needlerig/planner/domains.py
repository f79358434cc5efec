"""The exact domain of one branch over the port x, and its optimum there.

A branch (order, initial bevel, centre choices, turning arcs) exists where every condition that
bounds it holds: its arcs exist, stay in the tissue, within the depth, angle and entry ranges, and
keep the clearance. Every condition is a signed margin, a continuous function of the port x
(``chains``: >= 0 where it holds; geometry is continued past the point where it stops existing).
The domain is found as intervals, not sampled:

1. The margins are evaluated on the grid (only where the damage can matter). Every sign change of a
   margin between two neighbouring grid points brackets one of its roots; every grid maximum of a
   margin that is negative but within what its curvature could hide (a condition met only between
   two grid points) is zoomed on, and where it rises to >= 0 it brackets two roots.
2. Every root is located by vectorised multisection (``ROOT_POINTS`` per bracket per round, half of
   them focused on the secant estimate: at least 32-fold a round, on a jump too, and some 1000-fold
   on a smooth margin) to ``ROOT_TOL_MM``.
3. Between consecutive roots no margin changes sign, so the feasible intervals are the runs of
   feasible points among the grid points and the two sides of every root.
4. The optimum over each interval: every local minimum of the damage sampled there (interval edges
   included) is zoomed on (vectorised over the candidates, ``ZOOM_POINTS`` per round), interior ones
   polished by the vertex of a least-squares parabola (the damage is flat to rounding near its
   minimum), to ``X_TOL_MM``.

A domain narrower than the grid step is found like a wide one, provided each margin has at most one
extremum per grid step (they are smooth functions of x at the scale of the radius).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from needlerig.planner import (
    kernels,
    kernels_refine,  # noqa: F401 (registers the branch kernels)
)
from needlerig.planner.chains import ALL, TWO_PI, BodyArc, Limits, follow, peaks, steps
from needlerig.planner.lanes import batched_track, nominal_track
from needlerig.planner.turns import turn, turn_reach

X_TOL_MM = 1e-7
ROOT_TOL_MM = 1e-10
ROOT_ITERATIONS = 40
ROOT_POINTS = 63
#: of which spread evenly over the bracket (the others focused on the secant estimate, over a
#: ROOT_FOCUS-th of the bracket)
ROOT_COARSE = 31
ROOT_FOCUS = 64.0
ZOOM_POINTS = 129
#: points per round after the first (the first finds the minimum among ZOOM_POINTS over the whole
#: interval; the later ones only narrow the two steps round it)
ZOOM_NEXT_POINTS = 17
POLISH_POINTS = 41
#: the root finding and the zooms by the compiled kernels where they apply (``_Points.branch_args``)
REFINE_KERNELS = True
_ROOT_U = np.ascontiguousarray(np.linspace(0.0, 1.0, ROOT_COARSE + 2)[1:-1])
_ROOT_V = np.linspace(-1.0, 1.0, ROOT_POINTS - ROOT_COARSE)
_ZOOM_U = np.linspace(0.0, 1.0, ZOOM_POINTS)
_ZOOM_NEXT_U = np.linspace(0.0, 1.0, ZOOM_NEXT_POINTS)
POLISH_HALF_WIDTH_MM = 0.02


@dataclass(frozen=True)
class Branch:
    """One geometric branch: order (0-based), initial bevel sign, per-step (arc j, centre sign)."""

    visited: tuple[int, ...]
    first_bevel: int
    choices: tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class Optimum:
    """Refined optimum of one branch."""

    branch: Branch
    x_mm: float
    damage_mm: float
    x_bracket_mm: float  # width of the final bracket (precision reached)


class BranchFunction:
    """Damage of one branch as a function of the port x (inf where the branch is invalid), and the
    margins of the conditions that bound it."""

    def __init__(self, branch: Branch, targets: np.ndarray, radius_mm: float, limits: Limits) -> None:
        self.branch = branch
        self.targets = targets
        self.radius_mm = radius_mm
        self.limits = limits
        self.calls = 0
        self._arrays: tuple | None = None  # the branch as the kernels take it (``kernel_args``)

    def evaluate(self, x: np.ndarray | float, check_track: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """(damage, margins) at every x: margins has one row per condition (>= 0: met)."""
        xs = np.atleast_1d(np.asarray(x, dtype=float))
        self.calls += 1
        if not check_track or self.limits.radius_tolerance <= 0:
            return self._direct(xs, check_track and bool(self.limits.obstacles))
        return self._followed(xs, check_track)

    def _followed(self, xs: np.ndarray, check_track: bool) -> tuple[np.ndarray, np.ndarray]:
        """``evaluate`` by ``chains.follow`` (the radius band's margins too)."""
        # the nominal clearance of every arc in one pass (``lanes.nominal_track``), in its rows' places
        batched = check_track and batched_track(self.limits)
        history = follow(xs, self.targets, self.radius_mm, self.limits, self.branch.visited,
                         self.branch.first_bevel, self.branch.choices, check_track and not batched, mode=ALL)
        last = history[-1]
        rows = last.margins
        if batched:
            rows, start = [], 0
            for chain, nominal in zip(history, nominal_track([h.arcs[-1] for h in history], self.radius_mm,
                                                             self.limits)):
                rows += chain.margins[start:] + [nominal]
                start = len(chain.margins)
        margins = np.array(rows) if rows else np.zeros((0, xs.size))
        return last.damage, margins

    def _direct(self, x: np.ndarray, clearance: bool, need_row: np.ndarray | None = None,
                sign_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``evaluate`` without the radius band: ``chains.follow``'s numbers (ALL mode: every lane
        kept) computed straight along the branch, without its chains, and with the nominal clearance
        of every arc in one pass when ``clearance``: with ``need_row`` (per point, the one row wanted
        there) an arc's clearance row only at the points that want it (NaN elsewhere); with
        ``sign_only`` the clearance rows only as far as their signs (``lanes.nominal_track``)."""
        if kernels.ENABLED:
            return self._direct_kernel(x, clearance, need_row, sign_only)
        r = self.radius_mm
        lim = self.limits
        visited, choices = self.branch.visited, self.branch.choices
        # first arc (``chains.first_arcs``, one centre and bevel)
        px, py = self.targets[visited[0]]
        c, s = choices[0][1], self.branch.first_bevel
        dx = px - x
        k = np.hypot(dx, py)
        far = 2.0 * r - k
        k_i = np.maximum(k, 1e-300)
        h = np.sqrt(np.maximum(r * r - 0.25 * k_i * k_i, 0.0))
        ux, uy = dx / k_i, py / k_i
        mx, my = x + 0.5 * dx, 0.5 * py
        ox = mx - c * h * uy
        oy = my + c * h * ux
        phi0 = np.arctan2(0.0 - oy, x - ox)
        sweep0 = np.mod(phi0 - np.arctan2(py - oy, px - ox), TWO_PI)
        hx = s * oy / r
        hy = s * (x - ox) / r
        heading = np.arctan2(hy, hx)
        sweep = sweep0 if s < 0 else np.mod(-sweep0, TWO_PI)
        length = r * sweep
        arcs = [BodyArc(ox, oy, phi0, sweep, s)]
        groups = [[far, hy, heading - lim.angle_min_rad, lim.angle_max_rad - heading,
                   lim.max_depth_mm - length]]
        newest = [arcs[0]]
        damage = length
        bevel = s
        # every next arc (``chains.next_arcs`` with its choice, rotating)
        for t, (j, c) in zip(visited[1:], choices[1:]):
            px, py = self.targets[t]
            new_sign = -bevel
            depth_before = np.zeros(x.shape)
            for i in range(1, j + 1):
                depth_before = depth_before + r * arcs[i - 1].sweep
            arc_j = arcs[j]
            geo = turn_reach(arc_j.cx, arc_j.cy, px, py, r)
            near_m, far_m = geo[0], geo[1]
            tn = turn(arc_j.cx, arc_j.cy, arc_j.phi0, arc_j.sweep, arc_j.sign, geo, c, px, py, r, new_sign)
            ox, oy, ty, pos, on_track = tn.ox, tn.oy, tn.ty, tn.pos, tn.on_track
            phi0_new, sweep_new, in_tissue = tn.phi0_new, tn.sweep_new, tn.in_tissue
            depth = depth_before + r * pos + r * sweep_new
            groups.append([near_m, far_m, on_track, in_tissue, lim.max_depth_mm - depth,
                           ty - lim.min_turn_y_mm])
            new = BodyArc(ox, oy, phi0_new, sweep_new, new_sign)
            arcs = arcs[:j] + [BodyArc(arc_j.cx, arc_j.cy, arc_j.phi0, pos, arc_j.sign), new]
            newest.append(new)
            damage = damage + r * sweep_new
            bevel = new_sign
        return self._with_clearance(damage, groups, newest, x, clearance, need_row, sign_only)

    def _direct_kernel(self, x: np.ndarray, clearance: bool, need_row: np.ndarray | None,
                       sign_only: bool) -> tuple[np.ndarray, np.ndarray]:
        """``_direct`` by ``kernels.direct_eval`` (the clearance rows as there)."""
        b = self.branch
        tx, ty, visited, cj, cc, fb, r, amin, amax, maxd, minty = self.kernel_args()
        damage, margins, arcs = kernels.kernel("direct_eval")(
            np.ascontiguousarray(x, dtype=float), tx, ty, visited, cj, cc, fb, r, amin, amax, maxd, minty)
        if not clearance:
            return damage, margins
        groups = [list(margins[:5])] + [list(margins[5 + 6 * q:11 + 6 * q]) for q in range(len(visited) - 1)]
        newest, sign = [], b.first_bevel
        for q in range(len(visited)):
            newest.append(BodyArc(arcs[q, 0], arcs[q, 1], arcs[q, 2], arcs[q, 3], sign))
            sign = -sign
        return self._with_clearance(damage, groups, newest, x, clearance, need_row, sign_only)

    def kernel_args(self) -> tuple:
        """The branch and its limits as the kernels take them (``kernels.direct_eval``'s arguments after
        the ports)."""
        if self._arrays is None:
            b, lim = self.branch, self.limits
            self._arrays = (np.ascontiguousarray(self.targets[:, 0], dtype=float),
                            np.ascontiguousarray(self.targets[:, 1], dtype=float),
                            np.array(b.visited, dtype=np.int64),
                            np.array([j for j, _c in b.choices], np.int64),
                            np.array([float(c) for _j, c in b.choices]),
                            int(b.first_bevel), float(self.radius_mm), float(lim.angle_min_rad),
                            float(lim.angle_max_rad), float(lim.max_depth_mm), float(lim.min_turn_y_mm))
        return self._arrays

    def _with_clearance(self, damage: np.ndarray, groups: list[list[np.ndarray]], newest: list[BodyArc],
                        x: np.ndarray, clearance: bool, need_row: np.ndarray | None,
                        sign_only: bool) -> tuple[np.ndarray, np.ndarray]:
        """``_direct``'s (damage, margins) with the clearance row of each arc after its conditions."""
        r, lim = self.radius_mm, self.limits
        if clearance and need_row is None:
            for g, nominal in zip(groups, nominal_track(newest, r, lim, sign_only)):
                g.append(nominal)
        elif clearance:
            # the clearance row of arc i is row 5 + 7 i (after its conditions, 5 for the first arc, 6 on)
            wanted = [np.flatnonzero(need_row == 5 + 7 * i) for i in range(len(groups))]
            arcs_wanted = [a.take(w) for a, w in zip(newest, wanted) if w.size]
            values = iter(nominal_track(arcs_wanted, r, lim))
            for g, w in zip(groups, wanted):
                row = np.full(x.shape, np.nan)
                if w.size:
                    row[w] = next(values)
                g.append(row)
        return damage, np.array([row for g in groups for row in g])

    def exist_rows(self, check_track: bool = True) -> list[int]:
        """The rows of ``evaluate``'s margins that say whether an arc exists at all (within 2r of
        the port, between r and 3r of the previous centre): the others mean nothing beyond them."""
        lim = self.limits
        nt = (int(bool(lim.obstacles)) + int(lim.radius_tolerance > 0)) if check_track else 0
        rows, base = [0], 5 + nt
        for _ in self.branch.visited[1:]:
            rows += [base, base + 1]
            base += 6 + nt
        return rows

    def __call__(self, x: np.ndarray | float, check_track: bool = True) -> np.ndarray:
        damage, margins = self.evaluate(x, check_track)
        return np.where(np.all(margins >= 0, axis=0), damage, np.inf)

    def scalar(self, x: float) -> float:
        return float(self(x)[0])


#: added to the damage's change between neighbouring grid points in ``lower_bound`` (covers a
#: curvature of the damage up to 8 BOUND_SLACK_MM / h^2 per mm^2 between them: 3.2 / mm^2 on the
#: search's grid of at most 1 mm; the damage curves by at most 0.05 / mm^2 at the 51 minima inside a
#: domain on the leaf branches of 96 random 1-4 target scenes, sampled every 5 um)
BOUND_SLACK_MM = 0.4


def lower_bound(lane: np.ndarray, damage: np.ndarray, margin_mm: float) -> np.ndarray:
    """A lower bound of the damage within a grid step of each lane: its damage less the larger
    change to a neighbouring lane plus BOUND_SLACK_MM (a lane without neighbours: less
    ``margin_mm``). The least of three neighbouring values bounds a smooth function between them up
    to its curvature; near a domain edge (a square root) the change to the neighbour covers it."""
    n = lane.size
    if n < 2:
        return damage - margin_mm
    if kernels.ENABLED:
        return kernels.lower_bound_of(lane, damage, margin_mm, BOUND_SLACK_MM)
    adj = lane[1:] == lane[:-1] + 1
    with np.errstate(invalid="ignore"):
        step = np.where(adj, np.abs(damage[1:] - damage[:-1]), np.nan)
    pad = np.array([np.nan])
    both = np.fmax(np.concatenate([pad, step]), np.concatenate([step, pad]))
    return damage - np.where(np.isnan(both), margin_mm, both + BOUND_SLACK_MM)


def _dilate(mask: np.ndarray, k: int) -> np.ndarray:
    out = mask.copy()
    for s in range(1, k + 1):
        out[s:] |= mask[:-s]
        out[:-s] |= mask[s:]
    return out


def _sign_brackets(margins: np.ndarray, xs: np.ndarray, adj: np.ndarray):
    """(lo, hi, f_lo, f_hi, row) of every sign change of a margin between neighbouring points."""
    ok = margins >= 0
    rows, cols = np.nonzero((ok[:, 1:] != ok[:, :-1]) & adj[None, :])
    return xs[cols], xs[cols + 1], margins[rows, cols], margins[rows, cols + 1], rows


def _zoom_rows(values_at, a: np.ndarray, b: np.ndarray, tol: float, stop=None):
    """Minimise per candidate k the function ``values_at(x, k)`` (vectorised: x of shape (K, m)) on
    [a_k, b_k] by zooming: ZOOM_POINTS per round, keep the best's neighbours. ``stop(v)``: candidates
    whose best value meets it stop early. Returns (x, value, width) per candidate."""
    a, b = a.astype(float).copy(), b.astype(float).copy()
    k_all = np.arange(a.size)
    best_x, best_v = a.copy(), np.full(a.size, np.inf)
    width = b - a
    active = k_all
    u = _ZOOM_U
    while active.size:
        xs = a[active, None] + (b[active] - a[active])[:, None] * u[None, :]
        vals = values_at(xs, active)
        i = np.argmin(vals, axis=1)
        rows = np.arange(active.size)
        v = vals[rows, i]
        better = v < best_v[active]
        best_v[active] = np.where(better, v, best_v[active])
        best_x[active] = np.where(better, xs[rows, i], best_x[active])
        width[active] = b[active] - a[active]
        lo = xs[rows, np.maximum(i - 1, 0)]
        hi = xs[rows, np.minimum(i + 1, u.size - 1)]
        a[active], b[active] = lo, hi
        done = (width[active] <= tol) | ~np.isfinite(v)
        if stop is not None:
            done |= stop(best_v[active])
        active = active[~done]
        u = _ZOOM_NEXT_U
    return best_x, best_v, width


class _Points:
    """Evaluations of one branch, kept for the interval assembly."""

    def __init__(self, fun: BranchFunction) -> None:
        self.fun = fun

    def branch_args(self) -> tuple | None:
        """The branch as ``kernels.branch_roots`` / ``branch_zoom`` take it, where they apply: with the
        kernels, and margins without clearance rows (no obstacles, no radius band), else None."""
        fun = self.fun
        lim = fun.limits
        if not (kernels.ENABLED and REFINE_KERNELS) or lim.obstacles or lim.radius_tolerance > 0:
            return None
        fun.calls += 1
        return fun.kernel_args()

    def zoom(self, a: np.ndarray, b: np.ndarray, tol: float, rows: np.ndarray | None = None):
        """``_zoom_rows`` of the damage (``rows`` None) or of minus margin ``rows[k]`` (stopping at <= 0)
        over [a_k, b_k]: by ``kernels.branch_zoom`` where it applies, else by numpy."""
        args = self.branch_args()
        if args is None:
            if rows is None:
                return _zoom_rows(lambda xx, k: self.damage(xx), a, b, tol)
            return _zoom_rows(lambda x, k: -self.margin_rows(x, rows[k]), a, b, tol, stop=lambda v: v <= 0)
        a, b = a.astype(float).copy(), b.astype(float).copy()
        best_x, best_v, width = a.copy(), np.full(a.size, np.inf), b - a
        row = np.full(a.size, -1, np.int64) if rows is None else np.asarray(rows, np.int64)
        kernels.kernel("branch_zoom")(a, b, float(tol), _ZOOM_U, _ZOOM_NEXT_U, row, rows is not None, best_x,
                                      best_v, width, *args)
        return best_x, best_v, width

    def margin_rows(self, xs: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Margin ``rows[k]`` at ``xs[k, :]`` for every candidate k (the clearance of an arc only where
        it is wanted)."""
        fun = self.fun
        if fun.limits.obstacles and fun.limits.radius_tolerance <= 0:
            fun.calls += 1
            _d, m = fun._direct(xs.ravel(), True, np.repeat(rows, xs.shape[1]))
        else:
            _d, m = fun.evaluate(xs.ravel())
        m = m.reshape(m.shape[0], *xs.shape)
        return m[rows, np.arange(xs.shape[0])]

    def damage(self, xs: np.ndarray) -> np.ndarray:
        """The damage at ``xs`` where every condition holds, else inf (the margins' signs only)."""
        d, m = self.feasible(xs.ravel())
        return np.where(m, d, np.inf).reshape(xs.shape)

    def feasible(self, xs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(damage, whether every condition holds) at ``xs``: with obstacles (no radius band) the
        clearance measured only as far as its sign (``nominal_track``), the same answers."""
        fun = self.fun
        if fun.limits.obstacles and fun.limits.radius_tolerance <= 0:
            fun.calls += 1
            d, m = fun._direct(xs, True, sign_only=True)
        else:
            d, m = fun.evaluate(xs)
        return d, np.all(m >= 0, axis=0)


def _peak_brackets(pts: _Points, margins: np.ndarray, xs: np.ndarray, adj: np.ndarray):
    """Brackets of the roots on both sides of every grid maximum of a margin that is negative on the
    grid but rises to >= 0 between grid points (found by zooming on the maximum)."""
    if margins.shape[1] < 3:
        return None
    if kernels.ENABLED:
        cand = kernels.kernel("peak_candidates")(np.ascontiguousarray(margins, dtype=float),
                                                 np.ascontiguousarray(adj))
    else:
        near = peaks(margins, adj)
        if near is None:
            return None
        m0, m1, m2 = margins[:, :-2], margins[:, 1:-1], margins[:, 2:]
        cand = near & (m1 >= m0) & (m1 >= m2)
    rows, cols = np.nonzero(cand)
    if not rows.size:
        return None
    a, b = xs[cols], xs[cols + 2]
    x_top, v_top, _w = pts.zoom(a, b, ROOT_TOL_MM, rows)
    hit = v_top <= 0  # a point where the margin is >= 0
    if not np.any(hit):
        return None
    rows, a, b, x_top = rows[hit], a[hit], b[hit], x_top[hit]
    f_top = -v_top[hit]
    f_a, f_b = margins[rows, cols[hit]], margins[rows, cols[hit] + 2]
    return (np.concatenate([a, x_top]), np.concatenate([x_top, b]), np.concatenate([f_a, f_top]),
            np.concatenate([f_top, f_b]), np.concatenate([rows, rows]))


def _roots(pts: _Points, lo, hi, f_lo, f_hi, rows) -> tuple[np.ndarray, np.ndarray]:
    """Every bracket at once narrowed to ROOT_TOL_MM by multisection (ROOT_POINTS per bracket per
    round, keeping the first sign change): ROOT_COARSE of them spread evenly over the bracket, the
    others over the ROOT_FOCUS-th part of it around the secant estimate of the root. At least a
    32-fold shrink per round whatever the margin's shape, a jump (an angle wrapping round) included,
    and on a smooth margin, where the root falls among the focused points, some 1000-fold (the
    evenly spread multisection: 64-fold; the 3-target benchmark scenes need 91 margin evaluations
    instead of 126). Returns the final brackets (lo, hi), each end on its own side of the root."""
    lo, hi, f_lo, f_hi = (np.array(v, dtype=float) for v in (lo, hi, f_lo, f_hi))
    u, v = _ROOT_U, _ROOT_V
    branch_args = getattr(pts, "branch_args", None)
    args = branch_args() if branch_args is not None else None
    if args is not None:  # the same multisection point for point, compiled
        kernels.kernel("branch_roots")(lo, hi, f_lo, f_hi, np.asarray(rows, np.int64), u, v, ROOT_TOL_MM,
                                       ROOT_ITERATIONS, ROOT_FOCUS, *args)
        return lo, hi
    for _ in range(ROOT_ITERATIONS):
        act = np.flatnonzero(hi - lo > ROOT_TOL_MM)
        if not act.size:
            break
        a, b, fa, fb = lo[act], hi[act], f_lo[act], f_hi[act]
        w = b - a
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            est = a + w * (fa / (fa - fb))
        est = np.where(np.isfinite(est), np.clip(est, a, b), a + 0.5 * w)
        focus = np.clip(est[:, None] + (w / ROOT_FOCUS)[:, None] * v[None, :], a[:, None], b[:, None])
        xs = np.sort(np.concatenate([a[:, None] + w[:, None] * u[None, :], focus], axis=1), axis=1)
        fs = pts.margin_rows(xs, rows[act])
        side = (fs >= 0) == (fa[:, None] >= 0)
        # the first point on the other side than lo (none: the root lies after the last point)
        k = np.where(np.all(side, axis=1), ROOT_POINTS, np.argmin(side, axis=1))
        rows_a = np.arange(act.size)
        below, above = np.maximum(k - 1, 0), np.minimum(k, ROOT_POINTS - 1)
        lo[act] = np.where(k > 0, xs[rows_a, below], a)
        f_lo[act] = np.where(k > 0, fs[rows_a, below], fa)
        hi[act] = np.where(k < ROOT_POINTS, xs[rows_a, above], b)
        f_hi[act] = np.where(k < ROOT_POINTS, fs[rows_a, above], fb)
    return lo, hi


def _polish(pts: _Points, x: np.ndarray, v: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The vertex of a least-squares parabola through POLISH_POINTS samples over x +- half, kept where
    every sample is valid, the parabola convex, the vertex inside and its cost no worse."""
    u = np.linspace(-1.0, 1.0, POLISH_POINTS)
    vander = np.column_stack([u * u, u, np.ones_like(u)])
    xs = x[:, None] + half[:, None] * u[None, :]
    ys = pts.damage(xs)
    ok = np.all(np.isfinite(ys), axis=1)
    if not np.any(ok):
        return x, v
    coef = np.linalg.lstsq(vander, (ys[ok] - v[ok, None]).T, rcond=None)[0]
    qa, qb = coef[0], coef[1]
    idx = np.flatnonzero(ok)
    good = qa > 0
    uv = np.where(good, -qb / (2.0 * np.where(good, qa, 1.0)), 0.0)
    good &= np.abs(uv) <= 1.0
    idx, uv = idx[good], uv[good]
    if not idx.size:
        return x, v
    vertex = x[idx] + half[idx] * uv
    fv = pts.damage(vertex[:, None])[:, 0]
    better = fv <= v[idx] + 1e-12
    x, v = x.copy(), v.copy()
    x[idx[better]], v[idx[better]] = vertex[better], fv[better]
    return x, v


def refine(fun: BranchFunction, grid_x: np.ndarray, lanes: np.ndarray, tol: float = X_TOL_MM,
           threshold_mm: float = math.inf, margin_mm: float = 0.5) -> Optimum | None:
    """The optimum of one branch over its exact domain (see the module doc), where its damage on the
    grid may be within ``threshold_mm`` (``lower_bound``); ``lanes``: the grid points where the
    search met it."""
    n = grid_x.size
    lo_l, hi_l = max(int(lanes.min()) - 2, 0), min(int(lanes.max()) + 3, n)
    pts = _Points(fun)
    args = pts.branch_args()
    if args is not None:  # everything up to the zoom in one kernel call, the same numbers
        found, a, b, lo_e, hi_e = kernels.kernel("refine_core")(
            np.ascontiguousarray(grid_x, dtype=float), lo_l, hi_l, float(threshold_mm), float(margin_mm),
            BOUND_SLACK_MM, _ROOT_U, _ROOT_V, ROOT_TOL_MM, ROOT_ITERATIONS, ROOT_FOCUS, _ZOOM_U, _ZOOM_NEXT_U,
            *args)
        if not found or not a.size:
            return None
        return _best_of(pts, fun, a, b, lo_e, hi_e, tol)
    idx = np.arange(lo_l, hi_l)
    track = fun.limits.checks_track
    damage, margins = fun.evaluate(grid_x[idx], check_track=False)
    roi = _dilate(lower_bound(idx, damage, margin_mm) <= threshold_mm, 2)
    if not roi.any():
        return None
    idx = idx[roi]
    xs = grid_x[idx]
    if track:
        damage, margins = fun.evaluate(xs)
    else:
        damage, margins = damage[roi], margins[:, roi]
    adj = idx[1:] == idx[:-1] + 1
    # only the grid steps where every condition may hold somewhere matter (chains.steps)
    exist = np.min(margins[fun.exist_rows(track)], axis=0)
    adj = adj & (kernels.steps_soft(idx, margins, exist) if kernels.ENABLED else steps(idx, margins, exist))
    parts = [_sign_brackets(margins, xs, adj)]
    peaks = _peak_brackets(pts, margins, xs, adj)
    if peaks is not None:
        parts.append(peaks)
    lo, hi, f_lo, f_hi, rows = (np.concatenate([p[k] for p in parts]) for k in range(5))
    feasible = np.all(margins >= 0, axis=0)
    all_x, all_d, all_ok = xs, damage, feasible
    if lo.size:
        r_lo, r_hi = _roots(pts, lo, hi, f_lo, f_hi, rows)
        extra = np.concatenate([r_lo, r_hi])
        d_e, ok_e = pts.feasible(extra)
        all_x = np.concatenate([xs, extra])
        all_d = np.concatenate([damage, d_e])
        all_ok = np.concatenate([feasible, ok_e])
    # runs of grid points (a gap: lanes the search never met, or beyond the threshold)
    run_of_sample = np.concatenate([[0], np.cumsum(~adj)])
    cell = np.clip(np.searchsorted(xs, all_x, side="right") - 1, 0, xs.size - 1)
    run = run_of_sample[cell]
    order = np.lexsort((all_x, run))
    all_x, all_d, all_ok, run = all_x[order], all_d[order], all_ok[order], run[order]
    # feasible intervals: consecutive feasible points of one run
    starts = np.flatnonzero(all_ok & ~np.r_[False, all_ok[:-1] & (run[1:] == run[:-1])])
    cand_a, cand_b, edge_lo, edge_hi = [], [], [], []
    for start in starts.tolist():
        s: int = start
        e: int = s
        while e + 1 < all_x.size and all_ok[e + 1] and run[e + 1] == run[s]:
            e += 1
        d = all_d[s:e + 1]
        for q in range(e - s + 1):
            if (q > 0 and d[q] > d[q - 1]) or (q < e - s and d[q] > d[q + 1]):
                continue
            cand_a.append(all_x[s + max(q - 1, 0)])
            cand_b.append(all_x[s + min(q + 1, e - s)])
            edge_lo.append(all_x[s])
            edge_hi.append(all_x[e])
    if not cand_a:
        return None
    return _best_of(pts, fun, np.array(cand_a), np.array(cand_b), np.array(edge_lo), np.array(edge_hi), tol)


def _best_of(pts: _Points, fun: BranchFunction, a: np.ndarray, b: np.ndarray, lo_e: np.ndarray,
             hi_e: np.ndarray, tol: float) -> Optimum | None:
    """``refine``'s optimum from its candidates [a_k, b_k] (local minima of the damage sampled on feasible
    intervals [lo_e_k, hi_e_k]): each zoomed on, the interior ones polished."""
    x, v, w = pts.zoom(a, b, tol)
    half = np.minimum(POLISH_HALF_WIDTH_MM, 0.5 * np.minimum(x - lo_e, hi_e - x))
    inner = np.flatnonzero(np.isfinite(v) & (half > 1e-5))
    if inner.size:
        px, pv = _polish(pts, x[inner], v[inner], half[inner])
        x[inner], v[inner] = px, pv
    k = int(np.argmin(v))
    if not math.isfinite(float(v[k])):
        return None
    return Optimum(fun.branch, float(x[k]), float(v[k]), float(max(w[k], ROOT_TOL_MM)))
