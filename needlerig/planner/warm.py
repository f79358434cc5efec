"""Loading the planner's compiled kernels ahead of the first plan (``python -m needlerig.planner``,
``make``, the daemon at start-up)."""
from __future__ import annotations

import time

from needlerig.planner import Constraints, kernels, plan
from needlerig.planner.obstacles import Circle, Polygon


def warm() -> float:
    """Compile (the first time after an install or an edit, 45-60 s) or load (~1 s) the kernels every
    path of the planner runs, by planning a few small scenes: empty tissue, obstacles, a radius band and
    six targets (the search by depth). Returns the seconds it took; 0 without the kernels."""
    if not kernels.ENABLED:
        return 0.0
    t0 = time.perf_counter()
    three = [(60.0, 40.0), (95.0, 70.0), (130.0, 55.0)]
    plan(three, 150.0, entry_range_mm=(-100.0, 300.0))
    walls = (Circle((80.0, 50.0), 4.0), Polygon(((100.0, 40.0), (110.0, 42.0), (106.0, 50.0))))
    plan(three, 150.0, entry_range_mm=(-100.0, 300.0),
         constraints=Constraints(obstacles=walls, clearance_mm=1.0))
    plan(three[:2], 150.0, entry_range_mm=(-100.0, 300.0),
         constraints=Constraints(obstacles=walls[:1], clearance_mm=1.0, radius_tolerance=0.03))
    plan(three + [(80.0, 95.0), (110.0, 30.0), (70.0, 75.0)], 150.0, entry_range_mm=(-100.0, 300.0))
    return time.perf_counter() - t0
