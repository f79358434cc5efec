"""The procedure as data: its states, its transition table and a Mermaid drawing of it.

No behaviour lives here (``needlerig.procedure.machine`` runs the table, ``procedure.py`` does the
work), and nothing but the standard library is imported, so the daemon's clients can name states
through the wire protocol without importing the state machine.

Deviations from the brief's state list, both for the same reason (a state per thing the needle
may be doing, so that abort/fault and crash recovery know it): ``calibrating`` (the calibration
insertion and full retraction move the needle, so they need a moving state in which abort is
served) and ``aligned_for_next`` (DESIGN.md's name: the needle is inside the tissue at a turning
point with the bevel flipped, ready for the next insertion; unlike ``aligned`` it offers no
re-planning or re-alignment).
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any, Literal


class State(str, Enum):
    """Procedure states; the value is the name used in the journal and on the socket."""

    disconnected = "disconnected"  # bus closed
    idle = "idle"  # bus open, drives found, axes not yet zeroed
    ready = "ready"  # drives configured, axes zeroed at the loaded position
    calibrating = "calibrating"  # calibration insertion and full retraction (the radius)
    calibrated = "calibrated"  # radius of curvature known
    targeted = "targeted"  # targets set and validated
    planned = "planned"  # plan computed
    aligned = "aligned"  # operator confirmed the needle at the port and angle (needle outside)
    inserting = "inserting"
    measuring = "measuring"
    at_target = "at_target"
    retracting = "retracting"
    rotating = "rotating"
    aligned_for_next = "aligned_for_next"  # inside, at a turning point, bevel flipped
    withdrawing = "withdrawing"
    done = "done"
    fault = "fault"
    stopping = "stopping"


#: states in which an axis is driven by a procedure step
MOTION_STATES: frozenset[State] = frozenset(
    {State.calibrating, State.inserting, State.retracting, State.rotating, State.withdrawing}
)
#: states in which no procedure step runs: manual jog is allowed here
REST_STATES: frozenset[State] = frozenset(
    {State.ready, State.calibrated, State.targeted, State.planned, State.aligned, State.at_target,
     State.aligned_for_next, State.done, State.stopping, State.fault}
)
#: states whose phase stops the axes: it runs even if a listener failed
SAFETY_STATES: frozenset[State] = frozenset({State.stopping, State.fault})
#: states in which the axes have not been set up (zeroed): a restart has no position to keep
NOT_SET_UP_STATES: frozenset[State] = frozenset({State.disconnected, State.idle})
#: states in which the procedure holds targets without a plan necessarily (set_targets was fired)
HOLDS_TARGETS: frozenset[State] = frozenset({State.targeted, State.planned, State.aligned})
#: states a restarted procedure may continue an interrupted step from (the needle at rest, inside
#: or at the port)
RESUMABLE_STATES: frozenset[State] = frozenset({State.aligned, State.aligned_for_next, State.at_target})
#: the trigger the plan fires next from each rest state (calibrated, targeted, at_target and done
#: depend on what the procedure knows: ``Procedure.next_trigger``)
NEXT_TRIGGER: Mapping[State, str] = {
    State.disconnected: "connect", State.idle: "setup", State.ready: "calibrate", State.planned: "align",
    State.aligned: "insert", State.aligned_for_next: "insert", State.stopping: "withdraw",
}

Who = Literal["operator", "procedure"]


@dataclass(frozen=True)
class TransitionSpec:
    """One row of the transition table.

    ``dest`` None means an internal transition: the state does not change and ``action``
    (a phases method name) runs instead of an on-enter phase. ``by`` says who fires the
    trigger: the operator (listed in the menu) or the procedure (completion events).
    """

    trigger: str
    sources: tuple[State, ...]
    dest: State | None
    guards: tuple[str, ...] = ()
    by: Who = "operator"
    action: str | None = None

    def dest_for(self, source: State) -> State:
        return source if self.dest is None else self.dest


_ALL = tuple(State)
#: where the camera may be calibrated (again): the rest states before an insertion
_CAMERA_SOURCES = (State.ready, State.calibrated, State.targeted, State.planned, State.done)

#: The procedure, as data (DESIGN.md "The procedure"). Order = menu order.
TRANSITIONS: tuple[TransitionSpec, ...] = (
    TransitionSpec("connect", (State.disconnected,), State.idle),
    TransitionSpec("setup", (State.idle,), State.ready),
    # the camera (lens + phantom plane) from the board poses: in place, the needle outside
    TransitionSpec("calibrate_camera", _CAMERA_SOURCES, None,
                   ("at_rest", "needle_outside", "board_configured"),
                   action="calibrate_camera"),
    TransitionSpec("calibrate", (State.ready, State.calibrated, State.targeted, State.planned, State.done),
                   State.calibrating, ("at_rest", "camera_calibrated", "needle_outside")),
    TransitionSpec("reached", (State.calibrating,), State.calibrated, ("radius_calibrated",), by="procedure"),
    TransitionSpec("set_targets",
                   (State.calibrated, State.targeted, State.planned, State.aligned, State.done),
                   State.targeted, ("targets_valid",)),
    # obstacles (and their clearance) change before a plan; a plan already made is void
    TransitionSpec("set_obstacles", (State.ready, State.calibrated, State.targeted, State.done), None,
                   ("obstacles_valid",), action="set_obstacles_now"),
    TransitionSpec("set_obstacles", (State.planned, State.aligned), State.targeted, ("obstacles_valid",)),
    # the planner runs in the guard: a plan that cannot be made is refused with its reason (not a fault)
    TransitionSpec("plan", (State.targeted, State.planned), State.planned,
                   ("radius_calibrated", "targets_valid", "plan_possible")),
    TransitionSpec("align", (State.planned, State.aligned), State.aligned),
    TransitionSpec("insert", (State.aligned, State.aligned_for_next), State.inserting,
                   ("at_rest", "depth_within_limits")),
    TransitionSpec("reached", (State.inserting,), State.measuring, by="procedure"),
    TransitionSpec("measured", (State.measuring,), State.at_target, by="procedure"),
    TransitionSpec("retract", (State.at_target,), State.retracting, ("at_rest", "retract_not_past_port")),
    TransitionSpec("reached", (State.retracting,), State.rotating, ("at_rest",), by="procedure"),
    TransitionSpec("rotate", (State.at_target,), State.rotating, ("at_rest",)),
    TransitionSpec("reached", (State.rotating,), State.aligned_for_next, by="procedure"),
    TransitionSpec("withdraw", (State.at_target,), State.withdrawing, ("at_rest", "plan_complete")),
    TransitionSpec("withdraw", (State.stopping,), State.withdrawing, ("at_rest",)),
    # a needle left in the gel (a fault, a reset, setup keeping its depth): out before anything else
    TransitionSpec("withdraw", (State.ready,), State.withdrawing, ("at_rest", "needle_inside")),
    TransitionSpec("reached", (State.withdrawing,), State.done, by="procedure"),
    # re-entry: no target reached yet and the first one out of reach from the needle's track (it
    # entered off its plan, the target inside its circle, where no flip turns): withdrawn, the
    # same targets planned again for the operator to align once more
    TransitionSpec("reenter", (State.measuring,), State.withdrawing, by="procedure"),
    TransitionSpec("replan", (State.done,), State.planned, ("reentering",), by="procedure"),
    TransitionSpec("release", (State.stopping,), State.idle, ("at_rest",)),
    TransitionSpec("jog", tuple(s for s in _ALL if s in REST_STATES), None,
                   ("at_rest", "jog_within_limits"), action="jog"),
    TransitionSpec("abort", tuple(s for s in _ALL if s not in (State.disconnected, State.fault)),
                   State.stopping),
    TransitionSpec("abort", (State.disconnected, State.fault), None, action="stop_all"),
    TransitionSpec("fault", tuple(s for s in _ALL if s is not State.fault), State.fault, by="procedure"),
    TransitionSpec("reset", (State.fault,), State.idle, ("at_rest",)),
)


@dataclass(frozen=True)
class Argument:
    """One keyword argument an operator's trigger takes: ``kind`` "number" (finite, not a bool),
    "text", "flag" (true or false), "pairs" (a list of (x, y) numbers; whether they are good
    targets is the guard's to say), "obstacles" (a list of ``{"circle": ...}`` /
    ``{"polygon": ...}`` mappings; whether the shapes are good is the guard's to say) or a
    tuple of the accepted values; ``required`` or not."""

    kind: str | tuple[str, ...]
    required: bool = True


#: the keyword arguments each trigger takes (none for a trigger not listed): anything else, or a
#: value of the wrong kind, is refused before anything happens
TRIGGER_ARGUMENTS: dict[str, dict[str, Argument]] = {
    "set_targets": {"targets_mm": Argument("pairs", required=False)},  # default: procedure.targets_mm
    # [{"circle": [x, y, r]} | {"polygon": [[x, y], ...]}, ...] in tissue mm (an empty list: none)
    "set_obstacles": {"obstacles": Argument("obstacles"), "clearance_mm": Argument("number", required=False)},
    # one board pose (its index in camera.board.poses) laid and confirmed by the operator; none:
    # every pose (the emulator lays each) or, on a real rig, compute once all are captured
    "calibrate_camera": {"pose": Argument("number", required=False)},
    # zero=true: zero both axes at the loaded position even where the drives kept their counters
    "setup": {"zero": Argument("flag", required=False)},
    "jog": {"axis": Argument(("insertion", "rotation")), "step": Argument("number")},
    "fault": {"reason": Argument("text", required=False)},
}


def argument_problem(trigger: str, kwargs: Mapping[str, Any]) -> str | None:
    """Why ``kwargs`` are not what ``trigger`` takes (one line naming the argument), or None."""
    spec = TRIGGER_ARGUMENTS.get(trigger, {})
    for name, value in kwargs.items():
        arg = spec.get(name)
        if arg is None:
            takes = ", ".join(spec) or "no arguments"
            return f"trigger {trigger!r} takes no argument {name!r} (it takes: {takes})"
        if not _is_kind(arg.kind, value):
            want = f"one of {', '.join(arg.kind)}" if isinstance(arg.kind, tuple) else f"a {arg.kind}"
            return f"trigger {trigger!r}: argument {name}={value!r} must be {want}"
    missing = [n for n, a in spec.items() if a.required and n not in kwargs]
    if missing:
        return f"trigger {trigger!r} needs argument {missing[0]!r}"
    return None


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _is_kind(kind: str | tuple[str, ...], value: Any) -> bool:
    if isinstance(kind, tuple):
        return isinstance(value, str) and value in kind
    if kind == "number":
        return _is_number(value)
    if kind == "text":
        return isinstance(value, str)
    if kind == "flag":
        return isinstance(value, bool)
    if kind == "obstacles":
        return (isinstance(value, (list, tuple))
                and all(isinstance(o, Mapping) and len(o) == 1 and next(iter(o)) in ("circle", "polygon")
                        for o in value))
    try:  # pairs
        return not isinstance(value, str) and all(len(p) == 2 and all(map(_is_number, p)) for p in value)
    except TypeError:
        return False


def names_in(table: Iterable[TransitionSpec], attr: str) -> frozenset[str]:
    out: set[str] = set()
    for spec in table:
        value = getattr(spec, attr)
        out.update(value if isinstance(value, tuple) else ([value] if value else []))
    return frozenset(out)


#: every guard name used by the table: each is a predicate on the phases object
GUARDS: frozenset[str] = names_in(TRANSITIONS, "guards")


def validate_table(table: Iterable[TransitionSpec]) -> tuple[TransitionSpec, ...]:
    """Check the table: known states, one row per (trigger, source), actions for internal rows."""
    table = tuple(table)
    seen: dict[tuple[str, State], TransitionSpec] = {}
    for spec in table:
        if not spec.trigger.isidentifier():
            raise ValueError(f"trigger {spec.trigger!r} is not an identifier")
        if not spec.sources:
            raise ValueError(f"trigger {spec.trigger!r} has no source state")
        for s in (*spec.sources, *(() if spec.dest is None else (spec.dest,))):
            if not isinstance(s, State):
                raise ValueError(f"trigger {spec.trigger!r}: {s!r} is not a State")
        for s in spec.sources:
            if (spec.trigger, s) in seen:
                raise ValueError(f"trigger {spec.trigger!r} has two rows from state {s.value}")
            seen[(spec.trigger, s)] = spec
        if spec.dest is None and not spec.action:
            raise ValueError(f"internal trigger {spec.trigger!r} needs an action")
    return table


def to_mermaid(table: Iterable[TransitionSpec] = TRANSITIONS, *, initial: State = State.disconnected) -> str:
    """A Mermaid ``stateDiagram-v2`` of the table: one ``A --> B : trigger [guards]`` line per edge."""
    lines = ["stateDiagram-v2", f"    [*] --> {initial.value}"]
    for spec in table:
        label = spec.trigger
        if spec.guards:
            label += " [" + ", ".join(spec.guards) + "]"
        for source in spec.sources:
            lines.append(f"    {source.value} --> {spec.dest_for(source).value} : {label}")
    return "\n".join(lines) + "\n"


def _procedure_table() -> tuple[TransitionSpec, ...]:
    """TRANSITIONS as a real procedure runs them: plans may reach a target on the way to the
    next (``insert`` from ``at_target``), and the operator cannot skip a plan step (guard
    ``follows_plan`` on every operator insert, retract and rotate)."""
    rows = []
    for spec in TRANSITIONS:
        if spec.trigger in ("insert", "retract", "rotate") and spec.by == "operator":
            spec = replace(spec, guards=spec.guards + ("follows_plan",))
        rows.append(spec)
    insert = next(s for s in TRANSITIONS if s.trigger == "insert")
    if State.at_target not in insert.sources:
        rows.append(TransitionSpec("insert", (State.at_target,), State.inserting,
                                   ("at_rest", "depth_within_limits", "follows_plan")))
    return tuple(rows)


#: The table the procedure (``needlerig.procedure.procedure``) runs; ``needlerig states`` prints it.
PROCEDURE_TRANSITIONS: tuple[TransitionSpec, ...] = _procedure_table()


__all__ = [
    "TRIGGER_ARGUMENTS", "Argument", "argument_problem",
    "GUARDS", "HOLDS_TARGETS", "MOTION_STATES", "NEXT_TRIGGER", "NOT_SET_UP_STATES", "PROCEDURE_TRANSITIONS",
    "RESUMABLE_STATES", "REST_STATES", "SAFETY_STATES", "TRANSITIONS",
    "State", "TransitionSpec", "Who", "names_in", "to_mermaid", "validate_table",
]
