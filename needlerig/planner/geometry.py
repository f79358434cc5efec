"""Planar constant-curvature geometry (tissue frame, mm, radians inside this module).

A pose is a point and a heading. Pushing the needle with bevel side ``s`` (+1 left / CCW,
-1 right / CW) moves the tip on a circle of radius r whose centre lies at distance r to
that side of the heading.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from needlerig.planner.plan import bevel_sign


@dataclass(frozen=True)
class Pose:
    x: float
    y: float
    heading_rad: float


def center_of(pose: Pose, radius_mm: float, bevel: str) -> tuple[float, float]:
    """Centre of the circle the needle follows from ``pose`` when pushed with ``bevel``."""
    s = bevel_sign(bevel)
    return (pose.x - s * radius_mm * math.sin(pose.heading_rad), pose.y + s * radius_mm * math.cos(pose.heading_rad))


def advance(pose: Pose, length_mm: float, radius_mm: float, bevel: str) -> Pose:
    """Pose after pushing ``length_mm`` along the arc (negative length goes back)."""
    k = bevel_sign(bevel) / radius_mm
    h = pose.heading_rad
    h2 = h + k * length_mm
    return Pose(pose.x + (math.sin(h2) - math.sin(h)) / k, pose.y - (math.cos(h2) - math.cos(h)) / k, h2)
