"""Planner with obstacles: exact distances, validation, optimality against the independent grid
search, forward simulation with clearance checks (also across the radius band), replan, errors."""
import math

import numpy as np
import pytest

from needlerig.errors import InfeasiblePlanError, ObstacleBlockedError, PlanError
from needlerig.planner import Constraints, plan
from needlerig.planner.obstacles import (
    Circle,
    Polygon,
    arc_clearance,
    arc_min_y,
    arc_segment_distance,
    parse_obstacle,
)
from needlerig.planner.replan import replan
from tests.support.grid_search import _point_distances, grid_search_obstacles
from tests.support.needle_model import assert_plan_hits, obstacle_data, sampled_clearance

T3 = [(60.0, 40.0), (95.0, 70.0), (130.0, 55.0)]
RANGE = (-50.0, 200.0)
DISC = Circle((80.0, 50.0), 5.0)
NOTCH = Polygon(((40.0, 24.0), (50.0, 22.0), (52.0, 32.0), (46.0, 28.0), (38.0, 33.0)))  # non-convex
SPACING = 0.02


def arc_samples(cx, cy, r, phi0, sweep, sign, n=20001):
    t = np.linspace(0.0, sweep, n)
    return cx + r * np.cos(phi0 + sign * t), cy + r * np.sin(phi0 + sign * t)


def sampled_distance(px, py, ob):
    """Smallest distance from sample points to an obstacle, by the tests' own point formulas."""
    data = obstacle_data(ob)
    q, rad = (data[1], data[2]) if data[0] == "circle" else (0j, 0.0)
    return float(_point_distances(px + 1j * py, data, q, rad).clip(min=0.0).min())


# ------------------------------------------------------------------ exact distances
@pytest.mark.parametrize("seed", range(3))
def test_arc_distances_match_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    for _ in range(120):
        cx, cy = rng.uniform(-5, 5, 2)
        r, phi0, sweep = rng.uniform(0.5, 6), rng.uniform(-4, 4), rng.uniform(0, 2 * math.pi)
        sign = float(rng.choice([1, -1]))
        px, py = arc_samples(cx, cy, r, phi0, sweep, sign)
        h = r * sweep / 20000
        for ob in (Circle(tuple(rng.uniform(-8, 8, 2)), rng.uniform(0.1, 3)), NOTCH_SMALL):
            exact = float(ob.arc_distance(cx, cy, r, phi0, sweep, sign))
            sampled = sampled_distance(px, py, ob)
            assert exact <= sampled + 1e-9  # a real pair of points attains it
            assert sampled - exact <= h + 1e-9  # and nothing closer lies between the samples
        a, b = rng.uniform(-8, 8, 2), rng.uniform(-8, 8, 2)
        seg = float(arc_segment_distance(cx, cy, r, phi0, sweep, sign, a[0], a[1], b[0], b[1]))
        ab = complex(*(b - a))
        z = px + 1j * py - complex(*a)
        t = np.clip((z * np.conj(ab)).real / abs(ab) ** 2, 0.0, 1.0)
        brute = float(np.abs(z - t * ab).min())
        assert seg <= brute + 1e-9 and brute - seg <= h + 1e-9
        assert float(arc_min_y(cx, cy, r, phi0, sweep, sign)) == pytest.approx(py.min(), abs=h)


NOTCH_SMALL = Polygon(((-4.0, -1.0), (3.0, -3.0), (1.0, 0.0), (4.0, 4.0), (-2.0, 2.5)))


def test_arc_inside_polygon_and_crossing_are_zero_and_tangent_is_exact():
    big = Polygon(((-10.0, -10.0), (10.0, -10.0), (10.0, 10.0), (-10.0, 10.0)))
    assert float(big.arc_distance(0.0, 0.0, 3.0, 0.0, 1.0, 1.0)) == 0.0  # wholly inside, no edge touched
    assert float(big.arc_distance(0.0, 0.0, 12.0, 0.0, 1.0, 1.0)) == 0.0  # crosses an edge
    # an arc of radius 5 about (0, 0) from -30 to 30 deg: nearest the edge x = 8 at its middle
    sq = Polygon(((8.0, -20.0), (20.0, -20.0), (20.0, 20.0), (8.0, 20.0)))
    ccw = float(sq.arc_distance(0.0, 0.0, 5.0, -math.pi / 6, math.pi / 3, 1.0))
    # the same arc the other way round (clockwise from +30 deg) is the same set
    cw = float(sq.arc_distance(0.0, 0.0, 5.0, math.pi / 6, math.pi / 3, -1.0))
    assert ccw == pytest.approx(3.0, abs=1e-12) and cw == pytest.approx(3.0, abs=1e-12)
    assert float(Circle((0.0, 0.0), 1.0).arc_distance(0.0, 0.0, 5.0, 0.0, 1.0, 1.0)) == pytest.approx(4.0)


def test_vectorised_clearance_equals_per_obstacle_distances():
    rng = np.random.default_rng(5)
    obs = (Circle((1.0, 2.0), 1.5), NOTCH_SMALL, Circle((-6.0, 0.0), 0.5))
    n = 400
    cx, cy = rng.uniform(-5, 5, (2, n))
    r, phi0, sweep = rng.uniform(0.5, 6, n), rng.uniform(-4, 4, n), rng.uniform(0, 2 * math.pi, n)
    sign = rng.choice([1.0, -1.0], n)
    ref = np.array([[float(o.arc_distance(cx[i], cy[i], r[i], phi0[i], sweep[i], sign[i])) for o in obs]
                    for i in range(n)])
    d, which = arc_clearance(obs, cx, cy, r, phi0, sweep, sign)
    assert np.allclose(d, ref.min(axis=1), atol=1e-12) and np.all(ref[np.arange(n), which] == d)
    d1, _ = arc_clearance(obs, cx, cy, r, phi0, sweep, sign, within=1.0)
    near = ref.min(axis=1) < 1.0
    assert np.allclose(d1[near], ref.min(axis=1)[near]) and np.all(d1[~near] >= 1.0)


@pytest.mark.parametrize("vertices, text", [
    (((0, 0), (1, 0)), "at least 3"),
    (((0, 0), (2, 2), (2, 0), (0, 2)), "cross"),  # a bow tie
    (((0, 0), (1, 0), (1, 0), (0, 1)), "coincide"),
    (((0, 0), (1, 0), (float("nan"), 1)), "finite"),
    (((0, 0), (1, 0), (2, 0)), "overlap"),  # collinear: no area
    (((0, 0), (4, 0), (2, 0), (2, 2)), "overlap"),
])
def test_polygon_validation(vertices, text):
    with pytest.raises(PlanError, match=text):
        Polygon(vertices)


def test_circle_validation_and_file_form():
    with pytest.raises(PlanError, match="radius"):
        Circle((0, 0), 0)
    with pytest.raises(PlanError, match="finite"):
        Circle((0, float("inf")), 1)
    assert parse_obstacle({"circle": [1, 2, 3]}) == Circle((1.0, 2.0), 3.0)
    assert parse_obstacle({"polygon": [[0, 0], [1, 0], [0, 1]]}) == Polygon(((0, 0), (1, 0), (0, 1)))
    with pytest.raises(PlanError, match="unknown obstacle kind"):
        parse_obstacle({"square": [1, 2, 3]})


# ------------------------------------------------------------------ plans
def check_plan(p, obstacles, clearance_mm, radii=()):
    """The independent integrator reaches every target and keeps the clearance (sampled: the true
    distance is at most SPACING / 2 below the sampled one), at the nominal radius and at ``radii``."""
    d = p.to_dict()
    assert_plan_hits(d)
    sampled, _low = sampled_clearance(d, obstacles, spacing_mm=SPACING)
    assert sampled >= clearance_mm - 1e-6
    if obstacles:
        assert p.min_clearance_mm == pytest.approx(sampled, abs=SPACING / 2 + 1e-9)
    else:
        assert p.min_clearance_mm is None
    for r in radii:
        sampled_r, low = sampled_clearance(d, obstacles, radius_mm=r, spacing_mm=SPACING)
        assert sampled_r >= clearance_mm - 1e-6, f"radius {r}: clearance {sampled_r}"
        assert low >= -1e-6, f"radius {r}: the track leaves the tissue (y = {low})"


def test_obstacles_change_the_plan_and_the_optimum_sits_on_the_clearance_edge():
    free = plan(T3, 150.0, entry_range_mm=RANGE)
    p = plan(T3, 150.0, entry_range_mm=RANGE, constraints=Constraints(obstacles=(DISC,), clearance_mm=1.5))
    assert p.tissue_damage_mm > free.tissue_damage_mm + 1.0
    check_plan(p, [DISC], 1.5)
    # the disc blocks the empty-tissue optimum: the new one touches the clearance boundary exactly
    assert p.min_clearance_mm == pytest.approx(1.5, abs=1e-6)
    assert p.worst_clearance_mm == p.min_clearance_mm
    assert free.min_clearance_mm is None and free.worst_clearance_mm is None


@pytest.mark.parametrize("obstacles, clearance", [((DISC,), 1.5), ((DISC, NOTCH), 1.5), ((NOTCH,), 0.5)])
def test_optimum_not_worse_than_independent_grid_search(obstacles, clearance):
    p = plan(T3, 150.0, entry_range_mm=RANGE,
             constraints=Constraints(obstacles=obstacles, clearance_mm=clearance))
    check_plan(p, obstacles, clearance)
    # conservative grid search: everything it accepts truly keeps the clearance
    best, x, _order, _bevel = grid_search_obstacles(T3, 150.0, *RANGE, 0.25, obstacles=obstacles,
                                                    clearance_mm=clearance, sample_mm=0.1)
    assert math.isfinite(best)
    assert p.tissue_damage_mm <= best + 1e-9
    # and it comes close (the grid's port step and its sampled check cost it a little)
    assert best - p.tissue_damage_mm < 2.0


def test_radius_tolerance_plan_is_safe_across_the_band():
    obstacles = (DISC,)
    nominal = plan(T3, 150.0, entry_range_mm=RANGE, constraints=Constraints(obstacles=obstacles))
    tol = plan(T3, 150.0, entry_range_mm=RANGE,
               constraints=Constraints(obstacles=obstacles, radius_tolerance=0.05))
    assert tol.tissue_damage_mm >= nominal.tissue_damage_mm - 1e-9
    # the nominal optimum touches the clearance: some radius in the band takes it inside
    worst_nominal = min(sampled_clearance(nominal.to_dict(), obstacles, radius_mm=r, spacing_mm=0.1)[0]
                        for r in np.linspace(142.5, 157.5, 31))
    assert worst_nominal < 1.0 - 0.05
    radii = np.linspace(142.5, 157.5, 41)
    check_plan(tol, obstacles, 1.0, radii)
    # the reported worst case agrees with a dense independent sweep over the band
    dense = min(sampled_clearance(tol.to_dict(), obstacles, radius_mm=r, spacing_mm=0.05)[0]
                for r in np.linspace(142.5, 157.5, 151))
    assert tol.worst_clearance_mm <= dense + 1e-9
    assert dense - tol.worst_clearance_mm < 0.05
    assert tol.worst_clearance_mm >= 1.0 - 1e-6
    assert tol.worst_clearance_mm <= tol.min_clearance_mm


def test_band_worst_case_can_lie_inside_the_band():
    from needlerig.planner.clearance import band_clearance

    free = plan([(95.0, 70.0)], 150.0, entry_range_mm=RANGE)
    (arc,) = free.arcs()
    # a small disc on the nominal track: a wrong radius either way moves the track off it, so the
    # clearance over the band is smallest inside the band (at the nominal radius), not at its ends
    px, py = arc.point_at(0.8 * arc.length_mm)
    cx, cy = arc.center_mm
    u = np.array([px - cx, py - cy]) / math.hypot(px - cx, py - cy)
    disc = Circle((px + 0.02 * u[0], py + 0.02 * u[1]), 0.05)
    args = (free.entry_mm, free.insertion_angle_deg, free.initial_bevel, free.steps, free.radius_mm)
    worst, r_worst, _low = band_clearance((disc,), *args, 0.05)
    d = free.to_dict()
    ends = [sampled_clearance(d, [disc], radius_mm=r, spacing_mm=0.02)[0] for r in (142.5, 157.5)]
    dense = [sampled_clearance(d, [disc], radius_mm=r, spacing_mm=0.02)[0]
             for r in np.linspace(142.5, 157.5, 61)]
    assert worst == pytest.approx(min(dense), abs=0.02)
    assert worst == 0.0 and min(ends) > 0.2
    assert 145.0 < r_worst < 155.0


def test_tolerance_keeps_the_track_in_the_tissue_without_obstacles():
    p = plan(T3, 150.0, entry_range_mm=RANGE, constraints=Constraints(radius_tolerance=0.05))
    assert p.min_clearance_mm is None and p.worst_clearance_mm is None
    check_plan(p, [], 0.0, np.linspace(142.5, 157.5, 21))
    assert p.extras["band_min_y_mm"] >= -1e-6


def test_blocked_target_names_target_and_obstacle():
    # a wall of a polygon over every way into P1 from the surface
    wall = Polygon(((-600.0, 20.0), (600.0, 20.0), (600.0, 30.0), (-600.0, 30.0)))
    with pytest.raises(ObstacleBlockedError) as err:
        plan([(60.0, 40.0)], 150.0, entry_range_mm=RANGE, constraints=Constraints(obstacles=(DISC, wall)))
    msg = str(err.value)
    assert "\n" not in msg and "P1" in msg and "O2" in msg and "polygon" in msg
    assert err.value.target == 1 and err.value.obstacle == 2
    assert isinstance(err.value, InfeasiblePlanError)


@pytest.mark.parametrize("target, clearance, text", [((80.0, 50.0), 1.0, "inside obstacle O1"),
                                                      ((80.0, 55.5), 1.0, "within the 1 mm clearance")])
def test_target_in_obstacle_or_clearance_is_a_plan_error(target, clearance, text):
    with pytest.raises(PlanError, match=text) as err:
        plan([target], 150.0, constraints=Constraints(obstacles=(DISC,), clearance_mm=clearance))
    assert not isinstance(err.value, InfeasiblePlanError)


def test_bad_constraints():
    with pytest.raises(PlanError, match="clearance"):
        plan(T3, 150.0, constraints=Constraints(obstacles=(DISC,), clearance_mm=-1.0))
    with pytest.raises(PlanError, match="radius tolerance"):
        plan(T3, 150.0, constraints=Constraints(radius_tolerance=-0.01))


def test_replan_keeps_the_clearance():
    obstacles = (DISC, NOTCH)
    cons = Constraints(obstacles=obstacles, clearance_mm=1.5)
    p = plan(T3, 150.0, entry_range_mm=RANGE, constraints=cons)
    first = list(p.steps[:1])
    remaining = {t: T3[t - 1] for t in p.order[1:]}
    # the needle is really 3 % tighter than planned: re-plan on the body it made
    r_true = 150.0 * 0.97
    rp = replan(p.entry_mm, p.insertion_angle_deg, p.initial_bevel, first, r_true, remaining,
                constraints=cons)
    d = dict(p.to_dict(), radius_mm=r_true, steps=[s.to_dict() for s in first + list(rp.steps)])
    # every arc the re-plan inserts keeps the clearance (the executed first arc is what it is)
    dist, low = sampled_clearance(d, obstacles, spacing_mm=SPACING, from_step=1)
    assert dist >= 1.5 - 1e-6 and low >= -1e-6
    # without the obstacles the re-plan is never worse
    free = replan(p.entry_mm, p.insertion_angle_deg, p.initial_bevel, first, r_true, remaining)
    assert free.added_damage_mm <= rp.added_damage_mm + 1e-9


def test_replan_blocked_names_the_obstacle():
    p = plan([(60.0, 40.0), (95.0, 70.0)], 150.0, entry_range_mm=RANGE, order=[1, 2])
    first = list(p.steps[:1])
    # a wall across the tissue between the needle (at P1, y = 40) and P2 (y = 70)
    wall = Polygon(((-100.0, 60.0), (300.0, 60.0), (300.0, 62.0), (-100.0, 62.0)))
    with pytest.raises(ObstacleBlockedError, match="P2.*O1") as err:
        replan(p.entry_mm, p.insertion_angle_deg, p.initial_bevel, first, 150.0, {2: (95.0, 70.0)},
               constraints=Constraints(obstacles=(wall,), clearance_mm=0.5))
    assert "\n" not in str(err.value) and err.value.target == 2 and err.value.obstacle == 1
