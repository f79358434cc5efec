"""A known miss, found by the independent grid search in benchmarks/planner.py (seed 7): a branch
valid only on a window of ports narrower than the planner's grid (0.2 mm) is never refined. Here P3
and P2 lie almost on the arc to P1, and the branch P1-P2-P3 exists only for port x in about
[93.092, 93.121] mm, with less damage than the planner's optimum. Strict xfail: it fails loudly
once the planner finds such windows."""
import pytest

from needlerig.planner import plan
from tests.support.grid_search import grid_search_obstacles

TARGETS = [(131.2642785322168, 97.48469184621489), (96.955622253684, 45.591252985898336),
           (95.31503214917076, 23.337764691629577)]


@pytest.mark.xfail(strict=True, reason="branch domains narrower than the 0.2 mm port grid are missed")
def test_planner_finds_a_branch_valid_on_a_narrow_window_only():
    p = plan(TARGETS, 150.0, entry_range_mm=(-100.0, 300.0))
    best, x, order, _bevel = grid_search_obstacles(TARGETS, 150.0, 93.0, 93.2, 0.05)
    assert order == (0, 1, 2) and best < 132.7  # the window the grid search hits at x = 93.1
    assert p.tissue_damage_mm <= best + 1e-9  # today: 132.90 > 132.64
