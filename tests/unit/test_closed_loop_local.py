"""Issue 21's closed-loop pieces (pure): the tip's pose from the track near it, the tip's direction,
and the journal form of a second look."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlerig.planner.geometry import Pose
from needlerig.procedure.closed_loop import LOCAL_MAX_TURN_DEG, local_tip_pose
from needlerig.procedure.correction import tip_direction
from needlerig.procedure.motion import Segment


def curved_track(r0: float, r1: float, split_mm: float, length_mm: float, left: bool = True,
                 step_mm: float = 0.25) -> tuple[np.ndarray, Pose]:
    """A track from (0, 0) heading +y, radius r0 for ``split_mm`` then r1 (the curvature changes
    along it, as in gel), turning left or right; returns the points and the true tip pose."""
    s = np.arange(0.0, length_mm + 1e-9, step_mm)
    k = np.where(s < split_mm, 1.0 / r0, 1.0 / r1) * (1.0 if left else -1.0)
    heading = math.pi / 2 + np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * step_mm)])
    x = np.concatenate([[0.0], np.cumsum(np.cos(0.5 * (heading[1:] + heading[:-1])) * step_mm)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(0.5 * (heading[1:] + heading[:-1])) * step_mm)])
    return np.column_stack([x, y]), Pose(float(x[-1]), float(y[-1]), float(heading[-1]))


def single_radius_pose(track: np.ndarray, r: float, left: bool) -> Pose:
    """What a body of one radius r fitted from the start gives at the tip's arc length (the model)."""
    length = float(np.hypot(*np.diff(track, axis=0).T).sum())
    k = (1.0 if left else -1.0) / r
    h = math.pi / 2 + k * length
    cx, cy = (-r, 0.0) if left else (r, 0.0)
    return Pose(cx + r * math.sin(h) if left else cx - r * math.sin(h),
                cy - r * math.cos(h) if left else cy + r * math.cos(h), h)


@settings(max_examples=60, deadline=None)
@given(st.floats(55.0, 65.0), st.floats(-0.04, 0.04), st.booleans(), st.floats(20.0, 40.0))
def test_the_local_pose_has_the_tips_heading_where_the_curvature_changed(r0, change, left, split):
    r1 = r0 * (1.0 + change)
    track, truth = curved_track(r0, r1, split, split + 20.0, left)
    rng = np.random.default_rng(int(1000 * r0))
    seen = track + rng.normal(0.0, 0.02, track.shape)  # the track as measured
    prior = single_radius_pose(track, r0, left)
    local = local_tip_pose(seen, (float(seen[-1, 0]), float(seen[-1, 1])), "left" if left else "right", r0,
                           prior, branch_mm=60.0)
    assert local is not None
    err = abs(math.degrees(local.heading_rad - truth.heading_rad))
    assert err <= 0.35  # a third of a degree at most: 0.06 mm over a 10 mm finish
    if abs(change) >= 0.02:  # the body of one radius is off by half a degree or more there
        assert abs(math.degrees(prior.heading_rad - truth.heading_rad)) > err


def test_the_local_pose_needs_a_branch_and_keeps_close_to_the_body():
    track, truth = curved_track(60.0, 60.0, 100.0, 30.0)
    tip = (float(track[-1, 0]), float(track[-1, 1]))
    assert local_tip_pose(track, tip, "left", 60.0, truth, branch_mm=0.8) is None  # branch too short
    assert local_tip_pose(track[:5], tip, "left", 60.0, truth, branch_mm=30.0) is None  # too few points
    off = Pose(truth.x, truth.y, truth.heading_rad + math.radians(LOCAL_MAX_TURN_DEG + 3.0))
    assert local_tip_pose(track, tip, "left", 60.0, off, branch_mm=30.0) is None  # far from the body's
    found = local_tip_pose(track, tip, "left", 60.0, truth, branch_mm=30.0)
    assert found is not None and math.hypot(found.x - truth.x, found.y - truth.y) < 1e-3


def test_the_tips_direction_is_read_off_its_last_3_mm():
    track = np.column_stack([np.zeros(21), np.linspace(30.0, 40.0, 21)])  # heading +y, tip (0, 40)
    assert tip_direction(track) == pytest.approx([0.0, 1.0])
    assert tip_direction(track[:1]) is None


def test_a_measure_segment_keeps_its_label_and_target_in_the_journal():
    seg = Segment("measure", label="second look", target=2)
    assert Segment.from_dict(seg.to_dict()) == seg
    move = Segment("depth", 41.5, start_mm=30.0)
    assert Segment.from_dict(move.to_dict()) == move
    old = {"kind": "depth", "value": 3.0, "start_mm": None, "step": None}  # a journal before issue 21
    assert Segment.from_dict(old) == Segment("depth", 3.0)
