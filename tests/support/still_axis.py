"""An axis standing still at ``usteps``: what the emulated needle reads from a motor, for tests
and benchmarks that move the needle by setting the shaft position directly."""
from __future__ import annotations


class StillAxis:
    """``physical_usteps`` is ``usteps`` (set it to move); no speed, no ramp breakpoints."""

    def __init__(self, usteps: float = 0.0) -> None:
        self.usteps = float(usteps)

    def physical_usteps(self, t: float | None = None) -> float:
        return self.usteps

    def physical_speed(self, t: float | None = None) -> float:
        return 0.0

    def breakpoints(self, t0: float, t1: float) -> list[float]:
        return []
