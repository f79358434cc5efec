"""The emulated phantom's inclusions: config form, signed distances, and the contacts the needle records."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlerig.clock import FakeClock
from needlerig.errors import ConfigError
from needlerig.sim_firmware.config import NeedleConfig, sim_config_from_mapping
from needlerig.sim_firmware.needle import NeedleSim, inclusion_distance_mm
from needlerig.tissue import ObstacleConfig, PhantomConfig
from tests.support.still_axis import StillAxis

_Axis = StillAxis


def _needle(inclusions, radius_mm=60.0):
    cfg = NeedleConfig(true_radius_mm=radius_mm, placement_sigma_x_mm=0.0, placement_sigma_angle_deg=0.0,
                       curvature_noise_rel=0.0)
    ins, rot = _Axis(), _Axis()
    clock = FakeClock()
    n = NeedleSim(cfg, PhantomConfig(), ins, rot, clock, inclusions=tuple(inclusions))
    n.place(100.0, 90.0)
    return n, ins, clock, cfg


def _push(n, ins, clock, cfg, depth_mm):
    ins.usteps = depth_mm / cfg.insertion_mm_per_ustep
    clock.advance(1.0)
    n._advance(n._depth_at(clock.now()), n._bevel_at(clock.now()))


def test_config_form_and_errors():
    cfg = sim_config_from_mapping({"inclusions": [{"circle": [90, 40, 3]},
                                                  {"polygon": [[0, 1], [2, 1], [1, 3]]}]})
    assert cfg.inclusions[0].circle == (90.0, 40.0, 3.0)
    assert cfg.inclusions[1].polygon == ((0.0, 1.0), (2.0, 1.0), (1.0, 3.0))
    for bad in ([{"circle": [1, 2, -1]}], [{"polygon": [[0, 0], [1, 1]]}], [{}],
                [{"circle": [1, 2, 3], "polygon": [[0, 0], [1, 0], [0, 1]]}]):
        with pytest.raises(ConfigError, match="inclusions"):
            sim_config_from_mapping({"inclusions": bad})


@settings(max_examples=200, deadline=None)
@given(st.floats(-20, 20), st.floats(-20, 20))
def test_polygon_distance_matches_dense_sampling(px, py):
    # a non-convex "L"
    poly = ObstacleConfig(polygon=((0, 0), (10, 0), (10, 4), (4, 4), (4, 10), (0, 10)))
    d = float(inclusion_distance_mm(poly, np.array([[px, py]]))[0])
    v = np.array(poly.polygon, dtype=float)
    edges = []
    for a, b in zip(v, np.roll(v, -1, axis=0)):
        t = np.linspace(0, 1, 2001)[:, None]
        edges.append(a + t * (b - a))
    dense = float(np.hypot(*(np.vstack(edges) - [px, py]).T).min())
    assert abs(abs(d) - dense) < 0.01
    inside = (0 < px < 10 and 0 < py < 4) or (0 < px < 4 and 0 < py < 10)
    if dense > 1e-6:
        assert (d < 0) == inside


def test_straight_down_into_a_circle_records_one_contact_at_its_edge():
    # placed at x=100 heading +y (90 deg); radius huge so the track is almost straight
    n, ins, clock, cfg = _needle([ObstacleConfig(circle=(100.0, 30.0, 2.0))], radius_mm=1e6)
    for depth in np.arange(1.0, 40.0, 1.0):
        _push(n, ins, clock, cfg, depth)
    assert len(n.contacts) == 1
    c = n.contacts[0]
    assert c.inclusion == 0
    assert math.isclose(c.point_mm[1], 30.0 - 2.0 - 0.5 * cfg.diameter_mm, abs_tol=0.03)
    assert n.truth().to_dict()["contacts"][0]["inclusion"] == 0


def test_a_track_that_passes_clear_records_nothing():
    n, ins, clock, cfg = _needle([ObstacleConfig(circle=(103.0, 30.0, 2.0))], radius_mm=1e6)
    for depth in np.arange(1.0, 40.0, 1.0):
        _push(n, ins, clock, cfg, depth)
    assert n.contacts == []  # 3 mm to the side, 2 mm radius, half-diameter 0.355: 0.645 mm clear
    # following the same channel back and forth adds nothing either
    _push(n, ins, clock, cfg, 10.0)
    _push(n, ins, clock, cfg, 39.0)
    assert n.contacts == []


def test_the_camera_shows_each_inclusion_paler_than_the_gel():
    from needlerig.sim_firmware import SimRig

    cfg = sim_config_from_mapping({
        "inclusions": [{"circle": [90, 40, 4]}, {"polygon": [[120, 50], [140, 50], [130, 70]]}],
        "camera": {"noise_sigma": 0.0}})
    plain = SimRig(sim_config_from_mapping({"camera": {"noise_sigma": 0.0}}))
    rig = SimRig(cfg)
    try:
        with_inc, _ = rig.camera.frame()
        without, _ = plain.camera.frame()
        cam = rig.camera
        for centre in ((90.0, 40.0), (130.0, 56.0)):
            u, v = np.round(cam.mm_to_px(centre)).astype(int)
            assert with_inc[v, u].astype(float).mean() > without[v, u].astype(float).mean() + 10
        u, v = np.round(cam.mm_to_px((60.0, 100.0))).astype(int)  # far from both: unchanged
        assert np.array_equal(with_inc[v, u], without[v, u])
    finally:
        rig.stop()
        plain.stop()
