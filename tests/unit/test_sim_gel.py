"""The gel's effects in the emulator (issue 21): torsion, tissue deformation, curvature field."""
from __future__ import annotations

import math

import numpy as np
import pytest

from needlerig.sim_firmware import GelConfig, SimConfig, realistic_gel
from needlerig.sim_firmware.config import CameraConfig
from tests.unit.test_sim_needle import Driver, exact_config


def gel_config(gel: GelConfig, beads=(), **needle_kw) -> SimConfig:
    base = exact_config(**needle_kw)
    return SimConfig(needle=base.needle, gel=gel,
                     camera=CameraConfig(targets_mm=tuple(beads), show_targets=bool(beads)))


def test_without_torsion_a_flip_turns_the_tip_exactly_and_the_needle_stays_in_the_plane():
    d = Driver(gel_config(GelConfig()))
    d.rig.place(100.0, 90.0)
    d.insert_to(60.0)
    d.rotate_to(180.0)
    d.insert_to(90.0)
    t = d.rig.truth().needle
    assert t.tip_roll_deg == 180.0
    assert t.tip_z_mm == 0.0 and not np.any(t.track_z_mm)


@pytest.mark.parametrize("lag100,depth", [(45.0, 80.0), (20.0, 40.0)])
def test_the_tip_lags_the_hub_by_the_friction_of_the_length_in_the_gel(lag100, depth):
    gel = GelConfig(torsion_lag_deg_at_100mm=lag100, torsion_kinetic_ratio=0.8, torsion_release_mm=20.0)
    d = Driver(gel_config(gel))
    d.rig.place(100.0, 90.0)
    d.insert_to(depth)
    d.rotate_to(180.0)
    t = d.rig.truth().needle
    stick = lag100 * depth / 100.0
    lag = 180.0 - t.tip_roll_deg
    assert 0.8 * stick - 1e-9 <= lag <= stick + 1e-9  # stick-slip: between the kinetic and static windup
    assert t.bevel_deg == pytest.approx(180.0)
    # inserting releases the windup: exp(-length / release) of it is left
    d.insert_to(depth + 20.0)
    t2 = d.rig.truth().needle
    assert 180.0 - t2.tip_roll_deg == pytest.approx(lag * math.exp(-1.0), rel=0.02)
    # the lagging tip (short of 180 deg, on the side it turned through) bent the branch towards +z
    assert t2.tip_z_mm > 0.05


def test_over_rotating_by_the_windup_and_coming_back_turns_the_tip_to_the_hub_angle():
    gel = GelConfig(torsion_lag_deg_at_100mm=40.0, torsion_kinetic_ratio=0.9, torsion_release_mm=20.0)
    d = Driver(gel_config(gel))
    d.rig.place(100.0, 90.0)
    d.insert_to(70.0)
    stick = 40.0 * 0.7
    d.rotate_to(180.0 + 0.95 * stick)
    d.rotate_to(180.0)  # coming back by less than the static windup: the tip stays
    t = d.rig.truth().needle
    assert abs(t.tip_roll_deg - 180.0) <= 0.1 * stick + 0.05 * stick + 1e-9


def test_a_bead_ahead_is_pushed_along_the_needle_and_relaxes_partly_on_withdrawal():
    gel = GelConfig(push_mm=1.0, push_reach_mm=3.0, push_lateral_mm=1.5, push_relax=0.6)
    bead, aside = (100.0, 40.0), (106.0, 40.0)
    d = Driver(gel_config(gel, beads=(bead, aside), true_radius_mm=1e7))  # a straight needle
    d.rig.place(100.0, 90.0)
    d.insert_to(35.0)
    assert d.rig.beads_mm()[0] == pytest.approx(bead)  # 5 mm ahead: beyond reach
    d.insert_to(38.0)
    assert d.rig.beads_mm()[0][1] == pytest.approx(40.0 + 1.0 * 1.0 / 4.0, abs=1e-3)
    d.insert_to(41.0)  # the tip arrives at the pushed bead
    b = d.rig.beads_mm()
    assert b[0] == pytest.approx((100.0, 41.0), abs=1e-3)
    assert d.rig.truth().needle.tip_mm == pytest.approx(b[0], abs=1e-3)
    assert b[1] == pytest.approx(aside, abs=1e-6)  # 6 mm aside: not pushed
    d.insert_to(30.0)  # withdrawn past the reach: relaxes by 60 %
    assert d.rig.beads_mm()[0] == pytest.approx((100.0, 40.4), abs=1e-3)
    assert d.rig.truth().needle.beads_mm[0] == pytest.approx((100.0, 40.4), abs=1e-3)


def test_an_inclusion_ahead_is_pushed_too():
    from needlerig.tissue import ObstacleConfig

    gel = GelConfig(push_mm=1.0)
    base = gel_config(gel, true_radius_mm=1e7)
    from dataclasses import replace
    d = Driver(replace(base, inclusions=(ObstacleConfig(circle=(100.0, 50.0, 4.0)),)))
    d.rig.place(100.0, 90.0)
    d.insert_to(45.5)  # 0.5 mm from the resting boundary at y 46
    d.rig.truth()  # the needle follows the axes when asked
    (cx, cy, r), = [inc.circle for inc in d.rig.needle.inclusions]
    assert cx == pytest.approx(100.0) and 50.3 < cy < 51.0 and r == 4.0


def _curvature_along(track: np.ndarray) -> np.ndarray:
    seg = np.diff(track, axis=0)
    h = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    return np.diff(h) / np.hypot(*seg[1:].T)


def test_the_curvature_field_varies_smoothly_along_the_track():
    r = 60.0
    gel = GelConfig(curvature_field_rel=0.03, curvature_field_corr_mm=30.0, seed=3)
    d = Driver(gel_config(gel, true_radius_mm=r, noise_bin_mm=1.0))
    d.rig.place(60.0, 60.0)
    d.insert_to(120.0)
    k = _curvature_along(d.rig.truth().needle.track_mm) * r - 1.0
    k = k[np.isfinite(k)]
    assert 0.005 < float(np.std(k)) < 0.08  # a few % ...
    per_mm = k[::2]  # the track is sampled every 0.5 mm
    assert float(np.corrcoef(per_mm[:-5], per_mm[5:])[0, 1]) > 0.8  # ... correlated over 5 mm and more
    d0 = Driver(gel_config(GelConfig(), true_radius_mm=r))
    d0.rig.place(60.0, 60.0)
    d0.insert_to(120.0)
    assert np.std(_curvature_along(d0.rig.truth().needle.track_mm) * r - 1.0) < 1e-6


def test_gel_config_names_a_bad_value_and_the_realistic_gel_is_drawn_in_its_ranges():
    with pytest.raises(ValueError, match="push_relax must be within 0..1"):
        GelConfig(push_relax=1.5)
    with pytest.raises(ValueError, match="torsion_lag_deg_at_100mm must be >= 0"):
        GelConfig(torsion_lag_deg_at_100mm=-1.0)
    lags = [realistic_gel(s).torsion_lag_deg_at_100mm for s in range(200)]
    assert 0.0 <= min(lags) < 5.0 and 40.0 < max(lags) <= 45.0
    assert realistic_gel(7) == realistic_gel(7) and realistic_gel(7) != realistic_gel(8)
    g = realistic_gel(7)
    assert 0.8 <= g.push_mm <= 1.2 and g.curvature_field_rel == 0.03 and not g.ideal
    assert GelConfig().ideal


def _settled_roll_error(lag100, depth, estimate_factor, settle, start_deg=0.0):
    """The tip's roll error (deg) after the controller's rotation path (correction.rotation_path_deg)
    from ``start_deg`` to ``start_deg`` + 180 at ``depth`` in a gel of ``lag100``, its lag
    estimate ``estimate_factor`` times the true kinetic windup."""
    from needlerig.procedure.correction import Correction
    from needlerig.rig_config import CorrectionSection, ProcedureSection

    gel = GelConfig(torsion_lag_deg_at_100mm=lag100, torsion_kinetic_ratio=0.85, torsion_release_mm=25.0)
    d = Driver(gel_config(gel))
    d.rig.place(100.0, 90.0)
    d.rotate_to(start_deg)
    d.insert_to(depth)
    c = Correction(ProcedureSection(correction=CorrectionSection(torsion_settle=settle)))
    c.set_lag(estimate_factor * 0.925 * lag100 * 45.0 / 100.0, 45.0)
    to = start_deg + 180.0
    for a in c.rotation_path_deg(start_deg, to, depth) + [to]:
        d.rotate_to(a)
    t = d.rig.truth().needle
    assert t.bevel_deg == pytest.approx(to)
    return abs(t.tip_roll_deg - to), lag100 * depth / 100.0


@pytest.mark.parametrize("lag100,depth", [(45.0, 100.0), (30.0, 70.0), (10.0, 90.0), (5.0, 40.0)])
def test_the_settling_dither_leaves_the_tip_near_the_hub_whatever_the_lag_estimate(lag100, depth):
    """Issue 21: the stick-slip windup is 0.85-1 of the static one and the calibration's estimate of
    the lag is some 1-2 deg off at 45 mm; the dither about the new angle leaves the tip within 0.13
    of the static windup for estimates 0.5-2 of the truth, going past once by the estimate and back
    does not (it is as good as the estimate)."""
    dither = [_settled_roll_error(lag100, depth, f, "dither") for f in (0.5, 0.7, 1.0, 1.4, 2.0)]
    for err, stick in dither:
        assert err <= 0.13 * stick + 1e-9
    over = [_settled_roll_error(lag100, depth, f, "over") for f in (0.7, 1.4)]
    assert max(e for e, _s in over) > 0.2 * over[0][1]
    assert max(e for e, _s in dither) < max(e for e, _s in over)
