"""The turn (pure geometry, numpy broadcasting): after retracting to a turning point T on body arc j
and rotating 180 deg, the new circle of radius r is externally tangent to arc j's circle at T,
its centre 2r from arc j's and r from the next target (``chains`` module doc). Written once, used
by ``chains.next_arcs``, ``children.next_arcs_all``, the search by depth (``frontier``) and the
direct branch evaluation (``domains``)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from needlerig.planner import kernels, kernels_geometry

TWO_PI = 2.0 * math.pi


@dataclass
class Turn:
    """A new arc after a retraction to a turning point on arc j and a rotation (see the module doc),
    every quantity broadcast over its inputs: the new circle's centre (ox, oy), the turning
    point's depth ``ty``, its signed position along arc j ``pos`` (clipped to the arc) and how far
    inside the arc it lies ``on_track``, the new arc's start angle and sweep, and ``in_tissue``
    (>= 0: it does not pass its circle's lowest point below y = 0)."""

    ox: np.ndarray
    oy: np.ndarray
    ty: np.ndarray
    pos: np.ndarray
    on_track: np.ndarray
    phi0_new: np.ndarray
    sweep_new: np.ndarray
    in_tissue: np.ndarray


def turn_reach(cx, cy, px, py, r: float) -> tuple[np.ndarray, ...]:
    """(near, far, a, h, ux, uy) for a target (px, py) seen from arc j's centre (cx, cy): the margins
    of its distance (>= r and <= 3r) and the triangle of the centres (the new centre lies a along
    the unit direction (ux, uy) to the target and h aside; beyond the distance limits the nearest
    circle, on the line of the centres)."""
    vx, vy = px - cx, py - cy
    d = kernels.hyp(vx, vy)
    d_safe = np.where(d > 0, d, 2.0 * r)
    a = (d_safe * d_safe + 3.0 * r * r) / (2.0 * d_safe)
    h = np.sqrt(np.maximum(4.0 * r * r - a * a, 0.0))
    return d - r, 3.0 * r - d, a, h, vx / d_safe, vy / d_safe


def turn(cx, cy, phi0, sweep, sign: int, reach: tuple[np.ndarray, ...], c, px, py, r: float,
         new_sign: int) -> Turn:
    """The new arc (:class:`Turn`) on the centre side ``c`` (+1 / -1, or an array of them) from arc j
    (centre, start angle, sweep, bevel ``sign``) to the target (px, py), ``reach`` from
    :func:`turn_reach`."""
    if kernels.ENABLED:  # the kernel's numbers (its atan2), as the other kernels find them
        v = kernels_geometry.turn_of(cx, cy, phi0, sweep, sign, c, px, py, r, new_sign)
        return Turn(v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9])
    _near, _far, a, h, ux, uy = reach
    ox = (cx + a * ux) - c * (h * uy)
    oy = (cy + a * uy) + c * (h * ux)
    phi_t = np.arctan2(oy - cy, ox - cx)
    pos = np.mod(sign * (phi_t - phi0), TWO_PI)
    # signed position along arc j: a turning point before the arc's start is negative
    pos = np.where(pos > 0.5 * (sweep + TWO_PI), pos - TWO_PI, pos)
    on_track = np.minimum(pos + 1e-12, sweep + 1e-12 - pos)
    pos = np.minimum(np.maximum(pos, 0.0), sweep)
    phi0_new = phi_t + math.pi
    sweep_new = np.mod(new_sign * (np.arctan2(py - oy, px - ox) - phi0_new), TWO_PI)
    sweep_new = np.where(sweep_new > TWO_PI - 1e-12, 0.0, sweep_new)
    # the new arc must not pass the circle's lowest point when that point is below y = 0
    to_bottom = np.mod(new_sign * (-0.5 * math.pi - phi0_new), TWO_PI)
    in_tissue = np.maximum(oy - r, to_bottom - sweep_new)
    return Turn(ox, oy, 0.5 * (cy + oy), pos, on_track, phi0_new, sweep_new, in_tissue)
