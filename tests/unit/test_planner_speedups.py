"""The planner's shortcuts (issue 23's speed) give the numbers of the plain computations they replace:
the lane selection only where the bound leaves lanes, the clearance of many arcs in one pass, the
roots by focused multisection, the targets left per lane, the coarse incumbent."""
import math

import numpy as np
import pytest

import needlerig.planner.search as search
from needlerig.planner import Constraints, plan
from needlerig.planner.chains import (
    ALL,
    SOFT,
    STRICT,
    BodyArc,
    Chain,
    Limits,
    follow,
    select,
    track_margins,
)
from needlerig.planner.domains import ROOT_TOL_MM, _roots
from needlerig.planner.frontier import _to_go
from needlerig.planner.lanes import nominal_track, select_where
from needlerig.planner.obstacles import Circle, Polygon, arc_point_distance


def margins(rng, n_rows: int, n_k: int, lanes: np.ndarray) -> np.ndarray:
    """Smooth margins with narrow peaks just below / above 0, jumps and plain negative stretches."""
    x = lanes.astype(float)[None, None, :]
    a = rng.uniform(0.002, 0.05, (n_rows, n_k, 1))
    c = rng.uniform(0, lanes.max(), (n_rows, n_k, 1))
    top = rng.uniform(-0.3, 0.3, (n_rows, n_k, 1))
    m = top - a * (x - c) ** 2  # parabolas peaking near 0
    jump = rng.random((n_rows, n_k, 1)) < 0.3
    m = np.where(jump & (x > c), m + rng.uniform(-5, 5, (n_rows, n_k, 1)), m)
    # and waves changing sign within a lane or two, just below or above 0
    w = rng.uniform(0.3, 1.6, (n_rows, n_k, 1))
    wave = np.sin(w * x + rng.uniform(0, 6, (n_rows, n_k, 1))) + rng.uniform(-1.2, 0.3, (n_rows, n_k, 1))
    return np.where(rng.random((n_rows, n_k, 1)) < 0.5, m, wave)


@pytest.mark.parametrize("seed", range(40))
@pytest.mark.parametrize("mode", [SOFT, STRICT, ALL])
def test_select_where_is_select_and_need(seed, mode):
    rng = np.random.default_rng(seed)
    lanes = np.sort(rng.choice(400, size=240, replace=False))  # gaps: lanes that are not neighbours
    m = margins(rng, 4, 6, lanes)
    exist = m[0] + 0.5
    need = np.zeros(m.shape[1:], bool)
    for k in range(m.shape[1]):  # a few runs of needed lanes per branch (single ones too), some none
        for _ in range(int(rng.integers(0, 6))):
            s = int(rng.integers(0, lanes.size))
            need[k, s:s + int(rng.integers(1, 30 if rng.random() < 0.5 else 2))] = True
    want = select(lanes, m, mode, exist) & need
    assert np.array_equal(select_where(lanes, m, mode, exist, need), want)
    every = select_where(lanes, m, mode, exist, np.ones_like(need))
    assert np.array_equal(every, select(lanes, m, mode, exist))


@pytest.mark.parametrize("seed", range(40))
def test_select_where_narrowed_condition_by_condition_is_the_same(monkeypatch, seed):
    """On large inputs ``select_where`` first narrows ``need`` by the conditions failing most, each
    alone (``lanes.CASCADE_MIN``), with the branches laid end to end or not (``lanes.FLAT_MIN``): the
    lanes kept are those of the plain selection."""
    import needlerig.planner.lanes as lanes_mod

    rng = np.random.default_rng(seed)
    lanes = np.sort(rng.choice(400, size=240, replace=False))
    m = margins(rng, 4, 6, lanes)
    exist = m[0] + 0.5
    need = rng.random(m.shape[1:]) < rng.uniform(0.2, 1.0)
    want = select(lanes, m, SOFT, exist) & need
    # the same branches as one row of entries keyed branch * 1000 + lane (as ``frontier`` stacks them)
    keys = (np.arange(m.shape[1])[:, None] * 1000 + lanes[None, :]).ravel()
    flat_m, flat_e, flat_need = m.reshape(m.shape[0], -1), exist.ravel(), need.ravel()
    flat_want = select(keys, flat_m, SOFT, flat_e) & flat_need
    assert np.array_equal(flat_want.reshape(need.shape), want)
    for rows in (1, 2, 4):
        for flat_min in (0, 1 << 62):
            monkeypatch.setattr(lanes_mod, "CASCADE_MIN", 0)
            monkeypatch.setattr(lanes_mod, "CASCADE_ROWS", rows)
            monkeypatch.setattr(lanes_mod, "FLAT_MIN", flat_min)
            assert np.array_equal(select_where(lanes, m, SOFT, exist, need), want)
            assert np.array_equal(select_where(keys, flat_m, SOFT, flat_e, flat_need), flat_want)


def random_arc(rng, n: int, sign: int) -> BodyArc:
    return BodyArc(rng.uniform(0, 200, n), rng.uniform(-100, 150, n), rng.uniform(-math.pi, math.pi, n),
                   rng.uniform(0, 1.5, n), sign)


def test_nominal_track_is_track_margins_arc_by_arc():
    rng = np.random.default_rng(3)
    obstacles = (Circle((80.0, 40.0), 4.0), Polygon(((100.0, 20.0), (115.0, 25.0), (108.0, 40.0))),
                 Polygon(((40.0, 60.0), (60.0, 60.0), (60.0, 80.0), (50.0, 70.0), (40.0, 80.0))),
                 Circle((140.0, 70.0), 6.0))
    limits = Limits(obstacles=obstacles, clearance_mm=1.0)
    arcs = [random_arc(rng, int(n), s) for n, s in zip((50, 1, 120, 33), (1, -1, 1, -1))]
    together = nominal_track(arcs, 150.0, limits)
    for arc, got in zip(arcs, together):
        x = np.zeros(arc.cx.size)
        (want,) = track_margins([arc], 1, x, x, 150.0, limits, 0, None)
        assert np.array_equal(got, want)


def test_nominal_track_signs_only_keeps_the_signs():
    """``nominal_track(sign_only=True)`` may return lower bounds from the clearance on: every margin
    has the exact one's sign, and the failing ones are exact (arcs passing obstacles at -2 to 4 mm,
    their nearest circle point on the arc or beyond its ends, where the cheap bounds are loose)."""
    rng = np.random.default_rng(5)
    obstacles = (Circle((80.0, 40.0), 4.0), Polygon(((100.0, 20.0), (115.0, 25.0), (108.0, 40.0))),
                 Polygon(((40.0, 60.0), (60.0, 60.0), (60.0, 80.0), (50.0, 70.0), (40.0, 80.0))),
                 Circle((140.0, 70.0), 6.0))
    limits = Limits(obstacles=obstacles, clearance_mm=1.0)
    bound = np.array([ob.bounding_circle() for ob in obstacles])
    arcs = []
    for sign in (1, -1):
        k = rng.integers(0, len(obstacles), 3000)
        u = rng.uniform(-math.pi, math.pi, k.size)
        dist = 150.0 + bound[k, 2] * rng.uniform(0.3, 1.0, k.size) + rng.uniform(-2.0, 4.0, k.size)
        arcs.append(BodyArc(bound[k, 0] - dist * np.cos(u), bound[k, 1] - dist * np.sin(u),
                            u + rng.uniform(-0.15, 0.15, k.size), rng.uniform(0.0, 0.3, k.size), sign))
    for exact, fast in zip(nominal_track(arcs, 150.0, limits), nominal_track(arcs, 150.0, limits, True)):
        assert 0 < np.count_nonzero(exact < 0) < exact.size and np.any(exact != fast)
        assert np.array_equal(exact >= 0, fast >= 0)
        assert np.array_equal(exact[exact < 0], fast[exact < 0])


class Fake:
    """Margins as functions of x for ``_roots``: a smooth one, a square root edge, a jump."""

    funs = (lambda x: np.sin(x / 7.0) - 0.3, lambda x: np.sqrt(np.maximum(x - 3.3, 0.0)) - 1e-3 * (x < 3.3),
            lambda x: np.where(x < 5.123456789, -1.0, 2.0))

    def margin_rows(self, xs, rows):
        return np.array([self.funs[r](x) for r, x in zip(rows, xs)])


def test_roots_narrow_every_bracket_to_the_tolerance_on_its_sides():
    roots = np.array([7.0 * math.asin(0.3), 3.3, 5.123456789])
    lo, hi = roots - np.array([0.31, 0.2, 0.45]), roots + np.array([0.19, 0.3, 0.05])
    f = Fake()
    rows = np.arange(3)
    f_lo = np.array([f.funs[r](np.array([v]))[0] for r, v in zip(rows, lo)])
    f_hi = np.array([f.funs[r](np.array([v]))[0] for r, v in zip(rows, hi)])
    a, b = _roots(f, lo, hi, f_lo, f_hi, rows)
    assert np.all(b - a <= ROOT_TOL_MM)
    assert np.all((a <= roots + 1e-12) & (b >= roots - 1e-12))
    for r in rows:
        fa, fb = f.funs[r](np.array([a[r]]))[0], f.funs[r](np.array([b[r]]))[0]
        assert (fa >= 0) != (fb >= 0)


def test_to_go_per_lane_targets_left_as_without_the_shortcut():
    rng = np.random.default_rng(5)
    targets = rng.uniform([40, 20], [160, 100], (6, 2))
    n = 900
    arcs = [random_arc(rng, n, s) for s in (1, -1, 1)]
    chain = Chain(lane=np.arange(n), x=np.zeros(n), heading0=np.zeros(n), arcs=arcs, bevel=1,
                  damage=np.zeros(n), visited=())
    masks = np.array([sum(1 << t for t in rng.choice(6, 3, replace=False)) for _ in range(n)])
    mixed = masks.copy()
    mixed[::7] = 1  # one target visited only: not one depth, the general path
    for seen in (masks, mixed):
        left = ~((seen[None, :] >> np.arange(6)[:, None]) & 1).astype(bool)
        d = np.min(np.array([arc_point_distance(targets[:, 0, None], targets[:, 1, None], a.cx, a.cy, 150.0,
                                                a.phi0, a.sweep, float(a.sign)) for a in arcs]), axis=0)
        want = np.max(np.where(left, d, 0.0), axis=0)
        # the kernels' lengths (sqrt(x^2 + y^2)) are within an ulp of numpy's hypot
        assert np.allclose(_to_go(chain, seen, targets, 150.0), want, rtol=0.0, atol=1e-9)


def test_coarse_incumbent_leaves_the_plan_unchanged(monkeypatch):
    targets = [(60.0, 40.0), (95.0, 70.0), (130.0, 55.0), (80.0, 95.0), (110.0, 30.0), (70.0, 75.0)]
    cons = Constraints(obstacles=(Circle((100.0, 50.0), 3.0),), clearance_mm=1.0)
    calls = []
    bb = search.branch_and_bound

    def spy(targets, radius_mm, limits, grid_x, *args, **kwargs):
        out = bb(targets, radius_mm, limits, grid_x, *args, **kwargs)
        calls.append((grid_x.size, kwargs.get("spread", 1), out.incumbent_mm))
        return out

    monkeypatch.setattr(search, "branch_and_bound", spy)
    monkeypatch.setattr(search, "COARSE_TARGETS", 6)
    fast = plan(targets, 150.0, entry_range_mm=(-100.0, 300.0), constraints=cons)
    (n_coarse, spread, incumbent), (n_fine, _s, _i) = calls
    grid = search.grid_for(-100.0, 300.0, 150.0)
    # the coarse search ran on every COARSE_EVERY-th port, inside the fine one
    assert (n_coarse, spread, n_fine) == (grid[::search.COARSE_EVERY].size, 2, grid.size)
    assert math.isfinite(incumbent) and incumbent >= fast.tissue_damage_mm - 1e-9  # a plan's damage
    monkeypatch.setattr(search, "COARSE_TARGETS", 99)
    plain = plan(targets, 150.0, entry_range_mm=(-100.0, 300.0), constraints=cons)
    assert fast.order == plain.order and fast.initial_bevel == plain.initial_bevel
    assert fast.tissue_damage_mm == pytest.approx(plain.tissue_damage_mm, abs=1e-9)
    assert fast.entry_mm[0] == pytest.approx(plain.entry_mm[0], abs=1e-6)


def test_branch_function_clearance_in_one_pass_is_arc_by_arc(monkeypatch):
    import needlerig.planner.domains as domains
    from needlerig.planner.domains import Branch, BranchFunction

    targets = np.array([[60.0, 40.0], [95.0, 70.0], [130.0, 55.0]])
    obstacles = (Circle((80.0, 60.0), 4.0), Polygon(((100.0, 30.0), (115.0, 35.0), (108.0, 50.0))))
    limits = Limits(obstacles=obstacles, clearance_mm=1.0)
    fun = BranchFunction(Branch((0, 1, 2), 1, ((-1, 1), (0, 1), (1, -1))), targets, 150.0, limits)
    xs = np.linspace(-100.0, 300.0, 801)
    d1, m1 = fun.evaluate(xs)
    monkeypatch.setattr(domains, "batched_track", lambda limits: False)
    d2, m2 = fun.evaluate(xs)
    assert m1.shape == m2.shape == (5 + 1 + 2 * (6 + 1), xs.size)
    assert np.array_equal(d1, d2) and np.array_equal(m1, m2)


@pytest.mark.parametrize("obstacles", [(), (Circle((80.0, 60.0), 4.0),
                                           Polygon(((100.0, 30.0), (115.0, 35.0), (108.0, 50.0))))])
def test_branch_function_direct_evaluation_is_follow(obstacles):
    """``BranchFunction.evaluate`` straight along the branch gives ``chains.follow``'s numbers bit for bit
    (every branch the search leaves, with and without the track check, on the grid and off it)."""
    from needlerig.planner.domains import BranchFunction

    targets = np.array([[60.0, 40.0], [95.0, 70.0], [130.0, 55.0], [110.0, 90.0]])
    cons = Constraints(obstacles=obstacles, clearance_mm=1.0, max_depth_mm=400.0, min_turn_depth_mm=5.0)
    problem = search.make_problem(targets, 150.0, entry_range_mm=(-100.0, 300.0), constraints=cons)
    grid = problem.grid()
    result = search.branch_and_bound(problem.targets, problem.radius_mm, problem.limits, grid, None,
                                     problem.bevels, 10.0, mode=SOFT)
    assert result.leaves
    xs = np.concatenate([grid, np.random.default_rng(1).uniform(-100.0, 300.0, 57)])
    for branch, _lanes, _damage in result.leaves:
        fun = BranchFunction(branch, problem.targets, problem.radius_mm, problem.limits)
        for check_track in (True, False):
            d1, m1 = fun.evaluate(xs, check_track)
            d2, m2 = fun._followed(xs, check_track)
            assert m1.shape == m2.shape
            assert np.array_equal(d1, d2) and np.array_equal(m1, m2)


def test_margin_rows_clearance_only_where_wanted_is_the_full_evaluation():
    """``domains._Points.margin_rows`` computes an arc's clearance only for the candidates that want
    that row: the rows it returns are the full evaluation's, bit for bit, whichever rows are asked."""
    from needlerig.planner.domains import Branch, BranchFunction, _Points

    targets = np.array([[60.0, 40.0], [95.0, 70.0], [130.0, 55.0]])
    obstacles = (Circle((80.0, 60.0), 4.0), Polygon(((100.0, 30.0), (115.0, 35.0), (108.0, 50.0))))
    fun = BranchFunction(Branch((0, 1, 2), 1, ((-1, 1), (0, 1), (1, -1))), targets, 150.0,
                         Limits(obstacles=obstacles, clearance_mm=1.0))
    rng = np.random.default_rng(2)
    xs = np.sort(rng.uniform(-100.0, 300.0, (40, 9)), axis=1)
    rows = rng.integers(0, 5 + 1 + 2 * (6 + 1), 40)
    rows[:6] = [5, 12, 19, 5, 0, 19]  # every clearance row asked for
    _d, full = fun.evaluate(xs.ravel())
    want = full.reshape(full.shape[0], *xs.shape)[rows, np.arange(xs.shape[0])]
    got = _Points(fun).margin_rows(xs, rows)
    assert np.array_equal(got, want)


def test_feasibility_from_the_clearance_signs_is_the_full_evaluation():
    """``domains._Points.feasible`` measures the clearance only as far as its sign: the damage and
    feasibility are the full evaluation's at every point, tracks grazing the obstacles included."""
    from needlerig.planner.domains import BranchFunction, _Points

    targets = np.array([[60.0, 40.0], [95.0, 70.0], [130.0, 55.0]])
    problem = search.make_problem(targets, 150.0, entry_range_mm=(-100.0, 300.0))
    _result, best = search.solve(problem)
    b = best.branch
    xs = np.linspace(best.x_mm - 4.0, best.x_mm + 4.0, 4001)
    _d, free = BranchFunction(b, problem.targets, 150.0, Limits()).evaluate(xs)
    ok = np.all(free >= 0, axis=0)
    # small discs 1 - 3 mm from the branch's own tracks, so that the clearance decides some ports
    history = follow(xs[ok][::1000], problem.targets, 150.0, Limits(), b.visited, b.first_bevel, b.choices)
    arcs = history[-1].arcs
    rng = np.random.default_rng(4)
    obstacles = []
    for a in arcs:
        for lane in range(a.cx.size):
            phi = a.phi0[lane] + a.sign * 0.5 * a.sweep[lane]
            off = 150.0 + rng.uniform(2.0, 4.0) * rng.choice([-1.0, 1.0])
            centre = (float(a.cx[lane] + off * np.cos(phi)), float(a.cy[lane] + off * np.sin(phi)))
            obstacles.append(Circle(centre, 1.0))
    fun = BranchFunction(b, problem.targets, 150.0, Limits(obstacles=tuple(obstacles), clearance_mm=1.0))
    d_full, m_full = fun.evaluate(xs)
    d, feasible = _Points(fun).feasible(xs)
    want = np.all(m_full >= 0, axis=0)
    assert 0 < np.count_nonzero(want) < np.count_nonzero(ok)  # the clearance decides some ports
    assert np.array_equal(d, d_full) and np.array_equal(feasible, want)
