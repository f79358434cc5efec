"""An independent renderer of a real camera (tilted pinhole + radial lens) over the phantom
plane, for the lens, port-line and bead tests.

Independent of needlerig.vision and of needlerig.sim_firmware: its own camera geometry (a
pinhole at a 3-D position, rotated, with OpenCV's radial model k1, k2 applied and inverted
here by its own iteration) and its own image model. Frames: world = tissue frame (x along
the phantom surface, y into the tissue, z away from the camera: the phantom is z = 0);
camera axes x right, y down, z forward; image u right, v down, pixel centres at integers.

Rendering is by ray casting: every pixel's centre ray is undistorted and intersected with the plane of
the object; ``ss`` x ``ss`` samples per pixel are placed on that plane by the local affine
map (central differences), shaded there, and averaged (pixel integration), blurred by a small PSF and noised.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np


def rot_x(a_deg: float) -> np.ndarray:
    a = math.radians(a_deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def rot_y(a_deg: float) -> np.ndarray:
    a = math.radians(a_deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def rot_z(a_deg: float) -> np.ndarray:
    a = math.radians(a_deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


@dataclass(frozen=True)
class TrueCamera:
    """A camera looking down at the phantom. ``mm_per_px`` is the scale at the image centre
    for an untilted camera; the centre ray hits tissue ``look_at_mm``; ``tilt_x_deg`` /
    ``tilt_y_deg`` tip the camera about its x / y axes, ``rotation_deg`` turns it in the image."""

    f_px: float = 800.0
    aspect: float = 1.0  # fy / fx
    cx: float = 322.0
    cy: float = 237.0
    k1: float = -0.05
    k2: float = 0.01
    mm_per_px: float = 0.4265 * 1.015
    look_at_mm: tuple[float, float] = (125.0, 85.0)
    tilt_x_deg: float = 2.0
    tilt_y_deg: float = -1.5
    rotation_deg: float = 0.7
    size: tuple[int, int] = (640, 480)

    @property
    def K(self) -> np.ndarray:  # noqa: N802
        return np.array([[self.f_px, 0, self.cx], [0, self.f_px * self.aspect, self.cy], [0, 0, 1.0]])

    @property
    def rotation(self) -> np.ndarray:
        """World -> camera rotation."""
        return rot_z(self.rotation_deg) @ rot_x(self.tilt_x_deg) @ rot_y(self.tilt_y_deg)

    @property
    def centre_mm(self) -> np.ndarray:
        """Camera position in the world: on the optical axis, at the distance giving mm_per_px."""
        dist = self.f_px * self.mm_per_px
        axis_world = self.rotation.T @ np.array([0.0, 0.0, 1.0])
        look = np.array([self.look_at_mm[0], self.look_at_mm[1], 0.0])
        return look - dist * axis_world

    # ---------------------------------------------------------------- forward projection
    def distort(self, xn: np.ndarray) -> np.ndarray:
        r2 = np.sum(xn * xn, axis=-1, keepdims=True)
        return xn * (1.0 + self.k1 * r2 + self.k2 * r2 * r2)

    def undistort(self, xd: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`distort` by fixed-point iteration (its own, not OpenCV's)."""
        x = xd.copy()
        for _ in range(14):
            r2 = np.sum(x * x, axis=-1, keepdims=True)
            x = xd / (1.0 + self.k1 * r2 + self.k2 * r2 * r2)
        return x

    def world_to_px(self, xyz: np.ndarray) -> np.ndarray:
        pc = (np.asarray(xyz, dtype=float) - self.centre_mm) @ self.rotation.T
        xn = pc[..., :2] / pc[..., 2:3]
        xd = self.distort(xn)
        return np.stack([self.K[0, 0] * xd[..., 0] + self.cx, self.K[1, 1] * xd[..., 1] + self.cy], axis=-1)

    def tissue_to_px(self, xy_mm: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy_mm, dtype=float)
        return self.world_to_px(np.concatenate([xy, np.zeros(xy.shape[:-1] + (1,))], axis=-1))

    def rays(self, px: np.ndarray) -> np.ndarray:
        """World directions (..., 3) of the rays through image px (..., 2)."""
        xd = np.stack([(px[..., 0] - self.cx) / self.K[0, 0], (px[..., 1] - self.cy) / self.K[1, 1]], axis=-1)
        xn = self.undistort(xd)
        dc = np.concatenate([xn, np.ones(xn.shape[:-1] + (1,))], axis=-1)
        return dc @ self.rotation  # R^T d for row vectors

    def px_to_tissue(self, px: np.ndarray) -> np.ndarray:
        """Where the rays through image px hit the phantom plane z = 0 (tissue mm)."""
        d = self.rays(np.asarray(px, dtype=float))
        c = self.centre_mm
        lam = -c[2] / d[..., 2]
        return c[:2] + lam[..., None] * d[..., :2]


@dataclass(frozen=True)
class BoardPose:
    """A board in the world: board point b -> rotation @ (b_x, b_y, 0) + origin_mm."""

    origin_mm: tuple[float, float, float]
    angle_deg: float = 0.0  # about the world z axis
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0

    @property
    def rotation(self) -> np.ndarray:
        return rot_x(self.tilt_x_deg) @ rot_y(self.tilt_y_deg) @ rot_z(self.angle_deg)


def board_corners_px(cam: TrueCamera, pose: BoardPose, inner: tuple[int, int] = (9, 6),
                     square_mm: float = 10.0) -> np.ndarray:
    """True image positions of the inner corners, row j major, column i minor."""
    cols, rows = inner
    jj, ii = np.mgrid[0:rows, 0:cols]
    b = np.column_stack([ii.ravel() * square_mm, jj.ravel() * square_mm, np.zeros(cols * rows)])
    return cam.world_to_px(b @ pose.rotation.T + np.array(pose.origin_mm))


def _supersampled(fn, size: tuple[int, int], ss: int) -> tuple[np.ndarray, np.ndarray]:
    """``fn`` (image px (..., 2) -> plane coordinates (..., 2)) at ``ss`` x ``ss`` samples of
    every pixel: exact at the pixel centres, the local affine map (central differences over
    one pixel) in between. Returns (h, w, ss*ss, 2) and the centres (h, w, 2)."""
    w, h = size
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    centres = np.stack([uu, vv], axis=-1)
    q0 = fn(centres)
    du = 0.5 * (fn(centres + [0.5, 0.0]) - fn(centres - [0.5, 0.0]))
    dv = 0.5 * (fn(centres + [0.0, 0.5]) - fn(centres - [0.0, 0.5]))
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    ou, ov = np.meshgrid(offs, offs)
    ou, ov = ou.ravel(), ov.ravel()
    q = q0[:, :, None, :] + 2.0 * (ou[None, None, :, None] * du[:, :, None, :]
                                   + ov[None, None, :, None] * dv[:, :, None, :])
    return q, q0


def _finish(img: np.ndarray, psf_sigma: float, noise_sigma: float, rng: np.random.Generator) -> np.ndarray:
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), psf_sigma) if psf_sigma > 0 else img
    img = img + rng.normal(0.0, noise_sigma, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def render_board(cam: TrueCamera, pose: BoardPose, *, inner: tuple[int, int] = (9, 6),
                 square_mm: float = 10.0,
                 ss: int = 4, psf_sigma: float = 0.5, noise_sigma: float = 2.0, seed: int = 0,
                 background: float = 120.0) -> np.ndarray:
    """A board (black and white squares, one square of white margin) seen by ``cam``; BGR."""
    cols, rows = inner
    c = cam.centre_mm
    n = pose.rotation @ np.array([0.0, 0.0, 1.0])
    o = np.array(pose.origin_mm, dtype=float)

    def to_board(px: np.ndarray) -> np.ndarray:
        d = cam.rays(px)
        lam = ((o - c) @ n) / (d @ n)
        hit = c + lam[..., None] * d
        return ((hit - o) @ pose.rotation)[..., :2]

    b, _ = _supersampled(to_board, cam.size, ss)
    bx, by = b[..., 0] / square_mm + 1.0, b[..., 1] / square_mm + 1.0  # squares from the outer corner
    nx, ny = cols + 1, rows + 1
    inside = (bx >= 0) & (bx < nx) & (by >= 0) & (by < ny)
    paper = (bx >= -1) & (bx < nx + 1) & (by >= -1) & (by < ny + 1)
    dark = inside & ((np.floor(bx) + np.floor(by)) % 2 == 0)
    val = np.where(paper, 225.0, background)
    val = np.where(dark, 30.0, val)
    gray = val.mean(axis=2)
    rng = np.random.default_rng(seed)
    out = _finish(gray, psf_sigma, noise_sigma, rng)
    return cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)


GEL = np.array([172.0, 192.0, 206.0])  # B, G, R: warm gel (R above G and B, as in the emulator)
AIR = np.array([66.0, 70.0, 74.0])
NEEDLE = np.array([36.0, 36.0, 36.0])
SHEATH = np.array([140.0, 142.0, 150.0])
BEAD = np.array([40.0, 40.0, 190.0])


@dataclass(frozen=True)
class PhantomScene:
    """The phantom plane: gel at y >= 0, air above; beads (tissue mm centres, diameter
    ``bead_diameter_mm``); optionally a straight needle from ``needle_from_mm`` to
    ``needle_to_mm`` (its tip; from the port at y = 0) and the sheath behind the port; a
    texture, an illumination
    gradient (``gradient``), a global gain (``gain``: flicker / drift)."""

    beads_mm: tuple[tuple[float, float], ...] = ()
    bead_diameter_mm: float = 1.5
    bead_bgr: tuple[float, float, float] = (40.0, 40.0, 190.0)
    needle_from_mm: tuple[float, float] | None = None
    needle_to_mm: tuple[float, float] | None = None
    needle_width_mm: float = 0.71
    sheath: bool = True
    needle_inserted: bool = True  # False: only the sheath (a reference frame)
    texture: float = 0.08
    gradient: float = 0.2
    gain: float = 1.0
    noise_sigma: float = 2.5
    psf_sigma: float = 0.5
    seed: int = 0
    texture_seed: int = 0
    extra: dict = field(default_factory=dict)


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = b - a
    t = np.clip(((p - a) @ d) / float(d @ d), 0.0, 1.0)
    q = a + t[..., None] * d
    raw_t = ((p - a) @ d) / float(d @ d)
    return np.hypot(*(p - q).transpose(-1, *range(p.ndim - 1))), raw_t


def render_phantom(cam: TrueCamera, scene: PhantomScene, *, ss: int = 4) -> np.ndarray:
    """The phantom as ``cam`` sees it (BGR uint8)."""
    w, h = cam.size
    xy, _ = _supersampled(cam.px_to_tissue, cam.size, ss)  # (h, w, ss*ss, 2)
    col = np.where((xy[..., 1] >= 0.0)[..., None], GEL, AIR)
    for c in scene.beads_mm:
        cu, cv = cam.tissue_to_px(np.array(c, dtype=float))
        reach = 0.5 * scene.bead_diameter_mm / cam.mm_per_px * 1.3 + 3
        u0, u1 = max(int(cu - reach), 0), min(int(cu + reach) + 1, w)
        v0, v1 = max(int(cv - reach), 0), min(int(cv + reach) + 1, h)
        if u1 <= u0 or v1 <= v0:
            continue
        sub = xy[v0:v1, u0:u1]
        inside = np.hypot(sub[..., 0] - c[0], sub[..., 1] - c[1]) <= 0.5 * scene.bead_diameter_mm
        col[v0:v1, u0:u1][inside] = np.array(scene.bead_bgr)
    if scene.needle_from_mm is not None and scene.needle_to_mm is not None:
        a = np.array(scene.needle_from_mm, dtype=float)
        b = np.array(scene.needle_to_mm, dtype=float)
        dist, t = _seg_dist(xy, a, b)
        body = (dist <= 0.5 * scene.needle_width_mm) & (t >= 0.0) & (t <= 1.0)  # butt-ended at the tip
        body &= scene.needle_inserted
        col = np.where(body[..., None], NEEDLE, col)
        if scene.sheath:
            u = (b - a) / np.linalg.norm(b - a)
            port = a - u * (a[1] / u[1]) if abs(u[1]) > 1e-9 else a
            sd, st = _seg_dist(xy, port - 25.0 * u, port - 0.3 * u)
            col = np.where((sd <= 1.2)[..., None] & (st >= 0)[..., None] & (st <= 1)[..., None], SHEATH, col)
    img = col.mean(axis=2)  # (h, w, 3)
    rng_t = np.random.default_rng(scene.texture_seed)
    coarse = cv2.resize(rng_t.normal(0, 1, (h // 16 + 2, w // 16 + 2)).astype(np.float32), (w, h),
                        interpolation=cv2.INTER_CUBIC)
    fine = cv2.GaussianBlur(rng_t.normal(0, 1, (h, w)).astype(np.float32), (0, 0), 1.0)
    tex = 1.0 + scene.texture * (0.7 * coarse + 0.6 * fine)
    uu = np.linspace(-1, 1, w)[None, :]
    vv = np.linspace(-1, 1, h)[:, None]
    g = scene.gradient
    light = scene.gain * (1.0 + g * (0.6 * uu - 0.4 * vv) - 0.1 * g * (uu ** 2 + vv ** 2))
    img = img * (tex * light)[..., None]
    return _finish(img, scene.psf_sigma, scene.noise_sigma, np.random.default_rng(scene.seed))


def lens_poses() -> list[tuple[str, BoardPose, tuple[float, float, float] | None]]:
    """Board poses for a lens calibration: one on the phantom (with its placement) and tilted,
    raised poses towards the corners of the field."""
    return [
        ("phantom", BoardPose((70.0, 45.0, 0.0), angle_deg=3.0), (70.0, 45.0, 3.0)),
        ("tilt-left", BoardPose((20.0, 20.0, -30.0), angle_deg=-4.0, tilt_y_deg=28.0), None),
        ("tilt-right", BoardPose((130.0, 25.0, -20.0), angle_deg=5.0, tilt_y_deg=-28.0), None),
        ("tilt-top", BoardPose((60.0, 5.0, -30.0), angle_deg=2.0, tilt_x_deg=-28.0), None),
        ("tilt-bottom", BoardPose((75.0, 100.0, -25.0), angle_deg=-3.0, tilt_x_deg=26.0), None),
        ("corner-tl", BoardPose((20.0, 22.0, -40.0), angle_deg=10.0, tilt_x_deg=15.0, tilt_y_deg=15.0), None),
        ("corner-br", BoardPose((140.0, 95.0, -35.0), angle_deg=-8.0, tilt_x_deg=-15.0, tilt_y_deg=-18.0),
         None),
        ("corner-tr", BoardPose((150.0, 5.0, -35.0), angle_deg=6.0, tilt_x_deg=-15.0, tilt_y_deg=-15.0),
         None),
        ("corner-bl", BoardPose((10.0, 90.0, -35.0), angle_deg=-6.0, tilt_x_deg=15.0, tilt_y_deg=15.0), None),
    ]
