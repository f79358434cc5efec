"""``python -m needlerig.planner``: compile (the first time after an install or an edit) or load the
planner's kernels now, so that the first plan of a rig does not wait for them (``make`` runs it)."""
from needlerig.planner.warm import warm

seconds = warm()
print(f"planner kernels ready in {seconds:.1f} s" if seconds else "planner kernels off: numpy plans")
