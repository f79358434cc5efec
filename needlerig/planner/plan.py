"""Plan and Step value types and their JSON round trip.

Frames and units (DESIGN.md): tissue frame in mm, x along the surface, y into the tissue;
angles in degrees counter-clockwise from +x. Bevel "left" curves counter-clockwise,
"right" clockwise. Targets are numbered from 1 in the order the user gave them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from needlerig.errors import PlanError

# the bevel helpers live with the geometry (re-exported here, where callers have long found them)
from needlerig.planner.geometry import BEVELS as BEVELS
from needlerig.planner.geometry import Bevel, bevel_sign, center_of, run_steps
from needlerig.planner.geometry import flip as flip


@dataclass(frozen=True)
class Step:
    """One plan step: ``insert`` (reaches ``target``, or None for a correction that reaches
    no target), ``retract`` or ``rotate`` (180 deg)."""

    op: Literal["insert", "retract", "rotate"]
    length_mm: float | None = None
    target: int | None = None
    angle_deg: float | None = None

    def to_dict(self) -> dict[str, Any]:
        if self.op == "insert":
            return {"op": "insert", "length_mm": self.length_mm, "target": self.target}
        if self.op == "retract":
            return {"op": "retract", "length_mm": self.length_mm}
        if self.op == "rotate":
            return {"op": "rotate", "angle_deg": self.angle_deg}
        raise PlanError(f"unknown step op {self.op!r}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Step":
        op = d.get("op")
        if op == "insert":  # target None: an insertion that reaches no target (a correction)
            target = d.get("target")
            return cls("insert", length_mm=float(d["length_mm"]),
                       target=None if target is None else int(target))
        if op == "retract":
            return cls("retract", length_mm=float(d["length_mm"]))
        if op == "rotate":
            return cls("rotate", angle_deg=float(d["angle_deg"]))
        raise PlanError(f"unknown step op {op!r}")


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)


@dataclass(frozen=True)
class Arc:
    """One insertion arc of the plan, for drawing and simulation.

    Starts at ``start_mm`` with heading ``start_heading_deg``, runs ``length_mm`` curving to
    ``bevel`` about ``center_mm`` at radius ``radius_mm``.
    """

    start_mm: tuple[float, float]
    start_heading_deg: float
    length_mm: float
    bevel: Bevel
    center_mm: tuple[float, float]
    radius_mm: float

    def point_at(self, s_mm: float) -> tuple[float, float]:
        """Point at arc length ``s_mm`` from the start."""
        k = bevel_sign(self.bevel) / self.radius_mm
        h = math.radians(self.start_heading_deg)
        x0, y0 = self.start_mm
        return (x0 + (math.sin(h + k * s_mm) - math.sin(h)) / k,
                y0 - (math.cos(h + k * s_mm) - math.cos(h)) / k)

    @property
    def end_mm(self) -> tuple[float, float]:
        return self.point_at(self.length_mm)


@dataclass(frozen=True)
class Plan:
    """An insertion plan from one port.

    ``order`` lists target numbers (1-based, as given) in visiting order. ``turning_points_mm``
    are where the needle stops retracting and rotates 180 deg; ``steps`` is what the rig runs.
    ``tissue_damage_mm`` is the sum of insertion lengths.
    """

    radius_mm: float
    targets_mm: tuple[tuple[float, float], ...]
    order: tuple[int, ...]
    entry_mm: tuple[float, float]
    insertion_angle_deg: float
    initial_bevel: Bevel
    turning_points_mm: tuple[tuple[float, float], ...]
    steps: tuple[Step, ...]
    tissue_damage_mm: float
    extras: dict[str, Any] = field(default_factory=dict, compare=False)
    #: distance from the nominal track to the nearest obstacle (None without obstacles)
    min_clearance_mm: float | None = field(default=None, compare=False)
    #: the smallest such distance over the radius tolerance band (= min_clearance_mm at tolerance 0)
    worst_clearance_mm: float | None = field(default=None, compare=False)

    @property
    def turns(self) -> int:
        return sum(1 for s in self.steps if s.op == "rotate")

    def arcs(self) -> list[Arc]:
        """The insertion arcs in order (retractions run back along them)."""
        arcs: list[Arc] = []
        states = run_steps(self.entry_mm, self.insertion_angle_deg, self.initial_bevel, self.steps,
                           self.radius_mm)
        for step, state in zip(self.steps, states):
            if step.op == "insert":  # an insert appends its segment to the body
                start, bevel, length = state.body[-1]
                arcs.append(Arc((start.x, start.y), math.degrees(start.heading_rad), length, bevel,
                                center_of(start, self.radius_mm, bevel), self.radius_mm))
        return arcs

    def renumbered(self, numbers: tuple[int, ...], targets_mm: tuple[tuple[float, float], ...]) -> "Plan":
        """This plan, made for a subset of ``targets_mm`` (its target i is number ``numbers[i - 1]``
        of them), with its order and steps in their numbers and ``targets_mm`` all of them (the
        targets it does not visit are in no step)."""
        if len(numbers) != len(self.targets_mm):
            raise PlanError(f"{len(numbers)} target numbers for a plan of {len(self.targets_mm)} targets")
        for n, t in zip(numbers, self.targets_mm):
            if not 1 <= n <= len(targets_mm) or tuple(targets_mm[n - 1]) != tuple(t):
                raise PlanError(f"target number {n} is not the plan's target {t}")
        steps = tuple(s if s.target is None else Step(s.op, s.length_mm, numbers[s.target - 1], s.angle_deg)
                      for s in self.steps)
        return replace(self, targets_mm=tuple(targets_mm), order=tuple(numbers[i - 1] for i in self.order),
                       steps=steps, extras=dict(self.extras))

    def to_dict(self) -> dict[str, Any]:
        return {
            "radius_mm": self.radius_mm,
            "targets_mm": [list(t) for t in self.targets_mm],
            "order": list(self.order),
            "entry_mm": list(self.entry_mm),
            "insertion_angle_deg": self.insertion_angle_deg,
            "initial_bevel": self.initial_bevel,
            "turning_points_mm": [list(t) for t in self.turning_points_mm],
            "steps": [s.to_dict() for s in self.steps],
            "tissue_damage_mm": self.tissue_damage_mm,
            "min_clearance_mm": self.min_clearance_mm,
            "worst_clearance_mm": self.worst_clearance_mm,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Plan":
        try:
            return cls(
                radius_mm=float(d["radius_mm"]),
                targets_mm=tuple((float(x), float(y)) for x, y in d["targets_mm"]),
                order=tuple(int(i) for i in d["order"]),
                entry_mm=(float(d["entry_mm"][0]), float(d["entry_mm"][1])),
                insertion_angle_deg=float(d["insertion_angle_deg"]),
                initial_bevel=d["initial_bevel"],
                turning_points_mm=tuple((float(x), float(y)) for x, y in d["turning_points_mm"]),
                steps=tuple(Step.from_dict(s) for s in d["steps"]),
                tissue_damage_mm=float(d["tissue_damage_mm"]),
                min_clearance_mm=_optional_float(d.get("min_clearance_mm")),
                worst_clearance_mm=_optional_float(d.get("worst_clearance_mm")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise PlanError(f"invalid plan data: {exc!r}") from None


@dataclass(frozen=True)
class Constraints:
    """Optional planning constraints (mm and degrees; None = unconstrained).

    ``entry_range_mm``: allowed port x; ``angle_range_deg``: allowed insertion angle (CCW from
    +x, inside (0, 180)); ``max_depth_mm``: maximum needle length inside the tissue, measured
    from the port along the track; ``min_turn_depth_mm``: minimum y of every turning point.
    ``obstacles``: ``planner.obstacles.Circle`` / ``Polygon`` (or their file form, e.g.
    ``{"circle": [x, y, r]}``) the track must keep ``clearance_mm`` from; ``radius_tolerance``:
    a fraction (0.05 = 5 %): the steps run as they are by a needle of any radius within +- that
    of the nominal keep the clearance, stay in the tissue (y >= 0) and within ``max_depth_mm``.
    """

    entry_range_mm: tuple[float, float] | None = None
    angle_range_deg: tuple[float, float] | None = None
    max_depth_mm: float | None = None
    min_turn_depth_mm: float | None = None
    obstacles: tuple = ()
    clearance_mm: float = 1.0
    radius_tolerance: float = 0.0
