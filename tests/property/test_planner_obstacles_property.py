"""Property tests of obstacles: exact distances against sampling, monotonicity of the damage in the
obstacle set, far obstacles change nothing, mirrored scenes give mirrored plans (hypothesis)."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from needlerig.errors import InfeasiblePlanError, PlanError
from needlerig.planner import Constraints, plan
from needlerig.planner.obstacles import Circle, Polygon
from tests.support.grid_search import _point_distances
from tests.support.needle_model import assert_plan_hits, obstacle_data, sampled_clearance

SETTINGS = dict(deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
RANGE = (-100.0, 300.0)
coord = st.tuples(st.floats(40.0, 160.0), st.floats(15.0, 110.0))


def distinct(points, min_sep=2.0):
    return all(math.dist(a, b) >= min_sep for i, a in enumerate(points) for b in points[:i])


@st.composite
def polygons(draw, centre=st.tuples(st.floats(-6, 6), st.floats(-6, 6))):
    """Star-shaped simple polygons (convex or not) around a centre."""
    cx, cy = draw(centre)
    k = draw(st.integers(3, 7))
    angles = sorted(draw(st.lists(st.floats(0.0, 2 * math.pi), min_size=k, max_size=k, unique=True)))
    assume(all(b - a > 0.05 for a, b in zip(angles, angles[1:] + [angles[0] + 2 * math.pi])))
    radii = draw(st.lists(st.floats(0.5, 4.0), min_size=k, max_size=k))
    try:
        return Polygon(tuple((cx + r * math.cos(a), cy + r * math.sin(a)) for a, r in zip(angles, radii)))
    except PlanError:
        assume(False)


obstacle = st.one_of(st.builds(Circle, st.tuples(st.floats(-8, 8), st.floats(-8, 8)), st.floats(0.1, 3.0)),
                     polygons())


@settings(max_examples=150, **SETTINGS)
@given(obstacle, st.floats(-5, 5), st.floats(-5, 5), st.floats(0.5, 8.0), st.floats(-4, 4),
       st.floats(0.0, 2 * math.pi), st.sampled_from([1.0, -1.0]))
def test_exact_distance_against_dense_sampling(ob, cx, cy, r, phi0, sweep, sign):
    exact = float(ob.arc_distance(cx, cy, r, phi0, sweep, sign))
    n = 20001
    t = np.linspace(0.0, sweep, n)
    pts = cx + r * np.cos(phi0 + sign * t) + 1j * (cy + r * np.sin(phi0 + sign * t))
    data = obstacle_data(ob)
    q, rad = (data[1], data[2]) if data[0] == "circle" else (0j, 0.0)
    sampled = float(_point_distances(pts, data, q, rad).clip(min=0.0).min())
    assert exact <= sampled + 1e-9
    assert sampled - exact <= r * sweep / (n - 1) + 1e-9


def obstacles_near(targets, rng_seed, count, clearance=1.0):
    """``count`` random circles / polygons between the targets, none within the clearance of one."""
    rng = np.random.default_rng(rng_seed)
    out = []
    for _ in range(200):
        if len(out) == count:
            break
        c = np.array(targets[rng.integers(len(targets))]) + rng.uniform(-25, 25, 2)
        if len(out) % 2 == 0:
            ob = Circle((float(c[0]), float(c[1])), float(rng.uniform(1.0, 5.0)))
        else:
            k = int(rng.integers(3, 7))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rad = rng.uniform(1.5, 6.0, k)
            try:
                ob = Polygon(tuple((float(c[0] + a * math.cos(b)), float(c[1] + a * math.sin(b)))
                                   for a, b in zip(rad, ang)))
            except PlanError:
                continue
        if min(float(ob.point_distance(x, y)) for x, y in targets) >= clearance + 0.5:
            out.append(ob)
    return tuple(out)


def plan_or_none(targets, radius, obstacles, clearance=1.0, entry=RANGE):
    try:
        return plan(targets, radius, entry_range_mm=entry,
                    constraints=Constraints(obstacles=obstacles, clearance_mm=clearance))
    except InfeasiblePlanError:
        return None


@settings(max_examples=10, **SETTINGS)
@given(st.lists(coord, min_size=1, max_size=3).filter(distinct), st.floats(100.0, 200.0),
       st.integers(0, 2 ** 16))
def test_adding_an_obstacle_never_lowers_the_damage(targets, radius, seed):
    obs = obstacles_near(targets, seed, 3)
    assume(len(obs) == 3)
    previous = 0.0
    for k in range(len(obs) + 1):
        p = plan_or_none(targets, radius, obs[:k])
        if p is None:  # once infeasible, more obstacles keep it so
            for j in range(k + 1, len(obs) + 1):
                assert plan_or_none(targets, radius, obs[:j]) is None
            return
        assert p.tissue_damage_mm >= previous - 1e-7
        previous = p.tissue_damage_mm
        assert_plan_hits(p.to_dict())
        if k:
            d, _low = sampled_clearance(p.to_dict(), obs[:k], spacing_mm=0.05)
            assert d >= 1.0 - 1e-6


@settings(max_examples=10, **SETTINGS)
@given(st.lists(coord, min_size=1, max_size=3).filter(distinct), st.floats(100.0, 200.0),
       st.integers(0, 2 ** 16))
def test_an_obstacle_away_from_the_track_changes_nothing(targets, radius, seed):
    free = plan_or_none(targets, radius, ())
    assume(free is not None)
    obs = obstacles_near(targets, seed, 2)
    d, _low = sampled_clearance(free.to_dict(), obs, spacing_mm=0.05)
    assume(d > 1.0 + 0.05)  # every obstacle keeps the clearance from the free optimum's track
    p = plan_or_none(targets, radius, obs)
    assert p is not None
    assert p.tissue_damage_mm == pytest.approx(free.tissue_damage_mm, abs=1e-7)
    if p.order == free.order and p.initial_bevel == free.initial_bevel:
        assert p.entry_mm[0] == pytest.approx(free.entry_mm[0], abs=1e-3)


@settings(max_examples=8, **SETTINGS)
@given(st.lists(coord, min_size=1, max_size=3).filter(distinct), st.floats(100.0, 200.0),
       st.integers(0, 2 ** 16))
def test_mirrored_scene_gives_the_mirrored_plan(targets, radius, seed):
    obs = obstacles_near(targets, seed, 3)
    p = plan_or_none(targets, radius, obs)
    c = 100.0
    m_targets = [(2 * c - x, y) for x, y in targets]
    m_obs = tuple(o.mirrored(c) for o in obs)
    m = plan_or_none(m_targets, radius, m_obs, entry=(2 * c - RANGE[1], 2 * c - RANGE[0]))
    if p is None:
        assert m is None
        return
    assert m is not None
    assert m.tissue_damage_mm == pytest.approx(p.tissue_damage_mm, abs=1e-6)
    # the mirror image of p is a valid plan of the mirrored scene, as clear of its obstacles
    d = p.to_dict()
    md = dict(d, targets_mm=[list(t) for t in m_targets], entry_mm=[2 * c - d["entry_mm"][0], 0.0],
              insertion_angle_deg=180.0 - d["insertion_angle_deg"],
              initial_bevel="right" if d["initial_bevel"] == "left" else "left")
    assert_plan_hits(md)
    assert sampled_clearance(md, m_obs, spacing_mm=0.05)[0] == pytest.approx(
        sampled_clearance(d, obs, spacing_mm=0.05)[0], abs=1e-6)
    if m.order == p.order and m.initial_bevel != p.initial_bevel:  # the same plan, not a tie
        assert m.min_clearance_mm == pytest.approx(p.min_clearance_mm, abs=1e-6)
        assert m.entry_mm[0] == pytest.approx(2 * c - p.entry_mm[0], abs=1e-3)
        assert m.insertion_angle_deg == pytest.approx(180.0 - p.insertion_angle_deg, abs=1e-3)
