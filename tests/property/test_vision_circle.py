"""Property tests: the circle fit recovers any circle and is invariant to rigid motions."""
from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from needlerig.vision.circle import fit_circle

finite = dict(allow_nan=False, allow_infinity=False)


@settings(deadline=None, max_examples=60)
@given(cx=st.floats(-500, 500, **finite), cy=st.floats(-500, 500, **finite),
       r=st.floats(5, 1000, **finite), a0=st.floats(0, 360, **finite),
       span=st.floats(10, 350, **finite), n=st.integers(5, 200))
def test_noise_free_arcs_are_recovered(cx, cy, r, a0, span, n):
    t = np.radians(a0 + np.linspace(0.0, span, n))
    pts = np.column_stack([cx + r * np.cos(t), cy + r * np.sin(t)])
    f = fit_circle(pts)
    scale = max(r, abs(cx), abs(cy), 1.0)
    assert abs(f.radius - r) <= 1e-6 * scale
    assert math.hypot(f.center[0] - cx, f.center[1] - cy) <= 1e-6 * scale
    assert f.rms <= 1e-6 * scale


@settings(deadline=None, max_examples=40)
@given(seed=st.integers(0, 10_000), angle=st.floats(-math.pi, math.pi, **finite),
       dx=st.floats(-300, 300, **finite), dy=st.floats(-300, 300, **finite))
def test_fit_commutes_with_rotation_and_translation(seed, angle, dx, dy):
    rng = np.random.default_rng(seed)
    r = rng.uniform(20, 400)
    t = np.radians(rng.uniform(0, 360) + np.linspace(0, rng.uniform(20, 180), 80))
    pts = np.column_stack([r * np.cos(t), r * np.sin(t)]) + rng.normal(0, 0.3, (80, 2))
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    moved = pts @ rot.T + [dx, dy]
    a, b = fit_circle(pts), fit_circle(moved)
    assert abs(a.radius - b.radius) <= 1e-6 * r
    c = rot @ np.array(a.center) + [dx, dy]
    assert math.hypot(c[0] - b.center[0], c[1] - b.center[1]) <= 1e-6 * r
    assert abs(a.radius_stderr - b.radius_stderr) <= 1e-6 * max(a.radius_stderr, 1e-9) + 1e-9
