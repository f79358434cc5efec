"""Emulator benchmark: TMCL requests/s over a pty (wire timing off), in process, and through
TmclBus; the needle physics' real-time factor; camera frames per second (ideal and realistic
camera, with and without the calibration board).

    .venv/bin/python benchmarks/emulator.py [--quick]
"""
from __future__ import annotations

import argparse
import time

import serial

from needlerig.clock import FakeClock
from needlerig.protocol.tmcl import FRAME_LENGTH, AxisParameter, Command, Request
from needlerig.sim_firmware import BusConfig, CameraConfig, SimConfig, SimRig, camera_with_errors
from needlerig.sim_firmware.config import REALISTIC_FLICKER, REALISTIC_ILLUMINATION_DRIFT


def raw_pty_rate(n: int) -> float:
    """Requests/s with pyserial writing a GAP and reading its 9-byte reply, one at a time."""
    config = SimConfig(bus=BusConfig(turnaround_s=0.0, wire_timing=False))
    rig = SimRig.start(config, transport="pty", clock=FakeClock())
    try:
        port = serial.serial_for_url(rig.url, baudrate=115200, timeout=1.0)
        frame = Request(1, Command.GAP, AxisParameter.ACTUAL_POSITION, 0, 0).to_bytes()
        for _ in range(20):
            port.write(frame)
            port.read(FRAME_LENGTH)
        t0 = time.perf_counter()
        for _ in range(n):
            port.write(frame)
            if len(port.read(FRAME_LENGTH)) != FRAME_LENGTH:
                raise RuntimeError("reply timed out")
        dt = time.perf_counter() - t0
        port.close()
        return n / dt
    finally:
        rig.stop()


def tmclbus_rate(transport: str, n: int) -> float:
    """Requests/s through needlerig's TmclBus (stale-input check, matching) on a transport."""
    from needlerig.protocol.bus import TmclBus

    config = SimConfig(bus=BusConfig(turnaround_s=0.0, wire_timing=False))
    rig = SimRig.start(config, transport=transport, clock=FakeClock())
    try:
        with TmclBus(rig.url, echo="off", timeout_s=1.0) as bus:
            for _ in range(20):
                bus.get_axis_parameter(1, AxisParameter.ACTUAL_POSITION)
            t0 = time.perf_counter()
            for _ in range(n):
                bus.get_axis_parameter(1, AxisParameter.ACTUAL_POSITION)
            return n / (time.perf_counter() - t0)
    finally:
        rig.stop()


def feed_rate(n: int) -> float:
    """Requests/s of the bus model alone (decode, execute, encode)."""
    rig = SimRig(SimConfig(), clock=FakeClock())
    frame = Request(1, Command.GAP, AxisParameter.ACTUAL_POSITION, 0, 0).to_bytes()
    t0 = time.perf_counter()
    for _ in range(n):
        rig.bus.feed(frame)
    return n / (time.perf_counter() - t0)


def physics_rtf(depth_mm: float, poll_hz: float) -> tuple[float, float]:
    """Simulated seconds per wall second for an insertion polled at ``poll_hz`` (simulated),
    with a 180 deg rotation halfway; returns (real-time factor, simulated seconds)."""
    clock = FakeClock()
    rig = SimRig(SimConfig(), clock=clock)
    usteps = int(depth_mm * 25600)
    t0 = time.perf_counter()
    rig.bus.feed(Request(1, Command.MVP, 0, 0, usteps // 2).to_bytes())
    rotated = False
    while True:
        clock.advance(1.0 / poll_hz)
        rig.bus.feed(Request(1, Command.GAP, AxisParameter.POSITION_REACHED, 0, 0).to_bytes())
        if rig.module(1).position_reached():
            if rotated:
                break
            rig.bus.feed(Request(2, Command.MVP, 0, 0, 25600).to_bytes())
            while not rig.module(2).position_reached():
                clock.advance(1.0 / poll_hz)
                rig.bus.feed(Request(2, Command.GAP, AxisParameter.POSITION_REACHED, 0, 0).to_bytes())
            rig.bus.feed(Request(1, Command.MVP, 0, 0, usteps).to_bytes())
            rotated = True
    rig.needle.truth()
    wall = time.perf_counter() - t0
    return clock.now() / wall, clock.now()


def camera_fps(n: int, camera: CameraConfig | None = None, board: dict | None = None) -> float:
    """Frames/s of the emulated camera with the needle 60 mm in (and the calibration board if given)."""
    rig = SimRig(SimConfig(camera=camera or CameraConfig()), clock=FakeClock())
    rig.bus.feed(Request(1, Command.MVP, 0, 0, 60 * 25600).to_bytes())
    cam = rig.camera
    if board is not None:
        cam.place_board(board)
    cam.frame()
    t0 = time.perf_counter()
    for _ in range(n):
        rig.clock.advance(0.05)
        cam.frame()
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer iterations (a few seconds)")
    args = ap.parse_args()
    n = 500 if args.quick else 5000
    print(f"pty raw pyserial GAP round trips : {raw_pty_rate(n):9.0f} requests/s  "
          f"(wire timing off, turnaround 0)")
    print(f"pty via TmclBus                  : {tmclbus_rate('pty', n):9.0f} requests/s")
    print(f"tmclsim:// via TmclBus           : {tmclbus_rate('inprocess', n):9.0f} requests/s")
    print(f"bus model alone (feed)           : {feed_rate(n * 4):9.0f} requests/s")
    rtf, sim_s = physics_rtf(40.0 if args.quick else 100.0, 100.0)
    print(f"needle physics, polled at 100 Hz : {rtf:9.1f} x real time  ({sim_s:.1f} simulated s)")
    frames = 30 if args.quick else 200
    print(f"camera 640x480 frames            : {camera_fps(frames):9.1f} frames/s  (ideal camera)")
    real = camera_with_errors(CameraConfig(targets_mm=((80.0, 40.0), (120.0, 60.0))),
                              illumination_drift=REALISTIC_ILLUMINATION_DRIFT, flicker=REALISTIC_FLICKER)
    print(f"  realistic camera (lens, tilt)  : {camera_fps(frames, real):9.1f} frames/s  "
          f"(tilt 2 deg, rotation 0.7 deg, k1 -0.05, scale +1.5%, drift, flicker, 2 beads)")
    print(f"  realistic camera with the board: "
          f"{camera_fps(frames, real, {'x_mm': 60.0, 'y_mm': 30.0, 'tilt_x_deg': 20.0}):9.1f} frames/s")


if __name__ == "__main__":
    main()
