"""Property tests: px <-> mm mappings invert each other; similarities are recovered from points."""
from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from needlerig.vision.calibrate import CameraCalibration

finite = dict(allow_nan=False, allow_infinity=False)


@settings(deadline=None, max_examples=60)
@given(s=st.floats(0.05, 2.0, **finite), angle=st.floats(-180, 180, **finite),
       u0=st.floats(-500, 1000, **finite), v0=st.floats(-500, 1000, **finite), flip=st.booleans(),
       seed=st.integers(0, 10_000))
def test_similarity_is_recovered_from_points(s, angle, u0, v0, flip, seed):
    truth = CameraCalibration.from_scale(s, (u0, v0), x_axis_angle_deg=angle, flip_y=flip)
    rng = np.random.default_rng(seed)
    mm = rng.uniform(-100, 300, (int(rng.integers(3, 12)), 2))
    d1, d2 = mm[1] - mm[0], mm[2] - mm[0]
    if abs(d1[0] * d2[1] - d1[1] * d2[0]) < 1.0:
        mm[2] += [0.0, 50.0]
    cal = CameraCalibration.from_points(truth.mm_to_px(mm), mm, reflect=None)
    probe = rng.uniform(-200, 800, (5, 2))
    assert np.allclose(cal.px_to_mm(probe), truth.px_to_mm(probe), atol=1e-6 * max(1.0, 1000 * s))
    assert np.allclose(cal.into_tissue_px(10.0), truth.into_tissue_px(10.0), atol=1e-6)


@settings(deadline=None, max_examples=60)
@given(seed=st.integers(0, 100_000))
def test_px_mm_round_trip(seed):
    rng = np.random.default_rng(seed)
    a = math.radians(rng.uniform(-30, 30))
    sc = rng.uniform(0.2, 1.0)
    h = np.array([[sc * math.cos(a), -sc * math.sin(a), rng.uniform(-50, 50)],
                  [sc * math.sin(a), sc * math.cos(a), rng.uniform(-50, 50)],
                  [rng.uniform(-2e-4, 2e-4), rng.uniform(-2e-4, 2e-4), 1.0]])
    cal = CameraCalibration.from_homography(h)
    px = rng.uniform(0, 640, (20, 2))
    assert np.allclose(cal.mm_to_px(cal.px_to_mm(px)), px, atol=1e-8)
    single = cal.px_to_mm(px[0])
    assert single.shape == (2,) and np.allclose(single, cal.px_to_mm(px)[0])
