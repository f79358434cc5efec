"""An independent renderer of camera frames of the phantom with a needle, for vision tests.

Independent of needlerig.vision and of needlerig.sim_firmware.camera: its own geometry and
its own image model, so that the detector is not tested against its own assumptions.

Image model (BGR uint8, u right, v down, pixel centres at integer coordinates): a textured
gel (static texture, same in both frames) under an illumination gradient, a darker band
above the tissue surface, a sheath (dark, 5 px wide bar) on the insertion line outside the
tissue and the needle (0.71 mm wide, butt-ended, darkening by ``needle_contrast``) on its
circular arc from the port, blurred by a Gaussian PSF; the current frame may have a
different illumination, small dark bubbles not touching the needle, and independent sensor
noise. Tissue mm -> px: u = origin_u + x / mm_per_px, v = origin_v + y / mm_per_px.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class NeedleScene:
    """What to render. Lengths in mm, angles in degrees counter-clockwise from tissue +x."""

    radius_mm: float = 150.0
    length_mm: float = 70.0
    port_x_mm: float = 60.0
    insertion_angle_deg: float = 60.0
    bevel: str = "left"
    mm_per_px: float = 0.4265
    origin_px: tuple[float, float] = (20.0, 40.0)
    size: tuple[int, int] = (640, 480)  # width, height
    needle_width_mm: float = 0.71
    needle_contrast: float = 0.55
    psf_sigma_px: float = 0.6
    noise_sigma: float = 3.0
    illumination_change: float = 0.0
    bubbles: int = 0
    seed: int = 0


@dataclass(frozen=True)
class RenderedPair:
    """A reference frame (no needle inserted), a current frame and the truth in px."""

    reference: np.ndarray
    frame: np.ndarray
    port_px: tuple[float, float]
    tip_px: tuple[float, float]
    track_px: np.ndarray  # (N, 2) dense truth centreline from the port to the tip
    center_px: tuple[float, float]
    radius_px: float


def arc_point_mm(scene: NeedleScene, s_mm: np.ndarray | float) -> np.ndarray:
    """Tissue-frame point(s) at arc length ``s_mm`` from the port."""
    k = (1.0 if scene.bevel == "left" else -1.0) / scene.radius_mm
    h = math.radians(scene.insertion_angle_deg)
    s = np.asarray(s_mm, dtype=float)
    x = scene.port_x_mm + (np.sin(h + k * s) - math.sin(h)) / k
    y = -(np.cos(h + k * s) - math.cos(h)) / k
    return np.stack([x, y], axis=-1)


def to_px(scene: NeedleScene, mm: np.ndarray) -> np.ndarray:
    mm = np.asarray(mm, dtype=float)
    return np.stack([scene.origin_px[0] + mm[..., 0] / scene.mm_per_px,
                     scene.origin_px[1] + mm[..., 1] / scene.mm_per_px], axis=-1)


def _arc_coverage(scene: NeedleScene, shape: tuple[int, int]) -> np.ndarray:
    """Anti-aliased (4x4 supersampled) coverage of the inserted needle, float32 in [0, 1]."""
    h_img, w_img = shape
    s = 1.0 if scene.bevel == "left" else -1.0
    r_px = scene.radius_mm / scene.mm_per_px
    half_w = 0.5 * scene.needle_width_mm / scene.mm_per_px
    heading = math.radians(scene.insertion_angle_deg)
    port = to_px(scene, np.array([scene.port_x_mm, 0.0]))
    center = port + s * r_px * np.array([-math.sin(heading), math.cos(heading)])
    phi0 = math.atan2(port[1] - center[1], port[0] - center[0])
    length_px = scene.length_mm / scene.mm_per_px
    pts = to_px(scene, arc_point_mm(scene, np.linspace(0, scene.length_mm, 200)))
    u0 = max(int(math.floor(pts[:, 0].min() - 3)), 0)
    u1 = min(int(math.ceil(pts[:, 0].max() + 4)), w_img)
    v0 = max(int(math.floor(pts[:, 1].min() - 3)), 0)
    v1 = min(int(math.ceil(pts[:, 1].max() + 4)), h_img)
    cov = np.zeros(shape, np.float32)
    if u1 <= u0 or v1 <= v0:
        return cov
    vv, uu = np.mgrid[v0:v1, u0:u1].astype(np.float64)
    rho = np.hypot(uu - center[0], vv - center[1])
    band = np.abs(rho - r_px) < half_w + 1.0
    cu, cv = uu[band], vv[band]
    offs = (np.arange(4) + 0.5) / 4.0 - 0.5
    ou, ov = np.meshgrid(offs, offs)
    su = cu[:, None] + ou.ravel()[None, :]
    sv = cv[:, None] + ov.ravel()[None, :]
    srho = np.hypot(su - center[0], sv - center[1])
    sphi = np.arctan2(sv - center[1], su - center[0])
    # arc length from the port along the direction of travel (angle grows at rate s / r)
    dphi = np.mod(s * (sphi - phi0), 2.0 * math.pi)
    a = dphi * r_px
    inside = (np.abs(srho - r_px) <= half_w) & (a <= length_px)
    cov[band.nonzero()[0] + v0, band.nonzero()[1] + u0] = inside.mean(axis=1)
    return cov


def _segment_coverage(shape: tuple[int, int], p0: np.ndarray, p1: np.ndarray, half_w: float) -> np.ndarray:
    """Anti-aliased coverage of a butt-ended straight bar from p0 to p1 (px)."""
    h_img, w_img = shape
    cov = np.zeros(shape, np.float32)
    u0 = max(int(math.floor(min(p0[0], p1[0]) - half_w - 2)), 0)
    u1 = min(int(math.ceil(max(p0[0], p1[0]) + half_w + 3)), w_img)
    v0 = max(int(math.floor(min(p0[1], p1[1]) - half_w - 2)), 0)
    v1 = min(int(math.ceil(max(p0[1], p1[1]) + half_w + 3)), h_img)
    if u1 <= u0 or v1 <= v0:
        return cov
    d = p1 - p0
    length = float(np.hypot(*d))
    t = d / length
    n = np.array([-t[1], t[0]])
    vv, uu = np.mgrid[v0:v1, u0:u1].astype(np.float64)
    offs = (np.arange(4) + 0.5) / 4.0 - 0.5
    acc = np.zeros(uu.shape)
    for ou in offs:
        for ov in offs:
            ru, rv = uu + ou - p0[0], vv + ov - p0[1]
            along = ru * t[0] + rv * t[1]
            across = ru * n[0] + rv * n[1]
            acc += (along >= 0) & (along <= length) & (np.abs(across) <= half_w)
    cov[v0:v1, u0:u1] = acc / 16.0
    return cov


def _background(scene: NeedleScene, rng: np.random.Generator) -> np.ndarray:
    """Static scene radiance (float, ~0..255) before illumination: gel texture and the surface."""
    w, h = scene.size
    coarse = rng.normal(0.0, 1.0, (h // 32 + 2, w // 32 + 2)).astype(np.float32)
    smooth = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng.normal(0.0, 1.0, (h, w)).astype(np.float32), (0, 0), 1.2)
    tex = 1.0 + 0.06 * smooth + 0.10 * fine
    base = np.full((h, w), 175.0, np.float32) * tex
    surface_v = scene.origin_px[1]
    vv = np.arange(h, dtype=np.float32)[:, None]
    above = np.clip(surface_v - vv + 0.5, 0.0, 1.0)  # anti-aliased edge of the tissue surface
    return base * (1.0 - 0.45 * above)


def _illumination(scene: NeedleScene, change: float) -> np.ndarray:
    w, h = scene.size
    uu = np.linspace(-1.0, 1.0, w, dtype=np.float32)[None, :]
    vv = np.linspace(-1.0, 1.0, h, dtype=np.float32)[:, None]
    field = 1.0 + 0.15 * uu - 0.10 * vv - 0.05 * (uu * uu + vv * vv)
    return field * (1.0 + change * (0.6 * uu + 0.4 * vv) + 0.5 * change)


def _to_bgr(gray: np.ndarray, rng: np.random.Generator, noise_sigma: float) -> np.ndarray:
    tint = np.array([1.0, 0.97, 0.92], np.float32)  # B, G, R gains: a slightly blue gel
    img = gray[:, :, None] * tint[None, None, :]
    if noise_sigma > 0:
        img = img + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_pair(scene: NeedleScene) -> RenderedPair:
    """Render the reference and current frames of ``scene`` with their truth."""
    rng = np.random.default_rng(scene.seed)
    w, h = scene.size
    shape = (h, w)
    radiance = _background(scene, rng)
    heading = math.radians(scene.insertion_angle_deg)
    t = np.array([math.cos(heading), math.sin(heading)])  # x->u, y->v: same direction in px
    port = to_px(scene, np.array([scene.port_x_mm, 0.0]))
    needle_half_w = 0.5 * scene.needle_width_mm / scene.mm_per_px
    sheath = _segment_coverage(shape, port - 5.0 * t, port - 30.0 * t, 2.5)
    outside = _segment_coverage(shape, port - 5.5 * t, port, needle_half_w)
    static_dark = np.clip(0.7 * sheath + scene.needle_contrast * outside, 0.0, 0.95)
    static_dark = cv2.GaussianBlur(static_dark, (0, 0), scene.psf_sigma_px)
    needle = cv2.GaussianBlur(_arc_coverage(scene, shape), (0, 0), scene.psf_sigma_px)

    ref_gray = radiance * (1.0 - static_dark) * _illumination(scene, 0.0)
    dark = 1.0 - (1.0 - static_dark) * (1.0 - scene.needle_contrast * needle)
    pts = to_px(scene, arc_point_mm(scene, np.linspace(0.0, scene.length_mm, 400)))
    if scene.bubbles:
        bub = np.zeros(shape, np.float32)
        placed = 0
        for _ in range(scene.bubbles * 50):
            if placed >= scene.bubbles:
                break
            c = rng.uniform([10, scene.origin_px[1] + 10], [w - 10, h - 10])
            rad = rng.uniform(1.5, 3.5)
            if np.min(np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1])) < rad + 12.0:
                continue
            if np.hypot(*(c - port)) < 25.0:
                continue
            cv2.circle(bub, (int(round(c[0] * 16)), int(round(c[1] * 16))), int(round(rad * 16)),
                       0.5, -1, cv2.LINE_AA, 4)
            placed += 1
        dark = 1.0 - (1.0 - dark) * (1.0 - cv2.GaussianBlur(bub, (0, 0), scene.psf_sigma_px))
    cur_gray = radiance * (1.0 - dark) * _illumination(scene, scene.illumination_change)
    reference = _to_bgr(ref_gray, rng, scene.noise_sigma)
    frame = _to_bgr(cur_gray, rng, scene.noise_sigma)

    s = 1.0 if scene.bevel == "left" else -1.0
    r_px = scene.radius_mm / scene.mm_per_px
    center = port + s * r_px * np.array([-math.sin(heading), math.cos(heading)])
    tip = pts[-1]
    return RenderedPair(reference, frame, (float(port[0]), float(port[1])), (float(tip[0]), float(tip[1])),
                        pts, (float(center[0]), float(center[1])), float(r_px))


def render_checkerboard(board_to_px: np.ndarray, pattern: tuple[int, int] = (9, 6), square_mm: float = 10.0,
                        size: tuple[int, int] = (640, 480), texels_per_mm: float = 8.0,
                        noise_sigma: float = 1.5, seed: int = 0) -> np.ndarray:
    """A checkerboard photographed through ``board_to_px`` (3x3 homography board mm -> px).

    Board mm: the first inner corner (row 0, column 0 of the ``pattern`` = (inner corners
    per row, per column) grid) is (0, 0), x along the rows, y along the columns; one square
    of white margin surrounds the board. Returns a BGR uint8 image on a grey background.
    """
    cols, rows = pattern
    nx, ny = cols + 1, rows + 1
    margin = square_mm
    t = texels_per_mm
    width = int(round((nx * square_mm + 2 * margin) * t))
    height = int(round((ny * square_mm + 2 * margin) * t))
    tex = np.full((height, width), 235.0, np.float32)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    bx = (xx + 0.5) / t - margin  # board mm of the texel centre, measured from the board's outer corner
    by = (yy + 0.5) / t - margin
    inside = (bx >= 0) & (bx < nx * square_mm) & (by >= 0) & (by < ny * square_mm)
    dark = ((np.floor(bx / square_mm) + np.floor(by / square_mm)) % 2 == 0) & inside
    tex[dark] = 25.0
    # texel (i, j) -> board mm with the first inner corner at the origin
    tex_to_board = np.array([[1 / t, 0, 0.5 / t - margin - square_mm],
                             [0, 1 / t, 0.5 / t - margin - square_mm],
                             [0, 0, 1]])
    m = np.asarray(board_to_px, dtype=float) @ tex_to_board
    scale = math.sqrt(abs(np.linalg.det(m[:2, :2])))  # px per texel, roughly
    tex = cv2.GaussianBlur(tex, (0, 0), max(0.5 / scale, 0.3))
    img = cv2.warpPerspective(tex, m, size, flags=cv2.INTER_LINEAR, borderValue=140.0)
    img = cv2.GaussianBlur(img, (0, 0), 0.5)
    rng = np.random.default_rng(seed)
    img = img + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
    gray = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
