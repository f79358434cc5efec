"""The needle's true motion in the phantom, driven by the two emulated axes.

Tissue frame (DESIGN.md): x along the surface, y into the tissue, headings in degrees
counter-clockwise from +x; "left" curves counter-clockwise. The needle is a
constant-curvature unicycle (Webster et al. 2006): pushed, the tip cuts a circle of
radius ``true_radius_mm`` whose curvature is kappa * cos(bevel angle) (sign = side,
``bevel_at_zero`` gives the side at 0 deg), with a seeded relative curvature error drawn
per ``noise_bin_mm`` of depth; pulled, the tip goes back along its own track. Pushed again
with the same bevel it follows the channel it already cut; with another bevel it cuts a
new branch from the tip. The tip cannot leave the phantom (0 <= y <= depth_mm,
xmin_mm <= x <= xmax_mm): it stops at the boundary and the truth reports it.

Depth (mm) = insertion-axis microsteps since placement * mm/ustep * sign; the bevel angle
(deg) = rotation-axis microsteps since the simulator started * deg/ustep. The axes are read
at their physical (shaft) positions, so a reboot that zeroes a counter does not move the
needle. :meth:`NeedleSim.update` integrates exactly between the axes' ramp breakpoints.
"""
from __future__ import annotations

import bisect
import math
import threading
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from needlerig.clock import Clock
from needlerig.errors import NotReadyError
from needlerig.sim_firmware.config import NeedleConfig, PhantomConfig
from needlerig.tissue import ObstacleConfig

_EPS = 1e-9
_NOISE_BINS = 4096


class AxisSource(Protocol):
    """What the needle needs from a motor (an :class:`EmulatedModule` provides it)."""

    def physical_usteps(self, t: float | None = None) -> float: ...

    def physical_speed(self, t: float | None = None) -> float: ...

    def breakpoints(self, t0: float, t1: float) -> list[float]: ...


@dataclass(frozen=True)
class Placement:
    """Where the needle entered: planned (what the controller asked) and true (with error)."""

    planned_entry_x_mm: float
    planned_angle_deg: float
    entry_x_mm: float
    angle_deg: float


@dataclass(frozen=True)
class NeedleTruth:
    """The true state (for tests and the demo report; never for the controller's logic)."""

    tip_mm: tuple[float, float]
    heading_deg: float
    track_mm: np.ndarray = field(repr=False)  # (N, 2) needle body from the entry to the tip
    true_radius_mm: float = 0.0
    entry_mm: tuple[float, float] = (0.0, 0.0)
    angle_deg: float = 0.0
    planned_entry_x_mm: float = 0.0
    planned_angle_deg: float = 0.0
    depth_mm: float = 0.0  # from the insertion axis
    inserted_mm: float = 0.0  # tip arc length along the track
    bevel_deg: float = 0.0
    curvature_per_mm: float = 0.0  # nominal, signed (+ = left)
    at_boundary: bool = False
    blocked_mm: float = 0.0  # axis travel not turned into insertion (needle against the wall)
    cut_mm: float = 0.0  # total length of tissue cut (damage)
    branches_mm: tuple[np.ndarray, ...] = field(default=(), repr=False)  # abandoned channels
    contacts: tuple["Contact", ...] = ()  # every time the needle touched an inclusion
    #: the smallest distance (mm) from the centre line of everything cut to any inclusion (None: none)
    min_clearance_mm: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "tip_mm": list(self.tip_mm), "heading_deg": self.heading_deg,
            "track_mm": self.track_mm.tolist(), "true_radius_mm": self.true_radius_mm,
            "entry_mm": list(self.entry_mm), "angle_deg": self.angle_deg,
            "planned_entry_x_mm": self.planned_entry_x_mm, "planned_angle_deg": self.planned_angle_deg,
            "depth_mm": self.depth_mm, "inserted_mm": self.inserted_mm, "bevel_deg": self.bevel_deg,
            "curvature_per_mm": self.curvature_per_mm, "at_boundary": self.at_boundary,
            "blocked_mm": self.blocked_mm, "cut_mm": self.cut_mm,
            "branches_mm": [b.tolist() for b in self.branches_mm],
            "contacts": [c.to_dict() for c in self.contacts], "min_clearance_mm": self.min_clearance_mm,
        }


@dataclass(frozen=True)
class Contact:
    """The needle touched inclusion ``inclusion`` (index in ``sim.inclusions``): the first point of
    its centre line within half its diameter of the inclusion, at insertion depth ``depth_mm``."""

    inclusion: int
    point_mm: tuple[float, float]
    depth_mm: float
    time_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"inclusion": self.inclusion, "point_mm": list(self.point_mm), "depth_mm": self.depth_mm,
                "time_s": self.time_s}


#: arc length between the points where a newly cut piece of track is checked against inclusions
CONTACT_STEP_MM = 0.02


def inclusion_distance_mm(inclusion: ObstacleConfig, points_mm: np.ndarray) -> np.ndarray:
    """Signed distance (mm) from each point (N, 2) to the inclusion: negative inside."""
    p = np.asarray(points_mm, dtype=float).reshape(-1, 2)
    if inclusion.circle is not None:
        cx, cy, r = inclusion.circle
        return np.hypot(p[:, 0] - cx, p[:, 1] - cy) - r
    v = np.asarray(inclusion.polygon, dtype=float)
    a, b = v, np.roll(v, -1, axis=0)
    ab = b - a  # (M, 2)
    ap = p[:, None, :] - a[None, :, :]  # (N, M, 2)
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    d = np.hypot(*(ap - t[..., None] * ab).transpose(2, 0, 1)).min(axis=1)
    # even-odd rule: a ray towards +x crosses the edges whose y span holds the point
    ya, yb = a[None, :, 1], b[None, :, 1]
    py = p[:, None, 1]
    spans = (ya > py) != (yb > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[None, :, 0] + (py - ya) * ab[None, :, 0] / (yb - ya)
    inside = (spans & (p[:, None, 0] < x_cross)).sum(axis=1) % 2 == 1
    return np.where(inside, -d, d)


def arc_point(x: float, y: float, heading_rad: float, kappa: float, ds: float) -> tuple[float, float, float]:
    """Point and heading after arc length ``ds`` on a circle of curvature ``kappa`` (1/mm)."""
    if abs(kappa) < 1e-12:
        return x + ds * math.cos(heading_rad), y + ds * math.sin(heading_rad), heading_rad
    h1 = heading_rad + kappa * ds
    return (x + (math.sin(h1) - math.sin(heading_rad)) / kappa,
            y + (math.cos(heading_rad) - math.cos(h1)) / kappa, h1)


class _Track:
    """Arc pieces from the entry: piece i starts at arc length s[i] and runs to s[i+1] (or end)."""

    def __init__(self, x0: float, y0: float, heading_rad: float) -> None:
        self.s = [0.0]
        self.x = [x0]
        self.y = [y0]
        self.h = [heading_rad]
        self.k_nom = [math.nan]
        self.k = [0.0]
        self.end = 0.0

    def piece(self, s: float) -> int:
        return max(0, bisect.bisect_right(self.s, s) - 1)

    def point(self, s: float) -> tuple[float, float, float]:
        i = self.piece(s)
        return arc_point(self.x[i], self.y[i], self.h[i], self.k[i], s - self.s[i])

    def truncate(self, s: float) -> None:
        if s >= self.end:
            return
        i = self.piece(s)
        if self.s[i] >= s and i > 0:
            i -= 1
        del self.s[i + 1:], self.x[i + 1:], self.y[i + 1:], self.h[i + 1:], self.k_nom[i + 1:], self.k[i + 1:]
        self.end = s

    def extend(self, s1: float, k_nom: float, k: float, bin_index: int, bin_mm: float) -> None:
        """Cut from ``end`` to ``s1`` with curvature ``k`` (merged into the last piece when it
        has the same curvature and noise bin)."""
        i = len(self.s) - 1
        if i == 0 and self.end <= self.s[0]:
            self.k_nom[0], self.k[0] = k_nom, k
        elif not (math.floor(self.s[i] / bin_mm + _EPS) == bin_index and self.k[i] == k
                  and self.k_nom[i] == k_nom):
            x, y, h = self.point(self.end)
            self.s.append(self.end)
            self.x.append(x)
            self.y.append(y)
            self.h.append(h)
            self.k_nom.append(k_nom)
            self.k.append(k)
        self.end = s1

    def polyline(self, s_a: float, s_b: float, step_mm: float = 0.5) -> np.ndarray:
        """Points along the track from arc length ``s_a`` to ``s_b`` (mm), (N, 2)."""
        pts = []
        n = len(self.s)
        for i in range(n):
            a = max(self.s[i], s_a)
            b = min(self.s[i + 1] if i + 1 < n else self.end, s_b)
            if b <= a:
                continue
            m = max(1, int(math.ceil((b - a) / step_mm)))
            for j in range(m):
                x, y, _ = arc_point(self.x[i], self.y[i], self.h[i], self.k[i],
                                    a - self.s[i] + (b - a) * j / m)
                pts.append((x, y))
        x, y, _ = self.point(s_b)
        pts.append((x, y))
        return np.asarray(pts, dtype=float)


class NeedleSim:
    """The simulated needle; thread-safe through ``lock`` (share the bus lock)."""

    def __init__(self, config: NeedleConfig, phantom: PhantomConfig, insertion_axis: AxisSource,
                 rotation_axis: AxisSource, clock: Clock, lock: threading.RLock | None = None,
                 inclusions: tuple[ObstacleConfig, ...] = ()) -> None:
        self.config = config
        self.inclusions = tuple(inclusions)
        self.contacts: list[Contact] = []  # over the whole run, across placements
        self.min_clearance_mm: float | None = None if not self.inclusions else math.inf
        self.phantom = phantom
        self.insertion_axis = insertion_axis
        self.rotation_axis = rotation_axis
        self.clock = clock
        self.lock = lock or threading.RLock()
        self.kappa_per_mm = 1.0 / config.true_radius_mm
        self._side = 1.0 if config.bevel_at_zero == "left" else -1.0
        self._placement_rng = np.random.default_rng(config.seed)
        noise_rng = np.random.default_rng(config.seed + 1_000_003)
        self._noise = noise_rng.standard_normal(_NOISE_BINS) * config.curvature_noise_rel
        with self.lock:
            self.place(config.initial_entry_x_mm, config.initial_angle_deg)

    # ------------------------------------------------------------ placement
    def place(self, entry_x_mm: float, angle_deg: float) -> Placement:
        """Put the needle tip at the port (planned x and angle plus the seeded placement error).

        The depth is counted from the insertion axis's position now. Refused while the tip
        is inside the tissue.
        """
        if not (math.isfinite(entry_x_mm) and math.isfinite(angle_deg)):
            raise ValueError(f"placement must be finite, got x={entry_x_mm!r} angle={angle_deg!r}")
        if not 0.0 < angle_deg < 180.0:
            raise ValueError(f"insertion angle must point into the tissue (0..180 deg), got {angle_deg}")
        with self.lock:
            now = self.clock.now()
            if hasattr(self, "_s_tip"):
                self.update(now)
                if self._s_tip > _EPS:
                    raise NotReadyError(f"cannot place the needle: its tip is {self._s_tip:.2f} mm "
                                        f"inside the tissue")
            dx, da = self._placement_rng.standard_normal(2)
            x = float(entry_x_mm + dx * self.config.placement_sigma_x_mm)
            x = min(max(x, self.phantom.xmin_mm), self.phantom.xmax_mm)
            a = float(angle_deg + da * self.config.placement_sigma_angle_deg)
            a = min(max(a, 1.0), 179.0)
            self.placement = Placement(float(entry_x_mm), float(angle_deg), x, a)
            self._track = _Track(x, 0.0, math.radians(a))
            self._branches: list[np.ndarray] = []
            self._cut_mm = 0.0
            self._s_tip = 0.0
            self._wall = False
            self._touching: set[int] = set()  # inclusions the tip is within reach of now
            self._depth_ref = self.insertion_axis.physical_usteps(now)
            self._t = now
            self._depth = 0.0
            self._bevel_deg = self._bevel_at(now)
            return self.placement

    # ------------------------------------------------------------ kinematics
    def _depth_at(self, t: float) -> float:
        c = self.config
        return ((self.insertion_axis.physical_usteps(t) - self._depth_ref) * c.insertion_mm_per_ustep
                * c.insertion_sign)

    def _bevel_at(self, t: float) -> float:
        return self.rotation_axis.physical_usteps(t) * self.config.rotation_deg_per_ustep

    def nominal_curvature(self, bevel_deg: float) -> float:
        """Signed curvature (1/mm, + = counter-clockwise) for a bevel angle."""
        return self._side * self.kappa_per_mm * math.cos(math.radians(bevel_deg))

    def update(self, now: float | None = None) -> None:
        """Advance the needle to time ``now`` following both axes' motion since the last update."""
        with self.lock:
            t1 = self.clock.now() if now is None else now
            t0 = self._t
            if t1 <= t0:
                return
            c = self.config
            times = sorted({t0, t1, *self.insertion_axis.breakpoints(t0, t1),
                            *self.rotation_axis.breakpoints(t0, t1)})
            for a, b in zip(times[:-1], times[1:]):
                v_lin = max(abs(self.insertion_axis.physical_speed(a)),
                            abs(self.insertion_axis.physical_speed(b)))
                v_rot = max(abs(self.rotation_axis.physical_speed(a)),
                            abs(self.rotation_axis.physical_speed(b)))
                n = max(v_lin * (b - a) * c.insertion_mm_per_ustep / c.sample_step_mm,
                        v_rot * (b - a) * c.rotation_deg_per_ustep / c.sample_step_deg)
                n = int(min(max(1, math.ceil(n)), 1_000_000))
                for j in range(1, n + 1):
                    t = a + (b - a) * j / n
                    self._advance(self._depth_at(t), self._bevel_at(t))
            self._t = t1

    def _advance(self, depth_mm: float, bevel_deg: float) -> None:
        self._depth = depth_mm
        self._bevel_deg = bevel_deg
        target = max(0.0, depth_mm)
        tr = self._track
        if target <= self._s_tip:
            self._s_tip = target  # retraction: back along the track
            return
        k_nom = self.nominal_curvature(bevel_deg)
        # pushed with the bevel that cut the channel ahead: follow the channel
        while self._s_tip < target and self._s_tip < tr.end:
            i = tr.piece(self._s_tip + _EPS)
            if abs(tr.k_nom[i] - k_nom) > 1e-9:
                break
            piece_end = tr.s[i + 1] if i + 1 < len(tr.s) else tr.end
            self._s_tip = min(target, piece_end)
        if self._s_tip >= target:
            return
        if self._s_tip < tr.end:  # another bevel: a new branch from the tip
            self._branches.append(tr.polyline(self._s_tip, tr.end))
            tr.truncate(self._s_tip)
            self._wall = False
        if self._wall:
            return  # against the phantom wall: the axis pushes, the tip does not advance
        bin_mm = self.config.noise_bin_mm
        while self._s_tip < target:
            b = int(math.floor(self._s_tip / bin_mm + _EPS))
            seg_end = min(target, (b + 1) * bin_mm)
            k = float(k_nom * (1.0 + self._noise[b % _NOISE_BINS]))
            x0, y0, h0 = tr.point(self._s_tip)
            x1, y1, _ = arc_point(x0, y0, h0, k, seg_end - self._s_tip)
            if not self._inside(x1, y1):
                seg_end = self._boundary_length(x0, y0, h0, k, self._s_tip, seg_end)
                self._wall = True
            if seg_end > self._s_tip:
                if self.inclusions:
                    self._check_contacts(x0, y0, h0, k, self._s_tip, seg_end)
                tr.extend(seg_end, k_nom, k, b, bin_mm)
                self._cut_mm += seg_end - self._s_tip
                self._s_tip = seg_end
            if self._wall:
                return

    def _check_contacts(self, x0: float, y0: float, h0: float, k: float, s0: float, s1: float) -> None:
        """Record a :class:`Contact` for each inclusion the newly cut track ``s0..s1`` comes within
        half the needle's diameter of, once per approach (leaving and touching again is a new one)."""
        n = max(1, int(math.ceil((s1 - s0) / CONTACT_STEP_MM)))
        ds = np.linspace(0.0, s1 - s0, n + 1)[1:]
        if abs(k) < 1e-12:
            pts = np.column_stack([x0 + ds * math.cos(h0), y0 + ds * math.sin(h0)])
        else:
            h1 = h0 + k * ds
            pts = np.column_stack([x0 + (np.sin(h1) - math.sin(h0)) / k,
                                   y0 + (math.cos(h0) - np.cos(h1)) / k])
        reach = 0.5 * self.config.diameter_mm
        for i, inc in enumerate(self.inclusions):
            d = inclusion_distance_mm(inc, pts)
            so_far = math.inf if self.min_clearance_mm is None else self.min_clearance_mm
            self.min_clearance_mm = min(so_far, float(d.min()))
            near = d <= reach
            if not near.any():
                self._touching.discard(i)
                continue
            was = i in self._touching
            starts = np.flatnonzero(near & ~np.concatenate([[was], near[:-1]]))
            for j in starts:
                self.contacts.append(Contact(i, (float(pts[j, 0]), float(pts[j, 1])), float(s0 + ds[j]),
                                             self.clock.now()))
            if near[-1]:
                self._touching.add(i)
            else:
                self._touching.discard(i)

    def _inside(self, x: float, y: float) -> bool:
        p = self.phantom
        return -_EPS <= y <= p.depth_mm and p.xmin_mm <= x <= p.xmax_mm

    def _boundary_length(self, x0: float, y0: float, h0: float, k: float, s0: float, s1: float) -> float:
        lo, hi = s0, s1  # inside at lo, outside at hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            x, y, _ = arc_point(x0, y0, h0, k, mid - s0)
            if self._inside(x, y):
                lo = mid
            else:
                hi = mid
        return lo

    # ---------------------------------------------------------------- truth
    def truth(self) -> NeedleTruth:
        """The true state now (updates from the axes first)."""
        with self.lock:
            self.update()
            x, y, h = self._track.point(self._s_tip)
            pl = self.placement
            at_wall = self._wall and self._s_tip >= self._track.end - _EPS
            blocked = max(0.0, self._depth - self._s_tip) if at_wall else 0.0
            return NeedleTruth(
                tip_mm=(x, y), heading_deg=math.degrees(h), track_mm=self._track.polyline(0.0, self._s_tip),
                true_radius_mm=self.config.true_radius_mm, entry_mm=(pl.entry_x_mm, 0.0),
                angle_deg=pl.angle_deg, planned_entry_x_mm=pl.planned_entry_x_mm,
                planned_angle_deg=pl.planned_angle_deg, depth_mm=self._depth, inserted_mm=self._s_tip,
                bevel_deg=self._bevel_deg, curvature_per_mm=self.nominal_curvature(self._bevel_deg),
                at_boundary=at_wall, blocked_mm=blocked, cut_mm=self._cut_mm,
                branches_mm=tuple(self._branches), contacts=tuple(self.contacts),
                min_clearance_mm=self.min_clearance_mm,
            )

    def body_mm(self) -> np.ndarray:
        """The needle body in the tissue (entry to tip), (N, 2) mm, without a full truth copy."""
        with self.lock:
            self.update()
            return self._track.polyline(0.0, self._s_tip)
