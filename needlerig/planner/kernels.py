"""Compiled kernels (numba) for the planner's hot loops, with numpy as the fallback.

Why: at a few targets the planner's time went to numpy's per-call overhead (the search's nodes hold
~100-200 lanes) and to the many temporary arrays of its lane-wise logic (the SOFT lane selection
``chains.steps`` / ``peaks`` makes some 40 passes over every margin; issue 23). Each kernel here
computes, lane by lane in one pass, the numbers of one numpy function of the planner (named in its
doc); the callers use the kernel when ``ENABLED`` and the numpy code otherwise (test_planner_kernels
holds the two equal on seeded random inputs). This module holds the machinery, the lane selection,
the damage bound and the scalar helpers; ``kernels_geometry`` the turns, a node's extension and
prune, what is still to come and the first arcs; ``kernels_refine`` a branch's direct evaluation and
its refinement; ``kernels_clearance`` the obstacle distances. Each registers its kernels here
(``register``) when it is imported.

``ENABLED``: numba imports and the environment variable ``NEEDLERIG_NO_NUMBA`` is not "1" (decided
on its first read, the first plan); a live switch (read at each call; set it False to run the numpy
code, e.g. for a one-shot process: importing numba and loading the cached kernels takes ~0.8 s).
The kernels are compiled on first use, not at import, with ``cache=True``: numba keeps the machine
code beside these files (``__pycache__``, or its user cache where that is not writable), so only the
first run after an install or an edit compiles (30-50 s); a later process loads it
(``planner.warm``: ahead of the first plan).

Every kernel is written as plain Python over scalars (``math`` only; ``plain(name)`` returns it so),
``kernel(name)`` compiled; the helpers they call (a leading underscore) are compiled into them. The
selection kernels use only + - * / and comparisons: numpy's numbers bit for bit. The geometry kernels
use the C library's atan2, which is an ulp from numpy's vectorised one on some inputs, and
sqrt(x^2 + y^2) for lengths (``_hyp``; hypot is 8x slower), an ulp from numpy's hypot; so that a plan
is checked with the numbers it was found with, every path of the planner takes the first arcs and the
turns from the kernels when they are enabled (``chains.first_arcs``, ``turns.turn``), and the lengths
numpy computes beside them the kernels' way (``hyp``).

What runs compiled (issue 23): a search node's extension (``extend_pack``: turn geometry, damage
bound, SOFT selection, folded margin, the children gathered), its prune (``prune_keep``), the first
arcs (``first_soft``), the whole depth-first search without a radius band
(``kernels_search.dfs_soft``, those three node by node), the refinement up to its zoom
(``refine_core``: the grid's brackets, peaks, roots and feasible intervals) and the zooms
(``branch_zoom``), besides the numpy functions' kernels.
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
           "peak_candidates", "direct_eval", "branch_roots", "branch_zoom", "to_go_rows", "extend_pack",
           "prune_keep", "first_soft", "clearance_rows"}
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

    new = []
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
            new.append(_compiled[name])
    flush_stale(new, sources_digest())


def kernel_sources() -> list[str]:
    """The files of every module that defines kernels or their helpers."""
    import sys

    return sorted({sys.modules[f.__module__].__file__ or "" for f in _PLAIN.values()})


def sources_digest() -> str:
    """A digest of every kernel module's source and numba's version."""
    import hashlib

    import numba

    h = hashlib.sha256(numba.__version__.encode())
    for path in kernel_sources():
        h.update(path.encode())
        with open(path, "rb") as fh:
            h.update(fh.read())
    return h.hexdigest()


#: beside numba's cache files of the kernels: the ``sources_digest`` they were compiled from
DIGEST_FILE = "needlerig-kernels.sha256"


def flush_stale(dispatchers: list[Any], digest: str) -> None:
    """Empty the disk caches of ``dispatchers`` unless their directory holds ``digest`` (then record it).
    numba checks only the source file of the function it caches, not that of a function compiled into
    it: a kernel of one module keeps the old code of another module's kernel that has changed, until
    its own file does. The digest covers every kernel module, so any change recompiles them all."""
    dirs: dict[str, list[Any]] = {}
    for d in dispatchers:
        cache = getattr(d, "_cache", None)
        path = getattr(cache, "cache_path", None)
        if path:
            dirs.setdefault(path, []).append(cache)
    for path, caches in dirs.items():
        stamp = os.path.join(path, DIGEST_FILE)
        try:
            with open(stamp) as fh:
                if fh.read().strip() == digest:
                    continue
        except OSError:
            pass
        for cache in caches:
            cache.flush()
        try:
            os.makedirs(path, exist_ok=True)
            with open(stamp, "w") as fh:
                fh.write(digest + "\n")
        except OSError:
            pass  # not writable: numba's own cache would not be either


# ---------------------------------------------------------------------------------------------------
# the SOFT lane selection (``chains.peaks``, ``chains.steps``, ``chains._near``)


@_plain
def _rises(m0, m1, m2):
    """``chains.peaks``' parabola test at a failing middle point m1 between m0 and m2: whether the
    parabola through them peaks within a step no lower than PEAK_SLACK times its second difference
    below 0 (np.maximum's NaN propagated); and that second difference's size."""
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
    return peak + PEAK_SLACK * abs(s2) + 1e-12 * abs(m1) >= 0, abs(s2)


@_plain
def _least_d3(best, a0, a1, a2, a3):
    """``best`` and the third difference over a0 .. a3 (numpy's np.diff three times), the lesser, NaN
    as np.minimum propagates it."""
    e0, e1, e2 = a1 - a0, a2 - a1, a3 - a2
    d3 = abs((e2 - e1) - (e1 - e0))
    if d3 != d3:
        return math.nan
    if best == best and d3 < best:
        return d3
    return best


@_plain
def _near_at(m, lane, r, b, j):
    """``chains.peaks`` at middle lane j (1 <= j <= n - 2) of row r, branch b."""
    n = m.shape[2]
    if not (lane[j] == lane[j - 1] + 1 and lane[j + 1] == lane[j] + 1):
        return False
    m1 = m[r, b, j]
    if not (m1 < 0):
        return False
    rises, s2_abs = _rises(m[r, b, j - 1], m1, m[r, b, j + 1])
    if not rises:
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
        best = _least_d3(best, m[r, b, i], m[r, b, i + 1], m[r, b, i + 2], m[r, b, i + 3])
    if not math.isfinite(best):
        return True  # no smooth stretch to judge by (np.isfinite: inf and NaN alike)
    return best <= 0.5 * s2_abs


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
            rises, s2_abs = _rises(m0, m1, m2)
            if not rises:
                continue
            if n >= 4:
                best = math.inf
                for i in (j - 2, j - 1):
                    if i >= 0 and i + 3 <= n - 1 and adj[i] and adj[i + 1] and adj[i + 2]:
                        best = _least_d3(best, m[r, i], m[r, i + 1], m[r, i + 2], m[r, i + 3])
                if math.isfinite(best) and not (best <= 0.5 * s2_abs):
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
# scalar helpers of the geometry kernels (``kernels_geometry``, ``kernels_refine``, ``kernels_clearance``);
# np.minimum / np.maximum propagate NaN, so do these


#: where x^2 + y^2 lies within these, neither square overflowed nor lost precision that matters
HYP_SMALL, HYP_LARGE = 1e-300, 1e300


@_plain
def _hyp(x, y):
    """The length of (x, y): sqrt(x^2 + y^2) where that sum lies within HYP_SMALL .. HYP_LARGE (within an
    ulp of hypot there, and 8x faster than the C library's hypot), hypot outside (0, tiny or huge
    parts, inf, NaN). Every geometry kernel uses this one, so a plan is checked with the numbers it
    was found with."""
    s = x * x + y * y
    if HYP_SMALL <= s <= HYP_LARGE:
        return math.sqrt(s)
    return math.hypot(x, y)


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
def _on_arc(phi, phi0, sweep, sign):
    """``obstacles.on_arc``: whether polar angle phi lies on the arc (start phi0, sweep, side sign)."""
    pos = _mod2pi(sign * (phi - phi0))
    return pos <= sweep + ANGLE_EPS or pos >= 2.0 * math.pi - ANGLE_EPS


@_plain
def _near_arc(dx, dy, rho, ends, r, phi0, sweep, sign):
    """``obstacles.arc_point_distance`` from a point's offset (dx, dy) from the arc's centre, its length
    rho and its least distance ``ends`` to the arc's ends (the caller's lengths): the radial distance
    where the point's angle lies on the arc (or rho is 0) and it is the nearer, else ``ends``. The
    angle is needed only when the radial distance is the nearer."""
    radial = abs(rho - r)
    if radial >= ends:
        return ends
    if rho == 0 or _on_arc(math.atan2(dy, dx), phi0, sweep, sign):
        return _nmin(radial, ends)
    return ends


@_plain
def _clip(x, lo, hi):
    """np.clip(x, lo, hi) of one finite x (lo <= hi)."""
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


_ORDER = ["_div", "_rises", "_least_d3", "_near_at", "peak_candidates", "_steps_row_outer", "soft_select",
          "soft_steps", "lower_bound_rows", "_hyp", "_nmin", "_nmax", "_mod2pi", "_on_arc", "_near_arc",
          "_clip"]


# ---------------------------------------------------------------------------------------------------
# numpy-side wrappers: shapes and dtypes as the kernels want them


def _fresh(values: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``values`` (float) broadcast to ``shape`` as a writeable C-contiguous array (a read-only view would
    be another signature to compile)."""
    v = np.asarray(values, dtype=np.float64)
    return np.ascontiguousarray(v) if v.shape == shape else np.array(np.broadcast_to(v, shape))


def hyp(x, y) -> np.ndarray:
    """The length of (x, y) as the kernels compute it (``_hyp``: the same numbers to the bit) where they
    are enabled, else numpy's hypot: the margins numpy computes beside kernel geometry agree with it."""
    enabled = globals()["ENABLED"] if "ENABLED" in globals() else __getattr__("ENABLED")
    if not enabled:
        return np.hypot(x, y)
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    with np.errstate(over="ignore", under="ignore", invalid="ignore"):
        s = x * x + y * y
        plain = np.sqrt(s)
    extreme = ~((s >= HYP_SMALL) & (s <= HYP_LARGE))
    return np.where(extreme, np.hypot(x, y), plain) if extreme.any() else plain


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


