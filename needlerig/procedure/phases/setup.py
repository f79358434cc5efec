"""The rig's own phases: connect, set up, manual jog, stop, fault.

``stopping`` and ``fault`` stop every axis (they run even when a listener failed, see
:mod:`needlerig.procedure.machine`); ``jog`` and ``stop_all`` are actions of internal transitions
(the state stays).
"""
from __future__ import annotations

from needlerig.procedure.context import Context, PhaseFunction
from needlerig.procedure.machine import Firing, phase_name
from needlerig.procedure.motion import Segment
from needlerig.procedure.rig import INSERTION
from needlerig.procedure.states import State

__all__ = ["CALLBACKS"]


def on_enter_disconnected(ctx: Context, firing: Firing) -> None:
    ctx.close_bus()


def on_enter_idle(ctx: Context, firing: Firing) -> None:
    if firing.trigger == "connect" or ctx.rig is None:
        ctx.open_rig()


def on_enter_ready(ctx: Context, firing: Firing) -> None:
    info = ctx.the_rig().setup(zero=bool(firing.kwargs.get("zero")))
    ctx.note("setup done", firmware=info.firmware, drives=ctx.the_rig().drive_status(), kept=info.kept)
    ctx.say("setup: " + info.summary()
            + "; speeds, currents, 256 microsteps configured and read back; " + info.positions_text())


def on_enter_fault(ctx: Context, firing: Firing) -> None:
    ctx.stop_quietly()
    ctx.say(f"FAULT: {firing.kwargs.get('reason') or 'fault (no reason given)'} (both axes stopped)")


def on_enter_stopping(ctx: Context, firing: Firing) -> None:
    ctx.knowledge.reentry = None  # an abort ends a re-entry too: the operator decides
    ctx.motion.abort()
    ctx.stop_quietly()
    ctx.say("abort: both axes stopped")


def jog(ctx: Context, firing: Firing) -> None:
    """Start a manual move of ``axis`` by ``step`` (the guard checked the soft limits)."""
    rig = ctx.the_rig()
    axis, step = firing.kwargs["axis"], float(firing.kwargs["step"])
    now = rig.depth_mm() if axis == INSERTION else rig.bevel_deg()
    ctx.say(f"jog: {axis} by {step:+g} to {now + step:g}")
    ctx.motion.start([Segment("depth" if axis == INSERTION else "bevel", now + step)], None)


def stop_all(ctx: Context, firing: Firing) -> None:
    """``abort`` where the state stays (fault, disconnected): stop, journal the rest positions."""
    ctx.stop_quietly()


CALLBACKS: dict[str, PhaseFunction] = {
    phase_name(State.disconnected): on_enter_disconnected, phase_name(State.idle): on_enter_idle,
    phase_name(State.ready): on_enter_ready, phase_name(State.fault): on_enter_fault,
    phase_name(State.stopping): on_enter_stopping, "jog": jog, "stop_all": stop_all,
}
