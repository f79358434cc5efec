"""Property tests: ramps, module framing, needle arcs and the camera pose."""
from __future__ import annotations

import math

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from needlerig.clock import FakeClock
from needlerig.protocol.tmcl import Command, Reply, Request
from needlerig.sim_firmware.bus import EmulatedBus
from needlerig.sim_firmware.config import BusConfig, ModuleConfig, NeedleConfig, PhantomConfig
from needlerig.sim_firmware.module import EmulatedModule
from needlerig.sim_firmware.needle import NeedleSim
from needlerig.sim_firmware.ramp import Ramp, position_spec

SETTINGS = settings(deadline=None, max_examples=60)


@SETTINGS
@given(p0=st.floats(-1e6, 1e6), v0=st.floats(-5e4, 5e4), target=st.integers(-10**6, 10**6),
       vmax=st.floats(1.0, 1e5), amax=st.floats(10.0, 1e6))
def test_position_ramp_ends_on_target_within_its_limits(p0, v0, target, vmax, amax):
    ramp = Ramp(0.0, p0, v0, position_spec(p0, v0, float(target), vmax, amax), p_final=float(target))
    assert ramp.finite
    p_end, v_end = ramp.phases[-1].at(ramp.end_time) if ramp.phases else (p0, v0)
    assert abs(p_end - target) <= 1e-6 * max(1.0, abs(target), abs(p0)) + 1e-3
    # (absolute times lose precision on long ramps: allow amax * ulp(end_time))
    assert abs(v_end) <= 1e-6 * max(1.0, abs(v0), vmax) + 1e-12 * amax * max(1.0, ramp.end_time)
    assert ramp.at(ramp.end_time + 1.0) == (float(target), 0.0)
    for ph in ramp.phases:
        assert abs(ph.a_usteps_s2) <= amax * (1 + 1e-12)
    # after any initial braking the speed never exceeds max(vmax, |v0|)
    ts = np.linspace(0.0, ramp.end_time, 50)
    speeds = [abs(ramp.at(t)[1]) for t in ts]
    assert max(speeds) <= max(vmax, abs(v0)) * (1 + 1e-9) + 1e-6


@SETTINGS
@given(target=st.integers(-200000, 200000), vmax=st.integers(100, 200000), amax=st.integers(100, 500000),
       jumps=st.lists(st.floats(0.0, 3.0), min_size=1, max_size=6))
def test_time_jumps_do_not_change_the_trajectory(target, vmax, amax, jumps):
    """Sampling the motion at arbitrary clock jumps gives the same positions as one evaluation."""
    clock = FakeClock()
    m = EmulatedModule(ModuleConfig(address=1, max_speed_usteps_s=vmax, max_accel_usteps_s2=amax), clock)
    m.handle(Request(1, Command.MVP, 0, 0, target))
    reference = Ramp(0.0, 0.0, 0.0, position_spec(0.0, 0.0, float(target), vmax, amax), p_final=float(target))
    for dt in jumps:
        clock.advance(dt)
        assert m.actual_position() == round(reference.at(clock.now())[0])
    clock.advance(reference.end_time + 1.0)
    assert m.actual_position() == target and m.position_reached()


@SETTINGS
@given(frames=st.lists(st.tuples(st.integers(0, 3), st.integers(0, 255), st.integers(0, 255),
                                 st.integers(0, 3), st.integers(-2**31, 2**31 - 1)), min_size=1, max_size=8),
       split=st.integers(1, 8))
def test_any_request_stream_gets_one_wellformed_reply_per_addressed_frame(frames, split):
    clock = FakeClock()
    modules = [EmulatedModule(ModuleConfig(address=a), clock) for a in (1, 2)]
    bus = EmulatedBus(modules, BusConfig(modules=(ModuleConfig(address=1), ModuleConfig(address=2))),
                      wire_clock=FakeClock())
    stream = b"".join(Request(*f).to_bytes() for f in frames)
    out = []
    for i in range(0, len(stream), split):
        out += [d for _, d in bus.feed(stream[i:i + split])]
    expected = [f for f in frames if f[0] in (1, 2)]
    assert len(out) == len(expected)
    for data, f in zip(out, expected):
        if f[1] == Command.GET_FIRMWARE_VERSION and f[2] == 0:
            assert data == b"\x021161V130"
        else:
            reply = Reply.from_bytes(data)
            assert reply.module_address == f[0] and reply.command == f[1]


class _Axis:
    """A fixed axis position for the needle (usteps), no motion."""

    def __init__(self) -> None:
        self.p = 0.0

    def physical_usteps(self, t=None):
        return self.p

    def physical_speed(self, t=None):
        return 0.0

    def breakpoints(self, t0, t1):
        return []


@SETTINGS
@given(radius=st.floats(20.0, 500.0), angle=st.floats(30.0, 150.0), length=st.floats(0.5, 40.0),
       left=st.booleans(), steps=st.integers(1, 20))
def test_needle_tip_is_on_the_closed_form_arc_however_it_is_sampled(radius, angle, length, left, steps):
    kappa = (1 if left else -1) / radius
    h = math.radians(angle)
    ss = np.linspace(0.0, length, 400)[1:]
    assume(np.all((np.cos(h) - np.cos(h + kappa * ss)) / kappa > 1e-6 * ss))  # stays in the tissue
    lin, rot = _Axis(), _Axis()
    clock = FakeClock()
    cfg = NeedleConfig(true_radius_mm=radius, bevel_at_zero="left" if left else "right",
                       placement_sigma_x_mm=0.0, placement_sigma_angle_deg=0.0, curvature_noise_rel=0.0)
    needle = NeedleSim(cfg, PhantomConfig(xmin_mm=-1000, xmax_mm=1000, depth_mm=1000), lin, rot, clock)
    needle.place(0.0, angle)
    for k in range(1, steps + 1):
        lin.p = length * k / steps / cfg.insertion_mm_per_ustep
        clock.advance(1.0)
        needle.update()
    t = needle.truth()
    x = (math.sin(h + kappa * length) - math.sin(h)) / kappa
    y = (math.cos(h) - math.cos(h + kappa * length)) / kappa
    assert math.hypot(t.tip_mm[0] - x, t.tip_mm[1] - y) < 1e-6
    # retraction by any amount lands back on the same circle
    lin.p *= 0.5
    clock.advance(1.0)
    tip = needle.truth().tip_mm
    x2 = (math.sin(h + kappa * length / 2) - math.sin(h)) / kappa
    y2 = (math.cos(h) - math.cos(h + kappa * length / 2)) / kappa
    assert math.hypot(tip[0] - x2, tip[1] - y2) < 1e-6


@SETTINGS
@given(x=st.floats(-50, 300), y=st.floats(-50, 250), rot=st.floats(-10, 10), mpp=st.floats(0.1, 1.0))
def test_camera_pose_round_trip(x, y, rot, mpp):
    from needlerig.sim_firmware import CameraConfig, SimConfig, SimRig

    rig = SimRig(SimConfig(camera=CameraConfig(rotation_deg=rot, mm_per_px=mpp, width_px=32, height_px=24)),
                 clock=FakeClock())
    uv = rig.camera.mm_to_px((x, y))
    back = rig.camera.px_to_mm(uv)
    assert np.allclose(back, (x, y), atol=1e-9 * max(1.0, abs(x), abs(y)) + 1e-9)
    assert math.hypot(*(rig.camera.mm_to_px((x + 1.0, y)) - uv)) == __import__("pytest").approx(1.0 / mpp)
