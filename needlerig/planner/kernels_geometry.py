"""The planner's geometry kernels (numba; see ``kernels``, whose machinery compiles them): the turn after
a retraction and a rotation (``turns``), a search node's extension and prune (``children``,
``search``), what is still to come (``children.to_go``, ``frontier``) and the first arcs
(``chains.first_arcs``), each the numbers of the numpy code it replaces (``test_planner_kernels``).
Lengths are ``kernels._hyp``; np.minimum / np.maximum propagate NaN, so do ``_nmin`` / ``_nmax``."""
from __future__ import annotations

import math

import numpy as np

from needlerig.planner import kernels
from needlerig.planner.kernels import (
    _hyp,
    _mod2pi,
    _near_arc,
    _nmax,
    _nmin,
    _plain,
    kernel,
    lower_bound_rows,
    soft_select,
)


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
                ends = _nmin(_hyp(qx[t] - sx, qy[t] - sy), _hyp(qx[t] - ex, qy[t] - ey))
                near[t] = _nmin(near[t], _near_arc(dx, dy, _hyp(dx, dy), ends, r, p0, sw, sg))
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


kernels.register(["_turn1", "_first_circle", "_first_bevel"],
                 ["turn_grid", "extend_soft", "extend_pack", "turn_flat", "to_go_rows", "prune_keep",
                  "first_arc_rows", "first_soft"])


# ---------------------------------------------------------------------------------------------------
# numpy-side wrappers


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
