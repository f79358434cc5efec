"""The simulated camera: frame format, pose, needle rendering, targets, determinism."""
from __future__ import annotations

import numpy as np
import pytest

from needlerig.clock import FakeClock
from needlerig.protocol.tmcl import Command, Request
from needlerig.sim_firmware import CameraConfig, NeedleConfig, SimConfig, SimRig
from needlerig.sim_firmware.camera import SimCamera


def rig_with(camera: CameraConfig | None = None) -> tuple[SimRig, FakeClock]:
    clock = FakeClock()
    config = SimConfig(needle=NeedleConfig(placement_sigma_x_mm=0.0, placement_sigma_angle_deg=0.0,
                                           curvature_noise_rel=0.0, true_radius_mm=1e6),
                       camera=camera or CameraConfig())
    return SimRig(config, clock=clock), clock


def test_frame_is_640x480_bgr_uint8_with_the_simulation_timestamp():
    rig, clock = rig_with()
    clock.advance(3.25)
    image, t = rig.camera.frame()
    assert image.shape == (480, 640, 3) and image.dtype == np.uint8
    assert t == 3.25


def test_default_pose_maps_origin_and_scale():
    rig, _ = rig_with()
    cam = rig.camera
    assert cam.mm_to_px((0.0, 0.0)) == pytest.approx((20.0, 40.0))
    assert cam.mm_to_px((0.4265 * 100, 0.4265 * 50)) == pytest.approx((120.0, 90.0))
    pts = np.array([[10.0, 5.0], [200.0, 130.0]])
    assert cam.px_to_mm(cam.mm_to_px(pts)) == pytest.approx(pts)


def test_rotated_pose_round_trips():
    rig, _ = rig_with(CameraConfig(rotation_deg=3.0, origin_px=(30.0, 50.0), mm_per_px=0.5))
    cam = rig.camera
    assert cam.mm_to_px((10.0, 0.0))[1] > 50.0  # x tilted downwards by +3 deg
    pts = np.random.default_rng(0).uniform(0, 100, size=(20, 2))
    assert cam.px_to_mm(cam.mm_to_px(pts)) == pytest.approx(pts)


def test_the_inserted_needle_is_a_thin_dark_line_where_the_truth_says():
    rig, clock = rig_with(CameraConfig(noise_sigma=0.0))
    rig.place(100.0, 90.0)  # straight down (radius 1e6 mm)
    before, _ = rig.camera.frame()
    rig.bus.transact(Request(1, Command.MVP, 0, 0, 40 * 25600))
    clock.advance(60.0)
    image, _ = rig.camera.frame()
    gray_before = before.mean(axis=2)
    gray = image.mean(axis=2)
    u0, _ = rig.camera.mm_to_px((100.0, 0.0))
    for y_mm in (10.0, 20.0, 30.0):
        v = int(round(rig.camera.mm_to_px((100.0, y_mm))[1]))
        row = gray[v, :]
        darkest = int(np.argmin(row))
        assert abs(darkest - u0) <= 1
        assert row[darkest] < gray_before[v, darkest] - 60  # clearly darker than gel
        dark = np.flatnonzero(gray_before[v] - row > 20)
        assert 1 <= len(dark) <= 3  # 0.71 mm = 1.7 px, anti-aliased
        assert row[darkest] > 0  # not a saturated block
    v_deep = int(round(rig.camera.mm_to_px((100.0, 50.0))[1]))  # beyond the tip
    assert abs(gray[v_deep, int(round(u0))] - gray_before[v_deep, int(round(u0))]) < 5


def test_sensor_noise_is_seeded_and_varies_per_frame():
    a, _ = rig_with(CameraConfig(seed=9))
    b, _ = rig_with(CameraConfig(seed=9))
    fa1, fa2 = a.camera.frame()[0], a.camera.frame()[0]
    fb1 = b.camera.frame()[0]
    assert np.array_equal(fa1, fb1)
    diff = fa1.astype(int) - fa2.astype(int)
    assert 1.0 < diff.std() < 5.0  # sqrt(2) * sigma 2


def test_targets_are_drawn_as_reddish_markers():
    rig, _ = rig_with(CameraConfig(targets_mm=((60.0, 40.0),), noise_sigma=0.0))
    image, _ = rig.camera.frame()
    u, v = np.round(rig.camera.mm_to_px((60.0, 40.0))).astype(int)
    b, g, r = image[v, u].astype(int)
    assert r > b + 60 and r > g + 60
    plain, _ = rig_with(CameraConfig(targets_mm=((60.0, 40.0),), show_targets=False, noise_sigma=0.0))
    b2, g2, r2 = plain.camera.frame()[0][v, u].astype(int)
    assert abs(r2 - g2) < 30


def test_background_has_gel_texture_and_an_illumination_gradient():
    rig, _ = rig_with(CameraConfig(noise_sigma=0.0))
    gray = rig.camera.frame()[0].mean(axis=2)
    gel = gray[60:380, 40:600]
    assert gel.std() > 2.0  # texture
    left, right = gel[:, :100].mean(), gel[:, -100:].mean()
    assert right > left + 5  # the light comes from the right
    air = gray[5:30, 100:500].mean()
    assert air < gel.mean() - 50


def test_sheath_is_drawn_above_the_port():
    rig, _ = rig_with(CameraConfig(noise_sigma=0.0))
    rig.place(150.0, 90.0)
    image, _ = rig.camera.frame()
    u, v = np.round(rig.camera.mm_to_px((150.0, -5.0))).astype(int)
    u_off = int(round(rig.camera.mm_to_px((170.0, -5.0))[0]))
    assert image[v, u].mean() > image[v, u_off].mean() + 40


def test_simcamera_can_wrap_a_needle_directly():
    rig, _ = rig_with()
    cam = SimCamera(CameraConfig(width_px=320, height_px=240, mm_per_px=0.9), rig.needle)
    image, _ = cam.frame()
    assert image.shape == (240, 320, 3)


def test_targets_can_be_set_at_run_time():
    rig, _ = rig_with(CameraConfig(noise_sigma=0.0))
    u, v = np.round(rig.camera.mm_to_px((90.0, 70.0))).astype(int)
    before = rig.camera.frame()[0][v, u].astype(int)
    rig.camera.set_targets([(90.0, 70.0)])
    after = rig.camera.frame()[0][v, u].astype(int)
    assert after[2] > after[0] + 60 and abs(before[2] - before[0]) < 40
