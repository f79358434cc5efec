"""Shortcuts over the lanes (issue 23's speed), each giving the numbers of the plain computation:
the lane selection only where the damage bound leaves lanes (``select_where``), and the newest arcs'
clearance of many chains in one ``arc_clearance`` pass (``nominal_track``)."""
from __future__ import annotations

import numpy as np

from needlerig.planner import kernels
from needlerig.planner.chains import CLEAR_EPS_MM, SOFT, BodyArc, Limits, select
from needlerig.planner.obstacles import arc_clearance

#: how many lanes either side of a lane ``select``'s answer there depends on (``steps``: the step on each
#: side; a step looks at the lanes beside it and ``peaks`` at a third difference two lanes further out)
SELECT_REACH = 3


def dilate(mask: np.ndarray, k: int) -> np.ndarray:
    """``mask`` (along its last axis) widened by ``k`` entries on each side."""
    out = mask.copy()
    for s in range(1, k + 1):
        out[..., s:] |= mask[..., :-s]
        out[..., :-s] |= mask[..., s:]
    return out


#: from this many margin entries on, ``select_where`` narrows ``need`` first by the conditions that fail
#: most there, one at a time (``CASCADE_ROWS`` of them)
CASCADE_MIN = 30000
CASCADE_ROWS = 2
#: from this many margin entries on, several branches' lanes are selected as one row of entries, each
#: branch only on its own needed lanes (``_select_flat``)
FLAT_MIN = 0


def select_where(lane: np.ndarray, cols: np.ndarray, mode: str, exist: np.ndarray | None,
                 need: np.ndarray) -> np.ndarray:
    """``select(lane, cols, mode, exist) & need`` (``need``: the shape of ``cols`` less its first axis),
    computed only on the branches (leading axes) where ``need`` holds anywhere and on the lanes within
    SELECT_REACH of one where it does: ``select``'s answer at a lane depends on no lane farther, and a
    condition left out because it is met everywhere on that part changes nothing (see ``select``), so
    the answer is the same as on the whole, at a fraction of the cost where the bound prunes most.

    On large inputs (SOFT) ``need`` is narrowed first by ``select`` of the conditions that fail on the
    most needed lanes, alone: a lane the whole selection keeps, each condition alone keeps (a lane is
    kept where every condition holds or in a grid step where all may: each alone then may), so the
    answer is the same, and the selection on all conditions runs on what is left."""
    m = np.asarray(cols)
    if mode == SOFT and kernels.ENABLED and m.ndim > 1 and m.shape[0] > 0:
        return kernels.select_soft(lane, m, exist, need)
    if m.size >= FLAT_MIN and m.ndim > 2 and m.shape[0] > 1:
        return _select_flat(lane, m, mode, exist, need)
    if mode == SOFT and m.size >= CASCADE_MIN and m.shape[0] > 1:
        fails = np.count_nonzero((m < 0) & need, axis=tuple(range(1, m.ndim)))
        for r in np.argsort(-fails, kind="stable")[:CASCADE_ROWS].tolist():
            if fails[r] == 0:
                break
            need = _select_where(lane, m[r:r + 1], mode, exist, need)
    return _select_where(lane, m, mode, exist, need)


def _select_flat(lane: np.ndarray, m: np.ndarray, mode: str, exist: np.ndarray | None,
                 need: np.ndarray) -> np.ndarray:
    """``select_where`` with the branches (leading axes) laid end to end as one row of entries, each
    branch only on the lanes within SELECT_REACH of its own needed ones, keyed ``branch * stride +
    lane`` (no two branches' entries neighbours): the answer of each branch alone. Narrowed first
    condition by condition where the input is large (SOFT, see ``select_where``)."""
    shape = m.shape[1:]
    n_l = shape[-1]
    need2 = need.reshape(-1, n_l)
    m3 = m.reshape(m.shape[0], -1, n_l)
    e3 = None if exist is None else np.broadcast_to(exist, shape).reshape(-1, n_l)
    stride = int(lane.max()) + 2
    cascade = mode == SOFT and m.size >= CASCADE_MIN
    out = np.zeros(need2.shape, bool)
    order: list[int] = []
    if cascade:
        fails = np.count_nonzero((m3 < 0) & need2, axis=(1, 2))
        order = [r for r in np.argsort(-fails, kind="stable")[:CASCADE_ROWS].tolist() if fails[r] > 0]
    # np.take: the same entries as fancy indexing, several times faster
    m_flat = m3.reshape(m3.shape[0], -1)
    for stage in order + [-1]:
        kk, ll = dilate(need2, SELECT_REACH).nonzero()
        if not kk.size:
            return out.reshape(shape)
        keys = kk * stride + np.take(lane, ll)
        f = kk * n_l + ll
        sub = np.take(m_flat if stage < 0 else m_flat[stage:stage + 1], f, axis=1)
        kept = (select(keys, sub, mode, None if e3 is None else np.take(e3, f))
                & np.take(need2, f))
        need2 = np.zeros(need2.shape, bool)
        need2.reshape(-1)[f] = kept
    return need2.reshape(shape)


def _select_where(lane: np.ndarray, m: np.ndarray, mode: str, exist: np.ndarray | None,
                  need: np.ndarray) -> np.ndarray:
    shape = m.shape[1:]
    n_l = shape[-1]
    need2 = need.reshape(-1, n_l)
    rows = np.logical_or.reduce(need2, axis=1).nonzero()[0]
    if not rows.size:
        return np.zeros(shape, bool)
    lanes = dilate(np.logical_or.reduce(need2[rows], axis=0), SELECT_REACH).nonzero()[0]
    if rows.size == need2.shape[0] and lanes.size == n_l:
        return select(lane, m, mode, exist) & need
    # np.take: the same entries as fancy indexing, several times faster
    m3 = m.reshape(m.shape[0], -1, n_l)
    m2 = np.take(m3 if rows.size == need2.shape[0] else np.take(m3, rows, axis=1), lanes, axis=2)
    e2 = None
    if exist is not None:
        e3 = np.broadcast_to(exist, shape).reshape(-1, n_l)
        e2 = np.take(e3 if rows.size == need2.shape[0] else np.take(e3, rows, axis=0), lanes, axis=1)
    out = np.zeros(need2.shape, bool)
    out[np.ix_(rows, lanes)] = select(lane[lanes], m2, mode, e2) & need2[np.ix_(rows, lanes)]
    return out.reshape(shape)


def batched_track(limits: Limits) -> bool:
    """Whether the track margins are the nominal clearance alone (obstacles, no radius band): each a
    function of the newest arc only, so those of many arcs are found in one pass (``nominal_track``)."""
    return bool(limits.obstacles) and limits.radius_tolerance <= 0


def nominal_track(newest: list[BodyArc], radius_mm: float, limits: Limits,
                  sign_only: bool = False) -> list[np.ndarray]:
    """``track_margins``' nominal clearance margin of each arc in ``newest`` (with ``batched_track``),
    all in one ``arc_clearance`` pass: the same numbers as one call per arc. ``sign_only``: only
    whether each margin is >= 0 is wanted: distances from the clearance on may be lower bounds (not
    below it: the sign is that of the exact margin), so fewer arc-obstacle pairs are measured."""
    if not newest:
        return []
    sizes = [a.cx.size for a in newest]

    def cat(values):
        return np.concatenate(values) if len(values) > 1 else np.asarray(values[0], float)

    sign = cat([np.full(n, float(a.sign)) for a, n in zip(newest, sizes)])
    d, _which = arc_clearance(limits.obstacles, cat([a.cx for a in newest]), cat([a.cy for a in newest]),
                              radius_mm, cat([a.phi0 for a in newest]), cat([a.sweep for a in newest]), sign,
                              max(limits.clearance_mm, CLEAR_EPS_MM) if sign_only
                              else 2.0 * limits.clearance_mm + 1.0)
    nominal = d - max(limits.clearance_mm, CLEAR_EPS_MM)
    return np.split(nominal, np.cumsum(sizes)[:-1])


__all__ = ["CASCADE_MIN", "CASCADE_ROWS", "SELECT_REACH", "batched_track", "dilate", "nominal_track",
           "select_where"]
