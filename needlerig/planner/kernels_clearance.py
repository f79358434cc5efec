"""The compiled kernel of ``obstacles.arc_clearance`` (numba; see ``kernels``, whose machinery compiles
it): every arc's distance to the nearest obstacle, arc by arc in one pass over the obstacles, with
the same bounds and the same exact measurements as the numpy code (a test holds them equal)."""
from __future__ import annotations

import math

import numpy as np

from needlerig.planner import kernels
from needlerig.planner.kernels import _near_arc, _nmax, _nmin, _on_arc, _plain


@_plain
def _point_arc(qx, qy, cx, cy, r, phi0, sweep, sign, sx, sy, ex, ey):
    """``obstacles.arc_point_distance`` with the arc's ends known."""
    dx, dy = qx - cx, qy - cy
    ends = _nmin(math.hypot(qx - sx, qy - sy), math.hypot(qx - ex, qy - ey))
    return _near_arc(dx, dy, math.hypot(dx, dy), ends, r, phi0, sweep, sign)


@_plain
def _point_segment(px, py, ax, ay, bx, by):
    """``obstacles.point_segment_distance``."""
    ux, uy = bx - ax, by - ay
    t = ((px - ax) * ux + (py - ay) * uy) / (ux * ux + uy * uy)
    if t != t:
        return math.nan
    t = min(max(t, 0.0), 1.0)
    return math.hypot(px - (ax + t * ux), py - (ay + t * uy))


@_plain
def _arc_segment(cx, cy, r, phi0, sweep, sign, ax, ay, bx, by, sx, sy, ex, ey):
    """``obstacles.arc_segment_distance`` with the arc's ends known."""
    d = _nmin(_point_segment(sx, sy, ax, ay, bx, by), _point_segment(ex, ey, ax, ay, bx, by))
    d = _nmin(d, _point_arc(ax, ay, cx, cy, r, phi0, sweep, sign, sx, sy, ex, ey))
    d = _nmin(d, _point_arc(bx, by, cx, cy, r, phi0, sweep, sign, sx, sy, ex, ey))
    ux, uy = bx - ax, by - ay
    ll = ux * ux + uy * uy
    length = math.sqrt(ll)
    nx, ny = -uy / length, ux / length
    t = ((cx - ax) * ux + (cy - ay) * uy) / ll
    fx, fy = ax + t * ux, ay + t * uy
    on_seg = t >= 0.0 and t <= 1.0
    for k in (1.0, -1.0):
        px, py = cx + k * r * nx, cy + k * r * ny
        if on_seg and _on_arc(math.atan2(k * ny, k * nx), phi0, sweep, sign):
            d = _nmin(d, math.hypot(px - fx, py - fy))
    wx, wy = ax - cx, ay - cy
    bq = 2.0 * (wx * ux + wy * uy)
    cq = wx * wx + wy * wy - r * r
    disc = bq * bq - 4.0 * ll * cq
    root = math.sqrt(_nmax(disc, 0.0))
    for k in (1.0, -1.0):
        u = (-bq + k * root) / (2.0 * ll)
        ix, iy = ax + u * ux - cx, ay + u * uy - cy
        if disc >= 0 and u >= 0.0 and u <= 1.0 and _on_arc(math.atan2(iy, ix), phi0, sweep, sign):
            d = 0.0
    return d


@_plain
def clearance_rows(cx, cy, r, phi0, sweep, sign, within, kind, bound, circ, e_start, e_count, edges):
    """``obstacles.arc_clearance`` for arcs given as flat arrays: (distance, obstacle index) per arc.
    Obstacles: ``kind`` 0 circle (``circ``: x, y, radius) / 1 polygon (edges ``e_start`` .. + ``e_count``
    of ``edges``: ax, ay, bx, by), ``bound`` their bounding circles."""
    n = cx.shape[0]
    m = kind.shape[0]
    best = np.empty(n)
    which = np.empty(n, np.int64)
    dist = np.empty(m)
    lower = np.empty(m)
    for i in range(n):
        c_x, c_y, r_, p0, sw, sg = cx[i], cy[i], r[i], phi0[i], sweep[i], sign[i]
        sx, sy = c_x + r_ * math.cos(p0), c_y + r_ * math.sin(p0)
        phi1 = p0 + sg * sw
        ex, ey = c_x + r_ * math.cos(phi1), c_y + r_ * math.sin(phi1)
        half = 0.5 * math.hypot(ex - sx, ey - sy) if sw <= math.pi else math.inf
        any_circle = False
        for k in range(m):
            qx, qy, rad = bound[k, 0], bound[k, 1], bound[k, 2]
            lower[k] = _nmax(abs(math.hypot(c_x - qx, c_y - qy) - r_),
                             math.hypot(0.5 * (sx + ex) - qx, 0.5 * (sy + ey) - qy) - half) - rad
            dist[k] = _nmax(lower[k], 0.0)
            if kind[k] == 0 and lower[k] < within:
                any_circle = True
        for k in range(m):
            if kind[k] == 0:
                if any_circle:  # every circle measured once one is near (as the numpy code does)
                    d_k = _point_arc(circ[k, 0], circ[k, 1], c_x, c_y, r_, p0, sw, sg, sx, sy, ex, ey)
                    dist[k] = _nmax(d_k - circ[k, 2], 0.0)
                continue
            if not (lower[k] < within):
                continue
            qx, qy, rad = bound[k, 0], bound[k, 1], bound[k, 2]
            bnd = _nmax(_point_arc(qx, qy, c_x, c_y, r_, p0, sw, sg, sx, sy, ex, ey) - rad, 0.0)
            dist[k] = _nmax(dist[k], bnd)
            if not (bnd < within):
                continue
            per = math.inf
            crossings = 0
            for e in range(e_start[k], e_start[k] + e_count[k]):
                ax, ay, bx, by = edges[e, 0], edges[e, 1], edges[e, 2], edges[e, 3]
                far = _nmax(math.hypot(ax - c_x, ay - c_y), math.hypot(bx - c_x, by - c_y))
                pe = _nmax(_point_segment(c_x, c_y, ax, ay, bx, by) - r_, r_ - far)
                if pe < within:
                    pe = _arc_segment(c_x, c_y, r_, p0, sw, sg, ax, ay, bx, by, sx, sy, ex, ey)
                per = _nmin(per, pe)
                if (ay > sy) != (by > sy):
                    if sx < ax + (sy - ay) * (bx - ax) / (by - ay):  # by != ay: the edge straddles
                        crossings += 1
            dist[k] = 0.0 if crossings % 2 == 1 else per
        w = 0
        for k in range(m):
            if dist[k] != dist[k]:
                w = k  # np.argmin: the first NaN
                break
            if dist[k] < dist[w]:
                w = k
        best[i] = dist[w]
        which[i] = w
    return best, which


kernels.register(["_point_arc", "_point_segment", "_arc_segment"], ["clearance_rows"])


def arc_clearance_of(scene: tuple[np.ndarray, ...], cx, cy, r, phi0, sweep, sign,
                     within: float) -> tuple[np.ndarray, np.ndarray]:
    """``obstacles.arc_clearance`` by the kernel; ``scene``: the obstacles as its arrays (kind, bound,
    circ, e_start, e_count, edges; ``obstacles._kernel_scene``)."""
    values = [np.asarray(v, dtype=np.float64) for v in (cx, cy, r, phi0, sweep, sign)]
    shape = np.broadcast_shapes(*(v.shape for v in values))
    flat = [np.ascontiguousarray(v).reshape(-1) if v.shape == shape
            else np.array(np.broadcast_to(v, shape)).reshape(-1) for v in values]
    d, which = kernels.kernel("clearance_rows")(*flat, float(within), *scene)
    return d.reshape(shape), which.reshape(shape)
