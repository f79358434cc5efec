"""The planner's compiled kernels (``planner.kernels``, numba) give the numbers of the numpy code they
replace (the fallback, run with ``kernels.ENABLED`` False), each on seeded random inputs, and the
planner gives the same plans with and without them (in process, and in a fresh interpreter with
NEEDLERIG_NO_NUMBA=1)."""
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import needlerig.planner.kernels as kernels
import needlerig.planner.kernels_geometry as kernels_geometry
from needlerig.errors import PlanError
from needlerig.planner import Constraints, plan
from needlerig.planner import chains as chains_mod
from needlerig.planner.chains import SOFT, BodyArc, Chain, select, steps
from needlerig.planner.children import _lower_bound, to_go
from needlerig.planner.domains import BranchFunction, lower_bound
from needlerig.planner.frontier import _to_go
from needlerig.planner.obstacles import ANGLE_EPS, Circle, Polygon
from needlerig.planner.search import make_problem, solve
from needlerig.planner.turns import turn, turn_reach

pytest.importorskip("numba")
pytestmark = pytest.mark.skipif(not kernels.ENABLED, reason="kernels switched off (NEEDLERIG_NO_NUMBA=1)")

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def numpy_only(monkeypatch):
    """A context where the planner runs its numpy code (the fallback)."""

    class Switch:
        def __enter__(self):
            monkeypatch.setattr(kernels, "ENABLED", False)

        def __exit__(self, *exc):
            monkeypatch.setattr(kernels, "ENABLED", True)

    return Switch()


def margins(rng, n_rows: int, n_b: int, lanes: np.ndarray) -> np.ndarray:
    """Smooth margins with narrow peaks just below / above 0, jumps, waves changing sign within a lane
    or two, plain negative stretches, some NaN and infinite entries and a row met everywhere."""
    x = lanes.astype(float)[None, None, :]
    a = rng.uniform(0.002, 0.05, (n_rows, n_b, 1))
    c = rng.uniform(0, lanes.max(), (n_rows, n_b, 1))
    m = rng.uniform(-0.3, 0.3, (n_rows, n_b, 1)) - a * (x - c) ** 2
    jump = rng.random((n_rows, n_b, 1)) < 0.3
    m = np.where(jump & (x > c), m + rng.uniform(-5, 5, (n_rows, n_b, 1)), m)
    w = rng.uniform(0.3, 1.6, (n_rows, n_b, 1))
    wave = np.sin(w * x + rng.uniform(0, 6, (n_rows, n_b, 1))) + rng.uniform(-1.2, 0.3, (n_rows, n_b, 1))
    m = np.where(rng.random((n_rows, n_b, 1)) < 0.5, m, wave)
    odd = rng.random(m.shape)
    m[odd < 0.01] = np.nan
    m[(odd >= 0.01) & (odd < 0.015)] = np.inf
    m[(odd >= 0.015) & (odd < 0.02)] = -np.inf
    if rng.random() < 0.3:
        m[-1] = np.abs(np.nan_to_num(m[-1]))  # met everywhere
    return m


@pytest.mark.parametrize("seed", range(60))
def test_soft_selection_is_the_numpy_selection(seed, numpy_only):
    rng = np.random.default_rng(seed)
    n_b = int(rng.integers(1, 5))
    lanes = np.sort(rng.choice(300, size=int(rng.integers(2, 200)), replace=False))  # gaps: not neighbours
    m = margins(rng, int(rng.integers(1, 7)), n_b, lanes)
    exist = None if seed % 3 == 0 else m[0] + rng.uniform(-0.5, 0.5)
    if seed % 3 == 1 and exist is not None:
        exist = exist[:1]  # broadcast over the branches, as children.next_arcs_all passes it
    need = rng.random(m.shape[1:]) < rng.uniform(0.1, 1.0)
    m_in = m[:, 0] if n_b == 1 and seed % 2 else m  # (rows, lanes) too
    e_in = exist if exist is None or m_in.ndim == 3 else exist.reshape(-1)[: lanes.size]
    with numpy_only:
        want = select(lanes, m_in, SOFT, e_in)
        want_steps = steps(lanes, m_in, e_in)
    assert np.array_equal(kernels.select_soft(lanes, m_in, e_in), want)
    need_in = need[0] if m_in.ndim == 2 else need
    assert np.array_equal(kernels.select_soft(lanes, m_in, e_in, need_in), want & need_in)
    assert np.array_equal(kernels.steps_soft(lanes, m_in, e_in), want_steps)


def test_soft_selection_kernel_can_tell_a_difference(numpy_only):
    """A narrow window (two lanes failing by a little beside a concave peak) is kept, its absence not:
    the comparison above is not between two constant answers."""
    lanes = np.arange(6)
    m = np.array([[[-1.0, -0.2, -0.01, -0.2, -1.0, -2.0]]])
    with numpy_only:
        want = select(lanes, m, SOFT)
    got = kernels.select_soft(lanes, m, None)
    assert np.array_equal(got, want) and got[0, 2]
    m[0, 0, 2] = -0.5
    assert not kernels.select_soft(lanes, m, None)[0].any()


@pytest.mark.parametrize("seed", range(20))
def test_lower_bound_kernel_is_the_numpy_bound(seed, numpy_only):
    rng = np.random.default_rng(seed)
    lanes = np.sort(rng.choice(200, size=int(rng.integers(1, 120)), replace=False))
    d = rng.uniform(0, 300, (3, lanes.size))
    d[rng.random(d.shape) < 0.05] = np.inf
    adj = lanes[1:] == lanes[:-1] + 1
    with numpy_only, np.errstate(invalid="ignore"):
        want1 = lower_bound(lanes, d[0], 0.5)
        want2 = _lower_bound(adj, d, 0.7, 0.1)
    assert np.array_equal(kernels.lower_bound_of(lanes, d[0], 0.5), want1, equal_nan=True)
    assert np.array_equal(kernels.lower_bound_of(lanes, d, 0.7, 0.1), want2, equal_nan=True)


def test_mod_two_pi_is_numpys():
    rng = np.random.default_rng(3)
    two_pi = 2.0 * math.pi
    x = np.concatenate([rng.uniform(-30, 30, 20000), rng.normal(size=200) * 1e-300,
                        [0.0, -0.0, two_pi, -two_pi, 2 * two_pi, -2 * two_pi, np.nextafter(two_pi, 0),
                         np.nextafter(-two_pi, 0), np.nextafter(2 * two_pi, 0), 1e300, -1e-320,
                         np.inf, -np.inf, np.nan]])
    from numba import njit

    kernels.kernel("direct_eval")  # the helpers registered for compiled code
    helper = kernels._mod2pi

    @njit
    def mods(values):
        out = np.empty_like(values)
        for i in range(values.size):
            out[i] = helper(values[i])
        return out

    got = mods(x)
    assert np.array_equal(got, np.array([helper(float(v)) for v in x]), equal_nan=True)  # plain Python
    with np.errstate(invalid="ignore"):
        want = np.mod(x, two_pi)
    assert np.array_equal(got, want, equal_nan=True)
    assert np.array_equal(np.signbit(got), np.signbit(want))


def close(a, b, tol=1e-9) -> bool:
    """Equal where both are finite up to ``tol`` (relative beyond 1), the same inf / NaN elsewhere: the
    geometry kernels use the C library's atan2 / hypot, numpy its own (an ulp apart on some inputs)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    fin = np.isfinite(a) & np.isfinite(b)
    same = (a == b) | (np.isnan(a) & np.isnan(b))
    with np.errstate(invalid="ignore"):
        near = np.abs(a - b) <= tol * np.maximum(1.0, np.abs(b))
    return bool(np.all(np.where(fin, near, same)))


@pytest.mark.parametrize("seed", range(10))
def test_turn_kernel_is_the_numpy_turn(seed):
    rng = np.random.default_rng(seed)
    n, r = 2000, float(rng.uniform(50, 200))
    cx, cy = rng.uniform(-200, 300, n), rng.uniform(-200, 200, n)
    phi0, sweep = rng.uniform(-7, 7, n), rng.uniform(0, 2 * math.pi, n)
    px, py = rng.uniform(0, 150, n), rng.uniform(1, 100, n)
    px[:20], py[:20] = cx[:20], cy[:20]  # the target at the centre
    c = rng.choice([1.0, -1.0], n)
    sign = int(rng.choice([1, -1]))
    reach = turn_reach(cx, cy, px, py, r)
    with np.errstate(invalid="ignore"):
        tn = turn(cx, cy, phi0, sweep, sign, reach, c, px, py, r, -sign)
    want = [reach[0], reach[1], tn.ox, tn.oy, tn.ty, tn.pos, tn.on_track, tn.phi0_new, tn.sweep_new,
            tn.in_tissue]
    got = kernels_geometry.turn_of(cx, cy, phi0, sweep, sign, c, px, py, r, -sign)
    for k, w in enumerate(want):
        assert close(got[k], w), k


def random_chain(rng, n_lanes: int, n_arcs: int, r: float) -> Chain:
    arcs = [BodyArc(rng.uniform(-100, 250, n_lanes), rng.uniform(-150, 150, n_lanes),
                    rng.uniform(-7, 7, n_lanes), rng.uniform(0, 2 * math.pi, n_lanes), 1 if k % 2 else -1)
            for k in range(n_arcs)]
    lane = np.arange(n_lanes)
    return Chain(lane=lane, x=rng.uniform(-100, 300, n_lanes), heading0=np.zeros(n_lanes), arcs=arcs, bevel=1,
                 damage=np.zeros(n_lanes), visited=(0,))


@pytest.mark.parametrize("seed", range(10))
def test_to_go_kernel_is_the_numpy_bound(seed, numpy_only):
    rng = np.random.default_rng(seed)
    r = 150.0
    targets = np.column_stack([rng.uniform(50, 150, 6), rng.uniform(20, 100, 6)])
    chain = random_chain(rng, 300, int(rng.integers(1, 5)), r)
    # a target on an arc's circle (radial distance 0) and one at a centre
    targets[0] = (chain.arcs[0].cx[0] + r, chain.arcs[0].cy[0])
    targets[1] = (chain.arcs[0].cx[1], chain.arcs[0].cy[1])
    todo = [1, 3, 4]
    seen = rng.integers(0, 1 << 6, chain.size)
    seen[:50] = (1 << 6) - 1  # nothing left
    got, got_lanes = to_go(chain, todo, targets, r), _to_go(chain, seen, targets, r)
    with numpy_only:
        want, want_lanes = to_go(chain, todo, targets, r), _to_go(chain, seen, targets, r)
    assert close(got, want) and close(got_lanes, want_lanes)
    assert kernels.ANGLE_EPS == ANGLE_EPS


def test_kernel_constants_are_the_planners():
    assert (kernels.CELL_SLACK, kernels.PEAK_SLACK, kernels.EDGE_FACTOR) == (
        chains_mod.CELL_SLACK, chains_mod.PEAK_SLACK, chains_mod.EDGE_FACTOR)
    from needlerig.planner.domains import BOUND_SLACK_MM

    assert kernels.BOUND_SLACK_MM == BOUND_SLACK_MM


T3 = [(60.0, 40.0), (95.0, 70.0), (130.0, 55.0)]
TWO = (Circle((80.0, 50.0), 5.0), Polygon(((100.0, 40.0), (110.0, 42.0), (106.0, 50.0))))
#: (targets, constraints): empty tissue, obstacles, 4 targets, and the depth, turning depth and angle
#: limits (the plan's turning point and depth held by them)
SCENES = [
    (T3, Constraints()),
    ([(70.0, 30.0), (120.0, 80.0), (90.0, 60.0)], Constraints(obstacles=TWO)),
    ([(55.0, 35.0), (85.0, 75.0), (140.0, 60.0), (110.0, 25.0)], Constraints()),
    (T3, Constraints(max_depth_mm=185.0, min_turn_depth_mm=38.0, angle_range_deg=(20.0, 160.0))),
]


@pytest.mark.parametrize("scene", range(len(SCENES)))
def test_direct_branch_evaluation_kernel_is_the_numpy_one(scene, numpy_only):
    """Every leaf branch of a scene's search, at random ports: damage and every margin row (the
    clearance ones too: in full, only where wanted, as far as their signs)."""
    targets, cons = SCENES[scene]
    obstacles = cons.obstacles
    problem = make_problem(targets, 150.0, entry_range_mm=(-100.0, 300.0), constraints=cons)
    result, _best = solve(problem)
    rng = np.random.default_rng(scene)
    assert result.leaves
    for branch, _lanes, _damage in result.leaves[:40]:
        fun = BranchFunction(branch, problem.targets, problem.radius_mm, problem.limits)
        x = rng.uniform(-100.0, 300.0, 64)
        n_rows = fun._direct(x, False)[1].shape[0] + (len(branch.visited) if obstacles else 0)
        need_row = rng.integers(0, n_rows, x.size)
        got = [fun._direct(x, bool(obstacles)), fun._direct(x, bool(obstacles), need_row),
               fun._direct(x, bool(obstacles), sign_only=True)]
        with numpy_only:
            want = [fun._direct(x, bool(obstacles)), fun._direct(x, bool(obstacles), need_row),
                    fun._direct(x, bool(obstacles), sign_only=True)]
        for (dg, mg), (dw, mw) in zip(got, want):
            assert mg.shape == mw.shape
            assert close(dg, dw) and close(mg, mw)


def plan_numbers(p) -> tuple:
    return (p.tissue_damage_mm, p.entry_mm[0], p.insertion_angle_deg, p.order, p.initial_bevel)


def same_plan(a: tuple, b: tuple) -> bool:
    return all(abs(a[k] - b[k]) <= 1e-9 for k in range(3)) and a[3:] == b[3:]


@pytest.mark.parametrize("scene", range(len(SCENES)))
def test_plans_are_the_same_without_the_kernels(scene, numpy_only):
    targets, cons = SCENES[scene]
    with_kernels = plan_numbers(plan(targets, 150.0, entry_range_mm=(-100.0, 300.0), constraints=cons))
    with numpy_only:
        without = plan_numbers(plan(targets, 150.0, entry_range_mm=(-100.0, 300.0), constraints=cons))
    assert same_plan(with_kernels, without), (with_kernels, without)


def test_no_numba_environment_variable_runs_the_numpy_planner():
    """NEEDLERIG_NO_NUMBA=1: kernels.ENABLED is False in a fresh interpreter, numba is not imported,
    and the plan is the one found here with the kernels."""
    targets, cons = SCENES[1]
    code = ("import json, sys\n"
            "import needlerig.planner.kernels as k\n"
            "from needlerig.planner import Constraints, plan\n"
            "from needlerig.planner.obstacles import Circle, Polygon\n"
            f"p = plan({targets!r}, 150.0, entry_range_mm=(-100.0, 300.0),\n"
            "    constraints=Constraints(obstacles=(Circle((80.0, 50.0), 5.0),\n"
            "        Polygon(((100.0, 40.0), (110.0, 42.0), (106.0, 50.0))))))\n"
            "print(json.dumps([k.ENABLED, 'numba' in sys.modules, p.tissue_damage_mm, p.entry_mm[0], "
            "p.insertion_angle_deg, list(p.order), p.initial_bevel]))\n")
    env = dict(os.environ, NEEDLERIG_NO_NUMBA="1", PYTHONPATH=str(ROOT))
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300, check=False)
    assert run.returncode == 0, run.stderr
    enabled, imported, *numbers = json.loads(run.stdout.strip().splitlines()[-1])
    assert not enabled and not imported
    here = plan_numbers(plan(targets, 150.0, entry_range_mm=(-100.0, 300.0), constraints=cons))
    assert same_plan((*numbers[:3], tuple(numbers[3]), numbers[4]), here)


@pytest.mark.parametrize("mode", [SOFT, "strict"])
def test_first_arcs_with_the_kernel_are_the_numpy_ones(mode, numpy_only):
    from needlerig.planner.chains import Limits, first_arcs

    rng = np.random.default_rng(5)
    x = np.sort(rng.uniform(-100.0, 300.0, 500))
    lane = np.arange(x.size)
    limits = Limits(angle_min_rad=0.3, angle_max_rad=2.8, max_depth_mm=200.0)
    for target in ((60.0, 40.0), (130.0, 5.0), (20.0, 99.0)):
        got = first_arcs(x, lane, target, 0, 150.0, limits, check_track=False, mode=mode)
        with numpy_only:
            want = first_arcs(x, lane, target, 0, 150.0, limits, check_track=False, mode=mode)
        assert [(c.bevel, c.choices) for c in got] == [(c.bevel, c.choices) for c in want]
        for g, w in zip(got, want):
            assert np.array_equal(g.lane, w.lane)
            assert close(g.damage, w.damage) and close(g.heading0, w.heading0)
            assert all(close(a, b) for a, b in zip(g.margins, w.margins))
            for ga, wa in zip(g.arcs, w.arcs):
                assert close(ga.cx, wa.cx) and close(ga.cy, wa.cy) and close(ga.phi0, wa.phi0)
                assert close(ga.sweep, wa.sweep)


@pytest.mark.parametrize("seed", range(12))
def test_clearance_kernel_is_the_numpy_clearance(seed, numpy_only):
    """``obstacles.arc_clearance`` by the kernel (``kernels_clearance``): the distances and the nearest
    obstacle of the numpy code, exact where measured and the same bounds beyond ``within``."""
    from needlerig.planner.obstacles import arc_clearance

    rng = np.random.default_rng(seed)
    obstacles: list = []
    while len(obstacles) < int(rng.integers(1, 9)):
        c = rng.uniform((30.0, 10.0), (170.0, 110.0))
        if len(obstacles) % 2 == 0:
            obstacles.append(Circle((float(c[0]), float(c[1])), float(rng.uniform(2, 6))))
            continue
        k = int(rng.integers(4, 7))
        ang, rad = np.sort(rng.uniform(0, 2 * np.pi, k)), rng.uniform(3, 8, k)
        try:  # some not convex; a self-crossing one is refused
            obstacles.append(Polygon(tuple((float(c[0] + a * math.cos(b)), float(c[1] + a * math.sin(b)))
                                           for a, b in zip(rad, ang))))
        except PlanError:
            continue
    n = 2000
    cx, cy = rng.uniform(-100, 300, n), rng.uniform(-150, 150, n)
    r = 150.0 if seed % 2 else rng.uniform(100, 200, n)  # one radius, or one per arc (the band)
    phi0 = rng.uniform(-7, 7, n)
    sweep = rng.uniform(0, 2 * math.pi, n) * (rng.random(n) < 0.8) * rng.random(n)  # some 0
    sign = rng.choice([1.0, -1.0], n)
    for within in (math.inf, 1.0, 3.0):
        d_got, k_got = arc_clearance(tuple(obstacles), cx, cy, r, phi0, sweep, sign, within)
        with numpy_only:
            d_want, k_want = arc_clearance(tuple(obstacles), cx, cy, r, phi0, sweep, sign, within)
        assert close(d_got, d_want) and np.array_equal(k_got, k_want)
        assert np.any(d_want < within) and np.any(d_want == 0.0)  # near arcs and arcs through one


def test_numba_that_does_not_import_leaves_the_numpy_planner():
    """numba present but refusing to import (it raises ImportError for a numpy it does not support):
    ``ENABLED`` is False at the first plan and the plan is found by the numpy code."""
    code = ("import importlib.abc, json, sys\n"
            "class Refuse(importlib.abc.MetaPathFinder):\n"
            "    def find_spec(self, name, path, target=None):\n"
            "        if name.split('.')[0] == 'numba':\n"
            "            raise ImportError('numba refuses this numpy')\n"
            "sys.meta_path.insert(0, Refuse())\n"
            "import needlerig.planner.kernels as k\n"
            "from needlerig.planner import plan\n"
            "p = plan([(60.0, 40.0), (95.0, 70.0), (130.0, 55.0)], 150.0, entry_range_mm=(-100.0, 300.0))\n"
            "print(json.dumps([k.ENABLED, p.tissue_damage_mm]))\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("NEEDLERIG_NO_NUMBA", None)
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300, check=False)
    assert run.returncode == 0, run.stderr
    enabled, damage = json.loads(run.stdout.strip().splitlines()[-1])
    assert enabled is False
    assert abs(damage - plan(T3, 150.0, entry_range_mm=(-100.0, 300.0)).tissue_damage_mm) <= 1e-9


@pytest.mark.parametrize("seed", range(8))
def test_extension_kernel_gives_the_numpy_children(seed, numpy_only):
    """``next_arcs_all`` SOFT with the margins folded (what the search runs: ``kernels.extend_pack``, the
    children gathered in one block) against its numpy code: the same children, lanes, damage, folded
    margin and body, with a bound, with none, and on stacked nodes (``allowed``)."""
    from needlerig.planner.chains import Limits, first_arcs
    from needlerig.planner.children import next_arcs_all

    rng = np.random.default_rng(seed)
    targets = np.column_stack([rng.uniform(40, 160, 4), rng.uniform(15, 100, 4)])
    limits = Limits(max_depth_mm=float(rng.choice([np.inf, 260.0])),
                    min_turn_y_mm=float(rng.choice([-np.inf, 6.0])))
    grid = np.linspace(-100.0, 300.0, 401)
    compared = 0
    frontier = first_arcs(grid, np.arange(grid.size), tuple(targets[0]), 0, 150.0, limits, check_track=False,
                          mode=SOFT)
    for _depth in range(2):
        nxt = []
        for c in frontier:
            todo = [t for t in range(4) if t not in c.visited]
            best = float(rng.choice([np.inf, float(np.nanmin(c.damage)) + rng.uniform(100, 400)]))
            allowed = rng.random((len(todo), c.lane.size)) < 0.8 if rng.random() < 0.3 else None
            got = next_arcs_all(c, todo, targets, 150.0, limits, SOFT, best, 5.0, 0.4, fold_margins=True,
                                allowed=allowed)
            with numpy_only:
                want = next_arcs_all(c, todo, targets, 150.0, limits, SOFT, best, 5.0, 0.4, fold_margins=True,
                                     allowed=allowed)
            assert [(g.visited, g.choices) for g in got] == [(w.visited, w.choices) for w in want]
            for g, w in zip(got, want):
                assert np.array_equal(g.lane, w.lane) and close(g.x, w.x) and close(g.heading0, w.heading0)
                assert close(g.damage, w.damage) and len(g.margins) == len(w.margins) == 1
                assert close(g.margins[0], w.margins[0])
                assert [a.sign for a in g.arcs] == [a.sign for a in w.arcs] and g.fixed == w.fixed
                for ga, wa in zip(g.arcs, w.arcs):
                    assert close(ga.cx, wa.cx) and close(ga.cy, wa.cy) and close(ga.phi0, wa.phi0)
                    assert close(ga.sweep, wa.sweep)
                compared += 1
            nxt.extend(got)
        frontier = nxt[:6]
    assert compared >= 4


@pytest.mark.parametrize("seed", range(40))
def test_peak_candidates_kernel_is_the_numpy_one(seed):
    from needlerig.planner.chains import peaks

    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 40))
    m = margins(rng, 4, 1, np.arange(n))[:, 0, :]
    adj = rng.random(n - 1) < 0.9
    near = peaks(m, adj)
    want = (np.zeros((4, n - 2), bool) if near is None
            else near & (m[:, 1:-1] >= m[:, :-2]) & (m[:, 1:-1] >= m[:, 2:]))
    got = kernels.kernel("peak_candidates")(np.ascontiguousarray(m), np.ascontiguousarray(adj))
    assert np.array_equal(got, want)


def test_peak_candidates_kernel_finds_a_peak_between_grid_points():
    """A margin negative on the grid whose parabola peaks above 0 between two grid points is a
    candidate; lowered well below 0 it is not (the test above can tell the two apart)."""
    x = np.arange(9.0)
    m = 0.02 - 0.3 * (x - 4.4) ** 2  # -0.028 at 4, -0.088 at 5, +0.02 at 4.4
    adj = np.ones(8, bool)
    got = kernels.kernel("peak_candidates")(m[None, :].copy(), adj)
    assert got[0, 3] and got.sum() == 1  # the grid maximum, middle point 4 (index 3)
    assert not kernels.kernel("peak_candidates")((m - 1.0)[None, :].copy(), adj).any()


@pytest.mark.parametrize("scene", [0, 2, 3])
def test_refinement_kernels_give_the_numpy_refinement(scene, monkeypatch):
    """``domains.refine`` by ``kernels.refine_core`` (and its zoom by ``branch_zoom``) against the
    numpy refinement with the same evaluations: every leaf's optimum the same to the bit (the scenes
    without obstacles: with them the refinement is numpy's either way)."""
    from needlerig.planner import domains
    from needlerig.planner.domains import refine

    targets, cons = SCENES[scene]
    problem = make_problem(targets, 150.0, entry_range_mm=(-100.0, 300.0), constraints=cons)
    result, _best = solve(problem)
    grid = problem.grid()
    found = 0
    for branch, lanes, damage in result.leaves[:25]:
        fun = BranchFunction(branch, problem.targets, problem.radius_mm, problem.limits)
        for threshold in (math.inf, float(np.nanmin(damage)) + 1.0):
            got = refine(fun, grid, lanes, threshold_mm=threshold, margin_mm=20.0)
            monkeypatch.setattr(domains, "REFINE_KERNELS", False)
            want = refine(fun, grid, lanes, threshold_mm=threshold, margin_mm=20.0)
            monkeypatch.setattr(domains, "REFINE_KERNELS", True)
            assert (got is None) == (want is None)
            if got is not None:
                assert (got.x_mm, got.damage_mm, got.x_bracket_mm) == (want.x_mm, want.damage_mm,
                                                                       want.x_bracket_mm)
                found += 1
    assert found >= 2


def test_first_arcs_in_one_kernel_call_are_the_numpy_ones(numpy_only):
    """The search's roots (``children.first_arcs_soft``: ``kernels_geometry.first_soft``) against
    ``chains.first_arcs`` SOFT in numpy."""
    from needlerig.planner.chains import Limits, first_arcs
    from needlerig.planner.children import first_arcs_soft

    rng = np.random.default_rng(6)
    x = np.linspace(-100.0, 300.0, 401)
    lane = np.arange(x.size) * 2
    limits = Limits(angle_min_rad=0.3, angle_max_rad=2.8, max_depth_mm=200.0)
    for target in ((60.0, 40.0), (130.0, 5.0), tuple(rng.uniform([20, 10], [180, 110]))):
        got = first_arcs_soft(x, lane, target, 2, 150.0, limits)
        with numpy_only:
            want = first_arcs(x, lane, target, 2, 150.0, limits, check_track=False, mode=SOFT)
        assert got and [(c.bevel, c.choices, c.visited) for c in got] == [(c.bevel, c.choices, c.visited)
                                                                          for c in want]
        for g, w in zip(got, want):
            assert np.array_equal(g.lane, w.lane) and np.array_equal(g.x, w.x)
            assert close(g.damage, w.damage) and close(g.heading0, w.heading0)
            assert len(g.margins) == len(w.margins) and all(close(a, b) for a, b in zip(g.margins, w.margins))
            (ga,), (wa,) = g.arcs, w.arcs
            assert ga.sign == wa.sign and close(ga.cx, wa.cx) and close(ga.cy, wa.cy)
            assert close(ga.phi0, wa.phi0) and close(ga.sweep, wa.sweep)


def test_warm_loads_every_kernel_the_planner_runs():
    """``planner.warm`` (``python -m needlerig.planner``, ``make``, the daemon): after it, the kernels of
    the four paths it plans (empty tissue, obstacles, a radius band, the search by depth) are compiled."""
    from needlerig.planner.warm import warm

    assert warm() > 0.0
    for name in ("dfs_soft", "extend_pack", "prune_keep", "first_soft", "refine_core", "branch_zoom",
                 "direct_eval", "turn_flat", "to_go_rows", "soft_select", "clearance_rows"):
        assert kernels.kernel(name).signatures, name


def test_lengths_are_the_numpy_sides_at_any_scale():
    """``kernels._hyp`` (compiled) and ``kernels.hyp`` (numpy, beside kernel geometry) agree to the bit
    from subnormal to huge parts, inf and NaN included (sqrt(x^2 + y^2) only where the squares are
    safe), and a target 1e-232 mm from the port is planned (its length is not 0: hypothesis found a
    port the search kept that the check rejected when it was)."""
    import numba

    from needlerig.planner.kernels import _hyp, hyp

    kernels.kernel("lower_bound_rows")  # the helpers registered for compiled code
    length = numba.njit(lambda a, b: _hyp(a, b))
    rng = np.random.default_rng(0)
    vals = np.concatenate([rng.normal(size=300) * 10.0 ** rng.uniform(-320, 308, 300),
                           [0.0, -0.0, np.inf, -np.inf, np.nan, 1e-200, 1e200, 5e-324, 3.0, 4.0]])
    a, b = np.meshgrid(vals, vals[::7])
    want = hyp(a.ravel(), b.ravel())
    got = np.array([length(x, y) for x, y in zip(a.ravel(), b.ravel())])
    assert np.array_equal(got, want, equal_nan=True)
    assert hyp(np.array([3.0]), np.array([4.0]))[0] == 5.0
    p = plan([(0.0, 2.36561242492846e-232)], 1.0, entry_range_mm=(0.0, 0.0))
    assert p.entry_mm[0] == 0.0
