"""The port line from the image: the phantom's edge (gel/air boundary) against the board's y = 0.

The tissue frame a :class:`~needlerig.vision.lens.CameraModel` holds comes from the board's
confirmed placement. :func:`detect_port_line` finds the real edge in an image without the
board and reports where it lies in that frame, so a controller can check the placement or
correct the frame (:meth:`PortLine.corrected`).

Method: at tissue x every ``step_mm`` along the board-derived line y = 0, a brightness
profile is read across it, from y = -``search_mm`` (air) to +``search_mm`` (gel), through the
model (``mm_to_px``: the profile is straight in the tissue plane, whatever the lens does in
the image) on the slightly smoothed grey image. The edge is where the profile rises fastest
(dark air -> bright gel), to a fraction of a sample by a parabola through the derivative's
peak; a sample whose rise is weaker than ``min_step`` grey levels is skipped. A line
y = offset + tan(angle) (x - x_ref) is fitted to the edge points, dropping points more than
3 robust standard deviations off (the sheath, the needle, bubbles at the surface), and its
standard errors are reported: they are the statistical part of the accuracy only; the
model's own error on the plane (its ``rms_mm``, and more away from the board) comes on top.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from needlerig.errors import VisionError
from needlerig.vision.needle import to_gray


@dataclass(frozen=True)
class PortLine:
    """The detected edge in the model's tissue frame: y = offset_mm + tan(angle_deg) (x - x_ref_mm).

    ``rms_mm`` the edge points' scatter about the line, ``offset_sigma_mm`` /
    ``angle_sigma_deg`` the fit's standard errors, ``points`` used / ``rejected``,
    ``x_span_mm`` the range of x covered."""

    offset_mm: float
    angle_deg: float
    x_ref_mm: float
    rms_mm: float
    offset_sigma_mm: float
    angle_sigma_deg: float
    points: int
    rejected: int
    x_span_mm: tuple[float, float]

    def y_at(self, x_mm: float) -> float:
        return self.offset_mm + math.tan(math.radians(self.angle_deg)) * (x_mm - self.x_ref_mm)

    def correction_h(self) -> np.ndarray:
        """Rigid map (3x3) from the model's tissue frame to the frame whose y = 0 is the
        detected edge: rotated by -angle about the edge point at x_ref, the edge moved to
        y = 0; x is unchanged at x_ref."""
        a = -math.radians(self.angle_deg)
        c, s = math.cos(a), math.sin(a)
        p = np.array([self.x_ref_mm, self.offset_mm])
        rot = np.array([[c, -s], [s, c]])
        m = np.eye(3)
        m[:2, :2] = rot
        m[:2, 2] = np.array([self.x_ref_mm, 0.0]) - rot @ p
        return m

    def corrected(self, model: Any) -> Any:
        """``model`` (a CameraModel) with its plane moved so that the detected edge is y = 0."""
        return model.with_plane(self.correction_h() @ np.array(model.undist_to_mm_h))


def detect_port_line(image: np.ndarray, model: Any, *, x_range_mm: tuple[float, float] | None = None,
                     search_mm: float = 5.0, step_mm: float = 2.0, sample_mm: float = 0.05,
                     min_step: float = 20.0, min_points: int = 10) -> PortLine:
    """The gel/air edge near the model's y = 0 (see the module doc). ``x_range_mm`` limits
    the tissue x sampled (default: all of the line whose search band is inside the image)."""
    for name, v in (("search_mm", search_mm), ("step_mm", step_mm), ("sample_mm", sample_mm),
                    ("min_step", min_step)):
        if not (math.isfinite(v) and v > 0):
            raise VisionError(f"{name} must be a positive number, got {v!r}")
    gray = cv2.GaussianBlur(to_gray(image, "port-line image").astype(np.float32), (0, 0), 0.8)
    h, w = gray.shape
    if x_range_mm is None:
        xs = np.arange(-500.0, 1000.0, step_mm)
    else:
        x0, x1 = sorted(float(v) for v in x_range_mm)
        xs = np.arange(x0, x1 + 1e-9, step_mm)
    ys = np.arange(-search_mm, search_mm + 1e-9, sample_mm)
    grid = np.stack(np.broadcast_arrays(xs[:, None], ys[None, :]), axis=-1)  # (nx, ny, 2)
    px = model.mm_to_px(grid.reshape(-1, 2)).reshape(len(xs), len(ys), 2)
    inside = np.all((px[..., 0] >= 1) & (px[..., 0] <= w - 2) & (px[..., 1] >= 1) & (px[..., 1] <= h - 2),
                    axis=1)
    xs, px = xs[inside], px[inside]
    if len(xs) < min_points:
        raise VisionError(f"the port line y = 0 crosses the image over {len(xs)} samples only "
                          f"(need {min_points}): is the model for this camera?")
    prof = cv2.remap(gray, px[..., 0].astype(np.float32), px[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    deriv = np.gradient(prof, sample_mm, axis=1)  # grey levels per mm, into the tissue
    ex, ey = [], []
    n_band = max(int(round(1.0 / sample_mm)), 2)
    for k in range(len(xs)):
        d = deriv[k]
        i = int(np.argmax(d))
        if i < 1 or i >= len(d) - 1:
            continue
        lo = prof[k, max(i - 3 * n_band, 0):max(i - n_band, 1)]
        hi = prof[k, i + n_band:i + 3 * n_band]
        if len(lo) == 0 or len(hi) == 0 or float(np.median(hi) - np.median(lo)) < min_step:
            continue
        den = d[i - 1] - 2.0 * d[i] + d[i + 1]
        frac = 0.5 * (d[i - 1] - d[i + 1]) / den if den < 0 else 0.0
        ex.append(xs[k])
        ey.append(ys[i] + max(-0.5, min(0.5, frac)) * sample_mm)
    x_pts, y_pts = np.array(ex), np.array(ey)
    if len(x_pts) < min_points:
        raise VisionError(f"no phantom edge near y = 0: {len(x_pts)} edge points with a rise of at least "
                          f"{min_step:g} grey levels (need {min_points})")
    x_ref = float(np.median(x_pts))
    keep = np.ones(len(x_pts), bool)
    for _ in range(5):
        coef = np.polyfit(x_pts[keep] - x_ref, y_pts[keep], 1)
        res = y_pts - np.polyval(coef, x_pts - x_ref)
        sigma = max(1.4826 * float(np.median(np.abs(res[keep]))), 0.01)
        new = np.abs(res) <= 3.0 * sigma
        if new.sum() < min_points or np.array_equal(new, keep):
            break
        keep = new
    coef = np.polyfit(x_pts[keep] - x_ref, y_pts[keep], 1)
    res = y_pts[keep] - np.polyval(coef, x_pts[keep] - x_ref)
    n = int(keep.sum())
    rms = float(math.sqrt(float(np.mean(res * res))))
    s = float(math.sqrt(float(res @ res) / max(n - 2, 1)))
    xc = x_pts[keep] - x_ref
    sxx = float(np.sum((xc - xc.mean()) ** 2))
    slope_sigma = s / math.sqrt(sxx) if sxx > 0 else float("inf")
    offset_sigma = s * math.sqrt(1.0 / n + xc.mean() ** 2 / sxx) if sxx > 0 else float("inf")
    return PortLine(float(coef[1]), math.degrees(math.atan(float(coef[0]))), x_ref, rms, offset_sigma,
                    math.degrees(slope_sigma), n, int(len(x_pts) - n),
                    (float(x_pts[keep].min()), float(x_pts[keep].max())))
