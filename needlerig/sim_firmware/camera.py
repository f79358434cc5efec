"""Simulated camera: 640x480 BGR uint8 frames of the phantom seen from above.

Pose (tissue mm -> image px): u = u0 + (x cos r - y sin r) / s, v = v0 + (x sin r + y cos r) / s
with s = ``mm_per_px`` (0.4265 by default), (u0, v0) = ``origin_px`` (20, 40) and r =
``rotation_deg``. The picture: gel with texture and an illumination gradient, the air
above the surface and the container walls darker, the needle body as a dark anti-aliased
line ``needle_width_mm`` wide, the sheath at the port, optional target markers, and seeded
Gaussian sensor noise per frame.
"""
from __future__ import annotations

import math
import threading
from dataclasses import replace

import cv2
import numpy as np

from needlerig.sim_firmware.config import CameraConfig, PhantomConfig
from needlerig.sim_firmware.needle import NeedleSim

GEL_BGR = np.array([178.0, 196.0, 204.0], dtype=np.float32)
AIR_BGR = np.array([70.0, 72.0, 76.0], dtype=np.float32)
WALL_BGR = np.array([120.0, 128.0, 132.0], dtype=np.float32)
NEEDLE_BGR = np.array([38.0, 36.0, 34.0], dtype=np.float32)
SHEATH_BGR = np.array([150.0, 150.0, 156.0], dtype=np.float32)
TARGET_BGR = np.array([40.0, 40.0, 190.0], dtype=np.float32)


class SimCamera:
    """Renders frames from the needle's true state; ``frame()`` is the frame-source call."""

    def __init__(self, config: CameraConfig, needle: NeedleSim, phantom: PhantomConfig | None = None) -> None:
        self.config = config
        self.needle = needle
        self.phantom = phantom or needle.phantom
        self.clock = needle.clock
        r = math.radians(config.rotation_deg)
        s = config.mm_per_px
        #: 2x3 affine tissue mm -> px
        self.affine = np.array([[math.cos(r) / s, -math.sin(r) / s, config.origin_px[0]],
                                [math.sin(r) / s, math.cos(r) / s, config.origin_px[1]]])
        self._inverse = cv2.invertAffineTransform(self.affine)
        self._rng = np.random.default_rng(config.seed)
        self._background = self._render_background()
        self._sheath_key: object = None
        self._render_lock = threading.Lock()
        self._with_sheath = self._background
        self.frames = 0

    # ------------------------------------------------------------------ pose
    def mm_to_px(self, points_mm: np.ndarray | tuple[float, float]) -> np.ndarray:
        """Tissue (x, y) mm -> image (u, v) px; accepts (2,) or (N, 2)."""
        p = np.asarray(points_mm, dtype=float)
        return p @ self.affine[:, :2].T + self.affine[:, 2]

    def px_to_mm(self, points_px: np.ndarray | tuple[float, float]) -> np.ndarray:
        """Image (u, v) px -> tissue (x, y) mm; accepts (2,) or (N, 2)."""
        p = np.asarray(points_px, dtype=float)
        return p @ self._inverse[:, :2].T + self._inverse[:, 2]

    # ------------------------------------------------------------- rendering
    def _render_background(self) -> np.ndarray:
        c, ph = self.config, self.phantom
        h, w = c.height_px, c.width_px
        vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1)
        xy = self.px_to_mm(pts).reshape(h, w, 2)
        x, y = xy[..., 0], xy[..., 1]
        inside = (y >= 0) & (y <= ph.depth_mm) & (x >= ph.xmin_mm) & (x <= ph.xmax_mm)
        below = y > ph.depth_mm
        img = np.empty((h, w, 3), np.float32)
        img[:] = AIR_BGR
        img[below | ((y >= 0) & ~inside)] = WALL_BGR
        img[inside] = GEL_BGR
        # gel texture: smooth blotches plus fine grain
        coarse = self._rng.standard_normal((h // 8 + 1, w // 8 + 1)).astype(np.float32)
        coarse = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        coarse = cv2.GaussianBlur(coarse, (0, 0), 6.0)
        coarse /= max(float(coarse.std()), 1e-6)
        fine = cv2.GaussianBlur(self._rng.standard_normal((h, w)).astype(np.float32), (0, 0), 1.0)
        fine /= max(float(fine.std()), 1e-6)
        texture = (0.8 * coarse + 0.4 * fine) * c.texture_sigma
        img += (texture * inside)[..., None]
        # illumination: a linear gradient across the image and a soft vignette
        gx = (uu / w - 0.5)
        gy = (vv / h - 0.5)
        light = (1.0 + c.illumination_gradient * (0.7 * gx - 0.5 * gy)
                 - 0.25 * c.illumination_gradient * (gx**2 + gy**2) * 4)
        img *= light[..., None]
        if c.show_targets:
            for tx, ty in c.targets_mm:
                self._draw_disc(img, (tx, ty), c.target_radius_mm, TARGET_BGR)
        return img

    def _mask(self, draw, bbox_px: tuple[float, float, float, float]) -> tuple[np.ndarray, int, int] | None:
        """Anti-aliased coverage in [0, 1] of shapes drawn by ``draw(canvas, to_canvas)``."""
        c = self.config
        ss = c.supersample
        u0 = int(max(0, math.floor(bbox_px[0]) - 3))
        v0 = int(max(0, math.floor(bbox_px[1]) - 3))
        u1 = int(min(c.width_px, math.ceil(bbox_px[2]) + 3))
        v1 = int(min(c.height_px, math.ceil(bbox_px[3]) + 3))
        if u1 <= u0 or v1 <= v0:
            return None
        canvas = np.zeros(((v1 - v0) * ss, (u1 - u0) * ss), np.uint8)

        def to_canvas(px: np.ndarray) -> np.ndarray:
            return np.round((px - [u0, v0]) * ss * 16.0 + (ss * 16.0) / 2 - 8).astype(np.int32)

        draw(canvas, to_canvas)
        cov = cv2.resize(canvas, (u1 - u0, v1 - v0), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
        return cov, u0, v0

    @staticmethod
    def _blend(img: np.ndarray, mask: tuple[np.ndarray, int, int] | None, color: np.ndarray) -> None:
        if mask is None:
            return
        cov, u0, v0 = mask
        h, w = cov.shape
        region = img[v0:v0 + h, u0:u0 + w]
        region *= (1.0 - cov)[..., None]
        region += cov[..., None] * color

    def _draw_disc(self, img: np.ndarray, center_mm: tuple[float, float], radius_mm: float,
                   color: np.ndarray) -> None:
        c = self.config
        uv = self.mm_to_px(center_mm)
        r_px = radius_mm / c.mm_per_px
        ss = c.supersample

        def draw(canvas, to_canvas):
            cc = to_canvas(uv[None, :])[0]
            cv2.circle(canvas, (int(cc[0]), int(cc[1])), int(round(r_px * ss * 16)), 255, -1, cv2.LINE_8, 4)

        self._blend(img, self._mask(draw, (uv[0] - r_px, uv[1] - r_px, uv[0] + r_px, uv[1] + r_px)), color)

    def _draw_polyline(self, img: np.ndarray, pts_mm: np.ndarray, width_mm: float, color: np.ndarray) -> None:
        if len(pts_mm) < 2:
            return
        c = self.config
        px = self.mm_to_px(pts_mm)
        thickness = max(1, int(round(width_mm / c.mm_per_px * c.supersample)))
        half = width_mm / c.mm_per_px

        def draw(canvas, to_canvas):
            cv2.polylines(canvas, [to_canvas(px).reshape(-1, 1, 2)], False, 255, thickness, cv2.LINE_8, 4)

        bbox = (px[:, 0].min() - half, px[:, 1].min() - half, px[:, 0].max() + half, px[:, 1].max() + half)
        self._blend(img, self._mask(draw, bbox), color)

    def set_targets(self, targets_mm: list[tuple[float, float]] | tuple[tuple[float, float], ...]) -> None:
        """Replace the target markers drawn in the gel (tissue mm); re-renders the background."""
        pts = tuple((float(x), float(y)) for x, y in targets_mm)
        with self._render_lock:
            self.config = replace(self.config, targets_mm=pts)
            self._background = self._render_background()
            self._sheath_key = None

    def _sheath_background(self, entry_x_mm: float, angle_deg: float) -> np.ndarray:
        key = (entry_x_mm, angle_deg)
        if key != self._sheath_key:
            img = self._background.copy()
            a = math.radians(angle_deg)
            direction = np.array([math.cos(a), math.sin(a)])
            entry = np.array([entry_x_mm, 0.0])
            back = entry - self.config.sheath_length_mm * direction
            self._draw_polyline(img, np.stack([back, entry - 0.3 * direction]), self.config.sheath_width_mm,
                                SHEATH_BGR)
            self._with_sheath = img
            self._sheath_key = key
        return self._with_sheath

    def render(self, body_mm: np.ndarray, entry_x_mm: float, angle_deg: float) -> np.ndarray:
        """One frame (BGR uint8) with the needle body ``body_mm`` (N, 2) and the port's sheath."""
        c = self.config
        img = self._sheath_background(entry_x_mm, angle_deg).copy()
        # thick lines get round caps: end the drawn centre line half a width short of the
        # tip so that the visible needle ends at the true tip
        self._draw_polyline(img, _trim_end(body_mm, 0.5 * c.needle_width_mm), c.needle_width_mm, NEEDLE_BGR)
        if c.noise_sigma > 0:
            img += self._rng.standard_normal(img.shape, dtype=np.float32) * np.float32(c.noise_sigma)
        np.clip(img, 0.0, 255.0, out=img)
        self.frames += 1
        return img.astype(np.uint8)

    def frame(self) -> tuple[np.ndarray, float]:
        """(image BGR uint8 HxWx3, timestamp_s on the simulation clock) of the true state now."""
        with self.needle.lock:  # snapshot the state; render outside the lock
            t = self.clock.now()
            self.needle.update(t)
            body = self.needle.body_mm()
            placement = self.needle.placement
        with self._render_lock:
            return self.render(body, placement.entry_x_mm, placement.angle_deg), t


def _trim_end(pts_mm: np.ndarray, length_mm: float) -> np.ndarray:
    """The polyline ``pts_mm`` (N, 2) shortened by ``length_mm`` at its last point."""
    pts = np.asarray(pts_mm, dtype=float)
    if len(pts) < 2 or length_mm <= 0:
        return pts
    seg = np.hypot(*np.diff(pts, axis=0).T)
    from_end = np.cumsum(seg[::-1])
    if from_end[-1] <= length_mm:
        return pts[:1]
    k = int(np.searchsorted(from_end, length_mm))  # segments fully removed: k, partially: one
    i = len(pts) - 1 - k  # index of the end point of the segment cut
    excess = from_end[k] - length_mm  # length kept of segment (i-1 -> i)
    a, b = pts[i - 1], pts[i]
    cut = a + (b - a) * (excess / seg[i - 1])
    return np.vstack([pts[:i], cut[None, :]])
