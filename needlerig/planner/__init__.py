"""Pure insertion planner (numpy only, no I/O).

``plan(targets_mm, radius_mm, ...)`` returns the minimum-damage :class:`Plan` that reaches
every target from one port on the tissue surface (see ``search.plan``).
"""
from needlerig.planner.plan import Arc, Constraints, Plan, Step
from needlerig.planner.search import plan

__all__ = ["Arc", "Constraints", "Plan", "Step", "plan"]
