"""Circle fit to 2-D points (any consistent unit: px or mm).

Algebraic start by Taubin's method (unbiased on short arcs, unlike Kasa), geometric
refinement by Levenberg-Marquardt on the orthogonal distances, and optional RANSAC
(seeded, reproducible) to reject outliers before the final fit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from needlerig.errors import VisionError


@dataclass(frozen=True)
class CircleFit:
    """A fitted circle in the units of the input points.

    ``rms`` is the RMS orthogonal residual over the inliers, ``radius_stderr`` the standard
    error of the radius from the Gauss-Newton covariance, ``inliers`` a boolean mask over
    the input points (all True without RANSAC).
    """

    center: tuple[float, float]
    radius: float
    rms: float
    radius_stderr: float
    inliers: tuple[bool, ...]
    iterations: int = 0

    @property
    def inlier_count(self) -> int:
        return sum(self.inliers)

    def residuals(self, points: np.ndarray) -> np.ndarray:
        """Signed orthogonal distances of ``points`` (N, 2) to the circle (outside > 0)."""
        p = np.asarray(points, dtype=float).reshape(-1, 2)
        return np.hypot(p[:, 0] - self.center[0], p[:, 1] - self.center[1]) - self.radius


def _as_points(points: np.ndarray | list) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise VisionError(f"circle fit needs an (N, 2) array of points, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise VisionError("circle fit points must be finite")
    return p


def taubin(points: np.ndarray) -> tuple[float, float, float]:
    """Algebraic circle fit (Taubin, SVD form after Chernov); returns (cx, cy, r)."""
    p = _as_points(points)
    if len(p) < 3:
        raise VisionError(f"circle fit needs at least 3 points, got {len(p)}")
    mean = p.mean(axis=0)
    x = p[:, 0] - mean[0]
    y = p[:, 1] - mean[1]
    z = x * x + y * y
    z_mean = float(z.mean())
    if z_mean <= 0.0:
        raise VisionError("circle fit points are all identical")
    z0 = (z - z_mean) / (2.0 * math.sqrt(z_mean))
    _, _, vt = np.linalg.svd(np.column_stack([z0, x, y]), full_matrices=False)
    a = vt[2].copy()
    a0 = a[0] / (2.0 * math.sqrt(z_mean))
    a3 = -z_mean * a0
    if abs(a0) < 1e-300:
        raise VisionError("circle fit points are collinear (infinite radius)")
    cx = -a[1] / (2.0 * a0) + mean[0]
    cy = -a[2] / (2.0 * a0) + mean[1]
    r2 = a[1] ** 2 + a[2] ** 2 - 4.0 * a0 * a3
    r = math.sqrt(max(r2, 0.0)) / (2.0 * abs(a0))
    if not (math.isfinite(cx) and math.isfinite(cy) and math.isfinite(r)):
        raise VisionError("circle fit points are collinear (infinite radius)")
    return float(cx), float(cy), float(r)


def _geometric(p: np.ndarray, start: tuple[float, float, float], max_iter: int, tol: float
               ) -> tuple[np.ndarray, int]:
    """Levenberg-Marquardt on d_i = |p_i - c| - r; returns params (cx, cy, r) and iterations."""
    theta = np.array(start, dtype=float)
    lam = 1e-3

    def cost_and_jac(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dx = p[:, 0] - t[0]
        dy = p[:, 1] - t[1]
        rho = np.hypot(dx, dy)
        rho = np.where(rho > 1e-12, rho, 1e-12)
        res = rho - t[2]
        jac = np.column_stack([-dx / rho, -dy / rho, -np.ones_like(rho)])
        return res, jac

    res, jac = cost_and_jac(theta)
    cost = float(res @ res)
    it = 0
    for it in range(1, max_iter + 1):
        jtj = jac.T @ jac
        g = jac.T @ res
        while True:
            a = jtj + lam * np.diag(np.diag(jtj) + 1e-12)
            try:
                step = -np.linalg.solve(a, g)
            except np.linalg.LinAlgError:
                step = -np.linalg.lstsq(a, g, rcond=None)[0]
            trial = theta + step
            res_t, jac_t = cost_and_jac(trial)
            cost_t = float(res_t @ res_t)
            if cost_t <= cost:
                lam = max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
            if lam > 1e12:
                return theta, it
        converged = np.max(np.abs(step)) <= tol * max(1.0, abs(trial[2]))
        theta, res, jac, cost = trial, res_t, jac_t, cost_t
        if converged:
            break
    return theta, it


def _circle_through(p3: np.ndarray) -> tuple[float, float, float] | None:
    (x1, y1), (x2, y2), (x3, y3) = p3
    d = 2.0 * (x1 * (y2 - y3) + x2 * (y3 - y1) + x3 * (y1 - y2))
    if abs(d) < 1e-12:
        return None
    s1, s2, s3 = x1 * x1 + y1 * y1, x2 * x2 + y2 * y2, x3 * x3 + y3 * y3
    cx = (s1 * (y2 - y3) + s2 * (y3 - y1) + s3 * (y1 - y2)) / d
    cy = (s1 * (x3 - x2) + s2 * (x1 - x3) + s3 * (x2 - x1)) / d
    return cx, cy, math.hypot(x1 - cx, y1 - cy)


def _ransac(p: np.ndarray, threshold: float, iterations: int, seed: int) -> np.ndarray:
    """Boolean inlier mask of the best 3-point circle (most inliers, then least error)."""
    rng = np.random.default_rng(seed)
    n = len(p)
    best_mask = np.ones(n, dtype=bool)
    best_key = (-1, math.inf)
    for _ in range(iterations):
        idx = rng.choice(n, size=3, replace=False)
        c = _circle_through(p[idx])
        if c is None:
            continue
        d = np.abs(np.hypot(p[:, 0] - c[0], p[:, 1] - c[1]) - c[2])
        mask = d <= threshold
        key = (int(mask.sum()), float(d[mask].sum()))
        if key[0] > best_key[0] or (key[0] == best_key[0] and key[1] < best_key[1]):
            best_key, best_mask = key, mask
    return best_mask


def _correlation_inflation(res: np.ndarray, max_lag: int = 30) -> float:
    """Variance inflation 1 + 2 * sum(rho_k) of ordered residuals (initial positive sequence)."""
    n = len(res)
    r = res - res.mean()
    var = float(r @ r) / n
    if n < 8 or var <= 0:
        return 1.0
    total = 0.0
    for k in range(1, min(max_lag, n // 4) + 1):
        rho = float(r[:-k] @ r[k:]) / (n * var)
        if rho <= 0:
            break
        total += rho
    return 1.0 + 2.0 * total


def fit_circle(points: np.ndarray | list, *, ransac: bool = False, ransac_threshold: float = 1.0,
               ransac_iterations: int = 200, seed: int = 0, max_iter: int = 50,
               tol: float = 1e-10, ordered: bool = False) -> CircleFit:
    """Fit a circle to ``points`` (N, 2), N >= 3.

    With ``ransac``, points farther than ``ransac_threshold`` (input units) from the best
    3-point circle are rejected before the final fit; ``seed`` makes the sampling
    reproducible. With ``ordered`` (points sampled in order along a curve, e.g. a needle
    track, whose errors are correlated between neighbours), the radius standard error is
    inflated by the residuals' autocorrelation (effective sample size); otherwise it
    assumes independent residuals. Raises VisionError for too few, non-finite or
    collinear points.
    """
    p = _as_points(points)
    if len(p) < 3:
        raise VisionError(f"circle fit needs at least 3 points, got {len(p)}")
    mask = np.ones(len(p), dtype=bool)
    if ransac and len(p) > 3:
        mask = _ransac(p, float(ransac_threshold), int(ransac_iterations), int(seed))
        if mask.sum() < 3:
            raise VisionError("circle fit: RANSAC found fewer than 3 inliers")
    q = p[mask]
    start = taubin(q)
    theta, iterations = _geometric(q, start, max_iter, tol)
    if ransac and len(p) > 3:
        # Re-select inliers against the refined circle, then refine once more.
        d = np.abs(np.hypot(p[:, 0] - theta[0], p[:, 1] - theta[1]) - theta[2])
        mask = d <= ransac_threshold
        if mask.sum() >= 3:
            q = p[mask]
            theta, more = _geometric(q, tuple(theta), max_iter, tol)
            iterations += more
    cx, cy, r = (float(v) for v in theta)
    if not (math.isfinite(r) and r > 0):
        raise VisionError("circle fit did not converge (points nearly collinear?)")
    dx, dy = q[:, 0] - cx, q[:, 1] - cy
    rho = np.hypot(dx, dy)
    res = rho - r
    n = len(q)
    rms = float(math.sqrt(float(res @ res) / n))
    stderr = math.inf
    if n > 3:
        rho = np.where(rho > 1e-12, rho, 1e-12)
        jac = np.column_stack([-dx / rho, -dy / rho, -np.ones(n)])
        sigma2 = float(res @ res) / (n - 3)
        try:
            cov = sigma2 * np.linalg.inv(jac.T @ jac)
            stderr = float(math.sqrt(max(cov[2, 2], 0.0)))
            if ordered:
                stderr *= math.sqrt(_correlation_inflation(res))
        except np.linalg.LinAlgError:
            stderr = math.inf
    return CircleFit((cx, cy), r, rms, stderr, tuple(bool(m) for m in mask), iterations)
