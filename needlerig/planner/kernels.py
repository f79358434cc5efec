"""Compiled kernels (numba) for the planner's hot loops, with numpy as the fallback.

Why: at a few targets the planner's time went to numpy's per-call overhead and to the many
temporary arrays of its lane-wise logic (the SOFT lane selection ``chains.steps`` / ``peaks`` makes
some 40 passes over every margin; issue 23). Each kernel here computes, lane by lane in one pass, the
numbers of one numpy function of the planner (named in its doc); the callers use the kernel when
``ENABLED`` and the numpy function otherwise (a test holds the two equal on seeded random inputs).

``ENABLED``: numba is importable and the environment variable ``NEEDLERIG_NO_NUMBA`` is not "1".
The kernels are compiled on first use, not at import (``cache=True``: the machine code is kept in
numba's cache beside this file, ``__pycache__``, so a later process loads it instead of compiling).

Every kernel is written as plain Python over scalars (``math`` only); ``kernel(name)`` returns it
compiled. The selection kernels use only + - * / and comparisons, so they give numpy's numbers bit for
bit; the geometry kernels use ``math.atan2`` / ``math.hypot`` (the C library's), which may differ
from numpy's vectorised ones by an ulp.
"""
from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np

#: numba is wanted (not switched off by NEEDLERIG_NO_NUMBA=1) and importable
ENABLED = False
if os.environ.get("NEEDLERIG_NO_NUMBA", "") != "1":
    try:
        import importlib.util

        ENABLED = importlib.util.find_spec("numba") is not None
    except (ImportError, ValueError):
        ENABLED = False

#: ``chains`` constants, repeated here so that this module imports nothing of the planner (a test holds
#: them equal)
CELL_SLACK = 0.25
PEAK_SLACK = 0.25
EDGE_FACTOR = 4.0
BOUND_SLACK_MM = 0.1

_compiled: dict[str, Callable[..., Any]] = {}
_PLAIN: dict[str, Callable[..., Any]] = {}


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


def _compile_all() -> None:
    from numba import njit

    g = globals()
    # kernels call each other by their global names: compile the helpers first, then rebind them
    for name in _ORDER:
        jitted = njit(cache=True, error_model="numpy")(_PLAIN[name])
        _compiled[name] = jitted
        g[name] = jitted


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
def _step_ok(m, lane, exist, has_exist, b, i):
    """``chains.steps`` for the grid step between lanes i and i + 1 of branch b."""
    n = m.shape[2]
    if lane[i + 1] != lane[i] + 1:
        return False
    edge = False
    ea = True
    if has_exist:
        ea = exist[b, i] >= 0
        eb = exist[b, i + 1] >= 0
        edge = ea != eb
    lo_max = -math.inf
    hi_min = math.inf
    nan = False
    for r in range(m.shape[0]):
        a = m[r, b, i]
        bb = m[r, b, i + 1]
        oa = a >= 0
        ob = bb >= 0
        if edge:
            near_end = a if ea else bb
            if ea:
                prev = m[r, b, i - 1] if i >= 1 and lane[i] == lane[i - 1] + 1 else math.nan
            else:
                prev = m[r, b, i + 2] if i + 2 <= n - 1 and lane[i + 2] == lane[i + 1] + 1 else math.nan
            may = near_end >= 0 or prev != prev or abs(near_end) <= EDGE_FACTOR * abs(near_end - prev)
            lo = 0.0 if may else 1.0
            hi = 1.0 if may else 0.0
        elif a < 0 and bb < 0 and ((i + 1 <= n - 2 and _near_at(m, lane, r, b, i + 1))
                                    or (i >= 1 and _near_at(m, lane, r, b, i))):
            lo, hi = 0.0, 1.0  # a possible narrow window (``peaks``)
        else:
            if oa:
                lo = 0.0
            elif ob:
                lo = _div(a, a - bb)
            else:
                lo = 1.0
            if ob:
                hi = 1.0
            elif oa:
                hi = _div(a, a - bb)
            else:
                hi = 0.0
        if lo != lo or hi != hi:
            nan = True
        else:
            if lo > lo_max:
                lo_max = lo
            if hi < hi_min:
                hi_min = hi
    if nan:
        return False
    return lo_max <= hi_min + CELL_SLACK


@_plain
def _div(a, b):
    """a / b as numpy divides with the errors ignored (inf, nan)."""
    if b == 0.0:
        if a == 0.0 or a != a:
            return math.nan
        return math.inf if (a > 0) == (math.copysign(1.0, b) > 0) else -math.inf
    return a / b


@_plain
def soft_select(lane, m, exist, has_exist, need):
    """``chains.select(lane, m, SOFT, exist) & need`` for m of shape (rows, branches, lanes), exist and
    need (branches, lanes); lanes where ``need`` is False are not computed."""
    n_r, n_b, n = m.shape
    out = np.zeros((n_b, n), np.bool_)
    for b in range(n_b):
        for i in range(n):
            if not need[b, i]:
                continue
            ok = True
            for r in range(n_r):
                if not (m[r, b, i] >= 0):
                    ok = False
                    break
            if not ok and i >= 1 and _step_ok(m, lane, exist, has_exist, b, i - 1):
                ok = True
            if not ok and i + 1 < n and _step_ok(m, lane, exist, has_exist, b, i):
                ok = True
            out[b, i] = ok
    return out


@_plain
def soft_steps(lane, m, exist, has_exist):
    """``chains.steps(lane, m, exist)`` for m of shape (rows, branches, lanes): (branches, lanes - 1)."""
    n_r, n_b, n = m.shape
    out = np.zeros((n_b, max(n - 1, 0)), np.bool_)
    for b in range(n_b):
        for i in range(n - 1):
            out[b, i] = _step_ok(m, lane, exist, has_exist, b, i)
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


_ORDER = ["_div", "_near_at", "_step_ok", "soft_select", "soft_steps", "lower_bound_rows"]


# ---------------------------------------------------------------------------------------------------
# numpy-side wrappers: shapes and dtypes as the kernels want them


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
        e2 = np.ascontiguousarray(np.broadcast_to(exist, shape), dtype=np.float64).reshape(n_b, n)
    if need is None:
        nd = np.ones((n_b, n), np.bool_)
    else:
        nd = np.ascontiguousarray(np.broadcast_to(need, shape)).reshape(n_b, n)
    keep = kernel("soft_select")(np.ascontiguousarray(lane, dtype=np.int64), m3, e2, exist is not None, nd)
    return keep.reshape(shape)


def steps_soft(lane: np.ndarray, m: np.ndarray, exist: np.ndarray | None) -> np.ndarray:
    """``chains.steps(lane, m, exist)`` by the kernel: m (rows, ..., lanes)."""
    shape = m.shape[1:]
    n = shape[-1]
    m3 = np.ascontiguousarray(m, dtype=np.float64).reshape(m.shape[0], -1, n)
    n_b = m3.shape[1]
    e2 = (np.zeros((1, 1)) if exist is None
          else np.ascontiguousarray(np.broadcast_to(exist, shape), dtype=np.float64).reshape(n_b, n))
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
