"""The damage bound the search prunes with (``domains.lower_bound``) holds on the grid the planner
uses: within a grid step of a lane, no branch's damage falls below the bound at that lane (sampled
every 5 um on the leaves of random scenes), and its slack covers the curvature it claims."""
import math

import numpy as np
import pytest

from needlerig.planner import search
from needlerig.planner.domains import BOUND_SLACK_MM, BranchFunction, lower_bound
from needlerig.planner.search import make_problem


def test_slack_covers_the_claimed_curvature_over_the_grid_step():
    # a damage curving by k per mm^2 dips k h^2 / 8 below the lower of two equal neighbours
    assert 8.0 * BOUND_SLACK_MM / search.GRID_STEP_MM ** 2 >= 3.2


@pytest.mark.parametrize("seed", range(6))
def test_no_damage_within_a_grid_step_below_the_bound(seed):
    rng = np.random.default_rng(100 + seed)
    n = 1 + seed % 3
    targets = np.column_stack([rng.uniform(50, 150, n), rng.uniform(20, 100, n)])
    problem = make_problem(targets, 150.0, entry_range_mm=(-100.0, 300.0))
    grid = problem.grid()
    h = grid[1] - grid[0]
    result = search.branch_and_bound(problem.targets, problem.radius_mm, problem.limits, grid, None,
                                     problem.bevels, math.inf, mode=search.SOFT)
    checked = 0
    for branch, _lanes, _damage in result.leaves[:8]:
        fun = BranchFunction(branch, problem.targets, problem.radius_mm, problem.limits)
        # the bound on every lane of the grid (the search's lanes are a subset)
        span = np.arange(grid.size)
        d_grid = fun(grid[span], check_track=False)
        bound = lower_bound(span, d_grid, 20.0 * h)
        u = np.linspace(-1.0, 1.0, 401)
        x = grid[span][:, None] + h * u[None, :]
        d = fun(x.ravel(), check_track=False).reshape(x.shape)
        # where the lane and its neighbours are feasible (at a domain's edge the bound is the margin's)
        ok = np.isfinite(d_grid)
        inner = ok.copy()
        inner[1:] &= ok[:-1]
        inner[:-1] &= ok[1:]
        lows = np.min(np.where(np.isfinite(d), d, np.inf), axis=1)
        assert np.all(lows[inner] >= bound[inner] - 1e-9), np.max(bound[inner] - lows[inner])
        checked += int(inner.sum())
    assert checked >= 50
