"""Property tests of the planner over random target sets (hypothesis, seeded by the profile)."""
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from needlerig.errors import InfeasiblePlanError, PlanError
from needlerig.planner import plan
from tests.support.grid_search import grid_search
from tests.support.needle_model import assert_plan_hits

SETTINGS = dict(deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])

coord = st.tuples(st.floats(40.0, 160.0), st.floats(15.0, 110.0))


def distinct(points, min_sep=2.0):
    return all(math.dist(a, b) >= min_sep for i, a in enumerate(points) for b in points[:i])


@settings(max_examples=12, **SETTINGS)
@given(st.lists(coord, min_size=2, max_size=3).filter(distinct), st.floats(80.0, 200.0))
def test_optimum_never_worse_than_grid_search_and_hits_targets(targets, radius):
    lo, hi = 0.0, 200.0
    try:
        p = plan(targets, radius, entry_range_mm=(lo, hi))
    except InfeasiblePlanError:
        best, _x, _o = grid_search(targets, radius, lo, hi, 1.0)
        assert math.isinf(best), "grid search found a plan the planner missed"
        return
    assert_plan_hits(p.to_dict())
    assert lo - 1e-9 <= p.entry_mm[0] <= hi + 1e-9
    best, _x, _o = grid_search(targets, radius, lo, hi, 1.0)
    assert p.tissue_damage_mm <= best + 1e-9


def mirrored_plan(d, c):
    """The mirror image of a plan dict about the line x = c."""
    m = dict(d)
    m["targets_mm"] = [[2 * c - x, y] for x, y in d["targets_mm"]]
    m["entry_mm"] = [2 * c - d["entry_mm"][0], 0.0]
    m["insertion_angle_deg"] = 180.0 - d["insertion_angle_deg"]
    m["initial_bevel"] = "right" if d["initial_bevel"] == "left" else "left"
    return m


def shifted_plan(d, dx):
    m = dict(d)
    m["targets_mm"] = [[x + dx, y] for x, y in d["targets_mm"]]
    m["entry_mm"] = [d["entry_mm"][0] + dx, 0.0]
    return m


@settings(max_examples=20, **SETTINGS)
@given(st.lists(coord, min_size=1, max_size=3).filter(distinct), st.floats(80.0, 200.0),
       st.floats(-50.0, 50.0))
def test_mirror_and_shift(targets, radius, shift):
    try:
        p = plan(targets, radius, entry_range_mm=(-100.0, 300.0))
    except InfeasiblePlanError:
        return
    c = 100.0
    # mirroring the targets mirrors the plan: the mirror image is a valid plan, and optimal
    d = p.to_dict()
    assert_plan_hits(mirrored_plan(d, c))
    m = plan([(2 * c - x, y) for x, y in targets], radius, entry_range_mm=(2 * c - 300.0, 2 * c + 100.0))
    assert m.tissue_damage_mm == pytest.approx(p.tissue_damage_mm, abs=1e-6)
    # shifting the targets along x shifts the port
    assert_plan_hits(shifted_plan(d, shift))
    s = plan([(x + shift, y) for x, y in targets], radius, entry_range_mm=(-100.0 + shift, 300.0 + shift))
    assert s.tissue_damage_mm == pytest.approx(p.tissue_damage_mm, abs=1e-6)
    if s.order == p.order and s.initial_bevel == p.initial_bevel and s.turns == p.turns:
        assert s.entry_mm[0] == pytest.approx(p.entry_mm[0] + shift, abs=1e-3)


@settings(max_examples=40, **SETTINGS)
@given(
    st.lists(st.tuples(st.floats(-500.0, 500.0), st.floats(-50.0, 600.0)), min_size=1, max_size=4),
    st.floats(1.0, 300.0),
    st.tuples(st.floats(-300.0, 300.0), st.floats(0.0, 200.0)),
)
def test_any_input_gives_a_plan_or_a_plan_error(targets, radius, rng):
    lo, width = rng
    try:
        p = plan(targets, radius, entry_range_mm=(lo, lo + width))
    except PlanError as exc:
        assert str(exc)
        return
    assert_plan_hits(p.to_dict(), tol_mm=1e-5)
