"""Compiled kernels (numba) for the planner's hot loops, with numpy as the fallback.

Why: at a few targets the planner's time went to numpy's per-call overhead (the search's nodes hold
~100-200 lanes) and to the many temporary arrays of its lane-wise logic (the SOFT lane selection
``chains.steps`` / ``peaks`` makes some 40 passes over every margin; issue 23). Each kernel here
computes, lane by lane in one pass, the numbers of one numpy function of the planner (named in its
doc); the callers use the kernel when ``ENABLED`` and the numpy code otherwise (test_planner_kernels
holds the two equal on seeded random inputs). ``kernels_clearance`` holds the obstacle distances'.

``ENABLED``: numba imports and the environment variable ``NEEDLERIG_NO_NUMBA`` is not "1" (decided
on its first read, the first plan); a live switch (read at each call; set it False to run the numpy
code, e.g. for a one-shot process: importing numba and loading the cached kernels takes ~0.5 s).
The kernels are compiled on first use, not at import, with ``cache=True``: numba keeps the machine
code beside this file (``__pycache__``, or its user cache where that is not writable), so only the
first run after an install or an edit compiles (~11 s); a later process loads it.

Every kernel is written as plain Python over scalars (``math`` only; ``plain(name)`` returns it so),
``kernel(name)`` compiled; the helpers they call (a leading underscore) are compiled into them. The
selection kernels use only + - * / and comparisons: numpy's numbers bit for bit. The geometry kernels
use the C library's atan2, which is an ulp from numpy's vectorised one on some inputs, and
sqrt(x^2 + y^2) for lengths (``_hyp``; hypot is 8x slower), an ulp from numpy's hypot; so that a plan
is checked with the numbers it was found with, every path of the planner takes the first arcs and the
turns from the kernels when they are enabled (``chains.first_arcs``, ``turns.turn``), and the lengths
numpy computes beside them the kernels' way (``hyp``).

What runs here (issue 23): a search node's extension (``extend_pack``: turn geometry, damage bound,
SOFT selection, folded margin, the children gathered), its prune (``prune_keep``), the first arcs
(``first_soft``), the refinement up to its zoom (``refine_core``: the grid's brackets, peaks, roots and
feasible intervals) and the zooms (``branch_zoom``), besides the numpy functions' kernels.
"""
from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np


def _numba_usable() -> bool:
    """Not switched off (NEEDLERIG_NO_NUMBA=1) and numba imports (it refuses numpy versions it does not
    support with an ImportError)."""
    if os.environ.get("NEEDLERIG_NO_NUMBA", "") == "1":
        return False
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def __getattr__(name: str) -> Any:
    """``ENABLED`` decided on its first read (the first plan: numba is imported then, not when the
    planner is), then an ordinary module attribute."""
    if name == "ENABLED":
        value = _numba_usable()
        globals()["ENABLED"] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

#: ``chains`` constants, repeated here so that this module imports nothing of the planner (a test holds
#: them equal)
CELL_SLACK = 0.25
PEAK_SLACK = 0.25
EDGE_FACTOR = 4.0
BOUND_SLACK_MM = 0.4
ANGLE_EPS = 1e-12  # ``obstacles.ANGLE_EPS``

_compiled: dict[str, Callable[..., Any]] = {}
#: kernels that other kernels call (compiled into them as well)
_CALLED = {"soft_select", "soft_steps", "lower_bound_rows", "turn_grid", "first_arc_rows", "extend_soft",
           "peak_candidates", "direct_eval", "branch_roots", "branch_zoom", "to_go_rows"}
_PLAIN: dict[str, Callable[..., Any]] = {}
_done: set[str] = set()


def _plain(f: Callable[..., Any]) -> Callable[..., Any]:
    _PLAIN[f.__name__] = f
    return f


def kernel(name: str) -> Callable[..., Any]:
    """The kernel ``name`` compiled (numba, cached on disk); compiles every kernel on first use."""
    f = _compiled.get(name)
    if f is None:
        _compile_all()
        f = _compiled[name]
    return f


def plain(name: str) -> Callable[..., Any]:
    """The kernel ``name`` as plain Python (slow: for tests on small inputs)."""
    return _PLAIN[name]


def register(helpers: list[str], names: list[str]) -> None:
    """Kernels of another module (``kernels_clearance``), defined with ``_plain``: compiled like these."""
    _ORDER.extend(helpers + names)


def _compile_all() -> None:
    """The kernels (names without a leading underscore) as numba dispatchers, cached on disk; the helpers
    they call (a leading underscore) compiled into them (``register_jitable``: no dispatcher or cache
    file of their own, which halves the time a new process takes to load the kernels)."""
    from numba import njit
    from numba.extending import register_jitable

    for name in _ORDER:
        if name in _done:
            continue
        _done.add(name)
        if name.startswith("_"):
            register_jitable(_PLAIN[name])
        else:
            if name in _CALLED:
                register_jitable(_PLAIN[name])
            _compiled[name] = njit(cache=True, error_model="numpy")(_PLAIN[name])


# ---------------------------------------------------------------------------------------------------
# the SOFT lane selection (``chains.peaks``, ``chains.steps``, ``chains._near``)


@_plain
def _near_at(m, lane, r, b, j):
    """``chains.peaks`` at middle lane j (1 <= j <= n - 2) of row r, branch b."""
    n = m.shape[2]
    if not (lane[j] == lane[j - 1] + 1 and lane[j + 1] == lane[j] + 1):
        return False
    m0, m1, m2 = m[r, b, j - 1], m[r, b, j], m[r, b, j + 1]
    if not (m1 < 0):
        return False
    s2 = m0 - 2.0 * m1 + m2
    slope = 0.5 * (m2 - m0)
    concave = s2 < 0
    tv = -slope / (s2 if concave else -1.0)
    if concave and abs(tv) <= 1.0:
        peak = m1 + 0.5 * slope * tv
    elif m0 != m0 or m2 != m2:
        peak = math.nan  # np.maximum propagates NaN
    else:
        peak = max(m0, m2)
    if not (peak + PEAK_SLACK * abs(s2) + 1e-12 * abs(m1) >= 0):
        return False
    if n < 4:
        return True
    # the third difference over j - 2 .. j + 1 and j - 1 .. j + 2 (where all four are neighbours)
    best = math.inf
    for i in (j - 2, j - 1):
        if i < 0 or i + 3 > n - 1:
            continue
        if lane[i + 3] != lane[i] + 3 or lane[i + 1] != lane[i] + 1 or lane[i + 2] != lane[i] + 2:
            continue
        a0, a1, a2, a3 = m[r, b, i], m[r, b, i + 1], m[r, b, i + 2], m[r, b, i + 3]
        e0, e1, e2 = a1 - a0, a2 - a1, a3 - a2
        d3 = abs((e2 - e1) - (e1 - e0))
        if d3 != d3:
            best = math.nan
        elif best == best and d3 < best:
            best = d3
    if not math.isfinite(best):
        return True  # no smooth stretch to judge by (np.isfinite: inf and NaN alike)
    return best <= 0.5 * abs(s2)


@_plain
def peak_candidates(m, adj):
    """``domains._peak_brackets``' candidates: ``chains.peaks(m, adj) & (m1 >= m0) & (m1 >= m2)`` for m of
    shape (rows, n) and ``adj`` (n - 1): per row and middle point j (index j - 1), a grid maximum that
    fails but may rise to >= 0 near j. (peaks' early answer, no failing point beside a failing one,
    cannot differ here: a failing maximum's neighbours fail too.)"""
    n_r, n = m.shape
    out = np.zeros((n_r, max(n - 2, 0)), np.bool_)
    for r in range(n_r):
        for j in range(1, n - 1):
            if not (adj[j - 1] and adj[j]):
                continue
            m0, m1, m2 = m[r, j - 1], m[r, j], m[r, j + 1]
            if not (m1 < 0 and m1 >= m0 and m1 >= m2):
                continue
            s2 = m0 - 2.0 * m1 + m2
            slope = 0.5 * (m2 - m0)
            concave = s2 < 0
            tv = -slope / (s2 if concave else -1.0)
            if concave and abs(tv) <= 1.0:
                peak = m1 + 0.5 * slope * tv
            else:
                peak = max(m0, m2)  # both are numbers here (m1 >= each)
            if not (peak + PEAK_SLACK * abs(s2) + 1e-12 * abs(m1) >= 0):
                continue
            if n >= 4:
                best = math.inf
                for i in (j - 2, j - 1):
                    if i < 0 or i + 3 > n - 1:
                        continue
                    if not (adj[i] and adj[i + 1] and adj[i + 2]):
                        continue
                    a0, a1, a2, a3 = m[r, i], m[r, i + 1], m[r, i + 2], m[r, i + 3]
                    e0, e1, e2 = a1 - a0, a2 - a1, a3 - a2
                    d3 = abs((e2 - e1) - (e1 - e0))
                    if d3 != d3:
                        best = math.nan
                    elif best == best and d3 < best:
                        best = d3
                if math.isfinite(best) and not (best <= 0.5 * abs(s2)):
                    continue
            out[r, j - 1] = True
    return out


@_plain
def _div(a, b):
    """a / b as numpy divides with the errors ignored (inf, nan)."""
    if b == 0.0:
        if a == 0.0 or a != a:
            return math.nan
        return math.inf if (a > 0) == (math.copysign(1.0, b) > 0) else -math.inf
    return a / b


@_plain
def _steps_row_outer(m, lane, exist, has_exist, b, want, cache, lo_max, hi_min, bad, both, step):
    """``chains.steps`` for every grid step i (between lanes i and i + 1) of branch b where ``want[i]``,
    into ``step``; ``cache`` (rows, lanes; int8): ``_near_at`` of branch b where known (-1: not yet)."""
    n_r, _n_b, n = m.shape
    for i in range(n - 1):
        lo_max[i] = -math.inf
        hi_min[i] = math.inf
        bad[i] = not want[i] or lane[i + 1] != lane[i] + 1
        both[i] = False
    for r in range(n_r):
        for i in range(n - 1):
            if bad[i]:
                continue
            a = m[r, b, i]
            bb = m[r, b, i + 1]
            ea = True
            edge = False
            if has_exist:
                ea = exist[b, i] >= 0
                edge = ea != (exist[b, i + 1] >= 0)
            if edge:
                near_end = a if ea else bb
                if ea:
                    prev = m[r, b, i - 1] if i >= 1 and lane[i] == lane[i - 1] + 1 else math.nan
                else:
                    prev = m[r, b, i + 2] if i + 2 <= n - 1 and lane[i + 2] == lane[i + 1] + 1 else math.nan
                may = near_end >= 0 or prev != prev or abs(near_end) <= EDGE_FACTOR * abs(near_end - prev)
                lo = 0.0 if may else 1.0
                hi = 1.0 if may else 0.0
            elif a >= 0:
                lo = 0.0
                hi = 1.0 if bb >= 0 else _div(a, a - bb)
            elif bb >= 0:
                lo = _div(a, a - bb)
                hi = 1.0
            elif a < 0 and bb < 0:
                both[i] = True  # judged below, by ``peaks``
                continue
            else:
                lo, hi = 1.0, 0.0  # NaN at an end
            if lo != lo or hi != hi:
                bad[i] = True  # np.max / np.min propagate NaN: the comparison fails
                continue
            if lo > lo_max[i]:
                lo_max[i] = lo
            if hi < hi_min[i]:
                hi_min[i] = hi
            if not (lo_max[i] <= hi_min[i] + CELL_SLACK):
                bad[i] = True  # fails whatever the other rows hold
    for r in range(n_r):
        for i in range(n - 1):
            if bad[i] or not both[i]:
                continue
            if has_exist and (exist[b, i] >= 0) != (exist[b, i + 1] >= 0):
                continue
            if not (m[r, b, i] < 0 and m[r, b, i + 1] < 0):
                continue
            # a possible narrow window (lo 0, hi 1: changes nothing here) or none (lo 1, hi 0)
            near = False
            if i + 1 <= n - 2:
                if cache[r, i + 1] < 0:
                    cache[r, i + 1] = 1 if _near_at(m, lane, r, b, i + 1) else 0
                near = cache[r, i + 1] == 1
            if not near and i >= 1:
                if cache[r, i] < 0:
                    cache[r, i] = 1 if _near_at(m, lane, r, b, i) else 0
                near = cache[r, i] == 1
            if not near:
                bad[i] = True
    for i in range(n - 1):
        step[i] = not bad[i]


@_plain
def soft_select(lane, m, exist, has_exist, need):
    """``chains.select(lane, m, SOFT, exist) & need`` for m of shape (rows, branches, lanes), exist and
    need (branches, lanes); only the lanes where ``need`` holds are computed, each grid step once."""
    n_r, n_b, n = m.shape
    out = np.zeros((n_b, n), np.bool_)
    ok = np.empty(n, np.bool_)
    want = np.zeros(max(n - 1, 1), np.bool_)
    lo_max = np.empty(max(n - 1, 1))
    hi_min = np.empty(max(n - 1, 1))
    bad = np.empty(max(n - 1, 1), np.bool_)
    both = np.empty(max(n - 1, 1), np.bool_)
    step = np.zeros(max(n - 1, 1), np.bool_)
    cache = np.empty((n_r, n), np.int8)
    for b in range(n_b):
        any_need = False
        for i in range(n):
            ok[i] = need[b, i]
            any_need = any_need or need[b, i]
        if not any_need:
            continue
        for r in range(n_r):
            for i in range(n):
                if ok[i] and not (m[r, b, i] >= 0):
                    ok[i] = False
        for i in range(n):
            if ok[i]:
                out[b, i] = True
        if n < 2:
            continue
        for i in range(n - 1):
            want[i] = (need[b, i] and not ok[i]) or (need[b, i + 1] and not ok[i + 1])
        cache[:] = -1
        _steps_row_outer(m, lane, exist, has_exist, b, want, cache, lo_max, hi_min, bad, both, step)
        for i in range(n):
            if need[b, i] and not ok[i]:
                out[b, i] = (i >= 1 and step[i - 1]) or (i + 1 < n and step[i])
    return out


@_plain
def soft_steps(lane, m, exist, has_exist):
    """``chains.steps(lane, m, exist)`` for m of shape (rows, branches, lanes): (branches, lanes - 1)."""
    n_r, n_b, n = m.shape
    out = np.zeros((n_b, max(n - 1, 0)), np.bool_)
    if n < 2:
        return out
    want = np.ones(n - 1, np.bool_)
    lo_max = np.empty(n - 1)
    hi_min = np.empty(n - 1)
    bad = np.empty(n - 1, np.bool_)
    both = np.empty(n - 1, np.bool_)
    step = np.zeros(n - 1, np.bool_)
    cache = np.empty((n_r, n), np.int8)
    for b in range(n_b):
        cache[:] = -1
        _steps_row_outer(m, lane, exist, has_exist, b, want, cache, lo_max, hi_min, bad, both, step)
        for i in range(n - 1):
            out[b, i] = step[i]
    return out


# ---------------------------------------------------------------------------------------------------
# the damage bound (``domains.lower_bound``, ``children._lower_bound``)


@_plain
def lower_bound_rows(lane, damage, margin_mm, slack_mm):
    """``children._lower_bound`` (``domains.lower_bound`` with slack BOUND_SLACK_MM) on damage of shape
    (rows, lanes), the lanes' adjacency from ``lane``."""
    n_b, n = damage.shape
    out = np.empty((n_b, n))
    for b in range(n_b):
        for i in range(n):
            both = math.nan
            if i >= 1 and lane[i] == lane[i - 1] + 1:
                s = abs(damage[b, i] - damage[b, i - 1])
                if s == s:
                    both = s
            if i + 1 < n and lane[i + 1] == lane[i] + 1:
                s = abs(damage[b, i + 1] - damage[b, i])
                if s == s and not (both >= s):
                    both = s
            out[b, i] = damage[b, i] - (margin_mm if both != both else both + slack_mm)
    return out


# ---------------------------------------------------------------------------------------------------
# geometry (``turns.turn_reach`` + ``turns.turn``, ``obstacles.arc_point_distance``, ``children.to_go``,
# ``domains.BranchFunction._direct``); np.minimum / np.maximum propagate NaN, so do these


@_plain
def _hyp(x, y):
    """sqrt(x^2 + y^2) (the C library's hypot guards against overflow and is 8x slower; the planner's lengths,
    mm, neither overflow nor underflow: within an ulp of it). Every geometry kernel uses this one, so a
    plan is checked with the numbers it was found with."""
    return math.sqrt(x * x + y * y)


@_plain
def _nmin(a, b):
    if a != a or b != b:
        return math.nan
    return a if a < b else b


@_plain
def _nmax(a, b):
    if a != a or b != b:
        return math.nan
    return a if a > b else b


@_plain
def _mod2pi(a):
    """np.mod(a, 2 pi): numpy's C fmod, then + 2 pi if negative (Python's float %, numba's too). Within
    two turns of 0 without fmod (slow): there a - 2 pi and a + 2 pi are exact (Sterbenz), so fmod's
    result is found exactly."""
    b = 2.0 * math.pi
    if a >= 0:
        if a < b:
            return a if a != 0 else 0.0
        if a < 2.0 * b:
            return a - b
    elif a < 0:
        if a > -b:
            return a + b
        if a > -2.0 * b:
            m = a + b
            return m + b if m != 0 else 0.0
    return a % b


@_plain
def _turn1(cx, cy, phi0, sweep, sign, c, px, py, r, new_sign):
    """``turns.turn_reach`` and ``turns.turn`` at one point: (near, far, ox, oy, ty, pos, on_track,
    phi0_new, sweep_new, in_tissue)."""
    two_pi = 2.0 * math.pi
    vx, vy = px - cx, py - cy
    d = _hyp(vx, vy)
    d_safe = d if d > 0 else 2.0 * r
    a = (d_safe * d_safe + 3.0 * r * r) / (2.0 * d_safe)
    h = math.sqrt(_nmax(4.0 * r * r - a * a, 0.0))
    ux, uy = vx / d_safe, vy / d_safe
    ox = (cx + a * ux) - c * (h * uy)
    oy = (cy + a * uy) + c * (h * ux)
    phi_t = math.atan2(oy - cy, ox - cx)
    pos = _mod2pi(sign * (phi_t - phi0))
    if pos > 0.5 * (sweep + two_pi):
        pos = pos - two_pi
    on_track = _nmin(pos + 1e-12, sweep + 1e-12 - pos)
    pos = _nmin(_nmax(pos, 0.0), sweep)
    phi0_new = phi_t + math.pi
    sweep_new = _mod2pi(new_sign * (math.atan2(py - oy, px - ox) - phi0_new))
    if sweep_new > two_pi - 1e-12:
        sweep_new = 0.0
    to_bottom = _mod2pi(new_sign * (-0.5 * math.pi - phi0_new))
    in_tissue = _nmax(oy - r, to_bottom - sweep_new)
    return d - r, 3.0 * r - d, ox, oy, 0.5 * (cy + oy), pos, on_track, phi0_new, sweep_new, in_tissue


@_plain
def turn_grid(cx, cy, phi0, sweep, before, damage, sign, px, py, r, new_sign, max_depth_mm, min_turn_y_mm):
    """``children.next_arcs_all``'s geometry: turning arcs j (rows of cx, cy, phi0, sweep, before: the
    body length before them; (J, lanes)), targets (px, py) and centres +1 / -1, as (J, T, 2, lanes):
    margins (6, ...: near, far, on_track, in_tissue, depth, turn depth), the new arcs (5, ...: ox, oy,
    pos, phi0_new, sweep_new) and the damage (``damage``: the chain's, per lane)."""
    n_j, n = cx.shape
    n_t = px.shape[0]
    cols = np.empty((6, n_j, n_t, 2, n))
    geo = np.empty((5, n_j, n_t, 2, n))
    dmg = np.empty((n_j, n_t, 2, n))
    for j in range(n_j):
        for t in range(n_t):
            for ci in range(2):
                c = 1.0 if ci == 0 else -1.0
                for i in range(n):
                    near, far, ox, oy, ty, pos, on_track, phi0_new, sweep_new, in_tissue = _turn1(
                        cx[j, i], cy[j, i], phi0[j, i], sweep[j, i], sign, c, px[t], py[t], r, new_sign)
                    cols[0, j, t, ci, i] = near
                    cols[1, j, t, ci, i] = far
                    cols[2, j, t, ci, i] = on_track
                    cols[3, j, t, ci, i] = in_tissue
                    cols[4, j, t, ci, i] = max_depth_mm - (before[j, i] + r * pos + r * sweep_new)
                    cols[5, j, t, ci, i] = ty - min_turn_y_mm
                    geo[0, j, t, ci, i] = ox
                    geo[1, j, t, ci, i] = oy
                    geo[2, j, t, ci, i] = pos
                    geo[3, j, t, ci, i] = phi0_new
                    geo[4, j, t, ci, i] = sweep_new
                    dmg[j, t, ci, i] = damage[i] + r * sweep_new
    return cols, geo, dmg


@_plain
def extend_soft(cx, cy, phi0, sweep, before, damage, sign, px, py, r, new_sign, max_depth_mm, min_turn_y_mm,
                use, lane, best_mm, margin_mm, slack_mm, allowed, has_allowed, prev_least, has_prev):
    """``children.next_arcs_all`` in SOFT mode with the margins folded, in one call: ``turn_grid``'s
    geometry for the combinations k = (turning arc, target, centre) of shape (J, T, 2) laid out flat,
    the damage bound (``lower_bound_rows`` <= ``best_mm``; none when it is inf) and ``allowed``
    ((T, lanes), with ``has_allowed``) as what is needed, and ``soft_select`` on the margin rows
    ``use``. Returns keep (K, lanes), whether each k keeps any lane (K,), the new arcs (5, K, lanes),
    the damage (K, lanes) and the least margin (K, lanes; with ``has_prev``, of ``prev_least`` (lanes,)
    too), NaN as np.min propagates it."""
    all_cols, geo, dmg = turn_grid(cx, cy, phi0, sweep, before, damage, sign, px, py, r, new_sign,
                                   max_depth_mm, min_turn_y_mm)
    n_j, n_t = cx.shape[0], px.shape[0]
    n = cx.shape[1]
    k_all = n_j * n_t * 2
    n_use = use.shape[0]
    flat = all_cols.reshape(6, k_all, n)
    m3 = np.empty((n_use, k_all, n))
    for q in range(n_use):
        m3[q] = flat[use[q]]
    exist = np.empty((k_all, n))
    least = np.empty((k_all, n))
    for k in range(k_all):
        for i in range(n):
            exist[k, i] = _nmin(flat[0, k, i], flat[1, k, i])
            v = m3[0, k, i]
            for q in range(1, n_use):
                v = _nmin(v, m3[q, k, i])
            if has_prev:
                v = _nmin(v, prev_least[i])
            least[k, i] = v
    d2 = dmg.reshape(k_all, n)
    need = np.ones((k_all, n), np.bool_)
    if best_mm < math.inf:
        lb = lower_bound_rows(lane, d2, margin_mm, slack_mm)
        for k in range(k_all):
            for i in range(n):
                need[k, i] = lb[k, i] <= best_mm
    if has_allowed:
        for k in range(k_all):
            t = (k // 2) % n_t
            for i in range(n):
                need[k, i] = need[k, i] and allowed[t, i]
    keep = soft_select(lane, m3, exist, True, need)
    hit = np.zeros(k_all, np.bool_)
    for k in range(k_all):
        for i in range(n):
            if keep[k, i]:
                hit[k] = True
                break
    return keep, hit, geo.reshape(5, k_all, n), d2, least


@_plain
def extend_pack(body, js, damage, lane, x, heading0, px, py, r, new_sign, max_depth_mm, min_turn_y_mm, use,
                best_mm, margin_mm, slack_mm, allowed, has_allowed, prev_least, has_prev):
    """``extend_soft`` on a chain's body ((arcs, 4: cx, cy, phi0, sweep; lanes)) turning on its arcs
    ``js``, with every child's lanes gathered: returns the combinations k that keep a lane (in order),
    where each one's columns start in ``packed`` (one more: the end), the packed columns (rows: port x,
    heading0, damage, least margin, then per body arc of the child, the turning arc's sweep cut to the
    turning point and the new arc last: cx, cy, phi0, sweep) and the kept lanes."""
    n_a = body.shape[0]
    n = body.shape[2]
    n_j = js.shape[0]
    cx = np.empty((n_j, n))
    cy = np.empty((n_j, n))
    phi0 = np.empty((n_j, n))
    sweep = np.empty((n_j, n))
    before = np.empty((n_j, n))
    for q in range(n_j):
        j = js[q]
        for i in range(n):
            cx[q, i], cy[q, i] = body[j, 0, i], body[j, 1, i]
            phi0[q, i], sweep[q, i] = body[j, 2, i], body[j, 3, i]
            acc = 0.0
            for b in range(j):  # np.cumsum's order
                acc = r * body[b, 3, i] if b == 0 else acc + r * body[b, 3, i]
            before[q, i] = acc
    keep, hit, geo, d2, least = extend_soft(cx, cy, phi0, sweep, before, damage, -new_sign, px, py, r,
                                            new_sign, max_depth_mm, min_turn_y_mm, use, lane, best_mm,
                                            margin_mm, slack_mm, allowed, has_allowed, prev_least, has_prev)
    n_t = px.shape[0]
    k_all = n_j * n_t * 2
    n_hit = 0
    total = 0
    for k in range(k_all):
        if hit[k]:
            n_hit += 1
            for i in range(n):
                if keep[k, i]:
                    total += 1
    hits = np.empty(n_hit, np.int64)
    starts = np.empty(n_hit + 1, np.int64)
    packed = np.empty((4 + 4 * (n_a + 1), total))
    lanes = np.empty(total, np.int64)
    col = 0
    q = 0
    for k in range(k_all):
        if not hit[k]:
            continue
        hits[q] = k
        starts[q] = col
        q += 1
        j = js[k // (2 * n_t)]
        for i in range(n):
            if not keep[k, i]:
                continue
            lanes[col] = lane[i]
            packed[0, col] = x[i]
            packed[1, col] = heading0[i]
            packed[2, col] = d2[k, i]
            packed[3, col] = least[k, i]
            for b in range(j + 1):
                for f in range(4):
                    packed[4 + 4 * b + f, col] = body[b, f, i]
            packed[7 + 4 * j, col] = geo[2, k, i]  # the turning arc ends at the turning point
            packed[8 + 4 * j, col] = geo[0, k, i]
            packed[9 + 4 * j, col] = geo[1, k, i]
            packed[10 + 4 * j, col] = geo[3, k, i]
            packed[11 + 4 * j, col] = geo[4, k, i]
            col += 1
    starts[n_hit] = col
    return hits, starts, packed, lanes


@_plain
def turn_flat(cx, cy, phi0, sweep, sign, c, px, py, r, new_sign):
    """``turns.turn_reach`` + ``turns.turn`` on flat arrays (c, px, py per entry too): (10, entries) in
    ``_turn1``'s order."""
    n = cx.shape[0]
    out = np.empty((10, n))
    for i in range(n):
        v = _turn1(cx[i], cy[i], phi0[i], sweep[i], sign, c[i], px[i], py[i], r, new_sign)
        for k in range(10):
            out[k, i] = v[k]
    return out


@_plain
def to_go_rows(qx, qy, left, cx, cy, phi0, sweep, sign, r):
    """``frontier._to_go`` / ``children.to_go``: per lane the largest over the targets (qx, qy) it has
    ``left`` ((T, lanes)) of their least distance (``obstacles.arc_point_distance``) to the body's arcs
    ((A, lanes), ``sign`` (A,)), 0 with none left."""
    two_pi = 2.0 * math.pi
    n_a, n = cx.shape
    n_t = qx.shape[0]
    out = np.zeros(n)
    near = np.empty(n_t)
    for i in range(n):
        for t in range(n_t):
            near[t] = math.inf
        for a in range(n_a):
            c_x, c_y, p0, sw, sg = cx[a, i], cy[a, i], phi0[a, i], sweep[a, i], sign[a]
            sx, sy = c_x + r * math.cos(p0), c_y + r * math.sin(p0)
            phi1 = p0 + sg * sw
            ex, ey = c_x + r * math.cos(phi1), c_y + r * math.sin(phi1)
            for t in range(n_t):
                if not left[t, i]:
                    continue
                dx, dy = qx[t] - c_x, qy[t] - c_y
                rho = _hyp(dx, dy)
                radial = abs(rho - r)
                ends = _nmin(_hyp(qx[t] - sx, qy[t] - sy), _hyp(qx[t] - ex, qy[t] - ey))
                if radial >= ends:
                    d = ends  # min(radial, ends) or ends: the same
                else:
                    pos = _mod2pi(sg * (math.atan2(dy, dx) - p0))
                    on = pos <= sw + ANGLE_EPS or pos >= two_pi - ANGLE_EPS
                    d = _nmin(radial, ends) if on or rho == 0 else ends
                near[t] = _nmin(near[t], d)
        best = 0.0
        for t in range(n_t):
            if left[t, i]:
                best = _nmax(best, near[t])
        out[i] = best
    return out


@_plain
def prune_keep(body, sign, damage, lane, qx, qy, r, best_mm, margin_mm, slack_mm):
    """``search.branch_and_bound``'s SOFT prune in one call: the lanes whose damage plus what is still to
    come (``to_go_rows`` to the targets (qx, qy), every one left) may be within ``best_mm``
    (``lower_bound_rows``); body (arcs, 4: cx, cy, phi0, sweep; lanes), ``sign`` (arcs,)."""
    n = damage.shape[0]
    left = np.ones((qx.shape[0], n), np.bool_)
    ahead = to_go_rows(qx, qy, left, body[:, 0, :], body[:, 1, :], body[:, 2, :], body[:, 3, :], sign, r)
    for i in range(n):
        ahead[i] = damage[i] + ahead[i]
    lb = lower_bound_rows(lane, ahead.reshape(1, n), margin_mm, slack_mm)
    keep = np.empty(n, np.bool_)
    for i in range(n):
        keep[i] = lb[0, i] <= best_mm
    return keep


@_plain
def _first_circle(xi, px, py, r, c):
    """``chains.first_arcs``' circle through the port x and the target on centre side c: (far, ox, oy,
    phi0, sweep0)."""
    dx = px - xi
    k = _hyp(dx, py)
    far = 2.0 * r - k
    k_i = _nmax(k, 1e-300)
    h = math.sqrt(_nmax(r * r - 0.25 * k_i * k_i, 0.0))
    ux, uy = dx / k_i, py / k_i
    mx, my = xi + 0.5 * dx, 0.5 * py
    ox = mx - c * h * uy
    oy = my + c * h * ux
    phi0 = math.atan2(0.0 - oy, xi - ox)
    return far, ox, oy, phi0, _mod2pi(phi0 - math.atan2(py - oy, px - ox))


@_plain
def _first_bevel(xi, ox, oy, sweep0, r, s):
    """``chains.first_arcs``' arc on that circle with bevel s: (hy, heading, sweep, length)."""
    hx = s * oy / r
    hy = s * (xi - ox) / r
    heading = math.atan2(hy, hx)
    sweep = sweep0 if s < 0 else _mod2pi(-sweep0)
    return hy, heading, sweep, r * sweep


@_plain
def first_arc_rows(x, px, py, r, centres, bevels):
    """``chains.first_arcs``' geometry for every centre side and bevel at every port x: (centres, bevels,
    8: far, ox, oy, phi0, hy, heading, sweep, length; lanes)."""
    n = x.shape[0]
    out = np.empty((centres.shape[0], bevels.shape[0], 8, n))
    for ci in range(centres.shape[0]):
        for i in range(n):
            far, ox, oy, phi0, sweep0 = _first_circle(x[i], px, py, r, centres[ci])
            for si in range(bevels.shape[0]):
                hy, heading, sweep, length = _first_bevel(x[i], ox, oy, sweep0, r, bevels[si])
                out[ci, si, 0, i] = far
                out[ci, si, 1, i] = ox
                out[ci, si, 2, i] = oy
                out[ci, si, 3, i] = phi0
                out[ci, si, 4, i] = hy
                out[ci, si, 5, i] = heading
                out[ci, si, 6, i] = sweep
                out[ci, si, 7, i] = length
    return out


@_plain
def first_soft(x, lane, px, py, r, centres, bevels, angle_min_rad, angle_max_rad, max_depth_mm):
    """``chains.first_arcs`` in SOFT mode without the track check, in one call: ``first_arc_rows``'
    geometry (centres, bevels, 8, lanes), the margins of each centre and bevel (centres * bevels, 5:
    far, hy, heading - min, max - heading, depth; lanes) and ``soft_select`` of them with the circle's
    existence (far) (centres * bevels, lanes)."""
    geo = first_arc_rows(x, px, py, r, centres, bevels)
    n_c, n_s, _e, n = geo.shape
    m = np.empty((5, n_c * n_s, n))
    exist = np.empty((n_c * n_s, n))
    for ci in range(n_c):
        for si in range(n_s):
            k = ci * n_s + si
            for i in range(n):
                heading = geo[ci, si, 5, i]
                m[0, k, i] = geo[ci, si, 0, i]
                m[1, k, i] = geo[ci, si, 4, i]
                m[2, k, i] = heading - angle_min_rad
                m[3, k, i] = angle_max_rad - heading
                m[4, k, i] = max_depth_mm - geo[ci, si, 7, i]
                exist[k, i] = geo[ci, si, 0, i]
    keep = soft_select(lane, m, exist, True, np.ones((n_c * n_s, n), np.bool_))
    return geo, m, keep


@_plain
def _branch1(xi, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
             min_turn_y_mm, margins, i, newest, bcx, bcy, bphi, bsw, bsg):
    """``direct_eval`` at one port ``xi``: its margins into column ``i`` of ``margins`` (and, with a
    ``newest`` of more than one column, its newest arcs into column ``i`` of that); returns the damage.
    ``bcx``.. ``bsg``: scratch (one entry per step)."""
    n_s = visited.shape[0]
    keep_arcs = newest.shape[2] > 1
    s = first_bevel
    far, ox, oy, phi0, sweep0 = _first_circle(xi, tx[visited[0]], ty[visited[0]], r, cc[0])
    hy, heading, sweep, length = _first_bevel(xi, ox, oy, sweep0, r, s)
    margins[0, i] = far
    margins[1, i] = hy
    margins[2, i] = heading - angle_min_rad
    margins[3, i] = angle_max_rad - heading
    margins[4, i] = max_depth_mm - length
    bcx[0], bcy[0], bphi[0], bsw[0], bsg[0] = ox, oy, phi0, sweep, s
    if keep_arcs:
        newest[0, 0, i], newest[0, 1, i], newest[0, 2, i], newest[0, 3, i] = ox, oy, phi0, sweep
    dmg = length
    bevel = s
    row = 5
    for q in range(1, n_s):
        px, py = tx[visited[q]], ty[visited[q]]
        j, c = cj[q], cc[q]
        new_sign = -bevel
        depth_before = 0.0
        for b in range(1, j + 1):
            depth_before = depth_before + r * bsw[b - 1]
        near, far, ox, oy, tyy, pos, on_track, phi0_new, sweep_new, in_tissue = _turn1(
            bcx[j], bcy[j], bphi[j], bsw[j], bsg[j], c, px, py, r, new_sign)
        depth = depth_before + r * pos + r * sweep_new
        margins[row, i] = near
        margins[row + 1, i] = far
        margins[row + 2, i] = on_track
        margins[row + 3, i] = in_tissue
        margins[row + 4, i] = max_depth_mm - depth
        margins[row + 5, i] = tyy - min_turn_y_mm
        row += 6
        bsw[j] = pos
        bcx[j + 1], bcy[j + 1], bphi[j + 1] = ox, oy, phi0_new
        bsw[j + 1], bsg[j + 1] = sweep_new, new_sign
        if keep_arcs:
            newest[q, 0, i], newest[q, 1, i], newest[q, 2, i], newest[q, 3, i] = ox, oy, phi0_new, sweep_new
        dmg = dmg + r * sweep_new
        bevel = new_sign
    return dmg


@_plain
def direct_eval(x, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
                min_turn_y_mm):
    """``domains.BranchFunction._direct`` without the clearance: the branch (order ``visited``, per step
    the turning arc ``cj`` and centre ``cc``; step 0's centre is the first arc's) at every port x.
    Returns the damage (lanes,), the margins (5 + 6 (steps - 1), lanes) in ``_direct``'s row order and
    the newest arc of each step (steps, 4: cx, cy, phi0, sweep; lanes)."""
    n = x.shape[0]
    n_s = visited.shape[0]
    damage = np.empty(n)
    margins = np.empty((5 + 6 * (n_s - 1), n))
    newest = np.empty((n_s, 4, max(n, 2)))
    bcx = np.empty(n_s)
    bcy = np.empty(n_s)
    bphi = np.empty(n_s)
    bsw = np.empty(n_s)
    bsg = np.empty(n_s)
    for i in range(n):
        damage[i] = _branch1(x[i], tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad,
                             max_depth_mm, min_turn_y_mm, margins, i, newest, bcx, bcy, bphi, bsw, bsg)
    return damage, margins, newest[:, :, :n]


@_plain
def _clip(x, lo, hi):
    """np.clip(x, lo, hi) of one finite x (lo <= hi)."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@_plain
def _branch_at(xi, row, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
               min_turn_y_mm, m1, no_arcs, bcx, bcy, bphi, bsw, bsg):
    """The branch at one port: margin ``row`` of it (``row`` < 0: the damage where every margin is >= 0,
    else inf: ``domains._Points.damage``). ``m1``: scratch (rows, 1)."""
    d = _branch1(xi, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
                 min_turn_y_mm, m1, 0, no_arcs, bcx, bcy, bphi, bsw, bsg)
    if row >= 0:
        return m1[row, 0]
    for k in range(m1.shape[0]):
        if not (m1[k, 0] >= 0):
            return math.inf
    return d


@_plain
def branch_roots(lo, hi, f_lo, f_hi, rows, u, v, root_tol_mm, iterations, focus, tx, ty, visited, cj, cc,
                 first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm, min_turn_y_mm):
    """``domains._roots`` on a branch without clearance rows (``direct_eval``'s margins): every bracket
    (lo, hi, f_lo, f_hi, margin row) narrowed by the same multisection, point for point; lo .. f_hi are
    updated in place."""
    n_s = visited.shape[0]
    m1 = np.empty((5 + 6 * (n_s - 1), 1))
    no_arcs = np.empty((n_s, 4, 1))
    bcx, bcy, bphi, bsw, bsg = np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s)
    n_u, n_v = u.shape[0], v.shape[0]
    n_p = n_u + n_v
    xs = np.empty(n_p)
    fs = np.empty(n_p)
    for q in range(lo.shape[0]):
        row = rows[q]
        for _it in range(iterations):
            a, b, fa, fb = lo[q], hi[q], f_lo[q], f_hi[q]
            if not (b - a > root_tol_mm):
                break
            w = b - a
            est = a + w * _div(fa, fa - fb)
            if est - est == 0.0:
                est = _clip(est, a, b)
            else:
                est = a + 0.5 * w
            wf = w / focus
            for k in range(n_u):
                xs[k] = a + w * u[k]
            for k in range(n_v):
                xs[n_u + k] = _clip(est + wf * v[k], a, b)
            xs.sort()
            pos_a = fa >= 0
            k_first = n_p
            for k in range(n_p):
                fs[k] = _branch_at(xs[k], row, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad,
                                   angle_max_rad, max_depth_mm, min_turn_y_mm, m1, no_arcs, bcx, bcy, bphi,
                                   bsw, bsg)
                if (fs[k] >= 0) != pos_a:
                    k_first = k
                    break
            if k_first > 0:
                lo[q], f_lo[q] = xs[k_first - 1], fs[k_first - 1]
            if k_first < n_p:
                hi[q], f_hi[q] = xs[k_first], fs[k_first]


@_plain
def branch_zoom(a, b, tol, u_first, u_next, row, stop_at_zero, best_x, best_v, width, tx, ty, visited, cj, cc,
                first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm, min_turn_y_mm):
    """``domains._zoom_rows`` on a branch without clearance rows: per candidate the minimum over [a, b]
    of its damage where feasible (``row`` < 0) or of minus margin ``row`` (with ``stop_at_zero``: a
    candidate stops once its best is <= 0), zoomed the same way point for point (the points of
    ``u_first`` in the first round, of ``u_next`` after); a, b and the results (best_x, best_v,
    width) updated in place."""
    n_s = visited.shape[0]
    m1 = np.empty((5 + 6 * (n_s - 1), 1))
    no_arcs = np.empty((n_s, 4, 1))
    bcx, bcy, bphi, bsw, bsg = np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s)
    xs = np.empty(max(u_first.shape[0], u_next.shape[0]))
    for q in range(a.shape[0]):
        r_q = row[q]
        u = u_first
        while True:
            n_z = u.shape[0]
            aq, bq = a[q], b[q]
            i_best = -1
            v = math.inf
            for k in range(n_z):
                xs[k] = aq + (bq - aq) * u[k]
                f = _branch_at(xs[k], r_q, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad,
                               angle_max_rad, max_depth_mm, min_turn_y_mm, m1, no_arcs, bcx, bcy, bphi,
                               bsw, bsg)
                if r_q >= 0:
                    f = -f
                if i_best < 0 or (v == v and (f < v or f != f)):  # np.argmin: the first minimum, NaN first
                    i_best, v = k, f
            if v < best_v[q]:
                best_v[q] = v
                best_x[q] = xs[i_best]
            width[q] = bq - aq
            a[q] = xs[max(i_best - 1, 0)]
            b[q] = xs[min(i_best + 1, n_z - 1)]
            if width[q] <= tol or not (v - v == 0.0):
                break
            if stop_at_zero and best_v[q] <= 0:
                break
            u = u_next


@_plain
def refine_core(grid_x, lo_l, hi_l, threshold_mm, margin_mm, slack_mm, root_u, root_v, root_tol_mm,
                iterations, focus, zoom_u, zoom_next_u, tx, ty, visited, cj, cc, first_bevel, r,
                angle_min_rad, angle_max_rad, max_depth_mm, min_turn_y_mm):
    """``domains.refine`` up to the zoom on its candidates, on a branch without clearance rows, in one
    call and with the same numbers: the grid points lo_l .. hi_l - 1 where the damage may be within
    ``threshold_mm``, their steps where every condition may hold (``soft_steps``), every sign change
    and every peak (``peak_candidates`` zoomed by ``branch_zoom``) bracketed and narrowed
    (``branch_roots``), and the feasible intervals' local minima. Returns (found: the bound left any
    point, candidate a, b, their interval's edges lo, hi)."""
    n_s = visited.shape[0]
    n_m = 5 + 6 * (n_s - 1)
    x0 = grid_x[lo_l:hi_l].copy()
    lane0 = np.arange(lo_l, hi_l)
    d0, m0, _arcs = direct_eval(x0, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad,
                                max_depth_mm, min_turn_y_mm)
    n0 = x0.shape[0]
    lb = lower_bound_rows(lane0, d0.reshape(1, n0), margin_mm, slack_mm)
    near = np.zeros(n0, np.bool_)
    for i in range(n0):
        if lb[0, i] <= threshold_mm:
            for q in range(max(i - 2, 0), min(i + 3, n0)):
                near[q] = True
    n = 0
    for i in range(n0):
        if near[i]:
            n += 1
    empty = np.empty(0)
    if n == 0:
        return False, empty, empty, empty, empty
    idx = np.empty(n, np.int64)
    xs = np.empty(n)
    damage = np.empty(n)
    margins = np.empty((n_m, n))
    q = 0
    for i in range(n0):
        if near[i]:
            idx[q], xs[q], damage[q] = lane0[i], x0[i], d0[i]
            for k in range(n_m):
                margins[k, q] = m0[k, i]
            q += 1
    # the steps where every condition may hold somewhere (``chains.steps``)
    exist = np.empty((1, n))
    for i in range(n):
        v = margins[0, i]
        for k in range(n_s - 1):
            v = _nmin(v, margins[5 + 6 * k, i])
            v = _nmin(v, margins[6 + 6 * k, i])
        exist[0, i] = v
    adj = np.zeros(max(n - 1, 0), np.bool_)
    if n >= 2:
        st = soft_steps(idx, margins.reshape(n_m, 1, n), exist, True)
        for i in range(n - 1):
            adj[i] = idx[i + 1] == idx[i] + 1 and st[0, i]
    # brackets: sign changes (rows outer, as np.nonzero), then peaks (their left halves, then right)
    n_b = 0
    for k in range(n_m):
        for i in range(n - 1):
            if adj[i] and ((margins[k, i] >= 0) != (margins[k, i + 1] >= 0)):
                n_b += 1
    n_pk = 0
    cand = np.zeros((n_m, max(n - 2, 0)), np.bool_)
    if n >= 3:
        cand = peak_candidates(margins, adj)
        for k in range(n_m):
            for i in range(n - 2):
                if cand[k, i]:
                    n_pk += 1
    pa = np.empty(n_pk)
    pb = np.empty(n_pk)
    prow = np.empty(n_pk, np.int64)
    pcol = np.empty(n_pk, np.int64)
    q = 0
    for k in range(n_m):
        for i in range(n - 2):
            if cand[k, i]:
                pa[q], pb[q], prow[q], pcol[q] = xs[i], xs[i + 2], k, i
                q += 1
    top_x = pa.copy()
    top_v = np.full(n_pk, math.inf)
    top_w = pb - pa
    za, zb = pa.copy(), pb.copy()
    if n_pk:
        branch_zoom(za, zb, root_tol_mm, zoom_u, zoom_next_u, prow, True, top_x, top_v, top_w, tx, ty,
                    visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
                    min_turn_y_mm)
    n_hit = 0
    for q in range(n_pk):
        if top_v[q] <= 0:
            n_hit += 1
    n_all = n_b + 2 * n_hit
    lo = np.empty(n_all)
    hi = np.empty(n_all)
    f_lo = np.empty(n_all)
    f_hi = np.empty(n_all)
    rows = np.empty(n_all, np.int64)
    q = 0
    for k in range(n_m):
        for i in range(n - 1):
            if adj[i] and ((margins[k, i] >= 0) != (margins[k, i + 1] >= 0)):
                lo[q], hi[q], rows[q] = xs[i], xs[i + 1], k
                f_lo[q], f_hi[q] = margins[k, i], margins[k, i + 1]
                q += 1
    for half in range(2):
        for p in range(n_pk):
            if not (top_v[p] <= 0):
                continue
            k, i = prow[p], pcol[p]
            if half == 0:
                lo[q], hi[q], f_lo[q], f_hi[q] = pa[p], top_x[p], margins[k, i], -top_v[p]
            else:
                lo[q], hi[q], f_lo[q], f_hi[q] = top_x[p], pb[p], -top_v[p], margins[k, i + 2]
            rows[q] = k
            q += 1
    if n_all:
        branch_roots(lo, hi, f_lo, f_hi, rows, root_u, root_v, root_tol_mm, iterations, focus, tx, ty,
                     visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
                     min_turn_y_mm)
    # every point: the grid's and both ends of every root's bracket (all lo, then all hi)
    n_x = n + 2 * n_all
    all_x = np.empty(n_x)
    all_d = np.empty(n_x)
    all_ok = np.empty(n_x, np.bool_)
    for i in range(n):
        all_x[i], all_d[i] = xs[i], damage[i]
        ok = True
        for k in range(n_m):
            if not (margins[k, i] >= 0):
                ok = False
                break
        all_ok[i] = ok
    m1 = np.empty((n_m, 1))
    no_arcs = np.empty((n_s, 4, 1))
    bcx, bcy, bphi, bsw, bsg = np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s), np.empty(n_s)
    for q in range(2 * n_all):
        xq = lo[q] if q < n_all else hi[q - n_all]
        all_x[n + q] = xq
        d = _branch1(xq, tx, ty, visited, cj, cc, first_bevel, r, angle_min_rad, angle_max_rad, max_depth_mm,
                     min_turn_y_mm, m1, 0, no_arcs, bcx, bcy, bphi, bsw, bsg)
        ok = True
        for k in range(n_m):
            if not (m1[k, 0] >= 0):
                ok = False
                break
        all_d[n + q], all_ok[n + q] = d, ok
    # runs of grid points (a gap: lanes never met, or beyond the threshold), points sorted by (run, x)
    run_of = np.zeros(n, np.int64)
    for i in range(1, n):
        run_of[i] = run_of[i - 1] + (0 if adj[i - 1] else 1)
    run = np.empty(n_x, np.int64)
    for q in range(n_x):
        c = np.searchsorted(xs, all_x[q], side="right") - 1
        c = min(max(c, 0), n - 1)
        run[q] = run_of[c]
    order = np.arange(n_x)
    for a in range(1, n_x):  # a stable insertion sort (np.lexsort's order)
        o = order[a]
        b = a - 1
        while b >= 0 and (run[order[b]] > run[o] or (run[order[b]] == run[o] and all_x[order[b]] > all_x[o])):
            order[b + 1] = order[b]
            b -= 1
        order[b + 1] = o
    sx = all_x[order]
    sd = all_d[order]
    sok = all_ok[order]
    srun = run[order]
    # feasible intervals (consecutive feasible points of one run) and their local minima
    ca = np.empty(n_x)
    cb = np.empty(n_x)
    el = np.empty(n_x)
    eh = np.empty(n_x)
    n_c = 0
    for s0 in range(n_x):
        if not sok[s0] or (s0 > 0 and sok[s0 - 1] and srun[s0] == srun[s0 - 1]):
            continue
        e = s0
        while e + 1 < n_x and sok[e + 1] and srun[e + 1] == srun[s0]:
            e += 1
        for q in range(e - s0 + 1):
            dq = sd[s0 + q]
            if (q > 0 and dq > sd[s0 + q - 1]) or (q < e - s0 and dq > sd[s0 + q + 1]):
                continue
            ca[n_c] = sx[s0 + max(q - 1, 0)]
            cb[n_c] = sx[s0 + min(q + 1, e - s0)]
            el[n_c] = sx[s0]
            eh[n_c] = sx[e]
            n_c += 1
    return True, ca[:n_c].copy(), cb[:n_c].copy(), el[:n_c].copy(), eh[:n_c].copy()


_ORDER = ["_div", "_near_at", "peak_candidates", "_steps_row_outer", "soft_select", "soft_steps",
          "lower_bound_rows", "_hyp", "_nmin", "_nmax", "_mod2pi", "_turn1", "turn_grid", "extend_soft",
          "extend_pack", "turn_flat", "to_go_rows", "prune_keep", "_first_circle", "_first_bevel",
          "first_arc_rows", "first_soft", "_branch1", "direct_eval", "_clip", "_branch_at", "branch_roots",
          "branch_zoom", "refine_core"]


# ---------------------------------------------------------------------------------------------------
# numpy-side wrappers: shapes and dtypes as the kernels want them


def _fresh(values: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``values`` (float) broadcast to ``shape`` as a writeable C-contiguous array (a read-only view would
    be another signature to compile)."""
    v = np.asarray(values, dtype=np.float64)
    return np.ascontiguousarray(v) if v.shape == shape else np.array(np.broadcast_to(v, shape))


def hyp(x, y) -> np.ndarray:
    """The length of (x, y) as the kernels compute it (``_hyp``: sqrt(x^2 + y^2), the same numbers to the
    bit) where they are enabled, else numpy's hypot: the margins numpy computes alongside kernel
    geometry agree with it."""
    enabled = globals()["ENABLED"] if "ENABLED" in globals() else __getattr__("ENABLED")
    if enabled:
        return np.sqrt(x * x + y * y)
    return np.hypot(x, y)


def select_soft(lane: np.ndarray, m: np.ndarray, exist: np.ndarray | None,
                need: np.ndarray | None = None) -> np.ndarray:
    """``chains.select(lane, m, SOFT, exist)`` (``& need``) by the kernel: m (rows, ..., lanes)."""
    shape = m.shape[1:]
    n = shape[-1] if shape else 0
    m3 = np.ascontiguousarray(m, dtype=np.float64).reshape(m.shape[0], -1, n)
    n_b = m3.shape[1]
    if exist is None:
        e2 = np.zeros((1, 1))
    else:
        e2 = _fresh(exist, shape).reshape(n_b, n)
    if need is None:
        nd = np.ones((n_b, n), np.bool_)
    else:  # a fresh array where broadcast (broadcast_to's views are read-only: another signature)
        nd = (np.ascontiguousarray(need) if need.shape == shape else np.array(np.broadcast_to(need, shape)))
        nd = nd.reshape(n_b, n)
    keep = kernel("soft_select")(np.ascontiguousarray(lane, dtype=np.int64), m3, e2, exist is not None, nd)
    return keep.reshape(shape)


def steps_soft(lane: np.ndarray, m: np.ndarray, exist: np.ndarray | None) -> np.ndarray:
    """``chains.steps(lane, m, exist)`` by the kernel: m (rows, ..., lanes)."""
    shape = m.shape[1:]
    n = shape[-1]
    m3 = np.ascontiguousarray(m, dtype=np.float64).reshape(m.shape[0], -1, n)
    n_b = m3.shape[1]
    e2 = np.zeros((1, 1)) if exist is None else _fresh(exist, shape).reshape(n_b, n)
    out = kernel("soft_steps")(np.ascontiguousarray(lane, dtype=np.int64), m3, e2, exist is not None)
    return out.reshape(shape[:-1] + (n - 1,))


def lower_bound_of(lane: np.ndarray, damage: np.ndarray, margin_mm: float,
                   slack_mm: float = BOUND_SLACK_MM) -> np.ndarray:
    """``children._lower_bound`` / ``domains.lower_bound`` by the kernel: damage (..., lanes)."""
    n = damage.shape[-1]
    d2 = np.ascontiguousarray(damage, dtype=np.float64).reshape(-1, n)
    out = kernel("lower_bound_rows")(np.ascontiguousarray(lane, dtype=np.int64), d2, float(margin_mm),
                                     float(slack_mm))
    return out.reshape(damage.shape)


def turn_of(cx, cy, phi0, sweep, sign: int, c, px, py, r: float, new_sign: int) -> np.ndarray:
    """``turns.turn_reach`` + ``turns.turn`` by the kernel, every input broadcast to one shape: (10,
    shape) in ``_turn1``'s order."""
    values = [np.asarray(v, dtype=np.float64) for v in (cx, cy, phi0, sweep, c, px, py)]
    shape = np.broadcast_shapes(*(v.shape for v in values))
    # fresh writeable arrays (numba warns on every call about np.broadcast_arrays' views)
    flat = [np.ascontiguousarray(v).reshape(-1) if v.shape == shape
            else np.array(np.broadcast_to(v, shape)).reshape(-1) for v in values]
    out = kernel("turn_flat")(flat[0], flat[1], flat[2], flat[3], float(sign), flat[4], flat[5], flat[6],
                              float(r), float(new_sign))
    return out.reshape((10,) + shape)


def to_go_of(qx: np.ndarray, qy: np.ndarray, left: np.ndarray, arcs, r: float) -> np.ndarray:
    """``to_go_rows`` on a chain's body arcs (``chains.BodyArc``)."""
    cx = np.array([a.cx for a in arcs], dtype=np.float64)
    cy = np.array([a.cy for a in arcs], dtype=np.float64)
    phi0 = np.array([a.phi0 for a in arcs], dtype=np.float64)
    sweep = np.array([a.sweep for a in arcs], dtype=np.float64)
    sign = np.array([float(a.sign) for a in arcs])
    return kernel("to_go_rows")(np.ascontiguousarray(qx, dtype=np.float64),
                                np.ascontiguousarray(qy, dtype=np.float64), np.ascontiguousarray(left),
                                cx, cy, phi0, sweep, sign, float(r))


def first_arcs_of(x: np.ndarray, px: float, py: float, r: float, centres: tuple[int, ...],
                  bevels: tuple[int, ...]) -> np.ndarray:
    """``chains.first_arcs``' geometry by the kernel: (centres, bevels, 8, lanes), see ``first_arc_rows``."""
    return kernel("first_arc_rows")(np.ascontiguousarray(x, dtype=np.float64), float(px), float(py), float(r),
                                    np.array(centres, dtype=np.float64), np.array(bevels, dtype=np.float64))
