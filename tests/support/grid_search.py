"""An independent exhaustive grid search (the paper's method) for tests and benchmarks.

For each port x on a grid, every order, every initial circle and every next-arc centre
(2r from the previous centre, r from the next target) with the turning point on the current
arc is evaluated with plain complex arithmetic. It covers a subset of the planner's branches
(turning points only on the most recent arc), so the planner can never be worse than it.
"""
from __future__ import annotations

import cmath
import itertools
import math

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
