"""The emulated camera's true projection: pinhole, tilt, rotation, scale and OpenCV's radial lens."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from needlerig.clock import FakeClock
from needlerig.errors import ConfigError
from needlerig.sim_firmware import (
    CameraConfig,
    SimConfig,
    SimRig,
    camera_with_errors,
    sim_config_from_mapping,
)

REALISTIC = camera_with_errors(CameraConfig())


def camera(config: CameraConfig):
    return SimRig(SimConfig(camera=config), clock=FakeClock()).camera


def plane_points(n: int = 60, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform([0.0, -10.0], [250.0, 150.0], size=(n, 2))


def test_the_nominal_camera_is_the_old_affine_map_exactly():
    cam = camera(CameraConfig(rotation_deg=3.0, origin_px=(30.0, 50.0), mm_per_px=0.5))
    assert cam.ideal
    pts = plane_points()
    r = math.radians(3.0)
    u = 30.0 + (pts[:, 0] * math.cos(r) - pts[:, 1] * math.sin(r)) / 0.5
    v = 50.0 + (pts[:, 0] * math.sin(r) + pts[:, 1] * math.cos(r)) / 0.5
    assert np.array_equal(cam.mm_to_px(pts), pts @ cam.affine[:, :2].T + cam.affine[:, 2])
    assert np.allclose(cam.mm_to_px(pts), np.stack([u, v], 1), atol=1e-12, rtol=0)


def test_the_pinhole_model_without_tilt_and_lens_reduces_to_the_affine_map():
    cam = camera(CameraConfig(rotation_deg=-4.0, origin_px=(25.0, 35.0), mm_per_px=0.45))
    pts = plane_points()
    full = cam.world_to_px(np.hstack([pts, np.zeros((len(pts), 1))]))  # always the pinhole + lens
    assert np.allclose(full, cam.mm_to_px(pts), atol=1e-9, rtol=0)


def test_the_true_projection_is_what_cv2_projectpoints_computes():
    cam = camera(replace_k2(REALISTIC, 0.02))
    k, dist, rvec, tvec = cam.opencv_model()
    pts = plane_points()
    world = np.hstack([pts, np.zeros((len(pts), 1))])  # the world frame is (x, y, -z)
    cv_uv, _ = cv2.projectPoints(world, rvec, tvec, k, dist)
    assert np.allclose(cv_uv.reshape(-1, 2), cam.mm_to_px(pts), atol=1e-9, rtol=0)
    lifted = np.hstack([pts, np.full((len(pts), 1), 7.0)])  # 7 mm above the plane: world w = -7
    cv_up, _ = cv2.projectPoints(lifted * [1.0, 1.0, -1.0], rvec, tvec, k, dist)
    assert np.allclose(cv_up.reshape(-1, 2), cam.world_to_px(lifted), atol=1e-9, rtol=0)


def replace_k2(config: CameraConfig, k2: float) -> CameraConfig:
    from dataclasses import replace

    return replace(config, k2=k2)


def test_the_projection_round_trips_over_the_whole_image():
    cam = camera(replace_k2(REALISTIC, 0.02))
    vv, uu = np.mgrid[0:480:7, 0:640:7].astype(float)
    px = np.stack([uu.ravel(), vv.ravel()], 1)
    assert np.abs(cam.mm_to_px(cam.px_to_mm(px)) - px).max() < 1e-9
    pts = plane_points()
    assert np.abs(cam.px_to_mm(cam.mm_to_px(pts)) - pts).max() < 1e-9
    assert cam.mm_to_px(pts[0]).shape == (2,) and cam.px_to_mm(px[0]).shape == (2,)


def test_the_optical_axis_and_the_scale_at_the_image_centre():
    cam = camera(REALISTIC)
    q = cam.look_at_mm
    assert cam.mm_to_px(q) == pytest.approx(cam.principal_px, abs=1e-9)
    assert tuple(cam.principal_px) == (319.5, 239.5)
    # across the tilt the scale at the centre is mm_per_px; in every direction within cos(tilt)
    scales = []
    for a in np.radians(np.arange(0.0, 180.0, 5.0)):
        d = 1e-3 * np.array([math.cos(a), math.sin(a)])
        scales.append(1e-3 / np.hypot(*(cam.mm_to_px(q + d) - cam.mm_to_px(q - d))) * 2.0)
    assert min(scales) == pytest.approx(REALISTIC.mm_per_px, rel=1e-6)
    assert max(scales) == pytest.approx(REALISTIC.mm_per_px / math.cos(math.radians(2.0)), rel=1e-5)


def test_the_realistic_camera_is_far_enough_from_the_nominal_one_to_matter():
    ideal, real = camera(CameraConfig()), camera(REALISTIC)
    pts = plane_points()
    shift = np.hypot(*(real.mm_to_px(pts) - ideal.mm_to_px(pts)).T)
    assert shift.max() > 5.0 and np.median(shift) > 1.0


def test_without_a_lens_the_plane_maps_by_a_homography_not_an_affine_map():
    from dataclasses import replace

    cam = camera(replace(REALISTIC, k1=0.0, tilt_x_deg=4.0, tilt_y_deg=-3.0))
    pts = plane_points(80)
    uv = cam.mm_to_px(pts)
    k, _, rvec, tvec = cam.opencv_model()
    r = cv2.Rodrigues(rvec)[0]
    h = k @ np.column_stack([r[:, 0], r[:, 1], tvec])  # the plane z = 0: H = K [r1 r2 t]
    back = cv2.perspectiveTransform(pts.reshape(-1, 1, 2), h).reshape(-1, 2)
    assert np.abs(back - uv).max() < 1e-9
    fitted, _ = cv2.findHomography(pts, uv, 0)
    assert np.abs(cv2.perspectiveTransform(pts.reshape(-1, 1, 2), fitted).reshape(-1, 2) - uv).max() < 1e-4
    a, _ = cv2.estimateAffine2D(pts, uv, method=cv2.LMEDS)
    affine = pts @ a[:, :2].T + a[:, 2]
    assert np.abs(affine - uv).max() > 0.5  # the perspective is real


def test_the_lens_is_radial_about_the_image_centre_with_opencvs_k1():
    from dataclasses import replace

    nominal = camera(CameraConfig())
    lens = camera(replace(CameraConfig(), k1=-0.05, distance_mm=400.0))
    pts = plane_points()
    ideal_uv, uv = nominal.mm_to_px(pts), lens.mm_to_px(pts)
    c = lens.principal_px
    rel_ideal, rel = ideal_uv - c, uv - c
    cross = rel_ideal[:, 0] * rel[:, 1] - rel_ideal[:, 1] * rel[:, 0]
    assert np.abs(cross).max() < 1e-6 * np.abs(rel_ideal).max() ** 2  # purely radial
    r2 = (rel_ideal**2).sum(1) / lens.focal_px**2
    assert np.allclose(np.hypot(*rel.T), np.hypot(*rel_ideal.T) * (1.0 - 0.05 * r2), rtol=1e-12)
    assert lens.focal_px == pytest.approx(400.0 / 0.4265)


def local_scale_px_per_mm(cam, at_mm) -> float:
    p = np.asarray(at_mm, dtype=float)
    return float(np.hypot(*(cam.mm_to_px(p + [0.5, 0.0]) - cam.mm_to_px(p - [0.5, 0.0]))))


def test_tilt_signs_put_the_camera_where_the_docstring_says():
    from dataclasses import replace

    tx = camera(replace(CameraConfig(), tilt_x_deg=5.0))
    assert tx.centre_w[1] > tx.look_at_mm[1] + 40.0  # on the +y side of the look-at point
    assert local_scale_px_per_mm(tx, (120.0, 140.0)) > local_scale_px_per_mm(tx, (120.0, 10.0))  # closer
    ty = camera(replace(CameraConfig(), tilt_y_deg=5.0))
    assert ty.centre_w[0] < ty.look_at_mm[0] - 40.0  # on the -x side
    assert local_scale_px_per_mm(ty, (10.0, 70.0)) > local_scale_px_per_mm(ty, (240.0, 70.0))
    assert ty.centre_w[2] == pytest.approx(-500.0 * math.cos(math.radians(5.0)))  # above: world w = -z


def test_camera_with_errors_maps_the_demo_flags():
    base = CameraConfig()
    assert camera_with_errors(base, 0.0, 0.0, 0.0, 0.0) == base
    real = camera_with_errors(base)
    assert math.hypot(real.tilt_x_deg, real.tilt_y_deg) == pytest.approx(2.0)
    assert real.tilt_x_deg > 0 and real.tilt_y_deg > 0
    assert real.rotation_deg == pytest.approx(0.7) and real.k1 == -0.05 and real.k2 == 0.0
    assert real.mm_per_px == pytest.approx(0.4265 * 1.015)
    assert (real.illumination_drift, real.flicker) == (0.0, 0.0)
    lit = camera_with_errors(base, -1.0, -0.5, 0.02, -2.0, illumination_drift=0.03, flicker=0.004)
    assert lit.tilt_x_deg < 0 and lit.rotation_deg == -0.5 and lit.mm_per_px == pytest.approx(0.4265 * 0.98)
    assert (lit.illumination_drift, lit.flicker) == (0.03, 0.004)
    with pytest.raises(ValueError, match="tilt_deg must be a finite number, got nan"):
        camera_with_errors(base, float("nan"))
    with pytest.raises(ValueError, match="scale_error_pct must be within -50..100, got -60"):
        camera_with_errors(base, scale_error_pct=-60.0)
    with pytest.raises(ValueError, match="tilt_x_deg must be within -30..30"):
        camera_with_errors(base, tilt_deg=40.0)


@pytest.mark.parametrize("camera_map,message", [
    ({"tilt_x_deg": 31}, "sim.camera: tilt_x_deg must be within -30..30, got 31"),
    ({"k1": 2.0}, "sim.camera: k1 must be within -1..1, got 2.0"),
    ({"distance_mm": 0}, "sim.camera: distance_mm must be > 0, got 0"),
    ({"flicker": -0.1}, "sim.camera: flicker must be within 0..0.3, got -0.1"),
    ({"board": {"inner_corners": [1, 6]}}, "sim.camera.board: inner_corners must be two counts >= 2"),
    ({"board": {"square_mm": -3}}, "sim.camera.board: square_mm must be > 0, got -3"),
    ({"target_radius_mm": 1.0}, "target_radius_mm"),
])
def test_bad_camera_config_names_the_key(camera_map, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        sim_config_from_mapping({"camera": camera_map})


def test_the_shipped_sim_yaml_keeps_the_ideal_camera():
    from needlerig.sim_firmware import load_sim_config

    cam = load_sim_config("needlerig/data/sim.yaml").camera
    assert cam.ideal and cam.illumination_drift == 0.0 and cam.flicker == 0.0
    assert cam.board.inner_corners == (9, 6) and cam.board.square_mm == 10.0 and cam.bead_diameter_mm == 1.5
