"""Trapezoidal velocity ramps, computed analytically from time (no fixed ticks).

A :class:`Ramp` is a piecewise constant-acceleration motion that starts at time ``t0`` at
position ``p0`` (usteps) with velocity ``v0`` (usteps/s); it can be evaluated at any time,
so simulated time may jump. Positioning ramps end at rest exactly on their target.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

INF = math.inf


@dataclass(frozen=True)
class Phase:
    """Constant acceleration ``a_usteps_s2`` from ``t_start`` to ``t_end`` (seconds)."""

    t_start: float
    t_end: float
    p_start: float
    v_start: float
    a_usteps_s2: float

    def at(self, t: float) -> tuple[float, float]:
        dt = t - self.t_start
        return (self.p_start + self.v_start * dt + 0.5 * self.a_usteps_s2 * dt * dt,
                self.v_start + self.a_usteps_s2 * dt)


class Ramp:
    """A motion profile: phases built from (duration_s, acceleration) pairs.

    After the last phase the axis rests at ``p_final`` (exact target of a positioning
    ramp) or keeps the last phase's state if that phase is endless.
    """

    def __init__(self, t0: float, p0: float, v0: float, spec: list[tuple[float, float]],
                 p_final: float | None = None) -> None:
        self.t0, self.p0, self.v0 = t0, p0, v0
        phases: list[Phase] = []
        t, p, v = t0, p0, v0
        for duration, a in spec:
            if duration <= 0:
                continue
            end = t + duration
            phases.append(Phase(t, end, p, v, a))
            if math.isinf(duration):
                break
            p, v, t = p + v * duration + 0.5 * a * duration * duration, v + a * duration, end
        self.phases = tuple(phases)
        self._ends = [ph.t_end for ph in self.phases]
        self.end_time = self._ends[-1] if self.phases else t0
        if p_final is None:
            p_final = p
        self.p_final = p_final
        #: velocity after a finite ramp (0 for positioning ramps)
        self.v_final = 0.0 if abs(v) < 1e-6 else v
        self.finite = not math.isinf(self.end_time)

    @classmethod
    def rest(cls, t0: float, p0: float) -> "Ramp":
        return cls(t0, p0, 0.0, [], p_final=p0)

    def at(self, t: float) -> tuple[float, float]:
        """(position usteps, velocity usteps/s) at time ``t``."""
        if t <= self.t0:
            return self.p0, self.v0
        i = bisect.bisect_right(self._ends, t)
        if i >= len(self.phases):
            return self.p_final, self.v_final
        return self.phases[i].at(t)

    def done(self, t: float) -> bool:
        """True once a finite ramp has ended."""
        return self.finite and t >= self.end_time

    def breakpoints(self, t0: float, t1: float) -> list[float]:
        """Phase boundaries strictly inside (t0, t1)."""
        out = []
        for ph in self.phases:
            for tb in (ph.t_start, ph.t_end):
                if t0 < tb < t1:
                    out.append(tb)
        return out


def position_spec(p0: float, v0: float, target: float, vmax: float, amax: float) -> list[tuple[float, float]]:
    """Phases that bring an axis at (p0, v0) to rest on ``target`` with speed <= vmax.

    If the axis cannot stop before the target (or moves away from it) it first brakes to
    rest, then runs a rest-to-rest trapezoid (a triangle when the distance is short).
    ``vmax`` <= 0: the axis brakes and never starts (it cannot reach a different target).
    """
    spec: list[tuple[float, float]] = []
    d = target - p0
    if v0 != 0.0:
        stop = v0 * abs(v0) / (2.0 * amax)
        if (v0 > 0 and d < stop) or (v0 < 0 and d > stop):
            spec.append((abs(v0) / amax, -math.copysign(amax, v0)))
            p0, v0 = p0 + stop, 0.0
            d = target - p0
    if d == 0.0 and v0 == 0.0:
        return spec
    s = 1.0 if (d > 0 or (d == 0 and v0 > 0)) else -1.0
    dist, u0 = abs(d), s * v0
    if vmax <= 0:
        if u0 > 0:
            spec.append((u0 / amax, -s * amax))
        spec.append((INF, 0.0))
        return spec
    if u0 > vmax:
        spec.append(((u0 - vmax) / amax, -s * amax))
        cruise = max(0.0, dist - u0 * u0 / (2.0 * amax))
        spec.append((cruise / vmax, 0.0))
        spec.append((vmax / amax, -s * amax))
        return spec
    vp = min(vmax, math.sqrt(amax * dist + 0.5 * u0 * u0))
    accel_dist = (vp * vp - u0 * u0) / (2.0 * amax)
    brake_dist = vp * vp / (2.0 * amax)
    cruise = max(0.0, dist - accel_dist - brake_dist)
    spec.append(((vp - u0) / amax, s * amax))
    if vp > 0:
        spec.append((cruise / vp, 0.0))
        spec.append((vp / amax, -s * amax))
    return spec


def velocity_spec(v0: float, v_target: float, amax: float) -> list[tuple[float, float]]:
    """Phases that change the velocity from v0 to v_target at ``amax``, then hold it
    (a ramp to 0 is finite: the axis then rests)."""
    dv = v_target - v0
    spec = []
    if dv != 0.0:
        spec.append((abs(dv) / amax, math.copysign(amax, dv)))
    if v_target != 0.0:
        spec.append((INF, 0.0))
    return spec
