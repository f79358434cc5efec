"""Lens + plane calibration (needlerig.vision.lens) and the port line (vision.surface), on boards
and a phantom rendered independently (tests/support/lens_render.py: a tilted pinhole with
radial distortion, ray-cast, blurred and noised)."""
from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlerig.errors import BoardNotFound, CalibrationRefused, VisionError
from needlerig.vision.calibrate import CameraCalibration, load_calibration
from needlerig.vision.lens import (
    BoardView,
    CameraModel,
    board_points_mm,
    calibrate_camera,
    check_rms,
    find_board_corners,
    placement_to_tissue_mm,
)
from needlerig.vision.needle import DetectorParams, detect_needle
from needlerig.vision.surface import detect_port_line
from tests.support.lens_render import (
    BoardPose,
    PhantomScene,
    TrueCamera,
    board_corners_px,
    lens_poses,
    render_board,
    render_phantom,
)

CAM = TrueCamera()  # k1 -0.05, k2 0.01, tilt 2.0 / -1.5 deg, rotation 0.7 deg, scale +1.5 %


@pytest.fixture(scope="module")
def boards():
    return [(name, pose, placement, render_board(CAM, pose, seed=10 + i, noise_sigma=2.0))
            for i, (name, pose, placement) in enumerate(lens_poses())]


@pytest.fixture(scope="module")
def calibrated(boards):
    return calibrate_camera([BoardView(n, img, pl) for n, _, pl, img in boards])


@pytest.fixture(scope="module")
def phantom_pair():
    port, tip, bead = (130.0, 0.0), (150.0, 60.0), (150.3, 61.0)
    scene = PhantomScene(beads_mm=(bead,), needle_from_mm=port, needle_to_mm=tip, seed=1,
                         needle_inserted=False)
    ref = render_phantom(CAM, scene)
    cur = render_phantom(CAM, replace(scene, needle_inserted=True, seed=2, gain=1.02))
    return ref, cur, port, tip


def field_points(step: int = 20) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(0, 640, step, dtype=float), np.arange(0, 480, step, dtype=float))
    return np.column_stack([uu.ravel(), vv.ravel()])


def test_corners_sub_pixel_and_ordered_like_the_board(boards):
    for name, pose, placement, img in boards:
        angle = placement[2] if placement else 0.0
        found = find_board_corners(img, expected_angle_deg=angle, name=name)
        err = np.hypot(*(found - board_corners_px(CAM, pose)).T)
        assert err.max() < 0.3, (name, err.max())


def test_the_180_degree_symmetry_is_resolved_by_the_placement():
    # the board laid the other way round on the phantom: its origin far right, x pointing left
    pose = BoardPose((160.0, 100.0, 0.0), angle_deg=181.0)
    img = render_board(CAM, pose, seed=3)
    truth = board_corners_px(CAM, pose)
    found = find_board_corners(img, expected_angle_deg=181.0, name="reversed")
    assert np.hypot(*(found - truth).T).max() < 0.3
    # the board cannot tell: told 1 deg, the same corners come back in the reverse order
    other = find_board_corners(img, expected_angle_deg=1.0, name="reversed")
    assert np.hypot(*(other - truth[::-1]).T).max() < 0.3
    # a 9x6 board has no 90 deg symmetry: a placement 90 deg off is refused, not reinterpreted
    with pytest.raises(VisionError, match="'reversed'.*deg from the expected orientation"):
        find_board_corners(img, expected_angle_deg=91.0, name="reversed")


def test_calibration_recovers_the_lens_and_the_plane(calibrated, boards):
    model, per_pose = calibrated
    assert model.poses == len(boards) and model.image_size == (640, 480)
    assert model.rms_px <= 0.3, model.rms_px
    assert model.rms_mm <= 0.05, model.rms_mm
    assert all(p.rms_px <= 0.3 for p in per_pose)
    k = model.K
    assert abs(k[0, 0] / CAM.f_px - 1) < 0.005 and abs(k[1, 1] / CAM.f_px - 1) < 0.005, k
    assert abs(k[0, 2] - CAM.cx) < 2.0 and abs(k[1, 2] - CAM.cy) < 2.0, k
    assert model.dist[2:] == (0.0, 0.0, 0.0)  # p1, p2, k3 held at 0
    # the distortion field (px) over the image: the model's against the true lens
    p = field_points()
    true_und = CAM.K[:2, :2].diagonal() * CAM.undistort((p - [CAM.cx, CAM.cy]) / CAM.K[:2, :2].diagonal()) \
        + [CAM.cx, CAM.cy]
    d_true = p - true_und
    d_model = p - model.undistort_px(p)
    gap = np.hypot(*(d_true - d_model).T)
    print(f"\ndistortion field: true up to {np.hypot(*d_true.T).max():.2f} px, "
          f"model error max {gap.max():.3f} px, median {np.median(gap):.3f} px")
    assert np.median(gap) < 0.15 and gap.max() < 0.4
    # px -> mm across the whole field against the true ray/plane intersection
    err = np.hypot(*(model.px_to_mm(p) - CAM.px_to_tissue(p)).T)
    allc = np.vstack([board_corners_px(CAM, pose) for _, pose, _, _ in boards]).astype(np.float32)
    hull = cv2.convexHull(allc)
    inside = np.array([cv2.pointPolygonTest(hull, (float(u), float(v)), False) >= 0 for u, v in p])
    print(f"px_to_mm error: inside the boards' hull ({inside.sum()} points) max {err[inside].max():.3f} mm, "
          f"whole field max {err.max():.3f} mm, median {np.median(err):.3f} mm; rms_px {model.rms_px:.3f}, "
          f"rms_mm {model.rms_mm:.3f}")
    assert err[inside].max() < 0.15
    assert err.max() < 0.3
    # and mm -> px lands where the true camera puts tissue points
    mm = CAM.px_to_tissue(p[inside])
    assert np.hypot(*(model.mm_to_px(mm) - p[inside]).T).max() < 0.35


def test_a_pose_without_a_visible_board_is_refused_by_name(boards):
    views = [BoardView(n, img, pl) for n, _, pl, img in boards[:4]]
    empty = render_phantom(CAM, PhantomScene(seed=4))
    views.append(BoardView("pose 5", empty))
    with pytest.raises(BoardNotFound) as exc:
        calibrate_camera(views)
    msg = str(exc.value)
    assert "'pose 5'" in msg and "no 9x6 checkerboard" in msg and "\n" not in msg


def test_too_few_poses_or_none_on_the_phantom_is_refused(boards):
    views = [BoardView(n, img, pl) for n, _, pl, img in boards]
    with pytest.raises(CalibrationRefused, match="at least 3 board poses, got 2"):
        calibrate_camera(views[:2])
    with pytest.raises(CalibrationRefused, match="lying on the phantom"):
        calibrate_camera(views[1:])


def test_check_rms_refuses_with_the_figure(calibrated):
    model, _ = calibrated
    assert check_rms(model, 0.3) is model
    with pytest.raises(CalibrationRefused, match=rf"RMS {model.rms_px:.3f} px exceeds the limit 0.010 px"):
        check_rms(model, 0.01)
    with pytest.raises(VisionError, match="max_rms_px"):
        check_rms(model, -1.0)


def test_yaml_round_trip_through_the_calibration_entry_point(calibrated, tmp_path):
    model, _ = calibrated
    path = tmp_path / "camera.yaml"
    model.save_yaml(path)
    assert "kind: lens" in path.read_text()
    for loaded in (load_calibration(path), CameraCalibration.load_yaml(path), CameraModel.load_yaml(path)):
        assert isinstance(loaded, CameraModel)
        assert loaded == model
        p = field_points(40)
        assert np.allclose(loaded.px_to_mm(p), model.px_to_mm(p), atol=1e-9)


def test_old_calibration_kinds_still_load(tmp_path):
    old = CameraCalibration.from_scale(0.4265, (20.0, 40.0))
    path = tmp_path / "old.yaml"
    old.save_yaml(path)
    loaded = load_calibration(path)
    assert isinstance(loaded, CameraCalibration) and loaded.kind == "similarity"
    assert np.allclose(loaded.px_to_mm([20.0, 40.0]), [0.0, 0.0])
    path.write_text("camera_calibration:\n  kind: scale\n"
                    "  px_to_mm_h: [[0.5, 0, 0], [0, 0.5, 0], [0, 0, 1]]\n")
    assert load_calibration(path).kind == "scale"
    with pytest.raises(CalibrationRefused):
        check_rms(CameraModel(np.eye(3), (0.0,), np.eye(3), 0.5, 0.0, 3, (640, 480)), 0.3)
    with pytest.raises(VisionError, match="not a lens model"):
        CameraModel.load_yaml(path)
    path.write_text("camera_calibration:\n  kind: lens\n"
                    "  camera_matrix: [[800, 0, 320], [0, 800, 240], [0, 0, 1]]\n"
                    "  dist: {k1: -0.05, kk: 1}\n  undist_to_mm_h: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\n"
                    "  image_size: [640, 480]\n")
    with pytest.raises(VisionError, match=r"dist\.kk: unknown key"):
        load_calibration(path)


def test_port_line_is_found_at_the_board_derived_y0(calibrated):
    model, _ = calibrated
    img = render_phantom(CAM, PhantomScene(beads_mm=((80.0, 40.0),), needle_from_mm=(100.0, 0.0),
                                           needle_to_mm=(110.0, 20.0), seed=6))
    line = detect_port_line(img, model)
    print(f"\nport line: offset {line.offset_mm:+.3f} mm (sigma {line.offset_sigma_mm:.3f}), angle "
          f"{line.angle_deg:+.4f} deg (sigma {line.angle_sigma_deg:.4f}), {line.points} points, "
          f"{line.rejected} rejected, x {line.x_span_mm}")
    assert abs(line.offset_mm) < 0.12 and abs(line.angle_deg) < 0.05
    assert line.x_span_mm[1] - line.x_span_mm[0] > 200


def test_port_line_measures_and_corrects_a_wrong_placement(boards):
    # the operator confirmed the phantom pose 0.6 mm too deep and 0.3 deg turned: the model's
    # frame is then turned by 0.3 deg about the board origin (70, 45) and moved by +0.6 mm in y,
    # so the true edge appears at y = +0.6 below the board origin, at +0.3 deg
    views = []
    for n, _, pl, img in boards:
        if pl is not None:
            pl = (pl[0], pl[1] + 0.6, pl[2] + 0.3)
        views.append(BoardView(n, img, pl))
    model, _ = calibrate_camera(views)
    img = render_phantom(CAM, PhantomScene(seed=7))
    line = detect_port_line(img, model)
    assert abs(line.angle_deg - 0.3) < 0.06, line
    assert abs(line.y_at(70.0) - 0.6) < 0.12, line
    fixed = line.corrected(model)
    p = field_points(40)
    p = p[CAM.px_to_tissue(p)[:, 1] > 0]
    y_err = fixed.px_to_mm(p)[:, 1] - CAM.px_to_tissue(p)[:, 1]
    assert np.abs(y_err).max() < 0.25, np.abs(y_err).max()
    assert detect_port_line(img, fixed).offset_mm == pytest.approx(0.0, abs=0.05)


def test_port_line_refuses_an_image_without_an_edge(calibrated):
    model, _ = calibrated
    flat = np.full((480, 640, 3), 150, np.uint8)
    with pytest.raises(VisionError, match="no phantom edge near y = 0"):
        detect_port_line(flat, model)


def test_the_needle_tip_maps_through_the_lens_model(calibrated, phantom_pair):
    model, _ = calibrated
    ref, cur, port, tip = phantom_pair
    port_x = port[0]
    det = detect_needle(cur, ref, model.port_px(port_x), into_tissue_px=model.into_tissue_px(port_x))
    tip_mm = model.px_to_mm(np.asarray(det.tip_px))
    track_mm = model.px_to_mm(np.asarray(det.track_px))
    assert track_mm.shape == np.asarray(det.track_px).shape
    assert math.hypot(tip_mm[0] - tip[0], tip_mm[1] - tip[1]) < 0.25, tip_mm
    # the track is straight in the tissue frame (the lens bends it in the image)
    d = np.array(tip) - np.array([port_x, 0.0])
    n = np.array([-d[1], d[0]]) / np.hypot(*d)
    assert np.abs((track_mm - [port_x, 0.0]) @ n).max() < 0.2


def test_board_helpers():
    b = board_points_mm()
    assert b.shape == (54, 2) and tuple(b[1]) == (10.0, 0.0) and tuple(b[9]) == (0.0, 10.0)
    t = placement_to_tissue_mm(b[[0, 1]], (5.0, 7.0, 90.0))
    assert np.allclose(t, [[5.0, 7.0], [5.0, 17.0]])
    with pytest.raises(VisionError, match="inner_corners"):
        find_board_corners(np.zeros((10, 10), np.uint8), (6, 6))


lens = st.tuples(st.floats(600, 1000), st.floats(0.98, 1.02), st.floats(280, 360), st.floats(200, 280),
                 st.floats(-0.12, 0.05), st.floats(-0.03, 0.03))


def _model(params) -> CameraModel:
    f, aspect, cx, cy, k1, k2 = params
    h = np.array([[0.43, 0.004, -10.0], [-0.003, 0.431, -15.0], [1e-6, -2e-6, 1.0]])
    return CameraModel([[f, 0, cx], [0, f * aspect, cy], [0, 0, 1]], (k1, k2, 0.0, 0.0, 0.0), h, 0.1, 0.02, 5,
                       (640, 480))


@settings(max_examples=60, deadline=None)
@given(lens, st.floats(0, 639), st.floats(0, 479))
def test_px_mm_round_trip_property(params, u, v):
    m = _model(params)
    p = np.array([u, v])
    assert np.allclose(m.mm_to_px(m.px_to_mm(p)), p, atol=1e-6)
    assert np.allclose(m.distort_px(m.undistort_px(p)), p, atol=1e-6)
    q = m.px_to_mm(np.array([[u, v], [v, u * 0.75]]))  # (N, 2) works like (2,)
    assert q.shape == (2, 2) and np.allclose(q[0], m.px_to_mm(p))


@settings(max_examples=30, deadline=None)
@given(lens)
def test_undistort_matches_opencv_and_the_image_remap(params):
    m = _model(params)
    p = field_points(80)
    ref = cv2.undistortPoints(p.reshape(-1, 1, 2), m.K, m.dist_coeffs, P=m.K).reshape(-1, 2)
    assert np.abs(m.undistort_px(p) - ref).max() < 0.02  # cv2 iterates a fixed few times; ours to 1e-9
    # a dot at distorted px q appears at undistort_px(q) in undistort(image)
    img = np.zeros((480, 640), np.float32)
    q = np.array([400.0, 300.0])
    cv2.circle(img, (400, 300), 3, 255.0, -1)
    und = m.undistort(img)
    vv, uu = np.mgrid[0:480, 0:640]
    c = np.array([(und * uu).sum(), (und * vv).sum()]) / und.sum()
    assert np.hypot(*(c - m.undistort_px(q))) < 0.3


def test_the_tip_on_a_bead_with_the_max_channel_grey(calibrated):
    """The needle ends at a bead's centre (the closed loop's last frame): with luma grey the
    red bead is dark too and the tip is lost at the bead's edge; grey "max" keeps it."""
    model, _ = calibrated
    port, tip = (120.0, 0.0), (140.0, 70.0)
    scene = PhantomScene(beads_mm=(tip,), needle_from_mm=port, needle_to_mm=tip, seed=11,
                         needle_inserted=False)
    ref = render_phantom(CAM, scene)
    cur = render_phantom(CAM, replace(scene, needle_inserted=True, seed=12, gain=0.98))
    errs = {}
    for grey in ("luma", "max"):
        det = detect_needle(cur, ref, model.port_px(port[0]), into_tissue_px=model.into_tissue_px(port[0]),
                            params=DetectorParams(grey=grey))
        t = model.px_to_mm(np.asarray(det.tip_px))
        errs[grey] = math.hypot(t[0] - tip[0], t[1] - tip[1])
    print(f"\ntip on a bead: error {errs['luma']:.3f} mm (luma), {errs['max']:.3f} mm (max channel)")
    assert errs["max"] < 0.2
    with pytest.raises(VisionError, match="grey must be"):
        detect_needle(cur, ref, model.port_px(port[0]), params=DetectorParams(grey="red"))


def test_a_pose_off_the_phantom_may_lie_at_any_angle():
    pose = BoardPose((150.0, 20.0, -30.0), angle_deg=100.0, tilt_x_deg=10.0)
    img = render_board(CAM, pose, seed=21)
    truth = board_corners_px(CAM, pose).reshape(6, 9, 2)
    found = find_board_corners(img, expected_angle_deg=None, name="turned").reshape(6, 9, 2)
    views = [truth, truth[:, ::-1], truth[::-1, :], truth[::-1, ::-1]]
    assert min(np.hypot(*(found - v).reshape(-1, 2).T).max() for v in views) < 0.3
    with pytest.raises(VisionError, match="'turned'"):
        find_board_corners(img, expected_angle_deg=0.0, name="turned")
