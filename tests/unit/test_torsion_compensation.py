"""The controller's side of issue 21 (pure): the roll lag from the calibration's two branches,
the camera centre from the lens model, the over-rotation and the approach to a pushed bead."""
from __future__ import annotations

import math

import numpy as np
import pytest

from needlerig.procedure.closed_loop import camera_centre_mm, roll_lag_deg
from needlerig.procedure.correction import MAX_OVER_ROTATION_DEG, Correction, approach_mm
from needlerig.rig_config import CorrectionSection, ProcedureSection


def branch_3d(turn, heading, r, roll_deg, length=25.0, n=60):
    """A 3D circle from ``turn`` (heading in the plane) bending at ``roll_deg`` from the left
    normal towards +z: the same geometry as a needle whose tip lags (written independently)."""
    t = np.array([math.cos(heading), math.sin(heading), 0.0])
    left = np.array([-math.sin(heading), math.cos(heading), 0.0])
    b = math.cos(math.radians(roll_deg)) * left + math.sin(math.radians(roll_deg)) * np.array([0, 0, 1.0])
    s = np.linspace(0.0, length, n)
    return np.asarray(turn + (0.0,)) + np.outer(r * np.sin(s / r), t) + np.outer(r * (1 - np.cos(s / r)), b)


def seen(points, centre, height):
    """Where a camera at ``centre`` (x, y), ``height`` above the plane sees points with z on it."""
    c = np.asarray(centre, dtype=float)
    return c + (points[:, :2] - c) * (height / (height - points[:, 2]))[:, None]


@pytest.mark.parametrize("lag", [0.0, 4.0, 12.0, 25.0])
def test_the_lag_is_found_from_two_branches_through_the_parallax(lag):
    r, turn, heading = 57.0, (30.0, 40.0), math.radians(130.0)
    up = branch_3d(turn, heading, r, 90.0 - lag)  # hub +90: the tip lags behind
    down = branch_3d(turn, heading, r, -90.0 + lag)  # hub -90 (turned back through 0)
    camera = (125.0, 90.0, 500.0)
    tracks = [seen(up, camera[:2], camera[2]), seen(down, camera[:2], camera[2])]
    found, spread = roll_lag_deg(tracks, turn, heading, r, camera_mm=camera)
    assert found == pytest.approx(lag, abs=0.3) and spread < 0.5 + 0.1 * lag  # (z taken as if cos(lag) = 1)
    # without the camera the parallax (opposite on the two branches) cancels only in the mean
    mean, spread0 = roll_lag_deg(tracks, turn, heading, r)
    assert mean == pytest.approx(lag, abs=1.5) and spread0 > 3.0


def test_a_branch_too_short_is_a_value_error():
    r, turn, heading = 57.0, (30.0, 40.0), math.radians(130.0)
    short = branch_3d(turn, heading, r, 90.0, length=1.5, n=5)[:, :2]
    with pytest.raises(ValueError, match="torsion branch 1"):
        roll_lag_deg([short, short], turn, heading, r)


def test_the_camera_centre_comes_from_the_lens_and_the_plane_homography():
    f, cx, cy = 1170.0, 319.5, 239.5
    k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    tilt = math.radians(4.0)
    rot = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)], [0, math.sin(tilt), math.cos(tilt)]])
    centre = np.array([120.0, 95.0, -480.0])  # OpenCV's world frame (x, y, -z): the camera above
    t = -rot @ centre
    h_mm_to_px = k @ np.column_stack([rot[:, 0], rot[:, 1], t])
    x, y, height = camera_centre_mm(k, np.linalg.inv(h_mm_to_px) * 3.7)  # any scale
    assert (x, y, height) == pytest.approx((120.0, 95.0, 480.0), abs=1e-6)


def correction(enabled=True) -> Correction:
    return Correction(ProcedureSection(correction=CorrectionSection(torsion_compensation=enabled)))


def test_the_over_rotation_scales_with_the_depth_and_goes_the_way_of_the_rotation():
    c = correction()
    assert c.over_rotation_deg(0.0, 180.0, 60.0) == 0.0  # not measured yet
    c.set_lag(9.0, 45.0)  # 0.2 deg/mm
    assert c.over_rotation_deg(0.0, 180.0, 60.0) == pytest.approx(12.0)
    assert c.over_rotation_deg(180.0, 0.0, 60.0) == pytest.approx(-12.0)
    assert c.over_rotation_deg(0.0, 180.0, 0.0) == 0.0  # outside the gel the tip follows the hub
    assert c.over_rotation_deg(0.0, 180.0, 1000.0) == MAX_OVER_ROTATION_DEG
    c.set_lag(0.1, 45.0)
    assert c.over_rotation_deg(0.0, 180.0, 60.0) == 0.0  # below the noise: not compensated
    c.set_lag(9.0, 45.0, spread_deg=3.0)
    assert c.over_rotation_deg(0.0, 180.0, 60.0) == pytest.approx(12.0)
    # the branches disagree by more than the lag: still the best estimate (going past by too much
    # leaves the tip no farther off than not going past at all)
    c.set_lag(1.3, 45.0, spread_deg=12.2)
    assert c.over_rotation_deg(0.0, 180.0, 60.0) == pytest.approx(1.3 * 60.0 / 45.0)
    c.set_lag(-2.0, 45.0, spread_deg=3.0)  # a tip ahead of the hub is noise: none
    assert c.lag_deg_per_mm == 0.0
    off = correction(enabled=False)
    off.set_lag(9.0, 45.0)
    assert off.over_rotation_deg(0.0, 180.0, 60.0) == 0.0


def test_the_lag_is_restored_from_a_journaled_torsion_measurement():
    c = correction()
    c.restore_torsion([{"kind": "calibration", "values": {"fit": {"radius_mm": 57.0}}},
                       {"kind": "torsion", "values": {"fit": {"lag_deg_per_mm": 0.3}}}])
    assert c.lag_deg_per_mm == 0.3


def test_the_approach_inserts_on_to_a_bead_ahead_and_not_to_one_aside_or_behind():
    track = np.column_stack([np.zeros(21), np.linspace(30.0, 40.0, 21)])  # heading +y, tip (0, 40)
    assert approach_mm(track, (0.0, 40.8)) == pytest.approx(0.8)
    assert approach_mm(track, (0.1, 40.5)) == pytest.approx(0.5)
    assert approach_mm(track, (0.0, 40.02)) is None  # reached
    assert approach_mm(track, (0.0, 39.5)) is None  # behind
    assert approach_mm(track, (1.0, 40.5)) is None  # aside: no straight insertion reaches it
    assert approach_mm(track, (0.0, 45.0)) is None  # too far: not the bead the tip pushed


def test_a_restart_rebuilds_the_lag_into_the_knowledge():
    from needlerig.procedure.recovery.resume import RecoveredState, rebuild
    from needlerig.procedure.states import State

    values = {"kind": "torsion", "target": None, "depth_mm": 45.0, "tip_mm": [80.0, 60.0],
              "track_points": 200, "confidence": 0.9}
    calibration = {**values, "kind": "calibration", "fit": {"radius_mm": 57.0}}
    journaled = ({"kind": "calibration", "values": calibration},
                 {"kind": "torsion", "values": {**values, "fit": None}},  # branch 1: no fit yet
                 {"kind": "torsion", "values": {**values, "fit": {"lag_deg": 9.0, "lag_deg_per_mm": 0.2}}})
    found = rebuild(RecoveredState(state=State.calibrated, measurements=journaled, radius_mm=57.0), None,
                    state=State.calibrated, depth_mm=lambda: 0.0)
    assert found.torsion_lag_deg_per_mm == pytest.approx(0.2)
    assert rebuild(RecoveredState(state=State.calibrated, measurements=journaled[:2]), None,
                   state=State.calibrated, depth_mm=lambda: 0.0).torsion_lag_deg_per_mm is None


def test_the_rotation_path_is_a_decaying_dither_about_the_new_angle_or_one_going_past():
    from needlerig.procedure.correction import DITHER_END, DITHER_RATIO

    c = correction()
    assert c.rotation_path_deg(0.0, 180.0, 60.0) == []  # no lag measured: straight there
    c.set_lag(9.0, 45.0)  # 0.2 deg/mm: 12 deg expected at 60 mm
    path = c.rotation_path_deg(0.0, 180.0, 60.0)
    swings = np.array(path) - 180.0
    assert swings[0] == pytest.approx(2.0 * 12.0 / 0.925 + 4.0)  # first on past the new angle
    assert np.all(np.sign(swings[1:]) == -np.sign(swings[:-1]))  # then to either side in turn
    assert np.allclose(np.abs(swings[1:]) / np.abs(swings[:-1]), DITHER_RATIO)
    assert abs(swings[-1]) > DITHER_END * 12.0 / 0.925 >= abs(swings[-1]) * DITHER_RATIO
    back = np.array(c.rotation_path_deg(180.0, 0.0, 60.0))
    assert back[0] == pytest.approx(-swings[0])  # the other way round: past 0 towards negative
    assert c.rotation_path_deg(0.0, 180.0, 0.0) == []  # outside the gel
    # a lag within the measurement's noise (0.1 deg at 45 mm): the dither still settles the tip,
    # from 4 deg past down to 0.5 deg (a real 5 deg at 100 mm had been left uncompensated)
    c.set_lag(0.1, 45.0)
    small = np.array(c.rotation_path_deg(0.0, 180.0, 60.0)) - 180.0
    assert small[0] == pytest.approx(2.0 * 0.1 * 60.0 / 45.0 / 0.925 + 4.0)
    assert abs(small[-1]) > 0.5 >= abs(small[-1]) * DITHER_RATIO and len(small) > 10
    over = Correction(ProcedureSection(correction=CorrectionSection(torsion_settle="over")))
    over.set_lag(9.0, 45.0)
    assert over.rotation_path_deg(0.0, 180.0, 60.0) == [pytest.approx(192.0)]
    over.set_lag(0.1, 45.0)
    assert over.rotation_path_deg(0.0, 180.0, 60.0) == []  # going past once: not for a lag in the noise
    with pytest.raises(ValueError, match="torsion_settle must be 'dither' or 'over', got 'wiggle'"):
        CorrectionSection(torsion_settle="wiggle")
