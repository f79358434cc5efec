"""Arc chains, vectorised over candidate port positions.

A chain is the needle body after reaching some targets: a list of arcs from the port to the
tip, each a piece of a circle of radius r with a bevel sign (+1 left / CCW, -1 right / CW).
Every array has one entry per candidate port x (the "lanes"); lanes where a branch is not
geometrically valid are dropped, so arrays shrink as the search goes deeper.

Geometry (tissue frame, mm; polar angles about a circle's centre in radians):
- First arc: the two circles of radius r through the port (x, 0) and the first target; the
  needle enters tangentially with the bevel that points it into the tissue (heading in (0, pi)).
- Next arc: after retracting to a turning point T on a body arc j whose bevel equals the
  current bevel, a 180 deg rotation flips the curving side, so the new circle is externally
  tangent to arc j's circle at T: its centre O' is 2r from O_j and r from the next target,
  and T = (O_j + O') / 2. T must lie on the body (the needle retracts only along itself).
- Every arc's sweep is measured modulo 2 pi in its own turning direction, so arcs longer
  than half a turn are allowed; an arc is rejected if it passes below y = 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

TWO_PI = 2.0 * math.pi
#: reasons a lane is dropped, used to explain infeasible problems
REASONS = {
    "first_far": "beyond 2r from every port in range",
    "first_side": "every circle through it and a port would leave the port pointing out of the tissue",
    "first_angle": "the insertion angle would be outside the allowed range",
    "first_depth": "the insertion depth would exceed the maximum",
    "far": "beyond 3r from the previous arc's centre (or closer than r to it)",
    "off_track": "the turning point would not lie on the needle's own track",
    "tissue": "the path would leave the tissue (y < 0)",
    "depth": "the insertion depth would exceed the maximum",
    "turn_depth": "the turning point would be shallower than the minimum turning depth",
}


@dataclass(frozen=True)
class Limits:
    """Constraints applied while building chains (mm / radians)."""

    angle_min_rad: float = 0.0
    angle_max_rad: float = math.pi
    max_depth_mm: float = math.inf
    min_turn_y_mm: float = -math.inf


@dataclass
class BodyArc:
    """One arc of the needle body, per lane: centre, start polar angle, swept angle (rad)."""

    cx: np.ndarray
    cy: np.ndarray
    phi0: np.ndarray
    sweep: np.ndarray
    sign: int

    def take(self, keep: np.ndarray) -> "BodyArc":
        return BodyArc(self.cx[keep], self.cy[keep], self.phi0[keep], self.sweep[keep], self.sign)


@dataclass
class Chain:
    """The needle body after reaching ``visited`` targets, for every surviving lane."""

    lane: np.ndarray  # index into the port grid
    x: np.ndarray  # port x (mm)
    heading0: np.ndarray  # insertion angle (rad)
    arcs: list[BodyArc]
    bevel: int  # current curving side (+1 left, -1 right)
    damage: np.ndarray  # total inserted length so far (mm)
    visited: tuple[int, ...]  # 0-based target indices in visiting order
    choices: tuple[tuple[int, int], ...] = field(default=())  # per step: (arc j, centre sign)

    @property
    def size(self) -> int:
        return int(self.lane.size)

    def take(self, keep: np.ndarray) -> "Chain":
        return replace(
            self,
            lane=self.lane[keep],
            x=self.x[keep],
            heading0=self.heading0[keep],
            arcs=[a.take(keep) for a in self.arcs],
            damage=self.damage[keep],
        )


@dataclass
class Rejections:
    """Counts of lanes dropped per (target, reason); used for error messages."""

    counts: dict[tuple[int, str], int] = field(default_factory=dict)

    def add(self, target: int, reason: str, n: int) -> None:
        if n:
            self.counts[(target, reason)] = self.counts.get((target, reason), 0) + int(n)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return np.mod(angle, TWO_PI)


def first_arcs(
    x: np.ndarray,
    lane: np.ndarray,
    target: tuple[float, float],
    target_index: int,
    radius_mm: float,
    limits: Limits,
    bevels: tuple[int, ...] = (1, -1),
    rejections: Rejections | None = None,
    centres: tuple[int, ...] = (1, -1),
) -> list[Chain]:
    """All chains of one arc from ports ``x`` to ``target`` (one per centre choice and bevel)."""
    r = radius_mm
    px, py = target
    dx = px - x
    dy = np.full_like(x, py)
    k = np.hypot(dx, dy)
    inside = (k <= 2.0 * r) & (k > 0)
    if rejections is not None:
        rejections.add(target_index, "first_far", int(np.count_nonzero(~inside)) * 2 * len(bevels))
    chains: list[Chain] = []
    if not np.any(inside):
        return chains
    x_i, lane_i, dx_i, dy_i, k_i = x[inside], lane[inside], dx[inside], dy[inside], k[inside]
    h = np.sqrt(np.maximum(r * r - 0.25 * k_i * k_i, 0.0))
    ux, uy = dx_i / k_i, dy_i / k_i
    mx, my = x_i + 0.5 * dx_i, 0.5 * dy_i
    for c in centres:
        ox = mx - c * h * uy
        oy = my + c * h * ux
        for s in bevels:
            # heading = s * rot90(P0 - O) / r ; it must point into the tissue (y component > 0)
            hx = -s * (0.0 - oy) / r
            hy = s * (x_i - ox) / r
            heading = np.arctan2(hy, hx)
            ok_side = hy > 0
            ok_angle = (heading >= limits.angle_min_rad) & (heading <= limits.angle_max_rad)
            phi0 = np.arctan2(0.0 - oy, x_i - ox)
            phi1 = np.arctan2(py - oy, px - ox)
            sweep = _wrap(s * (phi1 - phi0))
            length = r * sweep
            ok_depth = length <= limits.max_depth_mm
            keep = ok_side & ok_angle & ok_depth
            if rejections is not None:
                rejections.add(target_index, "first_side", int(np.count_nonzero(~ok_side)))
                rejections.add(target_index, "first_angle", int(np.count_nonzero(ok_side & ~ok_angle)))
                rejections.add(target_index, "first_depth",
                               int(np.count_nonzero(ok_side & ok_angle & ~ok_depth)))
            if not np.any(keep):
                continue
            arc = BodyArc(ox[keep], oy[keep], phi0[keep], sweep[keep], s)
            chains.append(
                Chain(
                    lane=lane_i[keep],
                    x=x_i[keep],
                    heading0=heading[keep],
                    arcs=[arc],
                    bevel=s,
                    damage=length[keep],
                    visited=(target_index,),
                    choices=((-1, c),),
                )
            )
    return chains


def next_arcs(
    chain: Chain,
    target: tuple[float, float],
    target_index: int,
    radius_mm: float,
    limits: Limits,
    rejections: Rejections | None = None,
    choice: tuple[int, int] | None = None,
    rotate: bool = True,
) -> list[Chain]:
    """All chains that extend ``chain`` to ``target`` by retract, rotate 180 and insert.

    ``choice`` = (body arc j, centre sign) restricts the extension to one branch. With
    ``rotate=False`` the extension retracts onto an arc cut with the other bevel and
    re-inserts without rotating (the new circle is again externally tangent there).
    """
    r = radius_mm
    px, py = target
    out: list[Chain] = []
    new_sign = -chain.bevel if rotate else chain.bevel
    for j, arc_j in enumerate(chain.arcs):
        if arc_j.sign != -new_sign or (choice is not None and choice[0] != j):
            continue
        vx, vy = px - arc_j.cx, py - arc_j.cy
        d = np.hypot(vx, vy)
        reach = (d >= r) & (d <= 3.0 * r)
        if rejections is not None:
            rejections.add(target_index, "far", int(np.count_nonzero(~reach)) * 2)
        if not np.any(reach):
            continue
        d_safe = np.where(reach, d, 2.0 * r)
        a = (d_safe * d_safe + 3.0 * r * r) / (2.0 * d_safe)
        h = np.sqrt(np.maximum(4.0 * r * r - a * a, 0.0))
        ux, uy = vx / d_safe, vy / d_safe
        # retraction back along the body: lengths of the arcs after j
        later = np.zeros_like(d)
        for arc_k in chain.arcs[j + 1 :]:
            later = later + arc_k.sweep
        for c in (1, -1) if choice is None else (choice[1],):
            ox = arc_j.cx + a * ux - c * h * uy
            oy = arc_j.cy + a * uy + c * h * ux
            tx, ty = 0.5 * (arc_j.cx + ox), 0.5 * (arc_j.cy + oy)
            phi_t = np.arctan2(oy - arc_j.cy, ox - arc_j.cx)
            pos = _wrap(arc_j.sign * (phi_t - arc_j.phi0))
            # a turning point a hair before the arc's start wraps to ~2 pi: treat as the start
            pos = np.where(pos > TWO_PI - 1e-12, 0.0, pos)
            on_track = pos <= arc_j.sweep + 1e-12
            pos = np.minimum(pos, arc_j.sweep)
            phi0_new = np.arctan2(ty - oy, tx - ox)
            phi_p = np.arctan2(py - oy, px - ox)
            sweep_new = _wrap(new_sign * (phi_p - phi0_new))
            sweep_new = np.where(sweep_new > TWO_PI - 1e-12, 0.0, sweep_new)
            # the new arc must not pass the circle's lowest point when that point is below y = 0
            to_bottom = _wrap(new_sign * (-0.5 * math.pi - phi0_new))
            in_tissue = (oy >= r) | (to_bottom >= sweep_new)
            depth = r * pos
            for arc_k in chain.arcs[:j]:
                depth = depth + r * arc_k.sweep
            depth = depth + r * sweep_new
            ok_depth = depth <= limits.max_depth_mm
            ok_turn = ty >= limits.min_turn_y_mm
            keep = reach & on_track & in_tissue & ok_depth & ok_turn
            if rejections is not None:
                base = reach
                rejections.add(target_index, "off_track", int(np.count_nonzero(base & ~on_track)))
                base = base & on_track
                rejections.add(target_index, "tissue", int(np.count_nonzero(base & ~in_tissue)))
                base = base & in_tissue
                rejections.add(target_index, "depth", int(np.count_nonzero(base & ~ok_depth)))
                base = base & ok_depth
                rejections.add(target_index, "turn_depth", int(np.count_nonzero(base & ~ok_turn)))
            if not np.any(keep):
                continue
            body = [a_.take(keep) for a_ in chain.arcs[:j]]
            body.append(BodyArc(arc_j.cx[keep], arc_j.cy[keep], arc_j.phi0[keep], pos[keep], arc_j.sign))
            body.append(BodyArc(ox[keep], oy[keep], phi0_new[keep], sweep_new[keep], new_sign))
            out.append(
                Chain(
                    lane=chain.lane[keep],
                    x=chain.x[keep],
                    heading0=chain.heading0[keep],
                    arcs=body,
                    bevel=new_sign,
                    damage=chain.damage[keep] + r * sweep_new[keep],
                    visited=chain.visited + (target_index,),
                    choices=chain.choices + ((j, c),),
                )
            )
    return out


def follow(
    x: np.ndarray,
    targets: np.ndarray,
    radius_mm: float,
    limits: Limits,
    visited: tuple[int, ...],
    first_bevel: int,
    choices: tuple[tuple[int, int], ...],
) -> list[Chain]:
    """Chains along one fixed branch (order, first bevel, choices), vectorised over ``x``.

    Returns the chain after each target (empty list where the branch dies entirely);
    lanes where the branch is invalid are missing from the chains.
    """
    lane = np.arange(x.size)
    first = first_arcs(
        x, lane, tuple(targets[visited[0]]), visited[0], radius_mm, limits,
        bevels=(first_bevel,), centres=(choices[0][1],),
    )
    if not first:
        return []
    chain = first[0]
    history = [chain]
    for t, choice in zip(visited[1:], choices[1:]):
        nxt = next_arcs(chain, tuple(targets[t]), t, radius_mm, limits, choice=choice)
        if not nxt:
            return []
        chain = nxt[0]
        history.append(chain)
    return history
