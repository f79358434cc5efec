"""What the procedure knows, in one object: :class:`Knowledge` (with its plan progress, :class:`Progress`).

The phases read and change it; :func:`needlerig.procedure.recovery.resume.rebuild` builds one from
the journal after a restart, and ``Procedure.restore`` assigns it (no field is copied). What is not
here is either configuration (``RigConfig``), a part of the rig (bus, drives, camera, journal) or a
record of the session that a restart does not bring back (phase times, the last error, the
emulator's placement truth).

The radius lives once, in :attr:`Knowledge.radius_mm`: the calibrated radius, then the measured
body's after each closed-loop re-plan. ``plan.radius_mm`` is the radius that plan was made with
and ``body.radius_mm`` that fit's estimate: values of those records, never read as the
procedure's radius. Pure: no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from needlerig.planner import Plan, Step
from needlerig.planner.plan import Bevel
from needlerig.procedure.closed_loop import BodyEstimate
from needlerig.procedure.correction import Course
from needlerig.procedure.motion import Segment
from needlerig.procedure.sensing import Measurement

__all__ = ["Knowledge", "Progress", "Resume"]


@dataclass
class Resume:
    """The rest of plan step ``index`` that a restart interrupted: the operator's trigger for it
    runs ``segments`` (absolute targets) instead of a fresh step, ending at ``end_depth_mm``."""

    index: int
    step: Step
    segments: list[Segment]
    end_depth_mm: float
    what: str


@dataclass
class Progress:
    """Where the procedure is in its plan.

    ``queue``: the steps still to run (the head is next); ``executed``: the steps the needle made
    (their real lengths; mid-course parts included) from ``executed_start_bevel``;
    ``journaled_steps``: the steps of the last journaled plan record, which ``step_index`` (the
    next step's index) and ``active_step`` (the running one) count into; ``current_target``: the
    target of the insertion running or last made; ``resume``: the rest of a step a restart
    interrupted; ``completed_step``: a step whose move ended while the daemon was down
    (``Procedure.complete_move`` records it)."""

    queue: list[Step] = field(default_factory=list)
    executed: list[Step] = field(default_factory=list)
    executed_start_bevel: Bevel | None = None
    journaled_steps: list[Step] = field(default_factory=list)
    step_index: int = 0
    active_step: int | None = None
    current_target: int | None = None
    resume: Resume | None = None
    completed_step: Step | None = None

    def resuming_next(self) -> Resume | None:
        """The rest of an interrupted step, when it is the plan's next step."""
        r = self.resume
        return (r if r is not None and r.index == self.step_index and self.queue and self.queue[0] == r.step
                else None)

    def next_target(self) -> int | None:
        """The target of the next insertion of the queue (None when none is left)."""
        return next((s.target for s in self.queue if s.op == "insert" and s.target is not None), None)


@dataclass
class Knowledge:
    """The procedure's knowledge (module doc).

    ``targets_mm`` None: none set (``procedure.targets_mm`` is the default of set_targets);
    ``obstacles`` in the file form and ``clearance_mm``: what every plan keeps clear of (the
    configured ones until the operator sets others); ``camera``: the measured camera of the last
    calibrate_camera (rms, poses, file, port line) or None; ``aim_angle_deg``: the insertion angle
    aimed at align; ``body``: the latest fit of the needle's body; ``reached``: the measurement at
    each reached target (by number); ``extra_turns``: the mid-course finishes' flips; ``port_mm``:
    where the needle enters now (the calibration's port, then the plan's);
    ``torsion_lag_deg_per_mm``: the tip's roll lag per mm in the gel that the calibration measured
    (issue 21; None: not measured, no torsion compensation); ``reentry``: a re-entry decided and
    not yet planned (``reason``, ``damage_mm`` of the insertion withdrawn, ``radius_mm`` fitted to
    its track); ``earlier_damage_mm``: the damage of the insertions withdrawn for a re-entry in this
    procedure, ``reentries`` how many; ``planned_damage_mm``: the damage of the last plan for all the
    targets (a re-entry for the rest after a target plans only those: the report's planned damage
    stays its predecessor's, for all of them)."""

    targets_mm: tuple[tuple[float, float], ...] | None = None
    obstacles: tuple[dict[str, Any], ...] = ()
    clearance_mm: float = 0.0
    camera: dict[str, Any] | None = None
    radius_mm: float | None = None
    plan: Plan | None = None
    aim_angle_deg: float | None = None
    body: BodyEstimate | None = None
    measurements: list[Measurement] = field(default_factory=list)
    reached: dict[int, Measurement] = field(default_factory=dict)
    extra_turns: int = 0
    port_mm: tuple[float, float] | None = None
    torsion_lag_deg_per_mm: float | None = None
    progress: Progress = field(default_factory=Progress)
    reentry: dict[str, Any] | None = None
    earlier_damage_mm: float = 0.0
    reentries: int = 0
    planned_damage_mm: float | None = None

    def remaining(self, *, besides: int | None = None) -> dict[int, tuple[float, float]]:
        """The targets not yet reached (and not ``besides``), by number."""
        assert self.targets_mm is not None
        return {k: self.targets_mm[k - 1] for k in range(1, len(self.targets_mm) + 1)
                if k not in self.reached and k != besides}

    def course(self) -> Course:
        """The executed steps from their start bevel (the plan's initial bevel until one ran)."""
        assert self.plan is not None
        p = self.progress
        return Course(tuple(p.executed), p.executed_start_bevel or self.plan.initial_bevel)

    def plan_record(self, steps: list[Step]) -> dict[str, Any]:
        """A plan record for the journal: the plan with ``steps`` = what is to run from now on,
        plus what a restarted controller needs (see recovery.resume.rebuild)."""
        assert self.plan is not None
        p = self.progress
        d = self.plan.to_dict()
        d["steps"] = [s.to_dict() for s in steps]
        d["original_steps"] = [s.to_dict() for s in self.plan.steps]
        d["executed_steps"] = [s.to_dict() for s in p.executed]
        d["executed_start_bevel"] = p.executed_start_bevel
        d["aim_angle_deg"] = self.aim_angle_deg
        d["calibrated_radius_mm"] = self.radius_mm
        d["body"] = None if self.body is None else self.body.to_dict()
        d["reached"] = {str(k): m.to_dict() for k, m in self.reached.items()}
        d["extra_turns"] = self.extra_turns
        d["earlier_damage_mm"] = self.earlier_damage_mm
        d["reentries"] = self.reentries
        d["planned_damage_mm"] = self.planned_damage_mm
        return d

    def executed_plan(self) -> Plan:
        """The executed steps as a Plan on the best estimate of the real port, angle and radius
        (for drawing what the needle did; mid-course and extension steps included)."""
        assert self.plan is not None
        est = self.body
        x = est.entry_x_mm if est else self.plan.entry_mm[0]
        angle = est.angle_deg if est else (self.aim_angle_deg or self.plan.insertion_angle_deg)
        r = est.radius_mm if est else (self.radius_mm or self.plan.radius_mm)
        steps = tuple(self.progress.executed)
        order = tuple(s.target for s in steps if s.op == "insert" and s.target is not None)
        return Plan(r, self.plan.targets_mm, order, (x, 0.0), angle, self.course().start_bevel, (), steps,
                    float(sum(s.length_mm or 0.0 for s in steps if s.op == "insert")))
