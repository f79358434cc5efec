"""The per-target report of a procedure, as values, JSON and a text table.

Per target: the planned point, the measured tip (vision) and, on the emulated rig, the true
tip and its error (all tissue mm). For the procedure: tissue damage (sum of executed
insertion lengths, mm), turns (180 deg rotations executed; those added by mid-course
corrections separately), the radius estimate and the time per phase (on the procedure's
clock, simulated seconds on a fast emulator, and wall seconds).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

Point = tuple[float, float]


def _dist(a: Point | None, b: Point | None, z_mm: float = 0.0) -> float | None:
    if a is None or b is None:
        return None
    return float(math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + z_mm ** 2))


@dataclass(frozen=True)
class PhaseTime:
    """One visit of a state: entered by ``trigger`` at ``start_s``, lasting ``duration_s``
    (procedure clock) and ``wall_s`` (real time)."""

    state: str
    trigger: str
    start_s: float
    duration_s: float
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"state": self.state, "trigger": self.trigger, "start_s": self.start_s,
                "duration_s": self.duration_s, "wall_s": self.wall_s}


@dataclass(frozen=True)
class TargetResult:
    """One target (1-based ``number``): planned point (where the controller believes it is),
    measured tip, true tip and, on the emulated rig, the true bead at that target (or None)."""

    number: int
    target_mm: Point
    measured_mm: Point | None = None
    true_mm: Point | None = None
    true_target_mm: Point | None = None
    #: the true tip's height out of the phantom plane (the beads lie in it), emulated rig only
    true_z_mm: float = 0.0

    @property
    def reached(self) -> bool:
        return self.measured_mm is not None

    @property
    def error_mm(self) -> float | None:
        """3D distance from the true bead (where it was when the tip arrived; the planned target
        when no bead marks it) to the true tip: None off the emulator or if not reached."""
        return _dist(self.true_target_mm or self.target_mm, self.true_mm, self.true_z_mm)

    @property
    def measured_error_mm(self) -> float | None:
        """Distance from the target to the measured tip."""
        return _dist(self.target_mm, self.measured_mm)

    @property
    def measurement_error_mm(self) -> float | None:
        """Distance between the measured and the true tip (the vision error)."""
        return _dist(self.measured_mm, self.true_mm)


@dataclass(frozen=True)
class ProcedureReport:
    targets: tuple[TargetResult, ...]
    closed_loop: bool
    radius_estimate_mm: float | None
    tissue_damage_mm: float
    turns: int
    phases: tuple[PhaseTime, ...] = ()
    planned_damage_mm: float | None = None
    planned_turns: int | None = None
    extra_turns: int = 0
    state: str = ""
    fault_reason: str | None = None
    entry_mm: Point | None = None
    true_entry_mm: Point | None = None
    replans: int = 0
    #: on the emulated rig: the smallest true distance from the track to an inclusion (None: none),
    #: and how many times the needle touched one
    min_clearance_mm: float | None = None
    obstacle_contacts: int | None = None
    camera: dict[str, Any] | None = None  # the measured camera: rms_px, rms_mm, poses (None: not measured)
    reentries: int = 0  # insertions withdrawn to enter again (their damage is in tissue_damage_mm)

    @property
    def errors_mm(self) -> list[float | None]:
        return [t.error_mm for t in self.targets]

    @property
    def max_error_mm(self) -> float | None:
        errs = [e for e in self.errors_mm if e is not None]
        return max(errs) if errs and len(errs) == len(self.targets) else None

    @property
    def complete(self) -> bool:
        return self.state == "done" and all(t.reached for t in self.targets)

    def to_json_dict(self) -> dict[str, Any]:
        """Exactly the keys of ``needlerig demo --json`` (issue 6, + ``camera`` of issue 11:
        ``{"rms_px", "rms_mm", "poses"}`` of the measured camera, null when not measured)."""
        return {
            "targets_mm": [list(t.target_mm) for t in self.targets],
            "measured_mm": [None if t.measured_mm is None else list(t.measured_mm) for t in self.targets],
            "true_mm": [None if t.true_mm is None else list(t.true_mm) for t in self.targets],
            "errors_mm": self.errors_mm,
            "tissue_damage_mm": self.tissue_damage_mm,
            "turns": self.turns,
            "closed_loop": self.closed_loop,
            "radius_estimate_mm": self.radius_estimate_mm,
            "phases": [p.to_dict() for p in self.phases],
            "min_clearance_mm": self.min_clearance_mm,
            "obstacle_contacts": self.obstacle_contacts,
            "camera": None if self.camera is None else dict(self.camera),
        }

    def phase_totals(self) -> dict[str, tuple[float, float]]:
        """Per state name: (total procedure-clock s, total wall s), in first-visit order."""
        out: dict[str, tuple[float, float]] = {}
        for p in self.phases:
            a, b = out.get(p.state, (0.0, 0.0))
            out[p.state] = (a + p.duration_s, b + p.wall_s)
        return out

    def table(self) -> str:
        """The report as a plain-text table."""
        def f(v: float | None, nd: int = 2) -> str:
            return "-" if v is None else f"{v:.{nd}f}"

        def pt(p: Point | None) -> str:
            return "-" if p is None else f"({p[0]:.2f}, {p[1]:.2f})"

        head = (f"{'target':<7}{'planned (mm)':<18}{'measured tip (mm)':<20}{'true tip (mm)':<20}"
                f"{'error (mm)':>11}{'meas. err':>11}")
        lines = [f"{'closed' if self.closed_loop else 'open'}-loop procedure: {self.state}"
                 + (f" ({self.fault_reason})" if self.fault_reason else ""), head, "-" * len(head)]
        for t in self.targets:
            lines.append(f"P{t.number:<6}{pt(t.target_mm):<18}{pt(t.measured_mm):<20}{pt(t.true_mm):<20}"
                         f"{f(t.error_mm, 3):>11}{f(t.measured_error_mm, 3):>11}")
        lines.append("-" * len(head))
        errs = [e for e in self.errors_mm if e is not None]
        if errs:
            lines.append(f"true-tip error: max {max(errs):.3f} mm, mean {sum(errs) / len(errs):.3f} mm")
        lines.append(f"tissue damage {self.tissue_damage_mm:.2f} mm (planned {f(self.planned_damage_mm)}), "
                     f"turns {self.turns} (planned "
                     f"{self.planned_turns if self.planned_turns is not None else '-'}, "
                     f"+{self.extra_turns} by mid-course corrections), re-plans {self.replans}"
                     + (f", re-entries {self.reentries}" if self.reentries else ""))
        if self.camera is not None:
            lines.append(f"camera: measured from {self.camera['poses']} board poses, reprojection rms "
                         f"{self.camera['rms_px']:.3f} px, {self.camera['rms_mm']:.3f} mm on the phantom")
        lines.append(f"radius estimate {f(self.radius_estimate_mm)} mm; port "
                     f"{pt(self.entry_mm)} planned, {pt(self.true_entry_mm)} true")
        totals = self.phase_totals()
        if totals:
            lines.append("time per phase (procedure clock s / wall s): " + ", ".join(
                f"{name} {a:.1f}/{b:.2f}" for name, (a, b) in totals.items()))
        return "\n".join(lines)


__all__ = ["PhaseTime", "ProcedureReport", "TargetResult"]
