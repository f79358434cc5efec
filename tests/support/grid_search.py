"""An independent exhaustive grid search (the paper's method) for tests and benchmarks.

For each port x on a grid, every order, every initial circle and every next-arc centre
(2r from the previous centre, r from the next target) with the turning point on the current
arc is evaluated with plain complex arithmetic. It covers a subset of the planner's branches
(turning points only on the most recent arc), so the planner can never be worse than it.
``grid_search_obstacles`` is the same search vectorised over the port grid (numpy) and with
obstacles checked by sampling each arc with plain point distances; it imports nothing of
``needlerig.planner``.
"""
from __future__ import annotations

import cmath
import itertools
import math

import numpy as np

TWO_PI = 2 * math.pi


def _sweep(c: complex, a: complex, b: complex, sign: int) -> float:
    return (sign * (cmath.phase(b - c) - cmath.phase(a - c))) % TWO_PI


def _circle_pairs(p: complex, q: complex, rp: float, rq: float):
    d = abs(q - p)
    if d == 0 or d > rp + rq or d < abs(rp - rq):
        return []
    a = (rp * rp - rq * rq + d * d) / (2 * d)
    h2 = rp * rp - a * a
    h = math.sqrt(max(h2, 0.0))
    u = (q - p) / d
    base = p + a * u
    return [base + s * h * 1j * u for s in (1, -1)]


def damage_at(x: float, targets: list[complex], order, r: float, bevels=(1, -1)) -> float:
    """Minimum damage over the paper's branches for port x and a fixed order (inf if none)."""
    p0 = complex(x, 0.0)
    best = math.inf
    first = targets[order[0]]
    for o1 in _circle_pairs(p0, first, r, r):
        for s in bevels:
            heading = s * 1j * (p0 - o1) / r
            if heading.imag <= 0:
                continue
            l1 = r * _sweep(o1, p0, first, s)
            stack = [(o1, p0, first, s, l1)]  # (centre, arc start, tip, sign, damage)
            for t in order[1:]:
                nxt = []
                for o, start, tip, sign, dmg in stack:
                    for o2 in _circle_pairs(o, targets[t], 2 * r, r):
                        tp = 0.5 * (o + o2)
                        if _sweep(o, start, tp, sign) > _sweep(o, start, tip, sign) + 1e-12:
                            continue  # turning point not on the current arc
                        new_sign = -sign
                        sw = _sweep(o2, tp, targets[t], new_sign)
                        # reject arcs that pass below y = 0
                        if o2.imag < r:
                            bottom = o2 - 1j * r
                            if _sweep(o2, tp, bottom, new_sign) < sw:
                                continue
                        nxt.append((o2, tp, targets[t], new_sign, dmg + r * sw))
                stack = nxt
            for *_, dmg in stack:
                best = min(best, dmg)
    return best


def grid_search(targets_mm, r: float, lo: float, hi: float, step_mm: float, orders=None, bevels=(1, -1)):
    """(best damage, best x, best order) over the grid."""
    targets = [complex(a, b) for a, b in targets_mm]
    if orders is None:
        orders = list(itertools.permutations(range(len(targets))))
    n = int(round((hi - lo) / step_mm)) + 1
    best = (math.inf, None, None)
    for i in range(n):
        x = lo + i * step_mm
        for order in orders:
            d = damage_at(x, targets, order, r, bevels)
            if d < best[0]:
                best = (d, x, order)
    return best


# ------------------------------------------------------------------ vectorised, with obstacles
def _obstacle(ob):
    """Plain data of an obstacle (needlerig object's fields, or its file form): see needle_model."""
    from tests.support.needle_model import obstacle_data

    return obstacle_data(ob)


COARSE_MM = 4.0


def _wrap_np(a):
    return np.mod(a, TWO_PI)


def _pairs_np(p, q, rp: float, rq: float):
    """Both centres at distance rp from p and rq from q (complex arrays), and where they exist."""
    d = np.abs(q - p)
    ok = (d > 0) & (d <= rp + rq) & (d >= abs(rp - rq))
    d_s = np.where(ok, d, 1.0)
    a = (rp * rp - rq * rq + d_s * d_s) / (2 * d_s)
    h = np.sqrt(np.maximum(rp * rp - a * a, 0.0))
    u = (q - p) / d_s
    base = p + a * u
    return [(base + s * h * 1j * u, ok) for s in (1, -1)]


def _point_distances(pts, ob, q, rad):
    """Distance from points (complex array) to an obstacle, 0 inside (plain formulas)."""
    if ob[0] == "circle":
        return np.abs(pts - q) - rad
    vs = ob[1]
    dist = np.full(pts.shape, np.inf)
    inside = np.zeros(pts.shape, bool)
    for a, b in zip(vs, vs[1:] + vs[:1]):
        ab = b - a
        tt = np.clip(((pts - a) * np.conj(ab)).real / abs(ab) ** 2, 0.0, 1.0)
        dist = np.minimum(dist, np.abs(pts - (a + tt * ab)))
        if a.imag != b.imag:
            cross = (a.imag > pts.imag) != (b.imag > pts.imag)
            xs = a.real + (pts.imag - a.imag) * (b.real - a.real) / (b.imag - a.imag)
            inside ^= cross & (pts.real < xs)
    return np.where(inside, 0.0, dist)


def _arc_sampled_clear(o, start, sweep, sign, r: float, obstacles, clearance_mm: float,
                       sample_mm: float, margin: float) -> np.ndarray:
    """Whether every arc (centre o, from ``start`` sweeping ``sweep`` in ``sign``) keeps
    clearance_mm + margin from the obstacles at points every <= sample_mm along it (sampled).

    Coarse samples (COARSE_MM apart) first: a coarse interval whose two ends keep need + COARSE_MM / 2
    keeps need everywhere (each of its points is within COARSE_MM / 2 of an end), so only the run of
    coarse intervals that fail this is sampled finely."""
    ok = np.ones(o.shape, bool)
    if not obstacles or o.size == 0:
        return ok
    need = clearance_mm + margin
    coarse = max(COARSE_MM, sample_mm)
    for ob in obstacles:
        if ob[0] == "circle":
            q, rad = ob[1], ob[2]
        else:
            vs = np.array(ob[1])
            q = complex(0.5 * (vs.real.min() + vs.real.max()), 0.5 * (vs.imag.min() + vs.imag.max()))
            rad = float(np.abs(vs - q).max())
        # the whole circle keeps away: nothing to sample
        near = np.abs(np.abs(q - o) - r) - rad < need + sample_mm
        idx = np.flatnonzero(near & ok)
        for chunk in np.array_split(idx, max(1, idx.size // 2000)):
            if chunk.size == 0:
                continue
            kc = int(np.ceil(float((sweep[chunk] * r).max()) / coarse)) + 1
            u = np.linspace(0.0, 1.0, max(kc, 2))
            t = sweep[chunk, None] * u[None, :]
            pts = o[chunk, None] + (start[chunk, None] - o[chunk, None]) * np.exp(1j * sign * t)
            d = _point_distances(pts, ob, q, rad)
            flag = d < need + 0.5 * coarse
            any_flag = flag.any(axis=1)
            sub = np.flatnonzero(any_flag)
            if sub.size == 0:
                continue
            lo_i = np.maximum(np.argmax(flag[sub], axis=1) - 1, 0)
            hi_i = np.minimum(u.size - 1 - np.argmax(flag[sub, ::-1], axis=1) + 1, u.size - 1)
            lanes = chunk[sub]
            t0, t1 = sweep[lanes] * u[lo_i], sweep[lanes] * u[hi_i]
            kf = int(np.ceil(float(((t1 - t0) * r).max()) / sample_mm)) + 1
            tf = t0[:, None] + (t1 - t0)[:, None] * np.linspace(0.0, 1.0, max(kf, 2))[None, :]
            pts = o[lanes, None] + (start[lanes, None] - o[lanes, None]) * np.exp(1j * sign * tf)
            df = _point_distances(pts, ob, q, rad).min(axis=1)
            ok[lanes] &= (df >= need) & (df > 0)
    return ok


def grid_search_obstacles(targets_mm, r: float, lo: float, hi: float, step_mm: float, *, obstacles=(),
                          clearance_mm: float = 0.0, orders=None, bevels=(1, -1), sample_mm: float = 0.1,
                          conservative: bool = True):
    """The paper's exhaustive search vectorised over the port grid, with obstacles: every order,
    both first circles, every next centre (turning points on the most recent arc only), each arc
    sampled every <= ``sample_mm`` against the obstacles with plain point distances. With
    ``conservative`` an arc must keep clearance + sample_mm / 2 at the samples, so everything it
    accepts truly keeps the clearance (a point between samples is within sample_mm / 2 of one).
    Returns (best damage, best x, best order (0-based), best first bevel); damage inf if none."""
    obs = [_obstacle(o) for o in obstacles]
    margin = 0.5 * sample_mm if conservative else -0.5 * sample_mm
    targets = [complex(a, b) for a, b in targets_mm]
    if orders is None:
        orders = list(itertools.permutations(range(len(targets))))
    x = lo + step_mm * np.arange(int(round((hi - lo) / step_mm)) + 1)
    p0 = x + 0j
    best = (math.inf, None, None, None)
    for order in orders:
        first = targets[order[0]]
        for o1, exists in _pairs_np(p0, np.full_like(p0, first), r, r):
            for s in bevels:
                heading = s * 1j * (p0 - o1) / r
                keep = exists & (heading.imag > 0)
                sw = _wrap_np(s * (np.angle(first - o1) - np.angle(p0 - o1)))
                idx = np.flatnonzero(keep)
                keep[idx] = _arc_sampled_clear(o1[idx], p0[idx], sw[idx], s, r, obs, clearance_mm, sample_mm,
                                               margin)
                lanes = np.flatnonzero(keep)
                # state per lane: centre, arc start, tip, damage; sign is per branch
                stack = [(lanes, o1[lanes], p0[lanes], np.full(lanes.size, first), s, r * sw[lanes])]
                for t in order[1:]:
                    nxt = []
                    P = targets[t]
                    for ln, o, start, tip, sign, dmg in stack:
                        for o2, ok in _pairs_np(o, np.full_like(o, P), 2 * r, r):
                            tp = 0.5 * (o + o2)
                            on = (_wrap_np(sign * (np.angle(tp - o) - np.angle(start - o)))
                                  <= _wrap_np(sign * (np.angle(tip - o) - np.angle(start - o))) + 1e-12)
                            ns = -sign
                            sw2 = _wrap_np(ns * (np.angle(P - o2) - np.angle(tp - o2)))
                            to_bottom = _wrap_np(ns * (np.angle(-1j + 0 * o2) - np.angle(tp - o2)))
                            tissue = (o2.imag >= r) | (to_bottom >= sw2)
                            k = ok & on & tissue
                            idx = np.flatnonzero(k)
                            k[idx] = _arc_sampled_clear(o2[idx], tp[idx], sw2[idx], ns, r, obs, clearance_mm,
                                                        sample_mm, margin)
                            if np.any(k):
                                nxt.append((ln[k], o2[k], tp[k], np.full(int(k.sum()), P), ns,
                                            dmg[k] + r * sw2[k]))
                    stack = nxt
                for ln, *_rest, dmg in stack:
                    if dmg.size:
                        i = int(np.argmin(dmg))
                        if dmg[i] < best[0]:
                            best = (float(dmg[i]), float(x[ln[i]]), tuple(order), s)
    return best
