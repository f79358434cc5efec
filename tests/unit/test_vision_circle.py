"""Circle fit: algebraic start, geometric refinement, RANSAC, standard error."""
from __future__ import annotations

import math

import numpy as np
import pytest

from needlerig.errors import VisionError
from needlerig.vision.circle import fit_circle, taubin


def arc(center, radius, a0_deg, span_deg, n, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.radians(a0_deg + np.linspace(0.0, span_deg, n))
    pts = np.column_stack([center[0] + radius * np.cos(t), center[1] + radius * np.sin(t)])
    return pts + rng.normal(0.0, noise, pts.shape)


def test_exact_points_give_the_exact_circle():
    pts = arc((12.5, -40.0), 351.7, 10.0, 25.0, 50)
    fit = fit_circle(pts)
    assert fit.center == pytest.approx((12.5, -40.0), abs=1e-6)
    assert fit.radius == pytest.approx(351.7, rel=1e-9)
    assert fit.rms < 1e-6
    assert all(fit.inliers) and fit.inlier_count == 50


def test_taubin_alone_is_close_and_refinement_improves_on_short_noisy_arcs():
    errs_taubin, errs_fit = [], []
    for seed in range(30):
        pts = arc((0.0, 0.0), 350.0, 30.0, 12.0, 150, noise=0.1, seed=seed)
        errs_taubin.append(taubin(pts)[2] - 350.0)
        errs_fit.append(fit_circle(pts).radius - 350.0)
    # both essentially unbiased on a short arc (Kasa would underestimate strongly)
    assert abs(np.mean(errs_fit)) < 3 * np.std(errs_fit) / math.sqrt(30) + 0.5
    assert np.mean(np.abs(errs_fit)) <= np.mean(np.abs(errs_taubin)) * 1.05


def test_stderr_matches_the_scatter_of_repeated_fits():
    radii, stderrs = [], []
    for seed in range(200):
        pts = arc((5.0, 5.0), 100.0, 0.0, 40.0, 60, noise=0.2, seed=seed)
        f = fit_circle(pts)
        radii.append(f.radius)
        stderrs.append(f.radius_stderr)
    assert np.std(radii) == pytest.approx(np.mean(stderrs), rel=0.2)


def test_ordered_inflates_the_stderr_of_correlated_residuals():
    rng = np.random.default_rng(1)
    pts = arc((0.0, 0.0), 200.0, 0.0, 30.0, 300)
    # smooth (strongly correlated) radial error along the arc
    wiggle = np.convolve(rng.normal(0, 1, 340), np.ones(41) / 41, mode="valid")[:300] * 0.3
    t = np.arctan2(pts[:, 1], pts[:, 0])
    pts = pts + wiggle[:, None] * np.column_stack([np.cos(t), np.sin(t)])
    plain = fit_circle(pts)
    ordered = fit_circle(pts, ordered=True)
    assert ordered.radius == plain.radius
    assert ordered.radius_stderr > 3 * plain.radius_stderr


def test_ransac_rejects_outliers_reproducibly():
    pts = arc((50.0, 80.0), 120.0, 200.0, 60.0, 120, noise=0.05, seed=2)
    rng = np.random.default_rng(3)
    bad = rng.choice(120, size=25, replace=False)
    pts[bad] += rng.normal(0.0, 15.0, (25, 2))
    plain = fit_circle(pts)
    robust = fit_circle(pts, ransac=True, ransac_threshold=0.5, seed=4)
    again = fit_circle(pts, ransac=True, ransac_threshold=0.5, seed=4)
    assert robust == again
    assert abs(robust.radius - 120.0) < 0.1 < abs(plain.radius - 120.0)
    flagged = np.nonzero(~np.array(robust.inliers))[0]
    assert set(flagged) <= set(bad.tolist()) and len(flagged) >= 20
    assert robust.rms < 0.1


@pytest.mark.parametrize("points,message", [
    ([[0, 0], [1, 1]], "at least 3"),
    ([[0, 0], [1, 1], [2, 2], [3, 3]], "collinear"),
    ([[0, 0], [0, 0], [0, 0]], "identical"),
    ([[0, 0], [1, float("nan")], [2, 0]], "finite"),
    ([0, 1, 2], "shape"),
])
def test_degenerate_inputs_raise(points, message):
    with pytest.raises(VisionError, match=message):
        fit_circle(points)


def test_residuals_are_signed_distances():
    f = fit_circle(arc((0.0, 0.0), 10.0, 0.0, 90.0, 20))
    assert f.residuals(np.array([[12.0, 0.0], [0.0, 9.0]])) == pytest.approx([2.0, -1.0], abs=1e-6)
