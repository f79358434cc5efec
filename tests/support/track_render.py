"""An independent renderer of needle tracks made of several arcs (issue 21), for the tip detector.

Independent of needlerig.vision and needlerig.sim_firmware: its own arc chain, its own image
model. The track is a chain of arcs from a port (each ``(length_mm, curvature_per_mm)``, + =
counter-clockwise, as the bevel flips make it), drawn as a dark neutral line 0.71 mm wide with a
butt end, anti-aliased by the exact distance of 4x4 sub-samples to the centre line, over a
textured gel under an illumination gradient; optional red beads (shaded discs with a darker
rim), a pale inclusion and a faint abandoned channel (an earlier branch: the gel cut by the
needle, slightly darker). Reference = the same scene without the needle (and without the
channel when ``channel_in_reference`` is False). Tissue mm -> px: u = u0 + x / s, v = v0 + y / s.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class TrackScene:
    arcs: tuple[tuple[float, float], ...]
    port_x_mm: float = 100.0
    angle_deg: float = 90.0
    mm_per_px: float = 0.4265
    origin_px: tuple[float, float] = (20.0, 40.0)
    size: tuple[int, int] = (640, 480)
    needle_width_mm: float = 0.71
    beads_mm: tuple[tuple[float, float], ...] = ()
    #: how far (mm) each bead of ``beads_mm`` was pushed since the reference (the frame draws it
    #: there; the reference where it was)
    pushed_mm: tuple[tuple[float, float], ...] = ()
    bead_diameter_mm: float = 1.5
    inclusion: tuple[float, float, float] | None = None  # (x, y, r) mm
    channel: tuple[tuple[float, float], ...] = ()  # arcs of an earlier branch from the end of arcs[0]
    noise_sigma: float = 2.0
    seed: int = 0


def chain_points(port_x_mm: float, angle_deg: float, arcs, step_mm: float = 0.05,
                 start: tuple[float, float, float] | None = None) -> np.ndarray:
    """Points (N, 2) mm along the arc chain from the port (or from ``start``: x, y, heading rad)."""
    x, y, h = start if start is not None else (port_x_mm, 0.0, math.radians(angle_deg))
    pts = [(x, y)]
    for length, k in arcs:
        n = max(1, int(math.ceil(length / step_mm)))
        ds = length / n
        for _ in range(n):
            if abs(k) < 1e-12:
                x, y = x + ds * math.cos(h), y + ds * math.sin(h)
            else:
                h1 = h + k * ds
                x, y = x + (math.sin(h1) - math.sin(h)) / k, y - (math.cos(h1) - math.cos(h)) / k
                h = h1
            pts.append((x, y))
    return np.asarray(pts)


def end_pose(port_x_mm: float, angle_deg: float, arcs) -> tuple[float, float, float]:
    x, y, h = port_x_mm, 0.0, math.radians(angle_deg)
    for length, k in arcs:
        if abs(k) < 1e-12:
            x, y = x + length * math.cos(h), y + length * math.sin(h)
        else:
            h1 = h + k * length
            x, y = x + (math.sin(h1) - math.sin(h)) / k, y - (math.cos(h1) - math.cos(h)) / k
            h = h1
    return x, y, h


def _to_px(scene: TrackScene, mm: np.ndarray) -> np.ndarray:
    return np.column_stack([scene.origin_px[0] + mm[:, 0] / scene.mm_per_px,
                            scene.origin_px[1] + mm[:, 1] / scene.mm_per_px])


def _line_coverage(scene: TrackScene, pts_px: np.ndarray, half_w_px: float) -> np.ndarray:
    """4x4-supersampled coverage of a butt-ended thick polyline (distance of each sub-sample to the
    segments, counting only where it projects inside a segment or near a joint)."""
    w, h = scene.size
    cov = np.zeros((h, w), np.float32)
    u0 = max(int(pts_px[:, 0].min() - half_w_px - 3), 0)
    u1 = min(int(pts_px[:, 0].max() + half_w_px + 4), w)
    v0 = max(int(pts_px[:, 1].min() - half_w_px - 3), 0)
    v1 = min(int(pts_px[:, 1].max() + half_w_px + 4), h)
    if u1 <= u0 or v1 <= v0:
        return cov
    offs = (np.arange(4) + 0.5) / 4.0 - 0.5
    vv, uu = np.mgrid[v0:v1, u0:u1].astype(np.float64)
    a, b = pts_px[:-1], pts_px[1:]
    ab = b - a
    l2 = np.maximum((ab * ab).sum(1), 1e-12)
    acc = np.zeros(uu.shape)
    for ou in offs:
        for ov in offs:
            q = np.stack([(uu + ou).ravel(), (vv + ov).ravel()], 1)
            inside = np.zeros(len(q), bool)
            for i0 in range(0, len(a), 200):  # chunks of segments
                aa, bb, ll = a[i0:i0 + 200], ab[i0:i0 + 200], l2[i0:i0 + 200]
                rel = q[:, None, :] - aa[None]
                t = (rel * bb[None]).sum(2) / ll[None]
                ok_t = (t >= 0) & (t <= 1)
                d = np.hypot(*(rel - np.clip(t, 0, 1)[..., None] * bb[None]).transpose(2, 0, 1))
                inside |= ((d <= half_w_px) & ok_t).any(1)
                # joints: within the width of an interior vertex (no cap at the ends: butt ends)
            acc += inside.reshape(uu.shape)
    cov[v0:v1, u0:u1] = acc / 16.0
    return cov


def render_track(scene: TrackScene) -> dict:
    """{"reference", "frame" (BGR uint8), "port_px", "tip_px", "track_px"} of ``scene``."""
    rng = np.random.default_rng(scene.seed)
    w, h = scene.size
    tex = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), 1.5) * 4.0
    coarse = cv2.resize(rng.normal(0.0, 1.0, (h // 24 + 2, w // 24 + 2)).astype(np.float32), (w, h),
                        interpolation=cv2.INTER_CUBIC) * 5.0
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    light = 1.0 + 0.12 * (uu / w - 0.5) - 0.08 * (vv / h - 0.5)
    gel = np.array([176.0, 194.0, 203.0], np.float32)
    img = np.empty((h, w, 3), np.float32)
    img[:] = gel
    img += (tex + coarse)[..., None]
    above = (vv < scene.origin_px[1]).astype(np.float32)
    img *= (1.0 - 0.6 * above)[..., None]
    xmm = (uu - scene.origin_px[0]) * scene.mm_per_px
    ymm = (vv - scene.origin_px[1]) * scene.mm_per_px
    if scene.inclusion is not None:
        cx, cy, r = scene.inclusion
        d = np.hypot(xmm - cx, ymm - cy) - r
        cover = np.clip(0.5 - d / scene.mm_per_px, 0.0, 1.0)[..., None]
        img = img * (1 - cover) + cover * np.array([212.0, 220.0, 226.0], np.float32)
    gel_img = img

    def with_beads(beads) -> np.ndarray:
        out_img = gel_img
        for bx, by in beads:
            rho2 = ((xmm - bx) ** 2 + (ymm - by) ** 2) / (0.5 * scene.bead_diameter_mm) ** 2
            on = np.clip((1.0 - rho2) * 6.0, 0.0, 1.0)[..., None]
            shade = (0.55 + 0.45 * np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0)))[..., None]
            colour = shade * np.array([42.0, 45.0, 185.0], np.float32) + 40.0 * np.exp(-rho2 / 0.1)[..., None]
            out_img = out_img * (1 - on) + on * colour
        return out_img

    pushes = list(scene.pushed_mm) + [(0.0, 0.0)] * (len(scene.beads_mm) - len(scene.pushed_mm))
    img = with_beads(scene.beads_mm)
    now_img = with_beads([(bx + dx, by + dy) for (bx, by), (dx, dy) in zip(scene.beads_mm, pushes)])
    pts = chain_points(scene.port_x_mm, scene.angle_deg, scene.arcs, step_mm=0.25)
    pts_px = _to_px(scene, pts)
    half = 0.5 * scene.needle_width_mm / scene.mm_per_px
    channel_img, now_channel = img, now_img
    if scene.channel:
        start = end_pose(scene.port_x_mm, scene.angle_deg, scene.arcs[:1])
        ch = _to_px(scene, chain_points(0, 0, scene.channel, step_mm=0.25, start=start))
        c = cv2.GaussianBlur(_line_coverage(scene, ch, half), (0, 0), 0.6)[..., None]
        channel_img, now_channel = img * (1.0 - 0.12 * c), now_img * (1.0 - 0.12 * c)
    needle = cv2.GaussianBlur(_line_coverage(scene, pts_px, half), (0, 0), 0.6)[..., None]
    cur = now_channel * (1 - needle) + needle * np.array([36.0, 35.0, 33.0], np.float32)
    ref = channel_img if scene.channel else img

    def out(a: np.ndarray) -> np.ndarray:
        a = a * light[..., None] + rng.normal(0.0, scene.noise_sigma, a.shape).astype(np.float32)
        return np.clip(np.rint(a), 0, 255).astype(np.uint8)

    return {"reference": out(ref), "frame": out(cur), "port_px": tuple(map(float, pts_px[0])),
            "tip_px": tuple(map(float, pts_px[-1])), "track_px": pts_px,
            "into_tissue_px": (math.cos(math.radians(scene.angle_deg)),
                               math.sin(math.radians(scene.angle_deg)))}
