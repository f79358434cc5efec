"""Arc chains, vectorised over candidate port positions.

A chain is the needle body after reaching some targets: a list of arcs from the port to the
tip, each a piece of a circle of radius r with a bevel sign (+1 left / CCW, -1 right / CW).
Every array has one entry per candidate port x (the "lanes"); lanes where a branch is not
valid are dropped (STRICT), so arrays shrink as the search goes deeper.

Every condition on a branch is a signed margin (>= 0: met), continuous in the port x: the target
within 2r of the port (first arc) or between r and 3r of arc j's centre, the heading into the
tissue and within the angle range, the turning point on arc j (its signed angular position between
0 and the arc's sweep), the new arc in the tissue, within the maximum depth, the turning point below
the minimum turning depth, and (``track_margins``) the clearance and the radius band. Where an arc
stops existing its geometry is continued (the nearest circle), so the margins stay defined; chains
keep them (``Chain.margins``) for ``domains`` to find each branch's exact domain. ``select``: STRICT
keeps the lanes that meet every margin, SOFT also those where all may be met within a grid step
(``steps``), ALL every lane.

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

from needlerig.planner import kernels, kernels_geometry
from needlerig.planner.obstacles import arc_clearance, arc_min_y
from needlerig.planner.turns import turn, turn_reach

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
#: reasons with an obstacle index: "obstacle:i" (nominal track) and "band:i" (at some radius in the
#: tolerance band); "band_tissue": the track would leave the tissue at some radius in the band
BAND_TISSUE = "band_tissue"
#: a track point may lie this far above y = 0 at a radius in the band (the port itself is at y = 0)
TISSUE_EPS_MM = 1e-9
#: radius-band samples (u in [-1, 1], radius r (1 + tol u)), then zoom rounds around the worst one
BAND_SAMPLES = 9
BAND_ZOOM_ROUNDS = 3
#: a track must stay at least this far from an obstacle even at clearance 0 (it must not touch)
CLEAR_EPS_MM = 1e-12
#: how lanes that fail a condition are treated (see ``select``)
STRICT, SOFT, ALL = "strict", "soft", "all"


@dataclass(frozen=True)
class Limits:
    """Constraints applied while building chains (mm / radians)."""

    angle_min_rad: float = 0.0
    angle_max_rad: float = math.pi
    max_depth_mm: float = math.inf
    min_turn_y_mm: float = -math.inf
    obstacles: tuple = ()  # needlerig.planner.obstacles.Circle / Polygon, tissue frame
    clearance_mm: float = 0.0
    radius_tolerance: float = 0.0  # fraction: the track must stay safe for r (1 +- tol)
    band_samples: int = BAND_SAMPLES

    @property
    def checks_track(self) -> bool:
        return bool(self.obstacles) or self.radius_tolerance > 0


@dataclass
class BodyArc:
    """One arc of the needle body, per lane: centre, start polar angle, swept angle (rad)."""

    cx: np.ndarray
    cy: np.ndarray
    phi0: np.ndarray
    sweep: np.ndarray
    sign: int

    def take(self, keep: np.ndarray | slice) -> "BodyArc":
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
    #: leading body arcs whose geometry is measured (re-planning): a wrong radius does not move them
    fixed: int = 0
    #: the signed margins of every condition met so far, one array per condition (>= 0: met); kept in
    #: the SOFT and ALL modes, where lanes that fail a condition may stay (see ``select``)
    margins: list[np.ndarray] = field(default_factory=list)
    #: the newest arc's track margins (``track_margins``) when computed ahead (``nominal_track``), or None
    track: list[np.ndarray] | None = None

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
            margins=[m[keep] for m in self.margins],
            track=None if self.track is None else [t[keep] for t in self.track],
        )


@dataclass
class Rejections:
    """Counts of lanes dropped per (target, reason); used for error messages."""

    counts: dict[tuple[int, str], int] = field(default_factory=dict)

    def add(self, target: int, reason: str, n: int) -> None:
        if n:
            self.counts[(target, reason)] = self.counts.get((target, reason), 0) + int(n)


def band_last_arc(arcs: list[BodyArc], fixed: int, x: np.ndarray, heading0: np.ndarray, radius_mm: float,
                  radius2_mm) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The body's last arc when the steps are run by a needle of radius ``radius2_mm`` (per lane):
    same port, insertion angle, lengths and bevels; the first ``fixed`` arcs (measured) stay as
    they are. Returns its centre, start polar angle and sweep (cx, cy, phi0, sweep)."""
    r = radius_mm
    if fixed == 0:
        px, py, h = np.asarray(x, float), np.zeros(np.shape(x)), np.asarray(heading0, float)
    else:
        a = arcs[fixed - 1]
        phi = a.phi0 + a.sign * a.sweep
        px, py, h = a.cx + r * np.cos(phi), a.cy + r * np.sin(phi), phi + a.sign * 0.5 * math.pi
    for a in arcs[fixed:-1]:
        k = a.sign / radius2_mm
        h2 = h + k * (r * a.sweep)
        px = px + (np.sin(h2) - np.sin(h)) / k
        py = py - (np.cos(h2) - np.cos(h)) / k
        h = h2
    last = arcs[-1]
    cx = px - last.sign * radius2_mm * np.sin(h)
    cy = py + last.sign * radius2_mm * np.cos(h)
    return cx, cy, np.arctan2(py - cy, px - cx), r * last.sweep / radius2_mm


def _band_worst(arcs, fixed, x, heading0, r, limits: Limits, u):
    """(g, min distance, cause) of the last arc at radius r (1 + tol u): g = min(distance to the
    nearest obstacle - clearance, lowest y); cause = obstacle index, or -1 for the tissue surface."""
    r2 = r * (1.0 + limits.radius_tolerance * u)
    cx, cy, phi0, sweep = band_last_arc(arcs, fixed, x, heading0, r, r2)
    sign = arcs[-1].sign
    d, which = arc_clearance(limits.obstacles, cx, cy, r2, phi0, sweep, sign, 2.0 * limits.clearance_mm + 1.0)
    low = arc_min_y(cx, cy, r2, phi0, sweep, sign) + TISSUE_EPS_MM
    g = np.minimum(d - limits.clearance_mm, low)
    return g, d, np.where(d - limits.clearance_mm < low, which, -1)


def track_margins(arcs: list[BodyArc], fixed: int, x: np.ndarray, heading0: np.ndarray, radius_mm: float,
                  limits: Limits, target_index: int, rejections: Rejections | None) -> list[np.ndarray]:
    """The signed margins (>= 0: kept) of the newest arc (``arcs[-1]``, just inserted): its distance to
    the nearest obstacle less the clearance (with no obstacles: none), and with a radius tolerance the
    worst of that and of the lowest track point over the band (see ``track_keep``). Lanes whose
    nominal margin fails carry it as their band margin too (the band's worst is never better)."""
    last = arcs[-1]
    r = radius_mm
    cols: list[np.ndarray] = []
    d = np.full(np.shape(x), np.inf)
    nominal = d
    if limits.obstacles:
        d, which = arc_clearance(limits.obstacles, last.cx, last.cy, r, last.phi0, last.sweep, last.sign,
                                 2.0 * limits.clearance_mm + 1.0)
        nominal = d - max(limits.clearance_mm, CLEAR_EPS_MM)
        bad = nominal < 0
        if rejections is not None:
            for i in np.unique(which[bad]):
                rejections.add(target_index, f"obstacle:{int(i)}", int(np.count_nonzero(bad & (which == i))))
        cols.append(nominal)
    tol = limits.radius_tolerance
    if tol > 0:
        keep = nominal >= 0
        band = np.where(keep, np.inf, nominal)
        # a track point at arc length S from the port (or from the measured body) moves at most
        # S^2 / 2 |d(1/r)| over the band: lanes whose nominal margins exceed that are certified
        depth = r * sum(a.sweep for a in arcs)
        moved = 0.5 * depth * depth * tol / (r * (1.0 - tol))
        certain = d - limits.clearance_mm - moved
        if fixed == 0 and len(arcs) == 1:
            # the first arc leaves the surface at angle a and re-crosses it after turning 2 a: it stays
            # in the tissue for every radius iff it does at the smallest (exact, monotonic)
            heading = np.asarray(heading0, float)
            surface = 2.0 * (math.pi - heading) if last.sign > 0 else 2.0 * heading
            tissue = surface + 1e-12 - r * last.sweep / (r * (1.0 - tol))
            out = keep & (tissue < 0)
            if rejections is not None:
                rejections.add(target_index, BAND_TISSUE, int(np.count_nonzero(out)))
            band = np.minimum(band, tissue)
            keep &= ~out
        else:
            low = arc_min_y(last.cx, last.cy, r, last.phi0, last.sweep, last.sign)
            certain = np.minimum(certain, low - moved)
        band = np.where(keep & (certain >= 0), np.minimum(band, certain), band)
        idx = np.flatnonzero(keep & ~(certain >= 0))
        if idx.size:
            band[idx] = _band_sampled([a.take(idx) for a in arcs], fixed, x[idx], heading0[idx], r, limits,
                                      target_index, rejections)
        cols.append(band)
    return cols


def track_keep(arcs: list[BodyArc], fixed: int, x: np.ndarray, heading0: np.ndarray, radius_mm: float,
               limits: Limits, target_index: int, rejections: Rejections | None) -> np.ndarray:
    """Which lanes' newest arc (``arcs[-1]``, just inserted) keeps the clearance from every obstacle,
    and, with a radius tolerance, keeps it and stays in the tissue for every radius in the band.

    Earlier arcs were checked when they were inserted, and retractions run back along them, so
    checking each new arc once covers the whole track. Nominal distances are exact (closed form).
    The band: the clearance is not monotonic in the radius (an obstacle can sit where only
    mid-band tracks pass), so it is checked densely, then refined: BAND_SAMPLES radii across the band
    (ends and nominal included), then BAND_ZOOM_ROUNDS rounds of BAND_SAMPLES points around the
    worst one (the bracket shrinks by (BAND_SAMPLES - 1) / 2 per round), each point exact. A track
    point moves at most S^2 / (2 r'^2) mm per mm of radius (S its depth along the body: the heading
    error after arc length s is at most s |d(1/r)|), which bounds what lies between samples; the
    plan's reported worst clearance is re-checked more densely (``clearance.band_clearance``).
    """
    keep = np.ones(np.shape(x), bool)
    for m in track_margins(arcs, fixed, x, heading0, radius_mm, limits, target_index, rejections):
        keep &= m >= 0
    return keep


def _band_sampled(sub, fixed, xs, hs, radius_mm, limits, target_index, rejections) -> np.ndarray:
    """The band checked densely (BAND_SAMPLES radii) and refined (zoom rounds) per lane: the margin
    (>= 0: clear and in the tissue at every radius sampled)."""
    m = max(int(limits.band_samples), 3)
    us = np.linspace(-1.0, 1.0, m)
    cols = [_band_worst(sub, fixed, xs, hs, radius_mm, limits, u) for u in us]
    g = np.array([c[0] for c in cols])
    dmin = np.min([c[1] for c in cols], axis=0)
    k = np.argmin(g, axis=0)
    lanes = np.arange(xs.size)
    worst, cause = g[k, lanes], np.array([c[2] for c in cols])[k, lanes]
    lo, hi = us[np.maximum(k - 1, 0)], us[np.minimum(k + 1, m - 1)]
    for _ in range(BAND_ZOOM_ROUNDS):
        grid = lo[None, :] + (hi - lo)[None, :] * np.linspace(0.0, 1.0, m)[:, None]
        cols = [_band_worst(sub, fixed, xs, hs, radius_mm, limits, grid[i]) for i in range(m)]
        g = np.array([c[0] for c in cols])
        dmin = np.minimum(dmin, np.min([c[1] for c in cols], axis=0))
        k = np.argmin(g, axis=0)
        better = g[k, lanes] < worst
        worst = np.where(better, g[k, lanes], worst)
        cause = np.where(better, np.array([c[2] for c in cols])[k, lanes], cause)
        lo, hi = grid[np.maximum(k - 1, 0), lanes], grid[np.minimum(k + 1, m - 1), lanes]
    margin = np.minimum(worst, dmin - CLEAR_EPS_MM)
    bad = margin < 0
    if rejections is not None:
        for i in np.unique(cause[bad]):
            reason = BAND_TISSUE if i < 0 else f"band:{int(i)}"
            rejections.add(target_index, reason, int(np.count_nonzero(bad & (cause == i))))
    return margin


#: how far (in grid steps) the roots estimated by linear interpolation may be off when deciding
#: whether the conditions failing at the two ends of a grid step may all hold somewhere between
CELL_SLACK = 0.25
#: how far below 0 (in units of its second difference) a margin's parabola peak may lie and the margin
#: still be taken for one that may rise above 0 between grid points
PEAK_SLACK = 0.25
#: see ``_near``: how much more than its last change a margin may fail by next to an arc's edge
EDGE_FACTOR = 4.0


def peaks(m: np.ndarray, adj: np.ndarray, neg: np.ndarray | None = None) -> np.ndarray | None:
    """Per row of ``m`` (margins on lanes, ``adj``: whether neighbouring lanes are neighbouring grid
    points) and per middle lane j of three neighbours: whether the margin may rise to >= 0 near j
    though it fails at j: the parabola through j - 1, j, j + 1 peaks within one step of j, no lower
    than PEAK_SLACK times its second difference below 0, and the margin is smooth there (its third
    difference, where a fourth neighbour exists, at most half the second: a jump, an angle wrapping
    round, is no peak). None with fewer than three lanes. ``neg``: ``m < 0`` when already known."""
    n = m.shape[-1]
    if n < 3:
        return None
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        both = adj[:-1] & adj[1:]
        m0, m1, m2 = m[..., :-2], m[..., 1:-1], m[..., 2:]
        if neg is None:
            neg = m < 0
        fails = both & neg[..., 1:-1]
        if not (fails & (neg[..., :-2] | neg[..., 2:])).any():
            return np.zeros(m1.shape, bool)  # no lane fails with a neighbour that fails too
        s2 = m0 - 2.0 * m1 + m2
        slope = 0.5 * (m2 - m0)
        concave = s2 < 0
        tv = -slope / np.where(concave, s2, -1.0)  # the vertex, in grid steps from the middle lane
        peak = np.where(concave & (np.abs(tv) <= 1.0), m1 + 0.5 * slope * tv, np.maximum(m0, m2))
        near = fails & (peak + PEAK_SLACK * np.abs(s2) + 1e-12 * np.abs(m1) >= 0)
        if n >= 4 and near.any():
            d3 = np.abs(np.diff(m, 3, axis=-1))  # d3[:, i] spans lanes i .. i + 3
            ok3 = adj[:-2] & adj[1:-1] & adj[2:]
            d3 = np.where(ok3, d3, np.inf)
            # middle lane j (index j - 1 in ``near``): spans j - 2 .. j + 1 (d3[j - 2]) or j - 1 .. j + 2
            left = np.full(near.shape, np.inf)
            right = np.full(near.shape, np.inf)
            left[..., 1:] = d3
            right[..., :-1] = d3
            best = np.minimum(left, right)
            near &= ~np.isfinite(best) | (best <= 0.5 * np.abs(s2))
    return near


def _near(lane: np.ndarray, m: np.ndarray, exist: np.ndarray | None = None,
          ok: np.ndarray | None = None) -> np.ndarray:
    """The lanes to keep: feasible, or bordering a grid step that may be (``steps``); ``ok``: ``m >= 0``
    when already known."""
    if ok is None:
        ok = m >= 0
    keep = np.logical_and.reduce(ok, axis=0)
    if lane.size < 2:
        return keep
    step = steps(lane, m, exist, ok)
    keep[..., :-1] |= step
    keep[..., 1:] |= step
    return keep


def steps(lane: np.ndarray, m: np.ndarray, exist: np.ndarray | None = None,
          ok: np.ndarray | None = None) -> np.ndarray:
    """Per grid step between neighbouring lanes (shape (..., lanes - 1)): whether every condition
    margin (rows of ``m``) may be met somewhere in it. Each condition holds on a part of the step:
    the whole step, one side of the root (linear interpolation, up to CELL_SLACK steps), or, where it
    fails at both ends, the whole step if the parabola through its neighbours rises to within its
    own curvature of 0 there (a narrow window), else none; the step may be feasible if those parts
    overlap.

    ``exist``: the margin of the arc's existence. In a step where the arc stops existing the other
    margins at the far end describe continued geometry only, and near the edge they change like a
    square root: each may hold there unless it fails at the near end by more than EDGE_FACTOR times
    its change from the lane before (an angle that went round the circle does not come back).
    ``ok``: ``m >= 0`` when already known."""
    adj = lane[1:] == lane[:-1] + 1
    a, b = m[..., :-1], m[..., 1:]
    if ok is None:
        ok = m >= 0
    oa, ob = ok[..., :-1], ok[..., 1:]
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        t = a / (a - b)  # the linear root in the step, from its left end
        lo = np.where(oa, 0.0, np.where(ob, t, 1.0))
        hi = np.where(ob, 1.0, np.where(oa, t, 0.0))
        neg = m < 0
        near = peaks(m, adj, neg)
        if near is not None:
            # a possible window around lane j: both steps beside it
            unknown = np.zeros(a.shape, bool)
            unknown[..., :-1] = near
            unknown[..., 1:] |= near
            unknown &= neg[..., :-1] & neg[..., 1:]
            np.putmask(lo, unknown, 0.0)
            np.putmask(hi, unknown, 1.0)
        if exist is not None:
            ea, eb = exist[..., :-1] >= 0, exist[..., 1:] >= 0
            edge = adj & (ea != eb)
            if edge.any():
                near_end = np.where(ea, a, b)
                before = np.full(a.shape, np.nan)
                before[..., 1:] = np.where(adj[:-1], m[..., :-2], np.nan)  # the lane before a step's left end
                after = np.full(a.shape, np.nan)
                after[..., :-1] = np.where(adj[1:], m[..., 2:], np.nan)  # the lane after its right end
                prev = np.where(ea, before, after)
                may = ((near_end >= 0) | np.isnan(prev)
                       | (np.abs(near_end) <= EDGE_FACTOR * np.abs(near_end - prev)))
                lo = np.where(edge, np.where(may, 0.0, 1.0), lo)
                hi = np.where(edge, np.where(may, 1.0, 0.0), hi)
        return adj & (np.max(lo, axis=0) <= np.min(hi, axis=0) + CELL_SLACK)


def select(lane: np.ndarray, cols: list[np.ndarray] | np.ndarray, mode: str,
           exist: np.ndarray | None = None) -> np.ndarray:
    """Which lanes to keep given the margins of the conditions just met (>= 0: met; each of shape
    (..., lanes): several branches over the same lanes at once). STRICT keeps
    the lanes that meet every one; SOFT also those where a condition may be met between grid points
    (``_near``: the narrow windows that exact refinement then finds); ALL keeps every lane."""
    if mode == ALL or len(cols) == 0:
        return np.ones(np.shape(cols[0]) if len(cols) else lane.shape, bool)
    m = np.asarray(cols)
    if mode == STRICT:
        return np.all(m >= 0, axis=0)
    if kernels.ENABLED:
        return kernels.select_soft(lane, m, exist)
    # conditions met everywhere here (no limit: inf) cannot exclude a lane
    ok = m >= 0
    met = ok.reshape(ok.shape[0], -1).all(axis=1)
    if met.all():
        return np.ones(np.shape(cols[0]), bool)
    if met.any():
        m, ok = m[~met], ok[~met]
    return _near(lane, m, exist, ok)


def _count(rejections: Rejections | None, target_index: int, cols: list[np.ndarray],
           reasons: list[str]) -> None:
    """Count each lane under the first condition it fails (in the order given)."""
    if rejections is None:
        return
    base = np.ones(cols[0].shape, bool)
    for m, reason in zip(cols, reasons):
        bad = base & (m < 0)
        rejections.add(target_index, reason, int(np.count_nonzero(bad)))
        base &= ~bad


#: ``_with_track``'s lane index when every lane is kept: slices are views (no copies)
EVERY = slice(None)


def _size(idx: np.ndarray | slice, n: int) -> int:
    return n if isinstance(idx, slice) else int(idx.size)


def _with_track(keep: np.ndarray, lane: np.ndarray, cols: list[np.ndarray], arcs_of, x: np.ndarray,
                heading0: np.ndarray, fixed: int, radius_mm: float, limits: Limits, target_index: int,
                rejections: Rejections | None, mode: str,
                check_track: bool) -> tuple[np.ndarray | slice, list[np.ndarray]]:
    """The kept lane indices (EVERY when every lane is kept) and their margins, with the track check
    (obstacles, band) on the lanes the other conditions keep. ``arcs_of(idx)``: the body (newest arc
    last) on lanes ``idx``."""
    every = mode == ALL or bool(keep.all())
    idx: np.ndarray | slice = EVERY if every else np.flatnonzero(keep)
    margins = list(cols) if every else [c[idx] for c in cols]
    if check_track and limits.checks_track and _size(idx, lane.size):
        tcols = track_margins(arcs_of(idx), fixed, x[idx], heading0[idx], radius_mm, limits, target_index,
                              rejections)
        ok = select(lane[idx], tcols, mode)
        if every and (mode == ALL or ok.all()):
            return idx, margins + tcols
        idx = np.flatnonzero(ok) if every else idx[ok]  # type: ignore[index]
        margins = [c[ok] for c in margins] + [t[ok] for t in tcols]
    return idx, margins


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
    check_track: bool = True,
    mode: str = STRICT,
) -> list[Chain]:
    """All chains of one arc from ports ``x`` to ``target`` (one per centre choice and bevel).
    With ``check_track=False`` the obstacle / radius-band check is left to ``apply_track``.

    Conditions (margins, >= 0 when met): the target within 2r of the port, the heading into the
    tissue, within the angle range, the arc within the maximum depth. Beyond 2r the circle is
    continued by the one on the port-target chord as diameter (only its margins say it fails)."""
    r = radius_mm
    px, py = target
    dx = px - x
    k = kernels.hyp(dx, py)
    far = 2.0 * r - k
    if mode == STRICT:
        inside = (far >= 0) & (k > 0)
        if rejections is not None:
            rejections.add(target_index, "first_far", int(np.count_nonzero(~inside)) * 2 * len(bevels))
        if not inside.any():
            return []
        x_i, lane_i, dx_i, k_i, far_i = x[inside], lane[inside], dx[inside], k[inside], far[inside]
    else:
        x_i, lane_i, dx_i, k_i, far_i = x, lane, dx, np.maximum(k, 1e-300), far
    chains: list[Chain] = []
    if kernels.ENABLED:  # (SOFT without the track check: ``children.first_arcs_soft``, one kernel call)
        geo = kernels_geometry.first_arcs_of(x_i, px, py, r, centres, bevels)
    else:
        geo = None
        h = np.sqrt(np.maximum(r * r - 0.25 * k_i * k_i, 0.0))
        ux, uy = dx_i / k_i, py / k_i
        mx, my = x_i + 0.5 * dx_i, 0.5 * py
    for ci, c in enumerate(centres):
        if geo is None:
            ox = mx - c * h * uy
            oy = my + c * h * ux
            phi0 = np.arctan2(0.0 - oy, x_i - ox)
            sweep0 = np.mod(phi0 - np.arctan2(py - oy, px - ox), TWO_PI)
        for si, s in enumerate(bevels):
            if geo is not None:  # the kernel's numbers (its atan2): those of the direct evaluation's kernel
                _far, ox, oy, phi0, hy, heading, sweep, length = geo[ci, si]
            else:
                # heading = s * rot90(P0 - O) / r ; it must point into the tissue (y component > 0)
                hx = s * oy / r
                hy = s * (x_i - ox) / r
                heading = np.arctan2(hy, hx)
                sweep = sweep0 if s < 0 else np.mod(-sweep0, TWO_PI)
                length = r * sweep
            cols = [far_i, hy, heading - limits.angle_min_rad, limits.angle_max_rad - heading,
                    limits.max_depth_mm - length]
            _count(rejections, target_index, cols[1:],
                   ["first_side", "first_angle", "first_angle", "first_depth"])
            keep = select(lane_i, cols, mode, exist=far_i)

            def arcs_of(idx, ox=ox, oy=oy, phi0=phi0, sweep=sweep, s=s):
                return [BodyArc(ox[idx], oy[idx], phi0[idx], sweep[idx], s)]

            idx, margins = _with_track(keep, lane_i, cols, arcs_of, x_i, heading, 0, r, limits, target_index,
                                       rejections, mode, check_track)
            if not _size(idx, lane_i.size):
                continue
            chains.append(
                Chain(
                    lane=lane_i[idx],
                    x=x_i[idx],
                    heading0=heading[idx],
                    arcs=arcs_of(idx),
                    bevel=s,
                    damage=length[idx],
                    visited=(target_index,),
                    choices=((-1, c),),
                    margins=margins,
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
    check_track: bool = True,
    mode: str = STRICT,
) -> list[Chain]:
    """All chains that extend ``chain`` to ``target`` by retract, rotate 180 and insert.

    ``choice`` = (body arc j, centre sign) restricts the extension to one branch. With
    ``rotate=False`` the extension retracts onto an arc cut with the other bevel and
    re-inserts without rotating (the new circle is again externally tangent there).

    Conditions (margins): the target between r and 3r from arc j's centre (beyond, the new circle
    is continued by the nearest one, on the line of the centres), the turning point on arc j (its
    signed angular position between 0 and the arc's sweep), the new arc in the tissue, within the
    maximum depth, the turning point below the minimum turning depth.
    """
    r = radius_mm
    px, py = target
    out: list[Chain] = []
    new_sign = -chain.bevel if rotate else chain.bevel
    depth_before = np.zeros(chain.x.shape)
    for j, arc_j in enumerate(chain.arcs):
        if j > 0:
            depth_before = depth_before + r * chain.arcs[j - 1].sweep
        if arc_j.sign != -new_sign or (choice is not None and choice[0] != j):
            continue
        geo = turn_reach(arc_j.cx, arc_j.cy, px, py, r)
        near_m, far_m = geo[0], geo[1]
        if mode == STRICT:
            reach = (near_m >= 0) & (far_m >= 0)
            if not reach.any():
                if rejections is not None:
                    rejections.add(target_index, "far", int(np.count_nonzero(~reach)) * 2)
                continue
        for c in (1, -1) if choice is None else (choice[1],):
            tn = turn(arc_j.cx, arc_j.cy, arc_j.phi0, arc_j.sweep, arc_j.sign, geo, c, px, py, r, new_sign)
            ox, oy, ty, pos, on_track = tn.ox, tn.oy, tn.ty, tn.pos, tn.on_track
            phi0_new, sweep_new, in_tissue = tn.phi0_new, tn.sweep_new, tn.in_tissue
            depth = depth_before + r * pos + r * sweep_new
            cols = [near_m, far_m, on_track, in_tissue, limits.max_depth_mm - depth,
                    ty - limits.min_turn_y_mm]
            if mode == STRICT:
                cols = [np.where(reach, m, -1.0) for m in cols[:2]] + cols[2:]
            _count(rejections, target_index, cols,
                   ["far", "far", "off_track", "tissue", "depth", "turn_depth"])
            keep = select(chain.lane, cols, mode, exist=np.minimum(near_m, far_m))
            fixed = min(chain.fixed, j + 1)

            def arcs_of(idx, ox=ox, oy=oy, pos=pos, phi0_new=phi0_new, sweep_new=sweep_new, j=j, arc_j=arc_j):
                body = chain.arcs[:j] if idx is EVERY else [a_.take(idx) for a_ in chain.arcs[:j]]
                body.append(BodyArc(arc_j.cx[idx], arc_j.cy[idx], arc_j.phi0[idx], pos[idx], arc_j.sign))
                body.append(BodyArc(ox[idx], oy[idx], phi0_new[idx], sweep_new[idx], new_sign))
                return body

            idx, margins = _with_track(keep, chain.lane, cols, arcs_of, chain.x, chain.heading0, fixed, r,
                                       limits, target_index, rejections, mode, check_track)
            if not _size(idx, chain.lane.size):
                continue
            out.append(
                Chain(
                    lane=chain.lane[idx],
                    x=chain.x[idx],
                    heading0=chain.heading0[idx],
                    arcs=arcs_of(idx),
                    bevel=new_sign,
                    damage=chain.damage[idx] + r * sweep_new[idx],
                    visited=chain.visited + (target_index,),
                    choices=chain.choices + ((j, c),),
                    fixed=fixed,
                    margins=(chain.margins if idx is EVERY else [m[idx] for m in chain.margins]) + margins,
                )
            )
    return out


def apply_track(chain: Chain, radius_mm: float, limits: Limits,
                rejections: Rejections | None = None, mode: str = STRICT) -> Chain | None:
    """``chain`` without the lanes whose newest arc fails ``track_keep`` (None when none is left): the
    deferred form of the check, run by branch and bound after the damage bound has pruned lanes (SOFT
    mode: ``select``; the track's margins are added to the chain's)."""
    if not limits.checks_track:
        return chain
    if chain.track is not None and rejections is None:
        tcols = chain.track
    else:
        tcols = track_margins(chain.arcs, chain.fixed, chain.x, chain.heading0, radius_mm, limits,
                              chain.visited[-1], rejections)
    keep = select(chain.lane, tcols, mode)
    if not keep.any():
        return None
    chain = replace(chain, margins=chain.margins + tcols, track=None)
    return chain if keep.all() else chain.take(keep)


def follow(
    x: np.ndarray,
    targets: np.ndarray,
    radius_mm: float,
    limits: Limits,
    visited: tuple[int, ...],
    first_bevel: int,
    choices: tuple[tuple[int, int], ...],
    check_track: bool = True,
    mode: str = STRICT,
) -> list[Chain]:
    """Chains along one fixed branch (order, first bevel, choices), vectorised over ``x``
    (``check_track=False``: without the obstacle / radius-band check; ``mode``: see ``select``).

    Returns the chain after each target (empty list where the branch dies entirely);
    lanes where the branch is invalid are missing from the chains (every lane is kept in ALL mode).
    """
    lane = np.arange(x.size)
    first = first_arcs(
        x, lane, tuple(targets[visited[0]]), visited[0], radius_mm, limits,
        bevels=(first_bevel,), centres=(choices[0][1],), check_track=check_track, mode=mode,
    )
    if not first:
        return []
    chain = first[0]
    history = [chain]
    for t, choice in zip(visited[1:], choices[1:]):
        nxt = next_arcs(chain, tuple(targets[t]), t, radius_mm, limits, choice=choice,
                        check_track=check_track, mode=mode)
        if not nxt:
            return []
        chain = nxt[0]
        history.append(chain)
    return history
