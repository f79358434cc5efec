"""The emulated camera's scene: beads, the light's drift and flicker, the calibration board."""
from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest

from needlerig.clock import FakeClock
from needlerig.protocol.tmcl import Command, Request
from needlerig.sim_firmware import CameraConfig, NeedleConfig, SimConfig, SimRig, camera_with_errors

REALISTIC = camera_with_errors(CameraConfig())
SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-5)


def rig_with(camera: CameraConfig) -> tuple[SimRig, FakeClock]:
    clock = FakeClock()
    needle = NeedleConfig(placement_sigma_x_mm=0.0, placement_sigma_angle_deg=0.0, curvature_noise_rel=0.0,
                          true_radius_mm=1e6)
    return SimRig(SimConfig(needle=needle, camera=camera), clock=clock), clock


def redness(image: np.ndarray) -> np.ndarray:
    f = image.astype(float)
    return f[..., 2] - 0.5 * (f[..., 0] + f[..., 1])


# ------------------------------------------------------------------ beads
@pytest.mark.parametrize("config", [CameraConfig(), REALISTIC], ids=["ideal", "realistic"])
def test_beads_are_seen_where_they_are_and_centred_on_the_projected_centre(config):
    beads = ((80.0, 40.0), (160.5, 95.25), (230.0, 130.0))
    with_beads, _ = rig_with(replace(config, targets_mm=beads, noise_sigma=0.0))
    without, _ = rig_with(replace(config, targets_mm=beads, noise_sigma=0.0, show_targets=False))
    image, plain = with_beads.camera.frame()[0], without.camera.frame()[0]
    diff = np.abs(image.astype(float) - plain.astype(float)).sum(axis=2)
    for bead in beads:
        u, v = with_beads.camera.mm_to_px(bead)
        iu, iv = int(round(u)), int(round(v))
        b, g, r = image[iv, iu].astype(int)
        assert r > b + 60 and r > g + 60  # a red bead on the yellowish gel
        win = diff[iv - 4:iv + 5, iu - 4:iu + 5]
        vv, uu = np.mgrid[iv - 4:iv + 5, iu - 4:iu + 5]
        centroid = np.array([(win * uu).sum(), (win * vv).sum()]) / win.sum()
        assert np.hypot(*(centroid - (u, v))) < 0.05  # radially symmetric: centre = projected centre
        area_px = (diff[iv - 4:iv + 5, iu - 4:iu + 5] > 30).sum()
        expected = math.pi * (0.75 / config.mm_per_px) ** 2
        assert 0.5 * expected < area_px < 2.0 * expected  # 1.5 mm across
    assert with_beads.camera.beads_mm() == list(beads) and without.camera.beads_mm() == []


def test_the_needle_covers_part_of_a_bead_it_reaches():
    rig, clock = rig_with(replace(REALISTIC, targets_mm=((100.0, 30.0),), noise_sigma=0.0))
    rig.place(100.0, 90.0)  # straight down through the bead's centre
    before, _ = rig.camera.frame()
    rig.bus.transact(Request(1, Command.MVP, 0, 0, 40 * 25600))  # 40 mm
    clock.advance(60.0)
    after, _ = rig.camera.frame()
    u, v = np.round(rig.camera.mm_to_px((100.0, 30.0))).astype(int)
    red_before = (redness(before)[v - 4:v + 5, u - 4:u + 5] > 60).sum()
    red_after = (redness(after)[v - 4:v + 5, u - 4:u + 5] > 60).sum()
    assert red_before >= 8 and 0 < red_after < red_before - 2  # partly covered, still seen either side
    assert after[v, u].mean() < before[v, u].mean() - 40  # the needle is drawn over the bead


def test_set_targets_moves_the_beads():
    rig, _ = rig_with(replace(REALISTIC, noise_sigma=0.0))
    rig.camera.set_targets([(150.0, 100.0)])
    u, v = np.round(rig.camera.mm_to_px((150.0, 100.0))).astype(int)
    assert redness(rig.camera.frame()[0])[v, u] > 60
    assert rig.truth().beads_mm == ((150.0, 100.0),)


# ------------------------------------------------------------------ light
def test_flicker_is_bounded_seeded_and_changes_every_frame():
    cfg = replace(CameraConfig(), noise_sigma=0.0, flicker=0.01, seed=5)
    steady, _ = rig_with(replace(cfg, flicker=0.0))
    a, _ = rig_with(cfg)
    b, _ = rig_with(cfg)
    ref = steady.camera.frame()[0].astype(float).mean()
    ratios, gains = [], []
    for _ in range(12):
        ratios.append(a.camera.frame()[0].astype(float).mean() / ref)
        gains.append(a.camera.last_gain)
    again = [b.camera.frame()[0].astype(float).mean() / ref for _ in range(12)]
    assert ratios == again  # seeded
    assert all(abs(g - 1.0) <= 0.01 for g in gains) and np.std(gains) > 0.002
    assert np.allclose(ratios, gains, atol=0.003)  # the whole frame scales with the gain (uint8 rounding)
    other, _ = rig_with(replace(cfg, seed=6))
    assert [other.camera.frame()[0].astype(float).mean() / ref for _ in range(12)] != ratios


def test_illumination_drift_is_slow_bounded_and_seeded():
    cfg = replace(CameraConfig(), noise_sigma=0.0, illumination_drift=0.05, illumination_drift_period_s=240.0)
    rig, clock = rig_with(cfg)
    cam = rig.camera
    times = np.arange(0.0, 1200.0, 7.0)
    gains = np.array([cam.illumination(t) for t in times])
    assert np.abs(gains - 1.0).max() <= 0.05 + 1e-6
    assert np.abs(gains - gains[0]).max() > 0.03  # it does change over minutes
    step = np.abs(cam.illumination(60.05) - cam.illumination(60.0)).max()
    assert step < 1e-3  # and little between two frames
    assert np.array_equal(rig_with(cfg)[0].camera.illumination(300.0), cam.illumination(300.0))
    assert not np.array_equal(rig_with(replace(cfg, seed=4))[0].camera.illumination(300.0),
                              cam.illumination(300.0))
    f0, _ = cam.frame()
    clock.advance(100.0)
    f1, _ = cam.frame()
    ratio = cam.illumination(100.0) / cam.illumination(0.0)
    expected = np.clip(f0.astype(float) * ratio[..., None], 0, 255)
    assert np.abs(f1.astype(float) - expected).max() <= 1.51  # the frame follows the gain (uint8 rounding)
    assert np.abs(f1.astype(float) - f0.astype(float)).mean() > 1.0
    steady, sclock = rig_with(replace(cfg, illumination_drift=0.0))
    g0, _ = steady.camera.frame()
    sclock.advance(100.0)
    assert np.array_equal(steady.camera.frame()[0], g0) and steady.camera.illumination(5.0) is None


# ------------------------------------------------------------------ board
POSES = [
    {"x_mm": 40.0, "y_mm": 20.0},
    {"x_mm": 150.0, "y_mm": 50.0, "angle_deg": 10.0},
    {"x_mm": 60.0, "y_mm": 30.0, "tilt_x_deg": 25.0},
    {"x_mm": 120.0, "y_mm": 20.0, "tilt_y_deg": -25.0, "angle_deg": 4.0},
    {"x_mm": 90.0, "y_mm": 60.0, "tilt_x_deg": -20.0, "tilt_y_deg": 20.0},
    {"x_mm": 130.0, "y_mm": 70.0, "tilt_x_deg": 15.0, "tilt_y_deg": 25.0, "z_mm": 10.0},
    {"x_mm": 10.0, "y_mm": 10.0, "angle_deg": 3.0, "tilt_y_deg": 30.0},
]


def test_board_pose_semantics():
    rig, _ = rig_with(CameraConfig())
    cam = rig.camera
    flat = cam.board_corners_mm({"x_mm": 30.0, "y_mm": 20.0, "angle_deg": 30.0})
    a = math.radians(30.0)
    i, j = 4, 3
    b = np.array([i * 10.0, j * 10.0])
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    expected = np.array([30.0, 20.0]) + rot @ b
    assert flat[j * 9 + i] == pytest.approx([*expected, 0.0])
    assert flat.shape == (54, 3) and np.all(flat[:, 2] == 0.0)
    tx = cam.board_corners_mm({"x_mm": 0.0, "y_mm": 0.0, "tilt_x_deg": 10.0})
    c10, s10 = math.cos(math.radians(10)), math.sin(math.radians(10))
    assert tx[5 * 9 + 0] == pytest.approx([0.0, 50.0 * c10, 50.0 * s10])
    ty = cam.board_corners_mm({"x_mm": 0.0, "y_mm": 0.0, "tilt_y_deg": 10.0, "z_mm": 2.0})
    assert ty[8] == pytest.approx([80.0 * c10, 0.0, 2.0 + 80.0 * s10])
    # the corners are an orthonormal grid of 10 mm squares, tilted or not
    for pose in POSES:
        c = cam.board_corners_mm(pose).reshape(6, 9, 3)
        assert np.allclose(np.linalg.norm(np.diff(c, axis=1), axis=2), 10.0)
        assert np.allclose(np.linalg.norm(np.diff(c, axis=0), axis=2), 10.0)
        assert np.allclose((np.diff(c, axis=1)[:-1] * np.diff(c, axis=0)[:, :-1]).sum(axis=2), 0.0, atol=1e-9)


def test_the_board_is_drawn_opaque_with_its_squares_and_margin():
    rig, _ = rig_with(replace(REALISTIC, noise_sigma=0.0, targets_mm=((70.0, 35.0),)))
    cam = rig.camera
    plain, _ = cam.frame()
    pose = cam.place_board({"x_mm": 50.0, "y_mm": 25.0, "angle_deg": 6.0})
    assert pose == {"x_mm": 50.0, "y_mm": 25.0, "z_mm": 0.0, "angle_deg": 6.0, "tilt_x_deg": 0.0,
                    "tilt_y_deg": 0.0}
    image, _ = cam.frame()
    gray = image.astype(float).mean(axis=2)

    def at(bx, by):
        u, v = np.round(cam.world_to_px(cam.board_points_xyz(pose, np.array([[bx, by]]))[0])).astype(int)
        return gray[v, u], (u, v)

    assert at(-5.0, -5.0)[0] < 70  # the first square (bx, by in -s..0) is dark
    assert at(5.0, -5.0)[0] > 170 and at(-5.0, 5.0)[0] > 170
    assert at(85.0, 45.0)[0] < 70 and at(85.0, 55.0)[0] > 170  # (8, 4): even -> dark; (8, 5) light
    assert at(-15.0, 30.0)[0] > 170 and at(95.0, 65.0)[0] > 170  # the white margin
    _, (u, v) = at(-25.0, 30.0)  # outside the board: the scene as before
    assert abs(gray[v, u] - plain[v, u].astype(float).mean()) < 1.0
    # the bead at (70, 35) is under the board: covered
    bu, bv = np.round(cam.mm_to_px((70.0, 35.0))).astype(int)
    assert redness(plain)[bv, bu] > 60 and abs(redness(image)[bv, bu]) < 15
    assert cam.place_board(None) is None and cam.board_pose is None
    assert np.array_equal(cam.frame()[0], plain)


@pytest.mark.parametrize("config", [replace(CameraConfig(), noise_sigma=2.0), REALISTIC],
                         ids=["ideal", "realistic"])
def test_found_board_corners_land_on_the_true_projection(config):
    rig, _ = rig_with(config)
    cam = rig.camera
    worst = []
    for pose in POSES:
        cam.place_board(pose)
        gray = cv2.cvtColor(cam.frame()[0], cv2.COLOR_BGR2GRAY)
        ok, corners = cv2.findChessboardCorners(gray, (9, 6))
        assert ok, pose
        corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), SUBPIX).reshape(-1, 2)
        truth = cam.board_corners_px()
        err = min(np.hypot(*(corners - truth).T).max(), np.hypot(*(corners[::-1] - truth).T).max())
        worst.append(err)
    assert max(worst) < 0.3, worst


def test_cv2_calibratecamera_over_tilted_boards_recovers_the_true_lens():
    rig, _ = rig_with(REALISTIC)
    cam = rig.camera
    objp = np.zeros((54, 3), np.float32)
    objp[:, :2] = np.mgrid[0:9, 0:6].T.reshape(-1, 2) * 10.0  # corner (i, j) at (10 i, 10 j, 0)
    obj, img = [], []
    for pose in POSES:
        cam.place_board(pose)
        gray = cv2.cvtColor(cam.frame()[0], cv2.COLOR_BGR2GRAY)
        ok, corners = cv2.findChessboardCorners(gray, (9, 6))
        assert ok
        obj.append(objp)
        img.append(cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), SUBPIX))
    flags = cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3 | cv2.CALIB_FIX_K2
    rms, k, dist, _, _ = cv2.calibrateCamera(obj, img, (640, 480), None, None, flags=flags)
    true_k, true_dist, _, _ = cam.opencv_model()
    assert rms < 0.15
    assert dist.ravel()[0] == pytest.approx(REALISTIC.k1, abs=0.01)
    assert k[0, 0] == pytest.approx(true_k[0, 0], rel=0.01)
    assert k[1, 1] == pytest.approx(true_k[1, 1], rel=0.01)
    assert k[0, 2] == pytest.approx(true_k[0, 2], abs=5.0) and k[1, 2] == pytest.approx(true_k[1, 2], abs=5.0)


@pytest.mark.parametrize("pose,message", [
    ({"y_mm": 1.0}, "board pose needs 'x_mm'"),
    ({"x_mm": 1.0, "y_mm": 2.0, "roll_deg": 3.0}, "unknown board pose key 'roll_deg'"),
    ({"x_mm": "near", "y_mm": 2.0}, "board pose x_mm must be a finite number, got 'near'"),
    ({"x_mm": 1.0, "y_mm": 2.0, "tilt_x_deg": 75.0}, "tilt_x_deg must be within -60..60, got 75.0"),
    ({"x_mm": 1.0, "y_mm": 2.0, "z_mm": 480.0}, "put part of the board behind the camera"),
    ([1.0, 2.0], "a board pose must be a JSON object"),
])
def test_a_bad_board_pose_is_refused_and_changes_nothing(pose, message):
    rig, _ = rig_with(CameraConfig())
    kept = rig.camera.place_board({"x_mm": 40.0, "y_mm": 20.0})
    with pytest.raises(ValueError, match=message):
        rig.camera.place_board(pose)
    assert rig.camera.board_pose == kept


def test_frames_stay_fast_with_the_realistic_camera_and_a_board():
    """Not a timing test (benchmarks/ holds those): the frame path does no per-frame back-projection."""
    rig, clock = rig_with(replace(REALISTIC, illumination_drift=0.03, flicker=0.004))
    cam = rig.camera
    cam.place_board(POSES[2])
    calls = []
    original = cam._rays
    cam._rays = lambda *a: calls.append(1) or original(*a)
    for _ in range(3):
        clock.advance(0.1)
        cam.frame()
    assert calls == []
