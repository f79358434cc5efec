"""Camera calibration: checkerboard homography, points, port line, scale, YAML."""
from __future__ import annotations

import math

import numpy as np
import pytest

from needlerig.errors import VisionError
from needlerig.vision.calibrate import CameraCalibration
from tests.support.vision_render import render_checkerboard

S = 0.4265  # mm per px


def board_to_px(angle_deg=8.0, origin_px=(140.0, 110.0), persp=(1.5e-4, -1.0e-4), scale=1 / S):
    a = math.radians(angle_deg)
    return np.array([[scale * math.cos(a), -scale * math.sin(a), origin_px[0]],
                     [scale * math.sin(a), scale * math.cos(a), origin_px[1]],
                     [persp[0], persp[1], 1.0]])


def apply(h, pts):
    p = np.column_stack([pts, np.ones(len(pts))]) @ np.asarray(h).T
    return p[:, :2] / p[:, 2:]


def board_region_px(h, square_mm=10.0, pattern=(9, 6)):
    xs = np.linspace(0, (pattern[0] - 1) * square_mm, 7)
    ys = np.linspace(0, (pattern[1] - 1) * square_mm, 5)
    mm = np.array([(x, y) for x in xs for y in ys])
    return mm, apply(h, mm)


def test_checkerboard_recovers_a_known_homography():
    h = board_to_px()
    img = render_checkerboard(h, (9, 6), 10.0, seed=1)
    cal = CameraCalibration.from_checkerboard(img, (9, 6), 10.0)
    mm, px = board_region_px(h)
    assert np.abs(cal.px_to_mm(px) - mm).max() < 0.03
    assert np.abs(cal.mm_to_px(mm) - px).max() < 0.08
    assert cal.residual_px < 0.1 and cal.residual_mm < 0.05
    assert cal.points == 54 and cal.kind == "checkerboard" and cal.image_size == (640, 480)
    # the normalised homography itself matches the truth px -> mm
    truth = np.linalg.inv(h)
    truth /= truth[2, 2]
    assert np.allclose(cal.h_px_to_mm, truth, rtol=0.02, atol=2e-4)


def test_checkerboard_origin_and_angle_place_the_board_in_the_tissue_frame():
    h = board_to_px(angle_deg=-5.0)
    img = render_checkerboard(h, (9, 6), 10.0, seed=2)
    cal = CameraCalibration.from_checkerboard(img, (9, 6), 10.0, origin_mm=(30.0, 5.0), angle_deg=90.0)
    mm, px = board_region_px(h)
    expected = np.column_stack([30.0 - mm[:, 1], 5.0 + mm[:, 0]])  # board x -> tissue +y
    assert np.abs(cal.px_to_mm(px) - expected).max() < 0.03


def test_checkerboard_frame_is_normalised_to_the_image_top_left():
    # the board is upside down in the image: its own first corner is at the bottom right
    h = board_to_px(angle_deg=180.0, origin_px=(480.0, 330.0), persp=(0.0, 0.0))
    img = render_checkerboard(h, (9, 6), 10.0, seed=3)
    cal = CameraCalibration.from_checkerboard(img, (9, 6), 10.0)
    last = apply(h, np.array([[80.0, 50.0]]))[0]  # the renderer's last inner corner: now top-left
    assert cal.px_to_mm(last) == pytest.approx([0.0, 0.0], abs=0.03)
    first = apply(h, np.array([[0.0, 0.0]]))[0]
    assert cal.px_to_mm(first) == pytest.approx([80.0, 50.0], abs=0.05)


def test_small_5mm_board_at_the_rig_scale():
    h = board_to_px(angle_deg=3.0, persp=(0.0, 0.0))
    img = render_checkerboard(h, (9, 6), 5.0, seed=4)
    cal = CameraCalibration.from_checkerboard(img, (9, 6), 5.0)
    assert cal.residual_px < 0.2
    assert cal.mm_per_px_at((200.0, 150.0)) == pytest.approx(S, rel=0.01)


def test_no_checkerboard_is_a_clear_error():
    img = np.full((480, 640, 3), 128, np.uint8)
    with pytest.raises(VisionError, match="no 9x6 checkerboard found"):
        CameraCalibration.from_checkerboard(img, (9, 6), 5.0)
    with pytest.raises(VisionError, match="square_mm"):
        CameraCalibration.from_checkerboard(img, (9, 6), -1.0)


def test_from_scale_is_the_simulated_camera_pose():
    cal = CameraCalibration.from_scale(S, (20.0, 40.0))
    assert cal.mm_to_px([0.0, 0.0]) == pytest.approx([20.0, 40.0])
    assert cal.mm_to_px([S * 100, S * 50]) == pytest.approx([120.0, 90.0])
    assert cal.px_to_mm(np.array([[120.0, 90.0], [20.0, 40.0]])) == pytest.approx(
        np.array([[S * 100, S * 50], [0.0, 0.0]]))
    assert cal.port_px(S * 10) == pytest.approx((30.0, 40.0))
    assert cal.into_tissue_px(0.0) == pytest.approx((0.0, 1.0))
    assert cal.mm_per_px_at((300.0, 300.0)) == pytest.approx(S)
    flipped = CameraCalibration.from_scale(S, (20.0, 400.0), flip_y=True)
    assert flipped.into_tissue_px(0.0) == pytest.approx((0.0, -1.0))
    rotated = CameraCalibration.from_scale(S, (0.0, 0.0), x_axis_angle_deg=90.0)
    assert rotated.mm_to_px([S, 0.0]) == pytest.approx([0.0, 1.0], abs=1e-12)
    assert rotated.mm_to_px([0.0, S]) == pytest.approx([-1.0, 0.0], abs=1e-12)


def test_similarity_from_two_points_and_least_squares_from_many():
    truth = CameraCalibration.from_scale(0.5, (10.0, 20.0), x_axis_angle_deg=12.0)
    mm = np.array([[0.0, 0.0], [100.0, 0.0]])
    cal = CameraCalibration.from_points(truth.mm_to_px(mm), mm)
    probe = np.array([[300.0, 200.0], [50.0, 400.0]])
    assert cal.px_to_mm(probe) == pytest.approx(truth.px_to_mm(probe), abs=1e-9)
    assert cal.residual_px < 1e-9 and cal.points == 2
    rng = np.random.default_rng(0)
    mm = rng.uniform(0, 200, (30, 2))
    px = truth.mm_to_px(mm) + rng.normal(0, 0.3, (30, 2))
    cal = CameraCalibration.from_points(px, mm)
    assert cal.px_to_mm(probe) == pytest.approx(truth.px_to_mm(probe), abs=0.1)
    assert 0.2 < cal.residual_px < 0.5
    assert cal.residual_mm == pytest.approx(cal.residual_px * 0.5, rel=0.05)


def test_reflection_is_chosen_from_three_points_or_forced():
    mirrored = CameraCalibration.from_scale(0.4, (20.0, 460.0), flip_y=True)
    mm = np.array([[0.0, 0.0], [100.0, 0.0], [30.0, 80.0]])
    px = mirrored.mm_to_px(mm)
    best = CameraCalibration.from_points(px, mm, reflect=None)
    assert best.residual_px < 1e-9
    forced = CameraCalibration.from_points(px, mm, reflect=True)
    assert forced.residual_px < 1e-9
    proper = CameraCalibration.from_points(px, mm, reflect=False)
    assert proper.residual_px > 10.0


def test_port_line_defines_the_x_axis_and_the_tissue_side():
    for side_v, expected_dir in ((300.0, (0.0, 1.0)), (10.0, (0.0, -1.0))):
        cal = CameraCalibration.from_port_line((20.0, 40.0), (620.0, 40.0), 0.0, 600 * S,
                                               tissue_side_px=(300.0, side_v))
        assert cal.px_to_mm([320.0, 40.0]) == pytest.approx([300 * S, 0.0], abs=1e-9)
        assert cal.into_tissue_px(10.0) == pytest.approx(expected_dir, abs=1e-9)
        assert cal.px_to_mm([300.0, side_v])[1] > 0
    with pytest.raises(VisionError, match="port line"):
        CameraCalibration.from_port_line((20.0, 40.0), (620.0, 40.0), 0.0, 10.0, tissue_side_px=(300.0, 40.0))


def test_homography_from_points():
    h = board_to_px(angle_deg=20.0)
    mm = np.array([[0, 0], [80, 0], [80, 50], [0, 50], [40, 25]], float)
    cal = CameraCalibration.from_points(apply(h, mm), mm, model="homography")
    probe_mm = np.array([[10.0, 10.0], [70.0, 40.0]])
    assert cal.mm_to_px(probe_mm) == pytest.approx(apply(h, probe_mm), abs=1e-4)


@pytest.mark.parametrize("kwargs,message", [
    (dict(px_points=[[0, 0]], mm_points=[[0, 0]]), "at least 2"),
    (dict(px_points=[[0, 0], [1, 1]], mm_points=[[0, 0]]), "2 px points but 1 mm points"),
    (dict(px_points=[[0, 0], [1, 1], [2, 0]], mm_points=[[0, 0], [1, 1], [2, 0]], model="homography"),
     "at least 4"),
    (dict(px_points=[[0, 0], [1, 1]], mm_points=[[0, 0], [1, 1]], model="affine"),
     "unknown calibration model"),
    (dict(px_points=[[0, 0], [1, 1]], mm_points=[[0, 0], [1, 1]], reflect=None), "at least 3"),
    (dict(px_points=[[1, 1], [1, 1]], mm_points=[[0, 0], [1, 1]]), "identical"),
])
def test_bad_point_sets(kwargs, message):
    with pytest.raises(VisionError, match=message):
        CameraCalibration.from_points(**kwargs)


def test_yaml_round_trip_and_errors(tmp_path):
    h = board_to_px()
    cal = CameraCalibration.from_checkerboard(render_checkerboard(h, seed=5), (9, 6), 10.0)
    path = tmp_path / "camera.yaml"
    cal.save_yaml(path)
    back = CameraCalibration.load_yaml(path)
    assert back == cal
    with pytest.raises(VisionError, match="cannot read calibration"):
        CameraCalibration.load_yaml(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("camera_calibration: [1, 2\n")
    with pytest.raises(VisionError, match="invalid YAML"):
        CameraCalibration.load_yaml(tmp_path / "bad.yaml")
    (tmp_path / "typo.yaml").write_text("camera_calibration:\n  px_to_mm_h: [[1,0,0],[0,1,0],[0,0,1]]\n"
                                        "  residul_px: 1\n")
    with pytest.raises(VisionError, match="residul_px: unknown key"):
        CameraCalibration.load_yaml(tmp_path / "typo.yaml")
    (tmp_path / "sing.yaml").write_text("camera_calibration:\n  px_to_mm_h: [[1,0,0],[2,0,0],[0,0,1]]\n")
    with pytest.raises(VisionError, match="singular"):
        CameraCalibration.load_yaml(tmp_path / "sing.yaml")
