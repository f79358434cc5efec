"""Reading a restarted procedure's position in its plan back from the journal (pure, no I/O).

``interrupted_step(recovered)`` / ``interrupted_insert(recovered)`` take the journal's
:class:`~needlerig.controller.journal.RecoveredState`: which plan step a controller restart
interrupted and the operator may continue (the daemon's start decision and
``Procedure.restore`` both use it). ``start_of_move(records, after_seq)`` takes journal records:
the insertion depth (mm) an insertion move started from.
"""
from __future__ import annotations

from typing import Any

from needlerig.controller.machine import State
from needlerig.controller.rig import INSERTION


def start_of_move(records: list[Any], after_seq: int) -> float | None:
    """Where the insertion axis was (mm, its last confirmed position) when the first insertion
    move commanded after record ``after_seq`` was sent; None if none was commanded."""
    cmd = next((r for r in records if r.seq > after_seq and r.type == "commanded" and r["axis"] == INSERTION), None)
    if cmd is None:
        return None
    conf = [r for r in records if r.seq < cmd.seq and r.type == "confirmed" and r["axis"] == INSERTION]
    return float(conf[-1]["position_units"]) if conf else None


def interrupted_step(recovered: Any) -> tuple[int, str] | None:
    """(index into ``recovered.plan["steps"]``, op) of the plan step that a controller restart
    interrupted and the operator may continue: an insertion started and not done while
    ``inserting``, or done and not yet measured (``measuring``); a retraction started while
    ``retracting``; a rotation started and not yet commanded while ``rotating`` (a commanded
    one completes on its own: its completion moves nothing). None otherwise."""
    state = recovered.state
    plan = recovered.plan
    steps = plan.get("steps") if hasattr(plan, "get") else None
    if not isinstance(steps, list):
        return None
    index = recovered.step_in_progress
    if state in (State.inserting, State.measuring):
        op = "insert"
        if index is None and state is State.measuring and recovered.next_step:
            index = recovered.next_step - 1
    elif state is State.retracting:
        op = "retract"
    elif state is State.rotating and "rotation" not in recovered.axes_moved_in_state:
        op = "rotate"
    else:
        return None
    if index is None or not 0 <= index < len(steps):
        return None
    step = steps[index]
    return (index, op) if hasattr(step, "get") and step.get("op") == op else None


def interrupted_insert(recovered: Any) -> int | None:
    """The insertion step that a controller restart interrupted (see :func:`interrupted_step`)."""
    found = interrupted_step(recovered)
    return found[0] if found is not None and found[1] == "insert" else None


__all__ = ["interrupted_insert", "interrupted_step", "start_of_move"]
