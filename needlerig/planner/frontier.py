"""Branch and bound one depth at a time, every search node of a depth in one array pass.

The depth-first search (``search.branch_and_bound``) spends its time in numpy's per-call overhead:
the median node holds a handful of ports. Here every node of a depth with the same arc pattern
(initial bevel, number of body arcs: the arcs' bevels alternate, so that fixes every arc's side) is
stacked in one chain whose lanes are ``node * stride + grid lane`` (``stride`` > grid size + 1: lanes
of two nodes are never neighbours, so ``select``, ``lower_bound`` and every margin see each node's
lanes exactly as they would alone). One call of ``children.next_arcs_all`` then extends all of them,
each lane only to the targets its node has not visited (``allowed``).

The bound needs an incumbent from the start: a depth-first dive (``search``) finds one; the damage
bound only ever uses a real grid plan's damage (every condition met), as in the depth-first search,
so the lanes kept are those it keeps with its final incumbent or more: the leaves, refined exactly
afterwards, are the same branches.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from needlerig.planner import kernels, kernels_geometry
from needlerig.planner.chains import (
    SOFT,
    BodyArc,
    Chain,
    Limits,
    select,
    track_margins,
)
from needlerig.planner.children import first_arcs_soft
from needlerig.planner.domains import Branch, lower_bound
from needlerig.planner.lanes import select_where
from needlerig.planner.obstacles import arc_point_distance
from needlerig.planner.turns import turn, turn_reach


@dataclass
class _Nodes:
    """The search nodes made so far: per node its order, initial bevel and choices; its visited
    targets as a bit mask (an array, indexed per lane by node id)."""

    visited: list[tuple[int, ...]] = field(default_factory=list)
    bevel: list[int] = field(default_factory=list)
    choices: list[tuple[tuple[int, int], ...]] = field(default_factory=list)
    seen: list[int] = field(default_factory=list)

    def add(self, visited: tuple[int, ...], bevel: int, choices: tuple[tuple[int, int], ...],
            seen: int | None = None) -> int:
        """A node (``seen``: its visited targets' bit mask when known, e.g. its parent's and one more)."""
        self.visited.append(visited)
        self.bevel.append(bevel)
        self.choices.append(choices)
        self.seen.append(sum(1 << t for t in visited) if seen is None else seen)
        return len(self.visited) - 1


@dataclass
class LevelResult:
    leaves: list[tuple[Branch, np.ndarray, np.ndarray]]
    best: float
    nodes: int
    deepest: tuple[int, ...]


def _stack(pieces: list[tuple[Chain, np.ndarray]], stride: int) -> Chain:
    """One chain of ``pieces`` (chains with the same arc pattern, each with its lanes' node ids):
    lanes ``node * stride + grid lane``, one folded margin."""
    first = pieces[0][0]

    def cat(values: list[np.ndarray]) -> np.ndarray:
        return values[0] if len(values) == 1 else np.concatenate(values)

    arcs = [BodyArc(cat([p.arcs[i].cx for p, _ in pieces]), cat([p.arcs[i].cy for p, _ in pieces]),
                    cat([p.arcs[i].phi0 for p, _ in pieces]), cat([p.arcs[i].sweep for p, _ in pieces]),
                    first.arcs[i].sign) for i in range(len(first.arcs))]
    lane = cat([ids * stride + p.lane % stride for p, ids in pieces])
    return Chain(lane=lane, x=cat([p.x for p, _ in pieces]), heading0=cat([p.heading0 for p, _ in pieces]),
                 arcs=arcs, bevel=first.bevel, damage=cat([p.damage for p, _ in pieces]), visited=(),
                 margins=[cat([p.margins[0] for p, _ in pieces])])


def _fold(chain: Chain) -> Chain:
    if len(chain.margins) > 1:
        chain.margins = [np.min(np.array(chain.margins), axis=0)]
    return chain


def _bits(seen: np.ndarray, n: int) -> np.ndarray:
    """(targets, lanes): whether each lane's node has visited each target."""
    return ((seen[None, :] >> np.arange(n)[:, None]) & 1).astype(bool)


def _to_go(chain: Chain, seen: np.ndarray, targets: np.ndarray, radius_mm: float) -> np.ndarray:
    """``children.to_go`` per lane over the targets its node has not visited."""
    n = len(targets)
    left = ~_bits(seen, n)
    if not np.any(left):
        return np.zeros(chain.x.shape)
    arcs = chain.arcs
    if kernels.ENABLED:
        return kernels_geometry.to_go_of(targets[:, 0], targets[:, 1], left, arcs, radius_mm)
    cx = np.array([a.cx for a in arcs])
    cy = np.array([a.cy for a in arcs])
    phi0 = np.array([a.phi0 for a in arcs])
    sweep = np.array([a.sweep for a in arcs])
    sign = np.array([float(a.sign) for a in arcs])[:, None]
    count = np.count_nonzero(left, axis=0)
    if count.min() == count.max():
        # every lane has as many targets left (one depth): only those, (left, arcs, lanes)
        which = np.nonzero(left.T)[1].reshape(left.shape[1], int(count[0])).T
        qx, qy = targets[which, 0][:, None, :], targets[which, 1][:, None, :]
        d = arc_point_distance(qx, qy, cx, cy, radius_mm, phi0, sweep, sign)
        return np.max(np.min(d, axis=1), axis=0)
    d = arc_point_distance(targets[:, 0, None, None], targets[:, 1, None, None], cx, cy, radius_mm, phi0,
                           sweep, sign)
    near = np.min(d, axis=1)
    return np.max(np.where(left, near, 0.0), axis=0)


def _prune(chain: Chain, seen_of_node: np.ndarray, stride: int, targets: np.ndarray, radius_mm: float,
           limits: Limits, best: float, margin_mm: float) -> Chain | None:
    """``search``'s prune on a stacked chain: the damage bound with what is still to come, then the
    track check (obstacles, radius band) with its margins folded in."""
    seen = seen_of_node[chain.lane // stride]
    ahead = chain.damage + _to_go(chain, seen, targets, radius_mm)
    keep = lower_bound(chain.lane, ahead, margin_mm) <= best
    if not np.any(keep):
        return None
    if not np.all(keep):
        chain = chain.take(keep)
    if not limits.checks_track:
        return chain
    tcols = track_margins(chain.arcs, 0, chain.x, chain.heading0, radius_mm, limits, 0, None)
    keep = select(chain.lane, tcols, SOFT)
    if not np.any(keep):
        return None
    chain.margins = [np.min(np.array(chain.margins + tcols), axis=0)]
    return chain if np.all(keep) else chain.take(keep)


def _extend(chain: Chain, allowed: np.ndarray, targets: np.ndarray, radius_mm: float, limits: Limits,
            best: float, margin_mm: float) -> list[tuple[int, int, int, Chain]]:
    """``children.next_arcs_all`` (SOFT, margins folded) on a stacked chain, computed only on the
    (turning arc j, target t, centre c, lane) entries whose lane's node may go to t (``allowed``:
    (targets, lanes)). The entries are ordered by (j, t, c, lane) and keyed so that neighbouring
    lanes of one node and one (j, t, c) are neighbours, no others. Returns (t, j, c, child) per
    (j, t, c) that keeps any lane; the child's lanes are its parents' stacked lanes."""
    r = radius_mm
    new_sign = -chain.bevel
    arcs = chain.arcs
    js = [j for j, arc in enumerate(arcs) if arc.sign == -new_sign]
    t_idx, l_idx = np.nonzero(allowed)
    if not js or not t_idx.size:
        return []
    n = len(targets)
    # (t, c, lane) for one j: per target its lanes with centre +1, then with centre -1
    cuts = np.flatnonzero(np.r_[True, t_idx[1:] != t_idx[:-1], True])
    bt, bc, bl = [], [], []
    for s, e in zip(cuts[:-1].tolist(), cuts[1:].tolist()):
        for c in (1.0, -1.0):
            bt.append(t_idx[s:e])
            bc.append(np.full(e - s, c))
            bl.append(l_idx[s:e])
    bt_, bc_, bl_ = np.concatenate(bt), np.concatenate(bc), np.concatenate(bl)
    n_j, n_b = len(js), bt_.size
    ej = np.repeat(np.arange(n_j), n_b)
    et, ec, el = np.tile(bt_, n_j), np.tile(bc_, n_j), np.tile(bl_, n_j)
    row = (ej * n + et) * 2 + (ec < 0)
    key = row * (int(chain.lane.max()) + 2) + chain.lane[el]
    sweeps = np.array([a.sweep for a in arcs])
    before_all = np.zeros(sweeps.shape)
    if len(arcs) > 1:
        before_all[1:] = np.cumsum(r * sweeps[:-1], axis=0)
    jsa = np.asarray(js)
    cx = np.array([arcs[j].cx for j in js])[ej, el]
    cy = np.array([arcs[j].cy for j in js])[ej, el]
    phi0 = np.array([arcs[j].phi0 for j in js])[ej, el]
    sweep_j = sweeps[jsa][ej, el]
    before = before_all[jsa][ej, el]
    px, py = targets[et, 0], targets[et, 1]
    sign_j = -new_sign
    if kernels.ENABLED:
        near_m, far_m, ox, oy, ty, pos, on_track, phi0_new, sweep_new, in_tissue = kernels_geometry.turn_of(
            cx, cy, phi0, sweep_j, sign_j, ec, px, py, r, new_sign)
    else:
        geo = turn_reach(cx, cy, px, py, r)
        near_m, far_m = geo[0], geo[1]
        tn = turn(cx, cy, phi0, sweep_j, sign_j, geo, ec, px, py, r, new_sign)
        ox, oy, ty, pos, on_track = tn.ox, tn.oy, tn.ty, tn.pos, tn.on_track
        phi0_new, sweep_new, in_tissue = tn.phi0_new, tn.sweep_new, tn.in_tissue
    depth = before + r * pos + r * sweep_new
    conds = [near_m, far_m, on_track, in_tissue]
    # a condition without a limit (inf) is met everywhere: folded, it changes nothing (``children``)
    if math.isfinite(limits.max_depth_mm):
        conds.append(limits.max_depth_mm - depth)
    if math.isfinite(limits.min_turn_y_mm):
        conds.append(ty - limits.min_turn_y_mm)
    cols = np.array(conds)
    damage = chain.damage[el] + r * sweep_new
    # the damage bound first: the lane selection is computed only where it leaves something
    need = lower_bound(key, damage, margin_mm) <= best if math.isfinite(best) else np.ones(key.shape, bool)
    keep = select_where(key, cols, SOFT, np.minimum(near_m, far_m), need)
    sel = np.flatnonzero(keep)
    if not sel.size:
        return []
    least = np.minimum(np.min(cols[:, sel], axis=0), chain.margins[0][el[sel]])
    rows = row[sel]
    cuts = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1], True])
    out = []
    for s, e in zip(cuts[:-1].tolist(), cuts[1:].tolist()):
        q = sel[s:e]
        k = int(rows[s])
        jj, rest = divmod(k, 2 * n)
        t, ci = divmod(rest, 2)
        j = js[jj]
        idx = el[q]
        arc_j = arcs[j]
        body = [a_.take(idx) for a_ in arcs[:j]]
        body.append(BodyArc(arc_j.cx[idx], arc_j.cy[idx], arc_j.phi0[idx], pos[q], arc_j.sign))
        body.append(BodyArc(ox[q], oy[q], phi0_new[q], sweep_new[q], new_sign))
        out.append((t, j, 1 if ci == 0 else -1,
                    Chain(lane=chain.lane[idx], x=chain.x[idx], heading0=chain.heading0[idx], arcs=body,
                          bevel=new_sign, damage=damage[q], visited=(), margins=[least[s:e]])))
    return out


def level_search(targets: np.ndarray, radius_mm: float, limits: Limits, grid_x: np.ndarray,
                 allowed, bevels: tuple[int, ...], margin_mm: float, best: float,
                 spread: int = 1) -> LevelResult:
    """Branch and bound (SOFT mode) depth by depth; ``allowed(prefix)``: whether an order may start
    so; ``best``: an incumbent (the least damage of a grid plan meeting every condition, or inf);
    ``spread``: the grid point i is lane i * spread (2: no two are neighbours, see ``search``)."""
    n = len(targets)
    stride = grid_x.size * spread + 2
    nodes = _Nodes()
    groups: dict[tuple[int, int], list[tuple[Chain, np.ndarray]]] = {}
    lane = np.arange(grid_x.size) * spread
    for t in range(n):
        if not allowed((t,)):
            continue
        for chain in first_arcs_soft(grid_x, lane, tuple(targets[t]), t, radius_mm, limits, bevels):
            node = nodes.add((t,), chain.bevel, chain.choices)
            chain = _fold(chain)
            groups.setdefault((chain.bevel, 1), []).append((chain, np.full(chain.size, node)))
    deepest: tuple[int, ...] = ()
    leaves: list[tuple[Branch, np.ndarray, np.ndarray]] = []
    for depth in range(1, n + 1):
        seen_of_node = np.array(nodes.seen, dtype=np.int64)
        level: list[Chain] = []
        for key in sorted(groups):
            pruned = _prune(_stack(groups[key], stride), seen_of_node, stride, targets, radius_mm, limits,
                            best, margin_mm)
            if pruned is not None:
                level.append(pruned)
        if not level:
            break
        deepest = nodes.visited[int(level[0].lane[0] // stride)]
        if depth == n:
            for chain in level:
                met = chain.margins[0] >= 0
                if np.any(met):
                    best = min(best, float(np.min(chain.damage[met])))
            for chain in level:
                leaves.extend(_leaves(chain, nodes, stride))
            break
        groups = {}
        for chain in level:
            node_of_lane = chain.lane // stride
            first_node = int(node_of_lane[0])
            bevel0 = nodes.bevel[first_node]
            # the targets each lane's node may go to next
            unique_nodes = np.unique(node_of_lane)
            next_bits = {}
            for u in unique_nodes.tolist():
                prefix = nodes.visited[u]
                next_bits[u] = sum(1 << t for t in range(n) if t not in prefix and allowed(prefix + (t,)))
            if not any(next_bits.values()):
                continue
            bits_of_node = np.zeros(int(unique_nodes[-1]) + 1, dtype=np.int64)
            bits_of_node[unique_nodes] = [next_bits[u] for u in unique_nodes.tolist()]
            allowed_lanes = _bits(bits_of_node[node_of_lane], n)
            for t, j, c, child in _extend(chain, allowed_lanes, targets, radius_mm, limits, best, margin_mm):
                parent = child.lane // stride
                starts = np.flatnonzero(np.r_[True, parent[1:] != parent[:-1]])
                ids = np.empty(parent.size, dtype=np.int64)
                bounds = np.r_[starts, parent.size]
                for s, e in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
                    p = int(parent[s])
                    ids[s:e] = nodes.add(nodes.visited[p] + (t,), bevel0, nodes.choices[p] + ((j, c),),
                                         nodes.seen[p] | (1 << t))
                groups.setdefault((bevel0, len(child.arcs)), []).append((child, ids))
        if not groups:
            break
    return LevelResult(leaves, best, len(nodes.visited), deepest)


def _leaves(chain: Chain, nodes: _Nodes, stride: int) -> list[tuple[Branch, np.ndarray, np.ndarray]]:
    node_of_lane = chain.lane // stride
    starts = np.flatnonzero(np.r_[True, node_of_lane[1:] != node_of_lane[:-1]])
    bounds = np.r_[starts, node_of_lane.size].tolist()
    out = []
    for s, e in zip(bounds[:-1], bounds[1:]):
        u = int(node_of_lane[s])
        out.append((Branch(nodes.visited[u], nodes.bevel[u], nodes.choices[u]), chain.lane[s:e] % stride,
                    chain.damage[s:e].copy()))
    return out


__all__ = ["LevelResult", "level_search"]
