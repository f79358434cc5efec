"""Every extension of a chain at once: ``chains.next_arcs`` for several targets and both centre
choices in one vectorised pass per turning arc (arrays of shape (targets x centres, lanes)).

Branch and bound spends its time in many small array operations per node; computing all children
of a node together divides their number by twice the number of targets left. The geometry, the
margins and the lane selection are those of ``next_arcs`` (a test holds them equal); the track
check is left to ``apply_track`` as in the search.
"""
from __future__ import annotations

import math

import numpy as np

from needlerig.planner import kernels, kernels_geometry
from needlerig.planner.chains import SOFT, STRICT, BodyArc, Chain, Limits, first_arcs
from needlerig.planner.lanes import select_where
from needlerig.planner.obstacles import arc_point_distance
from needlerig.planner.turns import turn, turn_reach

#: placeholders for ``kernels.extend_soft``'s optional inputs
_NO_LANES = np.zeros(1)
_NO_ALLOWED = np.zeros((1, 1), bool)


def _lower_bound(adj: np.ndarray, damage: np.ndarray, margin_mm: float, slack_mm: float,
                 lane: np.ndarray | None = None) -> np.ndarray:
    """``domains.lower_bound`` along the last axis, the lanes' adjacency ``adj`` shared (``lane``: the
    lanes, for the kernel)."""
    if damage.shape[-1] < 2:
        return damage - margin_mm
    if lane is not None and kernels.ENABLED:
        return kernels.lower_bound_of(lane, damage, margin_mm, slack_mm)
    step = np.where(adj, np.abs(damage[..., 1:] - damage[..., :-1]), np.nan)
    pad = np.full(damage.shape[:-1] + (1,), np.nan)
    both = np.fmax(np.concatenate([pad, step], axis=-1), np.concatenate([step, pad], axis=-1))
    return damage - np.where(np.isnan(both), margin_mm, both + slack_mm)


def folded_rows(limits: Limits) -> list[int]:
    """The margin rows of an extension that matter when they are folded into one: a condition without
    a limit (inf: depth 4, turn depth 5) is met everywhere and changes nothing (the geometry is finite),
    so it is left out (``select`` would drop it)."""
    return [0, 1, 2, 3] + ([4] if math.isfinite(limits.max_depth_mm) else []) + (
        [5] if math.isfinite(limits.min_turn_y_mm) else [])


def next_arcs_all(chain: Chain, target_indices: list[int], targets: np.ndarray, radius_mm: float,
                  limits: Limits, mode: str, best_mm: float = math.inf, margin_mm: float = math.inf,
                  slack_mm: float = 0.1, fold_margins: bool = False,
                  allowed: np.ndarray | None = None) -> list[Chain]:
    """Every chain that extends ``chain`` by retract, rotate 180 and insert to one of
    ``target_indices`` (rows of ``targets``), without the track check. Lanes whose damage cannot
    come within a grid step below ``best_mm`` (``domains.lower_bound``) are dropped too.
    ``fold_margins``: each child carries one margin, the least of all (what branch and bound needs:
    whether every condition is met), instead of one per condition. ``allowed``: (targets, lanes),
    which of ``target_indices`` each lane may go to next (several search nodes stacked in one chain)."""
    if not target_indices:
        return []
    r = radius_mm
    new_sign = -chain.bevel
    js = [j for j, arc in enumerate(chain.arcs) if arc.sign == -new_sign]
    if not js:
        return []
    use = folded_rows(limits) if fold_margins else [0, 1, 2, 3, 4, 5]
    if kernels.ENABLED and mode == SOFT and fold_margins:  # one kernel call, the children's lanes gathered
        return _next_arcs_kernel(chain, js, new_sign, target_indices, targets, r, limits, use, best_mm,
                                 margin_mm, slack_mm, allowed)
    lane = chain.lane
    n_l = lane.size
    adj = lane[1:] == lane[:-1] + 1
    # combinations (turning arc j, target t, centre c), broadcast as (J, T, 2, lanes); quantities that
    # do not depend on the centre are computed on (J, T, 1, lanes)
    n_j, n_t = len(js), len(target_indices)
    pts = targets[np.asarray(target_indices)]
    px = pts[:, 0].reshape(1, n_t, 1, 1)
    py = pts[:, 1].reshape(1, n_t, 1, 1)
    cs = np.array([1.0, -1.0]).reshape(1, 1, 2, 1)
    arcs = chain.arcs
    cx = np.array([arcs[j].cx for j in js]).reshape(n_j, 1, 1, n_l)
    cy = np.array([arcs[j].cy for j in js]).reshape(n_j, 1, 1, n_l)
    phi0 = np.array([arcs[j].phi0 for j in js]).reshape(n_j, 1, 1, n_l)
    sweeps = np.array([a.sweep for a in arcs])
    sweep_j = sweeps[js].reshape(n_j, 1, 1, n_l)
    before_all = np.zeros(sweeps.shape)
    if len(arcs) > 1:
        before_all[1:] = np.cumsum(r * sweeps[:-1], axis=0)
    before = before_all[js].reshape(n_j, 1, 1, n_l)
    sign_j = -new_sign
    full = (n_j, n_t, 2, n_l)
    if kernels.ENABLED:
        all_cols, geo5, damage = kernels.kernel("turn_grid")(
            cx.reshape(n_j, n_l), cy.reshape(n_j, n_l), phi0.reshape(n_j, n_l), sweep_j.reshape(n_j, n_l),
            before.reshape(n_j, n_l), np.asarray(chain.damage, float), float(sign_j),
            np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]), r, float(new_sign),
            float(limits.max_depth_mm),
            float(limits.min_turn_y_mm))
        ox, oy, pos, phi0_new, sweep_new = geo5
        near_m, far_m = all_cols[0], all_cols[1]
        cols = all_cols if len(use) == 6 else all_cols[use]
    else:
        geo = turn_reach(cx, cy, px, py, r)
        near_m, far_m = geo[0], geo[1]
        tn = turn(cx, cy, phi0, sweep_j, sign_j, geo, cs, px, py, r, new_sign)
        ox, oy, pos, on_track = tn.ox, tn.oy, tn.pos, tn.on_track
        phi0_new, sweep_new, in_tissue = tn.phi0_new, tn.sweep_new, tn.in_tissue
        rows = [near_m, far_m, on_track, in_tissue,
                limits.max_depth_mm - (before + r * pos + r * sweep_new), tn.ty - limits.min_turn_y_mm]
        cols = np.empty((len(use),) + full)
        for i, k in enumerate(use):
            cols[i] = rows[k]
        damage = chain.damage + r * sweep_new
    exist = np.minimum(near_m, far_m)
    if mode == STRICT:
        reach = (cols[0] >= 0) & (cols[1] >= 0)
        cols[:2] = np.where(reach, cols[:2], -1.0)
    # the damage bound first: the lane selection is computed only where it leaves something
    need = np.ones(full, bool)
    if math.isfinite(best_mm):
        need &= _lower_bound(adj, damage, margin_mm, slack_mm, lane) <= best_mm
    if allowed is not None:
        need &= allowed[None, :, None, :]
    keep = select_where(lane, cols, mode, exist, need)
    k_all = n_j * n_t * 2
    keep = keep.reshape(k_all, n_l)
    hit = np.flatnonzero(keep.any(axis=1))
    if not hit.size:
        return []
    flat = [c.reshape(k_all, n_l) for c in (pos, ox, oy, phi0_new, sweep_new, damage)]
    pos, ox, oy, phi0_new, sweep_new, damage = flat
    cols = cols.reshape(len(use), k_all, n_l)
    if fold_margins:
        least = np.min(cols, axis=0)
        if chain.margins:
            least = np.minimum(least, np.min(np.array(chain.margins), axis=0))
    out: list[Chain] = []
    for k in hit.tolist():
        jj, rest = divmod(k, 2 * n_t)
        ti, ci = divmod(rest, 2)
        j = js[jj]
        arc_j = arcs[j]
        row = keep[k]
        every = bool(row.all())
        idx = slice(None) if every else row.nonzero()[0]
        body = [a_ if every else a_.take(idx) for a_ in arcs[:j]]
        body.append(BodyArc(arc_j.cx[idx], arc_j.cy[idx], arc_j.phi0[idx], pos[k, idx], arc_j.sign))
        body.append(BodyArc(ox[k, idx], oy[k, idx], phi0_new[k, idx], sweep_new[k, idx], new_sign))
        margins = ([least[k, idx]] if fold_margins
                   else [m[idx] for m in chain.margins] + [c[k, idx] for c in cols])
        out.append(Chain(
            lane=lane[idx],
            x=chain.x[idx],
            heading0=chain.heading0[idx],
            arcs=body,
            bevel=new_sign,
            damage=damage[k, idx],
            visited=chain.visited + (int(target_indices[ti]),),
            choices=chain.choices + ((j, 1 if ci == 0 else -1),),
            fixed=min(chain.fixed, j + 1),
            margins=margins,
        ))
    return out


def to_go(chain: Chain, target_indices: list[int], targets: np.ndarray, radius_mm: float) -> np.ndarray:
    """A lower bound (mm, per lane) of the damage still to come: the track that reaches the targets
    left must connect each of them to the body (the track stays connected), so it is at least as long
    as the farthest of them is from the body."""
    if not target_indices:
        return np.zeros(chain.x.shape)
    arcs = chain.arcs
    if kernels.ENABLED:
        pts = targets[np.asarray(target_indices)]
        every = np.ones((len(pts), chain.x.size), bool)
        return kernels_geometry.to_go_of(pts[:, 0], pts[:, 1], every, arcs, radius_mm)
    cx = np.array([a.cx for a in arcs])
    cy = np.array([a.cy for a in arcs])
    phi0 = np.array([a.phi0 for a in arcs])
    sweep = np.array([a.sweep for a in arcs])
    sign = np.array([float(a.sign) for a in arcs])[:, None]
    pts = targets[np.asarray(target_indices)]
    d = arc_point_distance(pts[:, 0, None, None], pts[:, 1, None, None], cx, cy, radius_mm, phi0, sweep, sign)
    bound = np.max(np.min(d, axis=1), axis=0)
    return bound


def _next_arcs_kernel(chain: Chain, js: list[int], new_sign: int, target_indices: list[int],
                      targets: np.ndarray, r: float, limits: Limits, use: list[int], best_mm: float,
                      margin_mm: float, slack_mm: float, allowed: np.ndarray | None) -> list[Chain]:
    """``next_arcs_all`` (SOFT, margins folded) by ``kernels.extend_pack``: the children's arrays are
    views of one gathered block."""
    arcs = chain.arcs
    body = np.array([(a.cx, a.cy, a.phi0, a.sweep) for a in arcs], dtype=float)
    pts = targets[np.asarray(target_indices)]
    margins = chain.margins
    has_prev = bool(margins)
    prev = (np.min(np.array(margins), axis=0) if len(margins) > 1 else margins[0]) if has_prev else _NO_LANES
    hits, starts, packed, lanes = kernels.kernel("extend_pack")(
        body, np.array(js, np.int64), np.asarray(chain.damage, float),
        np.ascontiguousarray(chain.lane, np.int64),
        np.ascontiguousarray(chain.x, float), np.ascontiguousarray(chain.heading0, float),
        np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]), float(r), float(new_sign),
        float(limits.max_depth_mm), float(limits.min_turn_y_mm), np.array(use, np.int64), float(best_mm),
        float(margin_mm), float(slack_mm), _NO_ALLOWED if allowed is None else np.ascontiguousarray(allowed),
        allowed is not None, np.ascontiguousarray(prev, dtype=float), has_prev)
    n_t = len(target_indices)
    out: list[Chain] = []
    for q, k in enumerate(hits.tolist()):
        blk = packed[:, int(starts[q]):int(starts[q + 1])]
        jj, rest = divmod(k, 2 * n_t)
        ti, ci = divmod(rest, 2)
        j = js[jj]
        body_arcs = [BodyArc(blk[4 + 4 * b], blk[5 + 4 * b], blk[6 + 4 * b], blk[7 + 4 * b], arcs[b].sign)
                     for b in range(j + 1)]
        body_arcs.append(BodyArc(blk[8 + 4 * j], blk[9 + 4 * j], blk[10 + 4 * j], blk[11 + 4 * j], new_sign))
        out.append(Chain(
            lane=lanes[int(starts[q]):int(starts[q + 1])],
            x=blk[0],
            heading0=blk[1],
            arcs=body_arcs,
            bevel=new_sign,
            damage=blk[2],
            visited=chain.visited + (int(target_indices[ti]),),
            choices=chain.choices + ((j, 1 if ci == 0 else -1),),
            fixed=min(chain.fixed, j + 1),
            margins=[blk[3]],
        ))
    return out


def first_arcs_soft(x: np.ndarray, lane: np.ndarray, target: tuple[float, float], target_index: int,
                    radius_mm: float, limits: Limits, bevels: tuple[int, ...] = (1, -1),
                    centres: tuple[int, ...] = (1, -1)) -> list[Chain]:
    """``chains.first_arcs`` in SOFT mode without the track check (the search's roots): with the kernels
    the geometry, the margins and the selection in one call (``kernels_geometry.first_soft``) and each
    chain gathered with one indexing per array; the same chains."""
    if not kernels.ENABLED:
        return first_arcs(x, lane, target, target_index, radius_mm, limits, bevels, None, centres,
                          check_track=False, mode=SOFT)
    geo, soft_m, soft_keep = kernels.kernel("first_soft")(
        np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(lane, dtype=np.int64), float(target[0]),
        float(target[1]), float(radius_mm), np.array(centres, dtype=float), np.array(bevels, dtype=float),
        float(limits.angle_min_rad), float(limits.angle_max_rad), float(limits.max_depth_mm))
    out: list[Chain] = []
    for ci, c in enumerate(centres):
        for si, s in enumerate(bevels):
            k = ci * len(bevels) + si
            idx = np.flatnonzero(soft_keep[k])
            if not idx.size:
                continue
            g = geo[ci, si][:, idx]  # far, ox, oy, phi0, hy, heading, sweep, length
            out.append(Chain(lane=lane[idx], x=x[idx], heading0=g[5],
                             arcs=[BodyArc(g[1], g[2], g[3], g[6], s)], bevel=s, damage=g[7],
                             visited=(target_index,), choices=((-1, c),), margins=list(soft_m[:, k][:, idx])))
    return out
