"""The planner's depth-first search as one kernel (numba; see ``kernels``, whose machinery compiles it):
``search.branch_and_bound`` in SOFT mode without a radius band (with or without obstacles: the newest
arc's nominal clearance), free order or one fixed order, depth first throughout (fewer than
``search.BY_LEVEL_TARGETS`` targets). Its nodes are extended by ``kernels_geometry.extend_pack``,
pruned by ``prune_keep`` and their newest arcs' clearance kept by ``kernels_clearance.clearance_rows``,
as the Python search's are, in the same order: the same leaves, lanes and damages, the same
incumbent, nodes and deepest prefix (``test_planner_search_kernel`` holds the two equal). What it
saves is the Python around each node (its chains, lists and small arrays): at 3 targets about half
the search's time.

A node is a block of columns, one per lane (rows: port x, heading0, damage, least margin, then per
body arc cx, cy, phi0, sweep: ``extend_pack``'s packing; the arcs' signs alternate from the first
bevel), its lanes, and its path (``META`` fields, then the visited targets and the (turning arc,
centre) choices). The stack holds nodes not yet pruned: a node is pruned when it is taken, with the
incumbent of that moment, as the Python search prunes a child when its turn comes."""
from __future__ import annotations

import math

import numpy as np

from needlerig.planner import kernels
from needlerig.planner.kernels import _nmin, _plain, soft_select
from needlerig.planner.kernels_clearance import clearance_rows
from needlerig.planner.kernels_geometry import extend_pack, first_soft, prune_keep

#: a node's path: number of body arcs, first bevel, bevel (the last arc's sign), targets visited; then
#: visited (n), the choices' turning arcs (n; -1 for the first arc) and centres (n)
META = 4


@_plain
def _py_order(keys):
    """The order in which CPython's list.sort puts ``keys`` (floats; < only, as it compares): its
    first run (strictly descending ones reversed), then binary insertion (what it does below 64
    items, and what any stable sort does without NaN)."""
    n = keys.shape[0]
    idx = np.arange(n)
    if n < 2:
        return idx
    run = 2
    if keys[1] < keys[0]:
        while run < n and keys[run] < keys[run - 1]:
            run += 1
        for i in range(run // 2):
            idx[i], idx[run - 1 - i] = idx[run - 1 - i], idx[i]
    else:
        while run < n and not keys[run] < keys[run - 1]:
            run += 1
    for start in range(run, n):
        pivot = idx[start]
        lo, hi = 0, start
        while lo < hi:
            mid = lo + ((hi - lo) >> 1)
            if keys[pivot] < keys[idx[mid]]:
                hi = mid
            else:
                lo = mid + 1
        for q in range(start, lo, -1):
            idx[q] = idx[q - 1]
        idx[lo] = pivot
    return idx


@_plain
def _min_nan(v):
    """np.min of a non-empty row (NaN propagated)."""
    m = v[0]
    for i in range(1, v.shape[0]):
        m = _nmin(m, v[i])
    return m


@_plain
def _body_of(block, n_arcs, first_bevel):
    """A node's body (arcs, 4: cx, cy, phi0, sweep; lanes) and its arcs' signs."""
    n = block.shape[1]
    body = np.empty((n_arcs, 4, n))
    sign = np.empty(n_arcs)
    s = float(first_bevel)
    for a in range(n_arcs):
        sign[a] = s
        s = -s
        for f in range(4):
            for i in range(n):
                body[a, f, i] = block[4 + 4 * a + f, i]
    return body, sign


@_plain
def _no_nodes(width):
    """Three empty lists of nodes: blocks, lanes and paths (typed by a first item taken off)."""
    blocks = [np.zeros((1, 1))]
    lanes = [np.zeros(1, np.int64)]
    paths = [np.zeros(width, np.int64)]
    blocks.pop()
    lanes.pop()
    paths.pop()
    return blocks, lanes, paths


@_plain
def _take(block, lanes, keep, count):
    """The ``count`` columns of a node's block and lanes where ``keep``."""
    kept = np.empty((block.shape[0], count))
    kept_lanes = np.empty(count, np.int64)
    q = 0
    for i in range(keep.shape[0]):
        if keep[i]:
            kept[:, q] = block[:, i]
            kept_lanes[q] = lanes[i]
            q += 1
    return kept, kept_lanes


@_plain
def dfs_soft(grid_x, lane0, tx, ty, r, centres, bevels, angle_min_rad, angle_max_rad, max_depth_mm,
             min_turn_y_mm, use, margin_mm, slack_mm, best_mm, order, has_order, has_track, within_mm,
             clear_mm, kind, bound, circ, e_start, e_count, edges):
    """``search.branch_and_bound`` (SOFT, depth first) from the ports ``grid_x`` (lanes ``lane0``) to the
    targets (tx, ty); ``use``: the margin rows its extensions fold (``next_arcs_all``); ``order``
    (targets) the one order allowed when ``has_order``. With ``has_track`` each node's newest arc
    keeps its clearance (``chains.apply_track`` with ``lanes.nominal_track``: the distance to the
    obstacles (``kernels_clearance``' arrays, exact within ``within_mm``) less ``clear_mm``, SOFT
    selected and folded into the node's margin) after the bound. Returns the leaves' paths (leaves,
    META + 3 n), where each one's lanes start in the lanes / damages returned (one more: the end),
    those, the incumbent, the nodes and the deepest prefix (its length first)."""
    n = tx.shape[0]
    width = META + 3 * n
    best = best_mm
    nodes = 0
    deepest = np.full(n + 1, -1, np.int64)
    deepest[0] = 0
    no_allowed = np.zeros((1, 1), np.bool_)
    leaf_blocks, leaf_lanes, leaf_paths = _no_nodes(width)
    # the roots: every first target, centre and bevel, each with the lanes SOFT keeps
    root_blocks, root_lanes, root_paths = _no_nodes(width)
    n_b = bevels.shape[0]
    for t in range(n):
        if has_order and order[0] != t:
            continue
        geo, soft_m, soft_keep = first_soft(grid_x, lane0, tx[t], ty[t], r, centres, bevels, angle_min_rad,
                                            angle_max_rad, max_depth_mm)
        for ci in range(centres.shape[0]):
            for si in range(n_b):
                k = ci * n_b + si
                count = 0
                for i in range(grid_x.shape[0]):
                    if soft_keep[k, i]:
                        count += 1
                if count == 0:
                    continue
                block = np.empty((8, count))
                lanes = np.empty(count, np.int64)
                q = 0
                for i in range(grid_x.shape[0]):
                    if not soft_keep[k, i]:
                        continue
                    lanes[q] = lane0[i]
                    block[0, q] = grid_x[i]
                    block[1, q] = geo[ci, si, 5, i]
                    block[2, q] = geo[ci, si, 7, i]
                    v = soft_m[0, k, i]
                    for m in range(1, soft_m.shape[0]):
                        v = _nmin(v, soft_m[m, k, i])
                    block[3, q] = v
                    block[4, q] = geo[ci, si, 1, i]
                    block[5, q] = geo[ci, si, 2, i]
                    block[6, q] = geo[ci, si, 3, i]
                    block[7, q] = geo[ci, si, 6, i]
                    q += 1
                path = np.zeros(width, np.int64)
                path[0] = 1
                path[1] = int(bevels[si])
                path[2] = int(bevels[si])
                path[3] = 1
                path[META] = t
                path[META + n] = -1
                path[META + 2 * n] = int(centres[ci])
                root_blocks.append(block)
                root_lanes.append(lanes)
                root_paths.append(path)
    keys = np.empty(len(root_blocks))
    for q in range(len(root_blocks)):
        keys[q] = _min_nan(root_blocks[q][2])
    stack_blocks, stack_lanes, stack_paths = _no_nodes(width)
    for root in _py_order(keys):
        stack_blocks.append(root_blocks[root])
        stack_lanes.append(root_lanes[root])
        stack_paths.append(root_paths[root])
        while len(stack_blocks) > 0:
            block = stack_blocks.pop()
            lanes = stack_lanes.pop()
            path = stack_paths.pop()
            n_arcs, first_bevel, bevel, depth = path[0], path[1], path[2], path[3]
            # the prune: the lanes whose damage and what is still to come may be within the incumbent
            seen = np.zeros(n, np.bool_)
            for d in range(depth):
                seen[path[META + d]] = True
            n_left = n - depth
            qx = np.empty(n_left)
            qy = np.empty(n_left)
            q = 0
            for t in range(n):
                if not seen[t]:
                    qx[q] = tx[t]
                    qy[q] = ty[t]
                    q += 1
            body, sign = _body_of(block, n_arcs, first_bevel)
            keep = prune_keep(body, sign, block[2], lanes, qx, qy, r, best, margin_mm, slack_mm)
            count = 0
            for i in range(keep.shape[0]):
                if keep[i]:
                    count += 1
            if count == 0:
                continue
            if count < keep.shape[0]:
                block, lanes = _take(block, lanes, keep, count)
                body, sign = _body_of(block, n_arcs, first_bevel)
            if has_track:  # the newest arc's clearance (``apply_track``), on what the bound left
                n_l = lanes.shape[0]
                last = n_arcs - 1
                dist, _which = clearance_rows(body[last, 0].copy(), body[last, 1].copy(), np.full(n_l, r),
                                              body[last, 2].copy(), body[last, 3].copy(),
                                              np.full(n_l, sign[last]), within_mm, kind, bound, circ, e_start,
                                              e_count, edges)
                track = np.empty((1, 1, n_l))
                for i in range(n_l):
                    track[0, 0, i] = dist[i] - clear_mm
                near = soft_select(lanes, track, np.zeros((1, 1)), False, np.ones((1, n_l), np.bool_))
                count = 0
                for i in range(n_l):
                    block[3, i] = _nmin(block[3, i], track[0, 0, i])
                    if near[0, i]:
                        count += 1
                if count == 0:
                    continue
                if count < n_l:
                    block, lanes = _take(block, lanes, near[0], count)
                    body, sign = _body_of(block, n_arcs, first_bevel)
            # the node
            nodes += 1
            if depth > deepest[0]:
                deepest[0] = depth
                for d in range(depth):
                    deepest[1 + d] = path[META + d]
            if depth == n:
                leaf_paths.append(path)
                leaf_lanes.append(lanes.copy())
                leaf_blocks.append(block[2:3].copy())
                low = math.inf
                found = False
                for i in range(lanes.shape[0]):
                    if block[3, i] >= 0:
                        low = block[2, i] if not found else _nmin(low, block[2, i])
                        found = True
                if found and low < best:
                    best = low
                continue
            # its children: retract, rotate 180 and insert to a target not yet visited (and allowed)
            n_todo = 0
            todo = np.empty(n, np.int64)
            for t in range(n):
                if has_order and order[depth] != t:
                    continue
                if not seen[t]:
                    todo[n_todo] = t
                    n_todo += 1
            new_sign = -bevel
            n_js = 0
            js = np.empty(n_arcs, np.int64)
            for a in range(n_arcs):
                if (n_arcs - 1 - a) % 2 == 0:  # the arcs whose sign is the bevel's
                    js[n_js] = a
                    n_js += 1
            if n_todo == 0 or n_js == 0:
                continue
            px = np.empty(n_todo)
            py = np.empty(n_todo)
            for q in range(n_todo):
                px[q] = tx[todo[q]]
                py[q] = ty[todo[q]]
            hits, starts, packed, child_lanes = extend_pack(
                body, js[:n_js].copy(), block[2].copy(), lanes, block[0].copy(), block[1].copy(), px, py, r,
                float(new_sign), max_depth_mm, min_turn_y_mm, use, best, margin_mm, slack_mm, no_allowed,
                False, block[3].copy(), True)
            n_hit = hits.shape[0]
            if n_hit == 0:
                continue
            child_keys = np.empty(n_hit)
            for q in range(n_hit):
                child_keys[q] = _min_nan(packed[2, starts[q]:starts[q + 1]])
            ranked = _py_order(child_keys)
            for w in range(n_hit - 1, -1, -1):  # the first child on top
                q = ranked[w]
                k = hits[q]
                jj, rest = k // (2 * n_todo), k % (2 * n_todo)
                ti, ci = rest // 2, rest % 2
                j = js[jj]
                child = packed[:12 + 4 * j, starts[q]:starts[q + 1]].copy()
                c_path = path.copy()
                c_path[0] = j + 2
                c_path[2] = new_sign
                c_path[3] = depth + 1
                c_path[META + depth] = todo[ti]
                c_path[META + n + depth] = j
                c_path[META + 2 * n + depth] = 1 if ci == 0 else -1
                stack_blocks.append(child)
                stack_lanes.append(child_lanes[starts[q]:starts[q + 1]].copy())
                stack_paths.append(c_path)
    n_leaf = len(leaf_paths)
    paths = np.zeros((n_leaf, width), np.int64)
    offsets = np.zeros(n_leaf + 1, np.int64)
    for q in range(n_leaf):
        paths[q] = leaf_paths[q]
        offsets[q + 1] = offsets[q] + leaf_lanes[q].shape[0]
    all_lanes = np.empty(offsets[n_leaf], np.int64)
    all_damage = np.empty(offsets[n_leaf])
    for q in range(n_leaf):
        all_lanes[offsets[q]:offsets[q + 1]] = leaf_lanes[q]
        all_damage[offsets[q]:offsets[q + 1]] = leaf_blocks[q][0]
    return paths, offsets, all_lanes, all_damage, best, nodes, deepest


kernels.register(["_py_order", "_min_nan", "_body_of", "_no_nodes", "_take"], ["dfs_soft"])
