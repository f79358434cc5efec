"""Coloured beads (the targets) in the gel: sub-pixel centres in px, and in mm with a model.

A bead is a small red-ish disc (1.5 mm, ~3.5 px at 0.4265 mm/px). Found by its colour, not
its brightness: ``redness = R - max(G, B)`` is near zero for everything neutral (gel
texture, an illumination gradient or flicker, the air, the dark needle, the grey sheath) and
large on a bead; the threshold is set from the image's own robust spread of redness.

Centre (per candidate, in a small window): every pixel's colour p is unmixed into the local
gel colour g (median of a ring around the bead) and the bead colour b (the reddest pixels):
p ~ a g + beta b. Then alpha = a + beta is how much light reaches the pixel (1 on gel and
bead; low under the needle, which is dark and neutral) and c = beta / alpha the bead's
coverage of the pixel, whatever the illumination. The coverage is fitted by a blurred disc
``A * Phi((R - r) / s)`` (centre, radius R, edge width s, amplitude A; Levenberg-Marquardt
with weak priors on R, the expected radius, and s, so that a bead seen only in slivers keeps
a sensible radius),
weighting each pixel by how unoccluded it is ((alpha - alpha_min) / (1 - alpha_min), 0 under
the needle), so a bead partly covered by the needle is fitted on its visible part. A
candidate is kept only if its radius is within ``radius_tolerance`` of the expected one,
enough of the disc is visible and the fit explains the window.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from needlerig.errors import VisionError


@dataclass(frozen=True)
class BeadParams:
    """``diameter_mm`` of a bead; ``mm_per_px`` the scale used without a model;
    ``min_redness`` the least R - max(G, B) (grey levels) at a bead's centre; ``noise_k``
    the threshold in robust standard deviations of the image's redness (the larger of the
    two is used); ``radius_tolerance`` the accepted relative error of the fitted radius;
    ``min_visible`` the least unoccluded fraction of the disc; ``alpha_min`` the light
    fraction below which a pixel counts as covered (by the needle)."""

    diameter_mm: float = 1.5
    mm_per_px: float = 0.4265
    min_redness: float = 40.0
    noise_k: float = 8.0
    radius_tolerance: float = 0.4
    min_visible: float = 0.25
    alpha_min: float = 0.75
    max_beads: int = 200

    def __post_init__(self) -> None:
        for name in ("diameter_mm", "mm_per_px", "min_redness", "noise_k", "radius_tolerance", "min_visible",
                     "alpha_min"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise VisionError(f"bead parameter {name} must be a positive number, got {v!r}")
        if not self.alpha_min < 1:
            raise VisionError(f"bead parameter alpha_min must be below 1, got {self.alpha_min!r}")


@dataclass(frozen=True)
class Bead:
    """One bead: centre in image px (sub-pixel) and, with a model, in tissue mm; fitted
    radius (px); ``redness`` at its centre (grey levels); ``visible`` the unoccluded
    fraction of its disc; ``fit_rms`` the coverage fit's RMS (fraction of the amplitude)."""

    px: tuple[float, float]
    mm: tuple[float, float] | None
    radius_px: float
    redness: float
    visible: float
    fit_rms: float


def redness(image: np.ndarray) -> np.ndarray:
    """R - max(G, B) of a BGR image, float32."""
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise VisionError(f"bead detection needs a BGR colour image, got shape {img.shape}")
    f = img.astype(np.float32)
    return f[:, :, 2] - np.maximum(f[:, :, 0], f[:, :, 1])


def detect_beads(image: np.ndarray, model: Any = None, *, params: BeadParams | None = None,
                 mask: np.ndarray | None = None) -> list[Bead]:
    """Every bead in ``image`` (BGR), sorted by u then v. ``model`` (a CameraModel or
    CameraCalibration) gives the expected size from its local scale and each bead's mm;
    ``mask`` (bool, image shape) limits the search to where it is True."""
    p = params or BeadParams()
    img = np.asarray(image)
    q = redness(img)
    h, w = q.shape
    if mask is not None and np.asarray(mask).shape != (h, w):
        raise VisionError(f"bead mask shape {np.asarray(mask).shape} differs from the image {(h, w)}")
    sample = q[::2, ::2].ravel()
    med = float(np.median(sample))
    sigma = 1.4826 * float(np.median(np.abs(sample - med)))
    peak_min = med + max(p.min_redness, p.noise_k * sigma)
    cand = (q > med + 0.5 * (peak_min - med)).astype(np.uint8)
    if mask is not None:
        cand &= np.asarray(mask, dtype=bool).astype(np.uint8)
    cand = cv2.dilate(cand, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(cand, connectivity=8)
    if n - 1 > 20 * p.max_beads:
        raise VisionError(f"{n - 1} red regions in the image: not a scene of beads (min_redness too low?)")
    f = img.astype(np.float64)
    beads: list[Bead] = []
    for i in range(1, n):
        x0, y0, bw, bh, _area = (int(v) for v in stats[i])
        sub = q[y0:y0 + bh, x0:x0 + bw]
        lab = labels[y0:y0 + bh, x0:x0 + bw] == i
        vals = np.where(lab, sub, -np.inf)
        j = int(np.argmax(vals))
        pv, pu = divmod(j, bw)
        peak = float(vals.flat[j])
        if peak < peak_min:
            continue
        u_pk, v_pk = x0 + pu, y0 + pv
        r_exp = _expected_radius_px(model, p, (u_pk, v_pk))
        if max(bw, bh) > 4.0 * r_exp + 6:
            continue  # a red region far larger than a bead
        bead = _fit_bead(f, q, (u_pk, v_pk), r_exp, peak, p)
        if bead is None:
            continue
        if any(math.hypot(bead.px[0] - b.px[0], bead.px[1] - b.px[1]) < r_exp for b in beads):
            continue
        if model is not None:
            mm = model.px_to_mm(np.array(bead.px))
            bead = Bead(bead.px, (float(mm[0]), float(mm[1])), bead.radius_px, bead.redness, bead.visible,
                        bead.fit_rms)
        beads.append(bead)
        if len(beads) > p.max_beads:
            raise VisionError(f"more than {p.max_beads} beads found: not a scene of beads")
    beads.sort(key=lambda b: (b.px[0], b.px[1]))
    return beads


def _expected_radius_px(model: Any, p: BeadParams, at_px: tuple[float, float]) -> float:
    scale = p.mm_per_px
    if model is not None:
        scale = float(model.mm_per_px_at(at_px))
    return 0.5 * p.diameter_mm / scale


def _norm_cdf(z: np.ndarray) -> np.ndarray:
    """Standard normal CDF (Abramowitz-Stegun 7.1.26 erf, |error| < 1.5e-7)."""
    x = np.abs(z) / math.sqrt(2.0)
    t = 1.0 / (1.0 + 0.3275911 * x)
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429))))
    erf = 1.0 - poly * np.exp(-x * x)
    return 0.5 * (1.0 + np.sign(z) * erf)


def _fit_bead(f: np.ndarray, q: np.ndarray, peak_px: tuple[int, int], r_exp: float, peak: float,
              p: BeadParams) -> Bead | None:
    h, w = q.shape
    half = int(math.ceil(r_exp + 4))
    u_pk, v_pk = peak_px
    u0, u1 = max(u_pk - half, 0), min(u_pk + half + 1, w)
    v0, v1 = max(v_pk - half, 0), min(v_pk + half + 1, h)
    if u1 - u0 < 5 or v1 - v0 < 5:
        return None
    win = f[v0:v1, u0:u1].reshape(-1, 3)
    qw = q[v0:v1, u0:u1].ravel().astype(np.float64)
    vv, uu = np.mgrid[v0:v1, u0:u1]
    uu, vv = uu.ravel().astype(np.float64), vv.ravel().astype(np.float64)
    rr = np.hypot(uu - u_pk, vv - v_pk)
    ring = rr > r_exp + 1.5
    if ring.sum() < 8:
        return None
    ring_cols = win[ring]
    bright = ring_cols.sum(axis=1)
    keep = bright >= np.percentile(bright, 30)  # the ring's needle pixels are dark
    gel = np.median(ring_cols[keep], axis=0)
    top = np.argsort(qw)[-2:]
    bead_col = win[top].mean(axis=0)
    basis = np.column_stack([gel, bead_col])  # (3, 2)
    if np.linalg.cond(basis) > 1e3:
        return None
    coef, *_ = np.linalg.lstsq(basis, win.T, rcond=None)  # (2, N)
    alpha = coef[0] + coef[1]
    with np.errstate(divide="ignore", invalid="ignore"):
        cov = np.where(alpha > 0.05, coef[1] / alpha, 0.0)
    wgt = np.clip((alpha - p.alpha_min) / (1.0 - p.alpha_min), 0.0, 1.0)
    wgt[alpha > 1.6] = 0.0
    # start: weighted centroid of the coverage near the peak
    near = (rr <= r_exp + 1.5) & (wgt > 0)
    cpos = np.clip(cov, 0, None) * wgt * near
    if cpos.sum() <= 0:
        return None
    x = np.array([float((cpos * uu).sum() / cpos.sum()), float((cpos * vv).sum() / cpos.sum()),
                  r_exp, max(float(cov[top].mean()), 0.3), 0.5])
    sw = np.sqrt(wgt)
    # weak priors on the radius and the edge width: a bead seen only in slivers (the needle
    # across its middle) still has a well-defined centre but not a radius of its own
    prior_x = np.array([r_exp, 0.5])
    prior_w = np.array([1.0 / (0.25 * r_exp), 1.0 / 0.3])

    def residuals(xv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mdl, jac = _disc_model(xv, uu, vv)
        r = np.concatenate([(cov - mdl) * sw, (prior_x - xv[[2, 4]]) * prior_w])
        jp = np.zeros((2, 5))
        jp[0, 2], jp[1, 4] = prior_w
        return r, np.vstack([jac * sw[:, None], jp])

    res, jw = residuals(x)
    lam, cost = 1e-3, float(res @ res)
    for _ in range(40):  # Levenberg-Marquardt
        a = jw.T @ jw
        step = np.linalg.solve(a + lam * np.diag(np.diag(a) + 1e-9), jw.T @ res)
        x_new = x + step
        x_new[2] = min(max(x_new[2], 0.3), 3.0 * r_exp)
        x_new[3] = min(max(x_new[3], 0.05), 5.0)
        x_new[4] = min(max(x_new[4], 0.15), 2.0)
        res_new, jw_new = residuals(x_new)
        c_new = float(res_new @ res_new)
        if c_new <= cost:
            x, cost, lam, res, jw = x_new, c_new, lam * 0.3, res_new, jw_new
            if float(np.max(np.abs(step[:2]))) < 1e-6:
                break
        else:
            lam *= 10.0
            if lam > 1e8:
                break
    model, _ = _disc_model(x, uu, vv)
    uc, vc, rad, amp, _s = (float(v) for v in x)
    if not (amp > 0.3 and abs(rad / r_exp - 1.0) <= p.radius_tolerance):
        return None
    if not (u0 <= uc < u1 and v0 <= vc < v1) or math.hypot(uc - u_pk, vc - v_pk) > r_exp + 1.0:
        return None
    inside = np.hypot(uu - uc, vv - vc) <= rad
    if inside.sum() == 0:
        return None
    visible = float(wgt[inside].mean())
    res = (cov - model) * sw
    fit_rms = float(math.sqrt(float(res @ res) / max(float(wgt.sum()), 1.0))) / amp
    if visible < p.min_visible or fit_rms > 0.25:
        return None
    return Bead((uc, vc), None, rad, peak, visible, fit_rms)


def _disc_model(x: np.ndarray, uu: np.ndarray, vv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blurred disc A * Phi((R - r) / s) and its Jacobian in (u0, v0, R, A, s)."""
    uc, vc, rad, amp, s = x
    du, dv = uu - uc, vv - vc
    r = np.maximum(np.hypot(du, dv), 1e-9)
    z = (rad - r) / s
    cdf = _norm_cdf(z)
    pdf = np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
    g = amp * pdf / s
    jac = np.column_stack([g * du / r, g * dv / r, g, cdf, -g * z])
    return amp * cdf, jac
