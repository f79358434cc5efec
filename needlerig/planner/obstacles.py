"""Obstacles in the tissue frame and exact distances from needle arcs to them (closed form).

An obstacle is a :class:`Circle` (a disc) or a simple :class:`Polygon` (convex or not; its
interior counts). The distance between a track arc and an obstacle is the Euclidean distance
between the two closed sets: 0 when they touch or overlap. Every function here is vectorised:
arcs are given as arrays (centre, radius, start polar angle ``phi0``, swept angle ``sweep``
>= 0, turning sign +1 CCW / -1 CW) that broadcast against each other.

Exactness: the distance between an arc and a segment is the minimum of a continuous function on
[0, sweep] x [0, 1]. Its minimum lies (a) where they intersect (distance 0), (b) on the rectangle's
boundary: an arc end to the segment or a segment end to the arc, each closed form, or (c) at an
interior critical point, where the connecting vector is normal to the segment and radial to the
circle: the arc point c +- r n (n the segment's unit normal) paired with the foot f of the centre on
the segment's line. Every candidate is a real pair of points, so the minimum over the candidates is
the exact distance (no sampling).
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from needlerig.errors import PlanError
from needlerig.planner import kernels
from needlerig.planner.kernels_clearance import arc_clearance_of

TWO_PI = 2.0 * math.pi
#: angular slack (rad) when deciding whether a polar angle lies on an arc
ANGLE_EPS = 1e-12


def _finite_pair(value, what: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise PlanError(f"{what} must be a pair of numbers (mm), got {value!r}") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise PlanError(f"{what} must be finite, got {value!r}")
    return x, y


@dataclass(frozen=True)
class Circle:
    """A disc obstacle: centre and radius in tissue mm."""

    center_mm: tuple[float, float]
    radius_mm: float

    def __post_init__(self) -> None:
        c = _finite_pair(self.center_mm, "circle centre")
        try:
            r = float(self.radius_mm)
        except (TypeError, ValueError):
            raise PlanError(f"circle radius must be a number (mm), got {self.radius_mm!r}") from None
        if not math.isfinite(r) or r <= 0:
            raise PlanError(f"circle radius must be a finite number > 0 mm, got {self.radius_mm!r}")
        object.__setattr__(self, "center_mm", c)
        object.__setattr__(self, "radius_mm", r)

    def describe(self) -> str:
        (x, y), r = self.center_mm, self.radius_mm
        return f"circle ({x:g}, {y:g}) r {r:g}"

    def point_distance(self, x, y) -> np.ndarray:
        """Distance (mm) from points to the disc (0 inside)."""
        cx, cy = self.center_mm
        dist = np.hypot(np.asarray(x, float) - cx, np.asarray(y, float) - cy)
        return np.maximum(dist - self.radius_mm, 0.0)

    def arc_distance(self, cx, cy, r, phi0, sweep, sign, within: float = math.inf) -> np.ndarray:
        """Exact distance from arcs to the disc (``within`` is for the polygon's interface)."""
        qx, qy = self.center_mm
        return np.maximum(arc_point_distance(qx, qy, cx, cy, r, phi0, sweep, sign) - self.radius_mm, 0.0)

    def bounding_circle(self) -> tuple[float, float, float]:
        return self.center_mm[0], self.center_mm[1], self.radius_mm

    def mirrored(self, c_mm: float) -> "Circle":
        return Circle((2 * c_mm - self.center_mm[0], self.center_mm[1]), self.radius_mm)


def _segments_cross(p1, p2, q1, q2) -> bool:
    """Whether closed segments p1p2 and q1q2 share a point (collinear overlaps included)."""

    def orient(a, b, c) -> float:
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    def on(a, b, c) -> bool:
        return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])

    d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
    d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
    if ((d1 > 0) != (d2 > 0)) and d1 != 0 and d2 != 0 and ((d3 > 0) != (d4 > 0)) and d3 != 0 and d4 != 0:
        return True
    return ((d1 == 0 and on(q1, q2, p1)) or (d2 == 0 and on(q1, q2, p2))
            or (d3 == 0 and on(p1, p2, q1)) or (d4 == 0 and on(p1, p2, q2)))


@dataclass(frozen=True)
class Polygon:
    """A simple polygon obstacle (convex or not), vertices in tissue mm in either winding."""

    vertices_mm: tuple[tuple[float, float], ...]
    # derived in __post_init__ (not arguments, not compared)
    _edge_arrays: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = field(init=False, repr=False,
                                                                                compare=False)
    _bound: tuple[float, float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        try:
            raw = list(self.vertices_mm)
        except TypeError:
            raise PlanError(f"polygon vertices must be a list of (x, y), got {self.vertices_mm!r}") from None
        vs = tuple(_finite_pair(v, f"polygon vertex {i + 1}") for i, v in enumerate(raw))
        if len(vs) < 3:
            raise PlanError(f"a polygon needs at least 3 vertices, got {len(vs)}")
        n = len(vs)
        for i in range(n):
            if math.dist(vs[i], vs[(i + 1) % n]) < 1e-9:
                raise PlanError(f"polygon vertices {i + 1} and {(i + 1) % n + 1} coincide")
        for i in range(n):
            a, b = vs[i], vs[(i + 1) % n]
            for j in range(i + 1, n):
                c, d = vs[j], vs[(j + 1) % n]
                if j == i + 1 or (i == 0 and j == n - 1):
                    # neighbours share a vertex: they must not fold back onto each other
                    shared = b if j == i + 1 else a
                    other_p = a if j == i + 1 else b
                    other_q = d if j == i + 1 else c
                    cross = ((other_p[0] - shared[0]) * (other_q[1] - shared[1])
                             - (other_p[1] - shared[1]) * (other_q[0] - shared[0]))
                    dot = ((other_p[0] - shared[0]) * (other_q[0] - shared[0])
                           + (other_p[1] - shared[1]) * (other_q[1] - shared[1]))
                    if cross == 0 and dot > 0:
                        raise PlanError(f"polygon edges {i + 1} and {j + 1} overlap (self-intersecting)")
                    continue
                if _segments_cross(a, b, c, d):
                    raise PlanError(f"polygon edges {i + 1} and {j + 1} cross (the polygon must be simple)")
        area2 = sum(vs[i][0] * vs[(i + 1) % n][1] - vs[(i + 1) % n][0] * vs[i][1] for i in range(n))
        if abs(area2) < 1e-12:
            raise PlanError("polygon has zero area")
        object.__setattr__(self, "vertices_mm", vs)
        v = np.array(vs, dtype=float)
        c = 0.5 * (v.min(axis=0) + v.max(axis=0))
        object.__setattr__(self, "_bound", (float(c[0]), float(c[1]), float(np.hypot(*(v - c).T).max())))
        w = np.roll(v, -1, axis=0)
        object.__setattr__(self, "_edge_arrays", (v[:, 0], v[:, 1], w[:, 0], w[:, 1]))

    def describe(self) -> str:
        return "polygon " + " ".join(f"({x:g}, {y:g})" for x, y in self.vertices_mm)

    def _edges(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return self._edge_arrays

    def contains(self, x, y) -> np.ndarray:
        """Whether points lie strictly inside (even-odd rule; points on an edge may go either way)."""
        x = np.asarray(x, float)[..., None]
        y = np.asarray(y, float)[..., None]
        ax, ay, bx, by = self._edges()
        straddle = (ay > y) != (by > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xi = ax + (y - ay) * (bx - ax) / (by - ay)
        crossings = np.count_nonzero(straddle & (x < xi), axis=-1)
        return crossings % 2 == 1

    def point_distance(self, x, y) -> np.ndarray:
        """Distance (mm) from points to the polygon (0 inside)."""
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        ax, ay, bx, by = self._edges()
        d = point_segment_distance(x[..., None], y[..., None], ax, ay, bx, by).min(axis=-1)
        return np.where(self.contains(x, y), 0.0, d)

    def bounding_circle(self) -> tuple[float, float, float]:
        """(x, y, radius) of a circle holding every vertex (centre: the vertices' box centre)."""
        return self._bound

    def arc_distance(self, cx, cy, r, phi0, sweep, sign, within: float = math.inf) -> np.ndarray:
        """Exact distance from arcs to the polygon. Where the distance to the bounding circle is at
        least ``within``, that lower bound is returned instead (it decides a clearance test the same)."""
        cx, cy, r, phi0, sweep, sign = np.broadcast_arrays(*(np.asarray(a, float)
                                                             for a in (cx, cy, r, phi0, sweep, sign)))
        bx_, by_, br = self.bounding_circle()
        lower = np.maximum(arc_point_distance(bx_, by_, cx, cy, r, phi0, sweep, sign) - br, 0.0)
        near = lower < within
        out = np.array(lower, dtype=float)
        if not np.any(near):
            return out
        cx, cy, r, phi0, sweep, sign = (a[near] for a in (cx, cy, r, phi0, sweep, sign))
        ax, ay, bx, by = self._edges()
        e = (...,) + (None,)
        d = arc_segment_distance(cx[e], cy[e], r[e], phi0[e], sweep[e], sign[e], ax, ay, bx, by).min(axis=-1)
        # no edge touched: the arc lies wholly inside or wholly outside; its start point tells
        sx, sy = cx + r * np.cos(phi0), cy + r * np.sin(phi0)
        out[near] = np.where(self.contains(sx, sy), 0.0, d)
        return out

    def mirrored(self, c_mm: float) -> "Polygon":
        return Polygon(tuple((2 * c_mm - x, y) for x, y in reversed(self.vertices_mm)))


Obstacle = Circle | Polygon


def on_arc(phi, phi0, sweep, sign) -> np.ndarray:
    """Whether polar angle ``phi`` lies on the arc from ``phi0`` sweeping ``sweep`` in ``sign``."""
    pos = np.mod(sign * (phi - phi0), TWO_PI)
    return (pos <= sweep + ANGLE_EPS) | (pos >= TWO_PI - ANGLE_EPS)


def arc_ends(cx, cy, r, phi0, sweep, sign):
    """Start and end points (sx, sy, ex, ey) of arcs."""
    phi1 = phi0 + sign * sweep
    return cx + r * np.cos(phi0), cy + r * np.sin(phi0), cx + r * np.cos(phi1), cy + r * np.sin(phi1)


def arc_point_distance(qx, qy, cx, cy, r, phi0, sweep, sign, ends=None) -> np.ndarray:
    """Exact distance from points q to arcs: the radial projection when it lies on the arc, else
    the nearer end (``ends``: the arcs' ``arc_ends`` when already known)."""
    dx, dy = qx - cx, qy - cy
    rho = np.hypot(dx, dy)
    phi = np.arctan2(dy, dx)
    radial = np.abs(rho - r)
    sx, sy, ex, ey = arc_ends(cx, cy, r, phi0, sweep, sign) if ends is None else ends
    ends = np.minimum(np.hypot(qx - sx, qy - sy), np.hypot(qx - ex, qy - ey))
    # a point at the centre is r from every arc point
    return np.where(on_arc(phi, phi0, sweep, sign) | (rho == 0), np.minimum(radial, ends), ends)


def point_segment_distance(px, py, ax, ay, bx, by) -> np.ndarray:
    ux, uy = bx - ax, by - ay
    t = np.clip(((px - ax) * ux + (py - ay) * uy) / (ux * ux + uy * uy), 0.0, 1.0)
    return np.hypot(px - (ax + t * ux), py - (ay + t * uy))


def arc_segment_distance(cx, cy, r, phi0, sweep, sign, ax, ay, bx, by, ends=None) -> np.ndarray:
    """Exact distance between arcs and segments (broadcast); see the module doc for the cases
    (``ends``: the arcs' ``arc_ends`` when already known)."""
    if ends is None:
        ends = arc_ends(cx, cy, r, phi0, sweep, sign)
    sx, sy, ex, ey = ends
    d = np.minimum(point_segment_distance(sx, sy, ax, ay, bx, by),
                   point_segment_distance(ex, ey, ax, ay, bx, by))
    d = np.minimum(d, arc_point_distance(ax, ay, cx, cy, r, phi0, sweep, sign, ends))
    d = np.minimum(d, arc_point_distance(bx, by, cx, cy, r, phi0, sweep, sign, ends))
    ux, uy = bx - ax, by - ay
    ll = ux * ux + uy * uy
    length = np.sqrt(ll)
    nx, ny = -uy / length, ux / length
    # interior critical points: the foot f of the centre on the line, paired with c +- r n
    t = ((cx - ax) * ux + (cy - ay) * uy) / ll
    fx, fy = ax + t * ux, ay + t * uy
    on_seg = (t >= 0.0) & (t <= 1.0)
    for k in (1.0, -1.0):
        px, py = cx + k * r * nx, cy + k * r * ny
        ok = on_seg & on_arc(np.arctan2(k * ny, k * nx), phi0, sweep, sign)
        d = np.where(ok, np.minimum(d, np.hypot(px - fx, py - fy)), d)
    # intersections of the segment's line with the circle: |a + u (b - a) - c|^2 = r^2
    wx, wy = ax - cx, ay - cy
    bq = 2.0 * (wx * ux + wy * uy)
    cq = wx * wx + wy * wy - r * r
    disc = bq * bq - 4.0 * ll * cq
    root = np.sqrt(np.maximum(disc, 0.0))
    for k in (1.0, -1.0):
        u = (-bq + k * root) / (2.0 * ll)
        ix, iy = ax + u * ux - cx, ay + u * uy - cy
        hit = (disc >= 0) & (u >= 0.0) & (u <= 1.0) & on_arc(np.arctan2(iy, ix), phi0, sweep, sign)
        d = np.where(hit, 0.0, d)
    return d


def arc_min_y(cx, cy, r, phi0, sweep, sign) -> np.ndarray:
    """Exact lowest y over arcs: the circle's lowest point when it lies on the arc, else an end."""
    sx, sy, ex, ey = arc_ends(cx, cy, r, phi0, sweep, sign)
    ends = np.minimum(sy, ey)
    return np.where(on_arc(-0.5 * math.pi, phi0, sweep, sign), np.minimum(ends, cy - r), ends)


@dataclass(frozen=True)
class _Scene:
    """Obstacles stacked for one vectorised pass (built once per obstacle tuple)."""

    bound: np.ndarray  # (m, 3) bounding circles x, y, radius
    circles: np.ndarray  # obstacle indices of the circles
    circle_xyr: np.ndarray  # (k, 3)
    polygons: np.ndarray  # obstacle indices of the polygons
    edges: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # every polygon edge, polygon by polygon
    starts: np.ndarray  # first edge of each polygon
    #: the polygons' edges padded to the most edges of one (a polygon's last edge repeated: the distance
    #: is unchanged), (polygons, edges) each, and which are real (the inside test counts only those)
    padded: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = ()  # type: ignore[assignment]
    real: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))


@functools.lru_cache(maxsize=32)
def _scene(obstacles: tuple) -> _Scene:
    circles = [i for i, ob in enumerate(obstacles) if isinstance(ob, Circle)]
    polygons = [i for i, ob in enumerate(obstacles) if not isinstance(ob, Circle)]
    cxyr = np.array([[*obstacles[i].center_mm, obstacles[i].radius_mm] for i in circles]).reshape(-1, 3)
    parts = [obstacles[i]._edges() for i in polygons]
    e0, e1, e2, e3 = (np.concatenate([p[k] for p in parts]) if parts else np.zeros(0) for k in range(4))
    edges = (e0, e1, e2, e3)
    starts = np.cumsum([0] + [p[0].size for p in parts[:-1]]) if parts else np.zeros(0, int)
    most = max((p[0].size for p in parts), default=0)
    real = np.array([[k < p[0].size for k in range(most)] for p in parts], bool).reshape(len(parts), most)
    padded = tuple(np.array([[p[i][min(k, p[0].size - 1)] for k in range(most)] for p in parts],
                            float).reshape(len(parts), most) for i in range(4))
    return _Scene(np.array([ob.bounding_circle() for ob in obstacles]).reshape(-1, 3), np.array(circles, int),
                  cxyr, np.array(polygons, int), edges, np.asarray(starts, int), padded, real)  # type: ignore[arg-type]


@functools.lru_cache(maxsize=32)
def _kernel_scene(obstacles: tuple) -> tuple[np.ndarray, ...]:
    """The obstacles as ``kernels_clearance``'s arrays (kind, bound, circ, e_start, e_count, edges)."""
    kind = np.array([0 if isinstance(ob, Circle) else 1 for ob in obstacles], np.int64)
    bound = np.array([ob.bounding_circle() for ob in obstacles], float).reshape(-1, 3)
    circ = np.array([(*ob.center_mm, ob.radius_mm) if isinstance(ob, Circle) else (0.0, 0.0, 0.0)
                     for ob in obstacles], float).reshape(-1, 3)
    starts: list[int] = []
    counts: list[int] = []
    rows: list[tuple[float, float, float, float]] = []
    for ob in obstacles:
        starts.append(len(rows))
        if isinstance(ob, Circle):
            counts.append(0)
            continue
        ax, ay, bx, by = ob._edges()
        counts.append(int(ax.size))
        rows.extend(zip(ax.tolist(), ay.tolist(), bx.tolist(), by.tolist()))
    edges = np.array(rows, dtype=np.float64).reshape(-1, 4)
    return kind, bound, circ, np.array(starts, np.int64), np.array(counts, np.int64), edges


def arc_clearance(obstacles, cx, cy, r, phi0, sweep, sign,
                  within: float = math.inf) -> tuple[np.ndarray, np.ndarray]:
    """(distance to the nearest obstacle, its index) per arc; (inf, -1) with no obstacles.

    Distances of ``within`` or more may be lower bounds (exact below it): an arc is never nearer to
    an obstacle than its whole circle is to the obstacle's bounding circle, nor (an arc of at most
    half a turn) than the circle on its chord as diameter is (every point of a minor arc sees its
    chord at an angle >= 90 deg), so only arc-obstacle pairs that pass both tests within ``within``
    are measured exactly. All obstacles are handled in one vectorised pass."""
    if obstacles and kernels.ENABLED:
        return arc_clearance_of(_kernel_scene(tuple(obstacles)), cx, cy, r, phi0, sweep, sign, within)
    arrays = np.broadcast_arrays(*(np.asarray(v, float) for v in (cx, cy, r, phi0, sweep, sign)))
    shape = arrays[0].shape
    if not obstacles:
        return np.full(shape, np.inf), np.full(shape, -1)
    cx, cy, r, phi0, sweep, sign = (v.ravel()[:, None] for v in arrays)
    sc = _scene(tuple(obstacles))
    sx, sy, ex, ey = arc_ends(cx, cy, r, phi0, sweep, sign)
    half = np.where(sweep <= math.pi, 0.5 * np.hypot(ex - sx, ey - sy), np.inf)
    qx, qy, rad = sc.bound[:, 0], sc.bound[:, 1], sc.bound[:, 2]
    lower = np.maximum(np.abs(np.hypot(cx - qx, cy - qy) - r),
                       np.hypot(0.5 * (sx + ex) - qx, 0.5 * (sy + ey) - qy) - half) - rad
    dist = np.maximum(lower, 0.0)
    near = lower < within
    if sc.circles.size:
        rows = np.flatnonzero(near[:, sc.circles].any(axis=1))
        if rows.size:
            c = sc.circle_xyr
            exact = np.maximum(arc_point_distance(c[:, 0], c[:, 1], cx[rows], cy[rows], r[rows], phi0[rows],
                                                  sweep[rows], sign[rows],
                                                  (sx[rows], sy[rows], ex[rows], ey[rows])) - c[:, 2], 0.0)
            dist[np.ix_(rows, sc.circles)] = exact
    if sc.polygons.size:
        # every (arc, polygon) pair whose first bound is within ``within``, in one pass
        rows, k = np.nonzero(near[:, sc.polygons])
        if rows.size:
            j = sc.polygons[k]
            c0, c1, c2, c3, c4, c5 = (v[rows, 0] for v in (cx, cy, r, phi0, sweep, sign))
            ends_ = tuple(v[rows, 0] for v in (sx, sy, ex, ey))
            # tighter, still cheap: the exact distance from the arc to the bounding circle
            bound = np.maximum(arc_point_distance(qx[j], qy[j], c0, c1, c2, c3, c4, c5, ends_) - rad[j], 0.0)
            dist[rows, j] = np.maximum(dist[rows, j], bound)
            close = bound < within
            rows, k, j = rows[close], k[close], j[close]
            ends_ = tuple(v[close] for v in ends_)
            if rows.size:
                cx_, cy_, r_, phi0_, sweep_, sign_ = (v[rows] for v in (cx, cy, r, phi0, sweep, sign))
                ax, ay, bx, by = (e[k] for e in sc.padded)
                # per edge, the distance from the arc's whole circle first (the nearest point of the
                # segment inside or the farthest outside it); the arc itself only where that is within
                far = np.maximum(np.hypot(ax - cx_, ay - cy_), np.hypot(bx - cx_, by - cy_))
                per = np.maximum(point_segment_distance(cx_, cy_, ax, ay, bx, by) - r_, r_ - far)
                near_e = per < within
                if np.any(near_e):
                    pi, ei = np.nonzero(near_e)
                    c0, c1, c2, c3, c4, c5 = (v[pi, 0] for v in (cx_, cy_, r_, phi0_, sweep_, sign_))
                    e0, e1, e2, e3 = (e[pi, ei] for e in (ax, ay, bx, by))
                    per[pi, ei] = arc_segment_distance(c0, c1, c2, c3, c4, c5, e0, e1, e2, e3,
                                                       tuple(v[pi] for v in ends_))
                per = per.min(axis=1)
                # an arc that touches no edge lies wholly inside or outside: its start point tells
                px, py = ends_[0][:, None], ends_[1][:, None]
                straddle = ((ay > py) != (by > py)) & sc.real[k]
                with np.errstate(divide="ignore", invalid="ignore"):
                    xi = ax + (py - ay) * (bx - ax) / (by - ay)
                inside = np.count_nonzero(straddle & (px < xi), axis=1) % 2 == 1
                dist[rows, j] = np.where(inside, 0.0, per)
    which = np.argmin(dist, axis=1)
    best = dist[np.arange(dist.shape[0]), which]
    return best.reshape(shape), which.reshape(shape)


def keeps_clearance(distance: np.ndarray, clearance_mm: float) -> np.ndarray:
    """The clearance rule: at least ``clearance_mm`` away and never touching (distance > 0)."""
    return (distance >= clearance_mm) & (distance > 0.0)


def parse_obstacle(spec) -> Obstacle:
    """An obstacle from its file form: ``{"circle": [x, y, r]}`` or ``{"polygon": [[x, y], ...]}``."""
    if isinstance(spec, Circle | Polygon):
        return spec
    if not isinstance(spec, dict) or len(spec) != 1:
        raise PlanError("an obstacle must be {circle: [x, y, r]} or {polygon: [[x, y], ...]}, "
                        f"got {spec!r}")
    (kind, value), = spec.items()
    if kind == "circle":
        try:
            x, y, r = value
        except (TypeError, ValueError):
            raise PlanError(f"circle must be [x, y, r], got {value!r}") from None
        return Circle((x, y), r)
    if kind == "polygon":
        if not isinstance(value, list | tuple):
            raise PlanError(f"polygon must be [[x, y], ...], got {value!r}")
        return Polygon(tuple(value))
    raise PlanError(f"unknown obstacle kind {kind!r} (circle or polygon)")


__all__ = ["Circle", "Obstacle", "Polygon", "arc_clearance", "arc_min_y", "arc_point_distance",
           "arc_segment_distance", "keeps_clearance", "on_arc", "parse_obstacle", "point_segment_distance"]
