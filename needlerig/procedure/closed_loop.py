"""Closed-loop geometry (pure): the needle body fitted to an observed track, and the ways to finish.

Frames and units: the tissue frame in mm (DESIGN.md) -- x along the tissue surface, y into the
tissue (depth, y > 0 inside), a port at (entry_x_mm, 0); headings and insertion angles
counter-clockwise from +x (``Pose.heading_rad`` in rad, ``angle_deg`` in deg); ``r`` /
``radius_mm`` the needle's arc radius (mm); arc and step lengths in mm. A ``Bevel`` is the side
the path curves to ("left" = counter-clockwise, planner.plan). Every
function here is a pure function of its arguments (numpy and the planner only: no I/O, no rig).

* :class:`BodyEstimate` and :func:`fit_body` - port x, insertion angle and radius that explain
  the observed track (Levenberg-Marquardt over the arc chain of the executed steps);
  :func:`body_points` - the modelled body as a polyline.
* :func:`replan_or_extend` - ``planner.replan`` from a body, inserting a little further first
  when no plan exists from where the tip is.
* :func:`finish_options` / :func:`z_options` - mid-course finishes (straight on, one flip,
  two flips) reaching a target from a pose.
* :func:`biased_first_arc` / :func:`biased_branch` - aim the first insertion, or a new branch's
  turning point, ``margin_mm`` to the inner side of a target so that a flip can correct outwards.
* :func:`roll_lag_deg` - the tip's roll lag (torsion) from two branches cut after rotating the
  hub +90 and -90 deg at one point (the calibration insertion).
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from needlerig.errors import PlanError
from needlerig.planner import Constraints, Step
from needlerig.planner.geometry import Pose, advance
from needlerig.planner.plan import Bevel, bevel_sign, flip


@dataclass(frozen=True)
class BodyEstimate:
    """Port x, insertion angle and radius that best explain the observed track (mm, deg)."""

    entry_x_mm: float
    angle_deg: float
    radius_mm: float
    rms_mm: float
    points: int

    def to_dict(self) -> dict[str, float]:
        """The journal/measurement ``fit`` form."""
        return {"entry_x_mm": self.entry_x_mm, "angle_deg": self.angle_deg, "radius_mm": self.radius_mm,
                "rms_mm": self.rms_mm, "points": self.points}

    @classmethod
    def from_dict(cls, d: Any) -> "BodyEstimate":
        """Inverse of :meth:`to_dict` (``rms_mm`` and ``points`` default to 0)."""
        return cls(float(d["entry_x_mm"]), float(d["angle_deg"]), float(d["radius_mm"]),
                   float(d.get("rms_mm", 0.0)), int(d.get("points", 0)))


#: insertions past a reached target (mm) tried when the rest cannot be planned from the body as it is
EXTENSIONS_MM = (0.5, 1.0, 2.0, 3.0, 5.0, 8.0)


def replan_or_extend(args: tuple, remaining: dict[int, tuple[float, float]], constraints: Constraints,
                     **band: Any) -> tuple[list[Step], float]:
    """``planner.replan`` from the body of ``args`` = (entry, angle, bevel, executed, radius); if
    no plan exists (a turning point would lie just beyond the tip), insert a little further
    first (EXTENSIONS_MM) and plan from there. ``band``: replan's continuation keywords
    (``approach_tol_mm``, ``band``). Returns (steps, added damage mm)."""
    from needlerig.planner.replan import replan

    entry, angle, bevel0, executed, r = args
    try:
        rp = replan(entry, angle, bevel0, list(executed), r, remaining, constraints=constraints, **band)
        return list(rp.steps), float(rp.added_damage_mm)
    except PlanError as exc:
        first = exc
    for e in EXTENSIONS_MM:
        ext = Step("insert", length_mm=e, target=None)
        try:
            rp = replan(entry, angle, bevel0, list(executed) + [ext], r, remaining, constraints=constraints,
                        **band)
        except PlanError:
            continue
        return [ext, *rp.steps], e + float(rp.added_damage_mm)
    raise first


def arc_centre(pose: Pose, bevel: Bevel, r: float) -> np.ndarray:
    """Centre (tissue mm) of the circle of radius ``r`` the needle follows from ``pose`` with ``bevel``."""
    s = bevel_sign(bevel)
    return np.array([pose.x - s * r * math.sin(pose.heading_rad),
                     pose.y + s * r * math.cos(pose.heading_rad)])


def _along(pose: Pose, bevel: Bevel, r: float, point: np.ndarray) -> float:
    """Arc length from ``pose`` (moving with ``bevel``) to the angular position of ``point`` (0..2 pi r)."""
    c = arc_centre(pose, bevel, r)
    s = bevel_sign(bevel)
    phi0 = math.atan2(pose.y - c[1], pose.x - c[0])
    phi = math.atan2(point[1] - c[1], point[0] - c[0])
    return r * ((s * (phi - phi0)) % (2 * math.pi))


def body_points(entry_x_mm: float, angle_deg: float, bevel: Bevel, steps: list[Step], radius_mm: float,
                spacing_mm: float = 0.5) -> np.ndarray:
    """The modelled needle body (N, 2) mm from the port to the tip after ``steps``."""
    from needlerig.planner.replan import body_after

    body, _ = body_after((entry_x_mm, 0.0), angle_deg, bevel, steps, radius_mm)
    pts = [np.array([[entry_x_mm, 0.0]])]
    for start, b, length in body:
        n = max(int(math.ceil(length / spacing_mm)), 1)
        s = np.linspace(0.0, length, n + 1)[1:]
        k = bevel_sign(b) / radius_mm
        h = start.heading_rad
        pts.append(np.column_stack([start.x + (np.sin(h + k * s) - math.sin(h)) / k,
                                    start.y - (np.cos(h + k * s) - math.cos(h)) / k]))
    return np.vstack(pts)


def _polyline_distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance (mm) of each point to a polyline."""
    a, b = line[:-1], line[1:]
    ab = b - a
    L2 = np.maximum((ab * ab).sum(axis=1), 1e-12)
    ap = points[:, None, :] - a[None, :, :]
    t = np.clip((ap * ab[None]).sum(axis=2) / L2[None], 0.0, 1.0)
    proj = a[None] + t[..., None] * ab[None]
    d = np.hypot(points[:, None, 0] - proj[..., 0], points[:, None, 1] - proj[..., 1])
    return d.min(axis=1)


#: fit_body: track points shallower than this (tissue y, mm) are left out (the sheath at the port)
FIT_SKIP_DEPTH_MM = 1.5
#: fit_body: at most this many track points are fitted (evenly thinned: the fit's cost is linear in them)
FIT_MAX_POINTS = 160
#: fit_body: Levenberg-Marquardt's numeric Jacobian steps (port x mm, angle deg, radius mm), its
#: damping bounds, tries per iteration, and the step below which it has converged
FIT_JACOBIAN_STEPS = (1e-4, 1e-4, 1e-3)
FIT_DAMPING = (1e-3, 1e-9)  # (initial, smallest)
FIT_TRIES = 8
FIT_CONVERGED = (1e-5, 1e-5, 1e-4)
#: fit_body: the smallest radius (mm) a trial step may take
FIT_MIN_RADIUS_MM = 1.0


def fit_body(track_mm: np.ndarray, tip_mm: tuple[float, float], steps: list[Step], bevel: Bevel,
             prior: BodyEstimate, *, radius_prior_mm: float, tip_weight: float = 1.0,
             prior_sigma: tuple[float, float, float] = (3.0, 3.0, 0.15),
             iterations: int = 30) -> BodyEstimate:
    """Least-squares port x, angle and radius of the arc chain ``steps`` through the observed
    track (distances of track points to the model body) and tip (model tip vs measured),
    with weak priors (sigma: mm, deg, relative radius). Levenberg-Marquardt, numeric Jacobian.
    ``tip_weight`` 1: the tip counts as a track point (at a target a pushed bead under it can
    shift it some tenths of a mm; at 4 such a tip bent the fitted radius 6 % off and left the
    remaining targets unreachable on the harsh world's tuning seeds 0, 5, 30 and 31), the finish
    takes the tip's pose from the track near it (``local_tip_pose``)."""
    from needlerig.planner.steps import simulate

    pts = np.asarray(track_mm, dtype=float)
    pts = pts[pts[:, 1] > FIT_SKIP_DEPTH_MM]  # the sheath region at the port is unreliable
    if len(pts) > FIT_MAX_POINTS:
        pts = pts[np.linspace(0, len(pts) - 1, FIT_MAX_POINTS).astype(int)]
    tip = np.asarray(tip_mm, dtype=float)
    p0 = np.array([prior.entry_x_mm, prior.angle_deg, prior.radius_mm])
    sig = np.array([prior_sigma[0], prior_sigma[1], prior_sigma[2] * radius_prior_mm])
    anchor = np.array([prior.entry_x_mm, prior.angle_deg, radius_prior_mm])

    def residuals(p: np.ndarray) -> np.ndarray:
        x, a, r = float(p[0]), float(p[1]), float(p[2])
        line = body_points(x, a, bevel, steps, r)
        d = _polyline_distance(pts, line) if len(pts) else np.zeros(0)
        pose, _ = simulate((x, 0.0), a, bevel, steps, r)[-1]
        return np.concatenate([d, tip_weight * (np.array([pose.x, pose.y]) - tip), (p - anchor) / sig])

    p = p0.copy()
    f = residuals(p)
    cost = float(f @ f)
    lam, lam_min = FIT_DAMPING
    steps_h = np.array(FIT_JACOBIAN_STEPS)
    for _ in range(iterations):
        J = np.empty((len(f), 3))
        for j in range(3):
            q = p.copy()
            q[j] += steps_h[j]
            J[:, j] = (residuals(q) - f) / steps_h[j]
        A, g = J.T @ J, J.T @ f
        improved = False
        for _ in range(FIT_TRIES):
            try:
                delta = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), g)
            except np.linalg.LinAlgError:
                break
            q = p + delta
            if q[2] <= FIT_MIN_RADIUS_MM:
                lam *= 10
                continue
            fq = residuals(q)
            cq = float(fq @ fq)
            if cq < cost:
                p, f, cost, lam, improved = q, fq, cq, max(lam / 10, lam_min), True
                break
            lam *= 10
        if not improved or np.all(np.abs(delta) < np.array(FIT_CONVERGED)):
            break
    d = f[: len(pts)]
    rms = float(math.sqrt(float(d @ d) / max(len(d), 1)))
    return BodyEstimate(float(p[0]), float(p[1]), float(p[2]), rms, int(len(pts)))


#: local_tip_pose: the track points this far (mm along the track) behind the tip are fitted...
LOCAL_FIT_MM = 15.0
#: ... leaving out the last LOCAL_TIP_SKIP_MM (the tip's own detection) and needing this many points
LOCAL_TIP_SKIP_MM = 0.5
LOCAL_MIN_POINTS = 12
#: the local pose replaces the body's only within these of it (mm, deg): else something is wrong
LOCAL_MAX_SHIFT_MM = 1.0
LOCAL_MAX_TURN_DEG = 5.0


def local_tip_pose(track_mm: np.ndarray, tip_mm: tuple[float, float], bevel: Bevel, r: float,
                   prior: Pose, branch_mm: float) -> Pose | None:
    """The tip's pose from the track near it: a circle of radius ``r`` (the needle's) fitted to the
    points up to LOCAL_FIT_MM (and at most ``branch_mm``, the present branch's length) behind the
    measured tip, its tangent at the tip. A body fitted with one radius to the whole track
    explains the track as a whole, but where the curvature varies along it (a few % in gel) its
    heading at the tip is off by up to a degree or two, which a finish inserted blind turns into a
    lateral miss of a few tenths of a mm; the track just behind the tip shows the heading there.
    None (use ``prior``, the body's tip) when too few points or the result is far from ``prior``."""
    pts = np.asarray(track_mm, dtype=float).reshape(-1, 2)
    tip = np.asarray(tip_mm, dtype=float)
    length = min(LOCAL_FIT_MM, float(branch_mm))
    if len(pts) < LOCAL_MIN_POINTS or length <= 2 * LOCAL_TIP_SKIP_MM:
        return None
    # arc length back from the tip along the polyline (the track runs from the port to the tip)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    back = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]]) + float(np.hypot(*(pts[-1] - tip)))
    near = pts[(back > LOCAL_TIP_SKIP_MM) & (back < length)]
    if len(near) < LOCAL_MIN_POINTS:
        return None
    c = arc_centre(prior, bevel, r)
    for _ in range(20):  # Gauss-Newton on the centre, the radius held
        v = near - c
        d = np.hypot(v[:, 0], v[:, 1])
        res = d - r
        jac = -v / d[:, None]
        try:
            delta = -np.linalg.solve(jac.T @ jac, jac.T @ res)
        except np.linalg.LinAlgError:
            return None
        c = c + delta
        if float(np.hypot(*delta)) < 1e-9:
            break
    u = tip - c
    u = u / max(float(np.hypot(*u)), 1e-12)
    at = c + r * u
    heading = math.atan2(u[1], u[0]) + bevel_sign(bevel) * 0.5 * math.pi
    turn = math.degrees((heading - prior.heading_rad + math.pi) % (2 * math.pi) - math.pi)
    shift = float(np.hypot(at[0] - prior.x, at[1] - prior.y))
    if shift > LOCAL_MAX_SHIFT_MM or abs(turn) > LOCAL_MAX_TURN_DEG:
        return None
    return Pose(float(at[0]), float(at[1]), prior.heading_rad + math.radians(turn))


def _signed_along(pose: Pose, bevel: Bevel, r: float, point: np.ndarray) -> float:
    """Arc length from ``pose`` to the angular position of ``point``, in (-pi r, pi r] (negative: behind)."""
    a = _along(pose, bevel, r, point)
    return a - 2 * math.pi * r if a > math.pi * r else a


def finish_options(pose: Pose, bevel: Bevel, r: float, target: tuple[float, float], *,
                   max_back_mm: float = 0.0) -> list[tuple[float, list[Step]]]:
    """Ways to finish an insertion from ``pose`` at ``target``: (miss_mm, steps) pairs.

    Always "straight on" to the target's angular position on the present circle (missing by
    its distance from that circle). When the target lies outside the present circle, also
    each short S-curve: one flip on a circle of radius r tangent to the present one through
    the target -- the flip point ahead (insert s1, rotate, insert s2) or up to
    ``max_back_mm`` behind the tip on the track (retract, rotate, insert s2)."""
    T = np.asarray(target, dtype=float)
    c1 = arc_centre(pose, bevel, r)
    d1 = float(np.hypot(*(T - c1)))
    out: list[tuple[float, list[Step]]] = []
    along = _signed_along(pose, bevel, r, T)
    if along > 0:
        out.append((abs(d1 - r), [Step("insert", length_mm=along)]))
    if not r < d1 <= 3 * r:
        return out
    # circle C2 (radius r, other side) through T, tangent to C1: |c2 - c1| = 2r, |c2 - T| = r
    u = (T - c1) / d1
    a = (3 * r * r + d1 * d1) / (2 * d1)
    h2 = 4 * r * r - a * a
    if h2 < 0:
        return out
    perp = np.array([-u[1], u[0]])
    for sgn in (1.0, -1.0):
        c2 = c1 + a * u + sgn * math.sqrt(h2) * perp
        F = 0.5 * (c1 + c2)
        s1 = _signed_along(pose, bevel, r, F)
        pf = advance(pose, s1, r, bevel)
        s2 = _along(pf, flip(bevel), r, T)
        if not 1e-6 < s2 < 0.5 * math.pi * r:
            continue
        if s1 >= 0:
            steps = ([Step("insert", length_mm=s1)] if s1 > 1e-6 else []) + [Step("rotate", angle_deg=180.0)]
        elif -s1 <= max_back_mm:
            steps = [Step("retract", length_mm=-s1), Step("rotate", angle_deg=180.0)]
        else:
            continue
        out.append((0.0, steps + [Step("insert", length_mm=s2)]))
    return out


def z_options(pose: Pose, bevel: Bevel, r: float, target: tuple[float, float], *, samples: int = 40,
              keep: int = 8) -> list[tuple[float, list[Step]]]:
    """Two-flip finishes (insert s1, rotate, insert s2, rotate, insert s3) reaching ``target``:
    a sideways shift of the path whose arrival heading depends on where the first flip is.
    Returns up to ``keep`` of them as (heading change from the straight-on arc, rad; steps),
    spread over the flip positions, the one closest to the straight-on heading first."""
    T = np.asarray(target, dtype=float)
    along = _signed_along(pose, bevel, r, T)
    if along <= 1.0:
        return []
    h_ref = advance(pose, along, r, bevel).heading_rad
    other = flip(bevel)
    found: list[tuple[float, float, list[Step]]] = []
    for s1 in np.linspace(0.0, along, samples):
        f1 = advance(pose, float(s1), r, bevel)
        c2 = arc_centre(f1, other, r)
        d = float(np.hypot(*(T - c2)))
        if not r < d <= 3 * r:
            continue
        u = (T - c2) / d
        a = (3 * r * r + d * d) / (2 * d)
        h2 = 4 * r * r - a * a
        if h2 < 0:
            continue
        perp = np.array([-u[1], u[0]])
        for sgn in (1.0, -1.0):
            c3 = c2 + a * u + sgn * math.sqrt(h2) * perp
            F2 = 0.5 * (c2 + c3)
            s2 = _along(f1, other, r, F2)
            if not 1e-3 < s2 < 0.25 * math.pi * r:
                continue
            f2 = advance(f1, s2, r, other)
            s3 = _along(f2, bevel, r, T)
            if not 1e-3 < s3 < 0.5 * math.pi * r:
                continue
            end = advance(f2, s3, r, bevel)
            dh = (end.heading_rad - h_ref + math.pi) % (2 * math.pi) - math.pi
            steps = ([Step("insert", length_mm=float(s1))] if s1 > 1e-6 else []) + [
                Step("rotate", angle_deg=180.0), Step("insert", length_mm=s2),
                Step("rotate", angle_deg=180.0), Step("insert", length_mm=s3)]
            found.append((abs(dh), float(s1), steps))
    if not found:
        return []
    found.sort(key=lambda f: f[1])
    pick = {0, len(found) - 1, int(np.argmin([f[0] for f in found]))}
    pick.update(int(i) for i in np.linspace(0, len(found) - 1, keep).round())
    chosen = sorted((found[i] for i in pick), key=lambda f: f[0])[:keep + 1]
    return [(f[0], f[2]) for f in chosen]


def inner_aim(pose: Pose, bevel: Bevel, r: float, finish: list[Step], target: tuple[float, float],
              margin_mm: float) -> tuple[float, float]:
    """``target`` moved ``margin_mm`` towards the centre of the arc on which ``finish`` (insertions
    and rotations from ``pose``) arrives at it: a finish aimed there passes inside the target, where
    a flip at the next look corrects outwards (none corrects inwards)."""
    p, b = pose, bevel
    for st in finish:
        if st.op == "insert":
            p = advance(p, float(st.length_mm or 0.0), r, b)
        elif st.op == "rotate":
            b = flip(b)
        else:
            raise ValueError(f"inner_aim: a finish of insertions and rotations only, got {st.op}")
    c = arc_centre(p, b, r)
    T = np.asarray(target, dtype=float)
    d = float(np.hypot(*(c - T)))
    u = (c - T) / d if d > 1e-9 else np.zeros(2)
    return float(T[0] + margin_mm * u[0]), float(T[1] + margin_mm * u[1])


def grid_roots(f: Callable[[float], float], lo: float, hi: float, samples: int,
               iterations: int = 50) -> list[float]:
    """Every root of ``f`` on [lo, hi] that a sign change between ``samples`` evenly spaced
    points brackets, each refined by ``iterations`` bisections (in increasing order)."""
    grid = np.linspace(lo, hi, samples)
    vals = [f(float(x)) for x in grid]
    roots = []
    for i in range(len(grid) - 1):
        if vals[i] == 0 or vals[i] * vals[i + 1] < 0:
            x0, x1, f0 = float(grid[i]), float(grid[i + 1]), vals[i]
            for _ in range(iterations):
                m = 0.5 * (x0 + x1)
                fm = f(m)
                if f0 * fm <= 0:
                    x1 = m
                else:
                    x0, f0 = m, fm
            roots.append(0.5 * (x0 + x1))
    return roots


def biased_first_arc(entry_mm: tuple[float, float], angle_deg: float, bevel: Bevel, r: float,
                      target: tuple[float, float], margin_mm: float) -> tuple[float, float]:
    """Insertion angle whose arc from the port passes ``margin_mm`` inside ``target`` (so that
    the target lies outside it, correctable by a flip), and the arc length to the target's
    angular position on it. Falls back to the planned angle if no such angle is near."""
    T = np.asarray(target, dtype=float)

    def gap(a: float) -> float:
        pose = Pose(entry_mm[0], entry_mm[1], math.radians(a))
        return float(np.hypot(*(T - arc_centre(pose, bevel, r)))) - r - margin_mm

    roots = grid_roots(gap, angle_deg - 10.0, angle_deg + 10.0, 81)
    best = min(roots, key=lambda a: abs(a - angle_deg)) if roots else None
    if best is None or not 0.0 < best < 180.0:
        best = angle_deg
    pose = Pose(entry_mm[0], entry_mm[1], math.radians(best))
    return float(best), _along(pose, bevel, r, T)


def new_branch(steps: list[Step]) -> int | None:
    """Index of the insertion that starts a new branch at the head of ``steps`` (retract,
    [rotate,] insert to a target), or None."""
    if len(steps) >= 2 and steps[0].op == "retract":
        i = 2 if steps[1].op == "rotate" else 1
        if i < len(steps) and steps[i].op == "insert" and steps[i].target is not None:
            return i
    return None


def biased_branch(args: tuple, steps: list[Step], target: tuple[float, float], margin_mm: float, *,
                  window_mm: float = 15.0, min_turn_y_mm: float = -math.inf) -> list[Step] | None:
    """The new branch at the head of ``steps`` (:func:`new_branch`) with its turning point moved
    along the track so that its arc passes ``margin_mm`` inside ``target`` (the target then lies
    outside the arc, where a flip near the end corrects outwards); the insertion ends at the
    target's angular position. The turning point moves at most ``window_mm`` and stays at
    tissue y >= ``min_turn_y_mm``; the rest of ``steps`` is kept. None if there is no such
    turning point (or ``steps`` start no branch)."""
    from needlerig.planner.steps import depth_after, simulate

    head = new_branch(steps)
    if head is None:
        return None
    entry, angle, bevel0, executed, r = args
    turn = steps[1:head]  # [rotate] or []
    T = np.asarray(target, dtype=float)
    depth = depth_after(executed)
    back0 = float(steps[0].length_mm or 0.0)

    def at(back: float) -> tuple[Pose, Bevel]:
        return simulate(entry, angle, bevel0, [*executed, Step("retract", length_mm=back), *turn], r)[-1]

    def gap(back: float) -> float:
        pose, bevel = at(back)
        return float(np.hypot(*(T - arc_centre(pose, bevel, r)))) - r - margin_mm

    lo, hi = max(1e-3, back0 - window_mm), min(depth - 1e-3, back0 + window_mm)
    if not hi > lo:
        return None
    for back in sorted(grid_roots(gap, lo, hi, 61), key=lambda b: abs(b - back0)):
        pose, bevel = at(back)
        if pose.y < min_turn_y_mm:
            continue
        length = _along(pose, bevel, r, T)
        if not 0.0 < length < 0.5 * math.pi * r:
            continue
        return [Step("retract", length_mm=back), *turn,
                Step("insert", length_mm=length, target=steps[head].target), *steps[head + 1:]]
    return None


#: roll_lag_deg: branch points nearer the turning point than this (mm, along the tangent) are left
#: out, and those nearer the tip than LAG_TIP_SKIP_MM (the tip's own detection bends the track's end)
LAG_SKIP_MM = 1.0
LAG_TIP_SKIP_MM = 2.0


def branch_offsets(track_mm: np.ndarray, turn_mm: tuple[float, float], heading_rad: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Along-tangent (s) and left-lateral (n) offsets (mm) of the track points ahead of the turning
    point ``turn_mm`` (tangent heading ``heading_rad``): those with LAG_SKIP_MM < s < the farthest
    less LAG_TIP_SKIP_MM."""
    p = np.asarray(track_mm, dtype=float).reshape(-1, 2) - np.asarray(turn_mm, dtype=float)
    t = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    n = np.array([-t[1], t[0]])
    s, lat = p @ t, p @ n
    keep = (s > LAG_SKIP_MM) & (s < s.max(initial=0.0) - LAG_TIP_SKIP_MM)
    return s[keep], lat[keep]


def camera_centre_mm(camera_matrix: Any, undist_to_mm_h: Any) -> tuple[float, float, float]:
    """The camera's centre over the phantom plane (tissue x, y mm) and its height above it (mm),
    from the lens K and the plane's homography undistorted px -> tissue mm (H^-1 = s K [r1 r2 t])."""
    k = np.asarray(camera_matrix, dtype=float)
    m = np.linalg.solve(k, np.linalg.inv(np.asarray(undist_to_mm_h, dtype=float)))
    m = m * (math.copysign(1.0, m[2, 2]) / float(np.linalg.norm(m[:, 0])))  # the plane in front
    r1, r2, t = m[:, 0], m[:, 1], m[:, 2]
    r = np.column_stack([r1, r2, np.cross(r1, r2)])
    c = -r.T @ t
    return float(c[0]), float(c[1]), float(abs(c[2]))


#: roll_lag_deg: fit a cubic term per branch too (the lag released along the branch)
LAG_CUBIC = True


def _lag_fit(branches: list[tuple[np.ndarray, np.ndarray]], radius_mm: float) -> list[float]:
    rows, ys = [], []
    for i, (s, n) in enumerate(branches):
        cols = np.zeros((len(s), 2 + 2 * len(branches)))
        cols[:, 0] = 1.0
        cols[:, 1] = s
        a = np.clip(s, 0.0, 0.999 * radius_mm)
        cols[:, 2 + 2 * i] = 2.0 * radius_mm * (radius_mm - np.sqrt(radius_mm ** 2 - a * a))  # circle
        cols[:, 3 + 2 * i] = s ** 3 if LAG_CUBIC else 0.0
        rows.append(cols)
        ys.append(n)
    coef, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(ys), rcond=None)
    return [math.degrees(math.asin(min(1.0, max(-1.0, 2.0 * coef[2 + 2 * i] * radius_mm))))
            for i in range(len(branches))]


def roll_lag_deg(branches: list[np.ndarray], turn_mm: tuple[float, float], heading_rad: float,
                 radius_mm: float, side: float = 1.0,
                 camera_mm: tuple[float, float, float] | None = None) -> tuple[float, float]:
    """The tip's roll lag (deg) behind the hub after a rotation, from the tracks of two branches cut
    from the turning point ``turn_mm`` (heading ``heading_rad``) after the hub turned from the
    bevel curving to ``side`` (+1 left, -1 right) by +90 deg and then by -180 deg (to -90).

    With no lag the bevel faces out of the plane on both branches and they run straight in it;
    a tip lagging by L bends each towards ``side`` with the in-plane curvature sin(L) / r
    (first order in L, unlike the cos(L) of a lagging flip). The branches leave the plane to
    opposite sides by about s^2 / 2r, which the camera sees displaced by the parallax
    (p - C) z / H (``camera_mm`` = the camera centre C over the plane and its height H): each
    branch's points are put back for either side out of the plane (which way the hub's +90 deg
    turns the bevel is not known) and the side on which the branches agree is taken; without
    ``camera_mm`` the parallax (opposite on the two branches) cancels only in their mean.
    Least squares n = a + b s + c2_i q(s) + c3_i s^3 (common errors of the turning point a and of
    its tangent b; q(s) = 2 r (r - sqrt(r^2 - s^2)), s^2 on a circle; c3 the lag released along
    the branch); L_i = asin(2 c2_i r). Returns (the mean lag, half the two branches'
    difference) in deg. ValueError if a branch has fewer than 8 points beyond the turning point."""
    t = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    for i, tr in enumerate(branches):
        s, _ = branch_offsets(tr, turn_mm, heading_rad)
        if len(s) < 8:
            raise ValueError(f"torsion branch {i + 1}: only {len(s)} track points beyond the turning point")
    hypotheses = [0.0] if camera_mm is None else [1.0, -1.0]
    best: tuple[float, float] | None = None
    for sign in hypotheses:
        data = []
        for i, tr in enumerate(branches):
            p = np.asarray(tr, dtype=float).reshape(-1, 2)
            if sign:
                cx, cy, height = camera_mm  # type: ignore[misc]
                c = np.array([cx, cy])
                seen = p
                for _ in range(4):  # fixed point: the height from where the point really is
                    a = np.clip((p - np.asarray(turn_mm)) @ t, 0.0, 0.999 * radius_mm)
                    z = radius_mm - np.sqrt(radius_mm ** 2 - a * a)  # a circle out of the plane
                    z = z * (sign if i % 2 == 0 else -sign)
                    p = c + (seen - c) * ((height - z) / height)[:, None]
            s, n = branch_offsets(p, turn_mm, heading_rad)
            data.append((s, side * n))
        lags = _lag_fit(data, radius_mm)
        out = (float(np.mean(lags)), float(0.5 * (max(lags) - min(lags))))
        if best is None or out[1] < best[1]:
            best = out
    assert best is not None
    return best


__all__ = ["EXTENSIONS_MM", "BodyEstimate", "arc_centre", "biased_branch", "biased_first_arc", "body_points",
           "branch_offsets", "camera_centre_mm", "finish_options", "fit_body", "grid_roots", "new_branch",
           "inner_aim", "local_tip_pose", "replan_or_extend", "roll_lag_deg", "z_options"]
