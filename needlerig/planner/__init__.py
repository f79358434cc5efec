"""Pure insertion planner (numpy only, no I/O)."""
from needlerig.planner.plan import Arc, Plan, Step
__all__ = ["Arc", "Plan", "Step"]
