"""The depth-first search as one kernel (``planner.kernels_search.dfs_soft``) is the Python search node
for node: the same leaves (branches, lanes, damages), incumbent, node count and deepest prefix, on
seeded random scenes of 1-5 targets with and without a fixed order, one bevel, depth limits,
obstacles (circles and polygons, some in the way), an incumbent and spread lanes; and it runs only
where the Python search would not check a radius band or count reasons."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import needlerig.planner.kernels as kernels
import needlerig.planner.kernels_search as kernels_search
from needlerig.errors import PlanError
from needlerig.planner import Constraints, plan, search
from needlerig.planner.chains import SOFT
from needlerig.planner.search import branch_and_bound, compiled_search, make_problem

pytest.importorskip("numba")
pytestmark = pytest.mark.skipif(not kernels.ENABLED, reason="kernels switched off (NEEDLERIG_NO_NUMBA=1)")


def random_obstacles(rng, t: np.ndarray, m: int) -> list[dict]:
    """``m`` circles and polygons (some not convex) between the targets, clear of them by 2 mm."""
    out: list[dict] = []
    while len(out) < m:
        c = np.array([rng.uniform(40, 160), rng.uniform(10, 110)])
        if len(out) % 2 == 0:
            rad = float(rng.uniform(2, 6))
            if np.min(np.hypot(*(t - c).T)) > rad + 2.0:
                out.append({"circle": [float(c[0]), float(c[1]), rad]})
            continue
        k = int(rng.integers(4, 7))
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        if np.max(np.diff(np.r_[ang, ang[0] + 2 * np.pi])) > 0.9 * np.pi:
            continue  # the centre would not see every edge: the polygon could cross itself
        rad_v = rng.uniform(3, 8, k)
        verts = c + np.column_stack([rad_v * np.cos(ang), rad_v * np.sin(ang)])
        if np.min(np.hypot(*(t - c).T)) > rad_v.max() + 2.0:
            out.append({"polygon": verts.tolist()})
    return out


def random_scene(rng, obstacles: bool = False):
    n = int(rng.integers(1, 6))
    while True:
        t = np.column_stack([rng.uniform(50, 150, n), rng.uniform(20, 100, n)])
        d = np.hypot(*(t[:, None, :] - t[None, :, :]).transpose(2, 0, 1))
        if n == 1 or d[np.triu_indices(n, 1)].min() > 5.0:
            break
    kw = {}
    if rng.random() < 0.3:
        kw["order"] = [int(i) + 1 for i in rng.permutation(n)]
    if rng.random() < 0.2:
        kw["bevel"] = ["left", "right"][int(rng.integers(2))]
    obs = random_obstacles(rng, t, int(rng.integers(1, 8))) if obstacles else []
    cons = Constraints(max_depth_mm=float(rng.uniform(120, 400)) if rng.random() < 0.5 else None,
                       min_turn_depth_mm=float(rng.uniform(0, 25)) if rng.random() < 0.5 else None,
                       obstacles=obs, clearance_mm=float(rng.uniform(0.5, 2.0)))
    return make_problem(t, float(rng.uniform(60, 200)), entry_range_mm=(-100, 300), constraints=cons, **kw)


def searched(problem, compiled: bool, monkeypatch, incumbent=math.inf, spread=1, every=1):
    monkeypatch.setattr(search, "COMPILED_SEARCH", compiled)
    grid = problem.grid()[::every]
    return branch_and_bound(problem.targets, problem.radius_mm, problem.limits, grid, problem.orders,
                            problem.bevels, 20.0 * (grid[1] - grid[0]), mode=SOFT, incumbent_mm=incumbent,
                            spread=spread)


def assert_same(a, b):
    assert a.incumbent_mm == b.incumbent_mm or (math.isinf(a.incumbent_mm) and math.isinf(b.incumbent_mm))
    assert a.evaluated_nodes == b.evaluated_nodes
    assert a.deepest == b.deepest
    assert len(a.leaves) == len(b.leaves)
    for (ba, la, da), (bb, lb, db) in zip(a.leaves, b.leaves):
        assert ba == bb
        assert np.array_equal(la, lb)
        assert np.array_equal(da, db, equal_nan=True)


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("obstacles", [False, True])
def test_compiled_search_is_the_python_search(seed, obstacles, monkeypatch):
    rng = np.random.default_rng([seed, 41, obstacles])
    for _ in range(3):
        problem = random_scene(rng, obstacles)
        assert compiled_search(problem.limits, problem.orders, SOFT, False, len(problem.targets))
        python = searched(problem, False, monkeypatch)
        compiled = searched(problem, True, monkeypatch)
        assert python.evaluated_nodes > 0
        assert_same(python, compiled)


@pytest.mark.parametrize("seed", range(4))
def test_compiled_search_with_an_incumbent_and_spread_lanes(seed, monkeypatch):
    """As the coarse incumbent search calls it (every 8th port, spread 2) and with a known incumbent."""
    rng = np.random.default_rng([seed, 43])
    problem = random_scene(rng, obstacles=seed % 2 == 1)
    full = searched(problem, False, monkeypatch)
    for kw in ({"spread": 2, "every": 8}, {"incumbent": full.incumbent_mm + 0.5}):
        assert_same(searched(problem, False, monkeypatch, **kw), searched(problem, True, monkeypatch, **kw))


def test_compiled_search_can_tell_a_difference(monkeypatch):
    """The comparison sees a changed search: one bevel fewer, or an incumbent just below the optimum's
    grid damage."""
    problem = make_problem([(80, 60), (110, 40), (95, 85)], 150.0, entry_range_mm=(-100, 300))
    a = searched(problem, True, monkeypatch)
    left = make_problem([(80, 60), (110, 40), (95, 85)], 150.0, entry_range_mm=(-100, 300), bevel="left")
    for b in (searched(left, True, monkeypatch), searched(problem, True, monkeypatch, a.incumbent_mm - 1.0)):
        with pytest.raises(AssertionError):
            assert_same(a, b)


def test_a_band_reasons_and_many_targets_take_the_python_search():
    free = make_problem([(80, 60), (110, 40)], 150.0)
    assert compiled_search(free.limits, free.orders, SOFT, False, 2)
    assert not compiled_search(free.limits, free.orders, SOFT, True, 2)  # the reasons are wanted
    assert not compiled_search(free.limits, free.orders, "strict", False, 2)
    assert not compiled_search(free.limits, free.orders, SOFT, False, search.BY_LEVEL_TARGETS)
    walled = make_problem([(80, 60), (110, 40)], 150.0,
                          constraints=Constraints(obstacles=[{"circle": [95, 50, 3]}]))
    assert compiled_search(walled.limits, walled.orders, SOFT, False, 2)
    for obs in ([], [{"circle": [95, 50, 3]}]):
        band = make_problem([(80, 60), (110, 40)], 150.0,
                            constraints=Constraints(radius_tolerance=0.05, obstacles=obs))
        assert not compiled_search(band.limits, band.orders, SOFT, False, 2)


def test_plans_are_the_same_with_the_compiled_search(monkeypatch):
    rng = np.random.default_rng(47)
    for k in range(6):
        targets = [tuple(t) for t in random_scene(rng).targets]
        cons = Constraints(obstacles=random_obstacles(rng, np.array(targets), 5) if k % 2 else [])
        plans = []
        for compiled in (False, True):
            monkeypatch.setattr(search, "COMPILED_SEARCH", compiled)
            try:
                plans.append(plan(targets, 150.0, entry_range_mm=(-100, 300), constraints=cons).to_dict())
            except PlanError as exc:
                plans.append(str(exc))
        assert plans[0] == plans[1]


keys = st.lists(st.one_of(st.sampled_from([0.0, 1.0, -1.0, 2.5, math.nan, math.inf]),
                          st.floats(-5, 5, allow_nan=False)), max_size=63)


@settings(max_examples=300, deadline=None)
@given(keys)
def test_children_are_ordered_as_python_sorts_them(values):
    """``_py_order`` is list.sort's order by key, ties and NaN keys included (numba compares floats as
    Python does)."""
    want = sorted(range(len(values)), key=values.__getitem__)
    assert kernels_search._py_order(np.array(values, dtype=float)).tolist() == want


def test_every_kernel_module_is_in_the_cache_digest():
    import needlerig.planner.kernels_clearance  # noqa: F401
    import needlerig.planner.kernels_refine  # noqa: F401

    names = {p.rsplit("/", 1)[-1] for p in kernels.kernel_sources()}
    assert names == {"kernels.py", "kernels_geometry.py", "kernels_refine.py", "kernels_clearance.py",
                     "kernels_search.py"}


def test_a_changed_kernel_source_empties_the_disk_cache(tmp_path):
    """numba tracks only a cached function's own file; ``flush_stale`` empties the caches when the
    digest of every kernel module differs from the one recorded beside them (here a tiny kernel, in
    fresh processes: hit, hit, miss after the digest changed, hit)."""
    import subprocess
    import sys
    from pathlib import Path

    (tmp_path / "tinyk.py").write_text("from numba import njit\n\n\n@njit(cache=True)\n"
                                       "def f(x):\n    return x + 1\n")
    script = ("import sys\nsys.path.insert(0, sys.argv[2])\nimport tinyk\n"
              "from needlerig.planner.kernels import flush_stale\nflush_stale([tinyk.f], sys.argv[1])\n"
              "assert tinyk.f(1) == 2\n"
              "print(sum(tinyk.f.stats.cache_hits.values()), sum(tinyk.f.stats.cache_misses.values()))\n")
    root = Path(__file__).resolve().parents[2]

    def run(digest):
        out = subprocess.run([sys.executable, "-c", script, digest, str(tmp_path)], cwd=root, check=True,
                             capture_output=True, text=True, timeout=120).stdout.split()
        return tuple(int(v) for v in out)

    assert run("a") == (0, 1)  # nothing cached yet
    assert run("a") == (1, 0)
    assert run("b") == (0, 1)  # the digest changed: compiled again
    assert run("b") == (1, 0)
