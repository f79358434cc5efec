"""The in-process rig API and its camera HTTP server."""
from __future__ import annotations

import json
import time
import urllib.error
import urllib.request

import pytest

from needlerig.clock import FakeClock, MonotonicClock, ScaledClock
from needlerig.protocol.tmcl import Command, Request
from needlerig.sim_firmware import ClockConfig, SimConfig, SimRig, make_clock
from needlerig.sim_firmware.serve import TimedWriter, registered_rig


def test_make_clock_kinds():
    assert isinstance(make_clock(ClockConfig("real")), MonotonicClock)
    assert isinstance(make_clock(ClockConfig("scaled", 50.0)), ScaledClock)
    assert isinstance(make_clock(ClockConfig("fake")), FakeClock)


def test_inprocess_rig_is_registered_until_stopped():
    rig = SimRig.start(transport="inprocess", clock=FakeClock())
    name = rig.url.removeprefix("tmclsim://")
    assert registered_rig(name) is rig
    rig.stop()
    assert registered_rig(name) is None
    with pytest.raises(ValueError, match="unknown transport"):
        SimRig.start(transport="carrier-pigeon")


def test_timed_writer_delivers_in_due_order():
    got: list[bytes] = []
    w = TimedWriter(got.append)
    now = time.monotonic()
    w.schedule([(now + 0.06, b"c"), (now + 0.0, b"a"), (now + 0.03, b"b")])
    deadline = time.monotonic() + 5
    while len(got) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    w.stop()
    assert got == [b"a", b"b", b"c"]


def test_truth_is_json_serialisable_and_tracks_the_axes():
    rig = SimRig(SimConfig(), clock=FakeClock())
    rig.bus.transact(Request(1, Command.MVP, 0, 0, 25600 * 5))
    rig.clock.advance(30.0)
    truth = rig.truth()
    assert truth.needle.depth_mm == pytest.approx(5.0)
    assert truth.axes[0].counter_usteps == 25600 * 5 and truth.axes[0].position_reached
    assert json.loads(json.dumps(truth.to_dict()))["needle"]["inserted_mm"] == pytest.approx(5.0)


def _post(url: str, obj) -> tuple[int, dict]:
    req = urllib.request.Request(url, data=json.dumps(obj).encode(), method="POST")
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, json.load(r)
    except urllib.error.HTTPError as exc:
        return exc.code, json.load(exc)


def test_camera_http_place_conflict_and_unknown_paths():
    rig = SimRig.start(transport="inprocess", clock=FakeClock(), camera_http=("127.0.0.1", 0))
    try:
        base = rig.camera_url
        code, placed = _post(base + "/place", {"entry_x_mm": 120.0, "angle_deg": 95.0})
        assert code == 200 and placed["planned_angle_deg"] == 95.0
        rig.bus.transact(Request(1, Command.MVP, 0, 0, 25600 * 3))
        rig.clock.advance(30.0)
        code, err = _post(base + "/place", {"entry_x_mm": 10.0, "angle_deg": 90.0})
        assert code == 409 and "inside the tissue" in err["error"]
        code, err = _post(base + "/place", {"entry_x_mm": 10.0, "angle_deg": 300.0})
        assert code == 400
        code, ok = _post(base + "/fault", {"kind": "stall", "address": 2})
        assert code == 200 and rig.module(2).stalled
        code, err = _post(base + "/fault", {"kind": "meteor"})
        assert code == 400 and "unknown fault" in err["error"]
        code, err = _post(base + "/fault", {"kind": "drop", "nth": 1, "colour": "red"})
        assert code == 400
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(base + "/nothing", timeout=5)
        assert exc.value.code == 404
        with urllib.request.urlopen(base + "/truth", timeout=5) as r:
            assert json.load(r)["needle"]["inserted_mm"] == pytest.approx(3.0)
        with urllib.request.urlopen(base + "/snapshot.jpg", timeout=5) as r:
            assert r.headers["Content-Type"] == "image/jpeg" and float(r.headers["X-Timestamp-S"]) == 30.0
    finally:
        rig.stop()


def test_camera_http_board_and_truth():
    from dataclasses import replace

    from needlerig.sim_firmware import CameraConfig

    beads = ((80.0, 40.0), (120.0, 60.0))
    config = SimConfig(camera=replace(CameraConfig(), targets_mm=beads, noise_sigma=0.0))
    rig = SimRig.start(config, transport="inprocess", clock=FakeClock(), camera_http=("127.0.0.1", 0))
    try:
        base = rig.camera_url
        with urllib.request.urlopen(base + "/truth", timeout=5) as r:
            truth = json.load(r)
        assert truth["beads_mm"] == [[80.0, 40.0], [120.0, 60.0]] and truth["board"] is None
        code, placed = _post(base + "/board", {"pose": {"x_mm": 30.0, "y_mm": 20.0, "angle_deg": -3.0}})
        assert code == 200 and placed == {"pose": {"x_mm": 30.0, "y_mm": 20.0, "z_mm": 0.0, "angle_deg": -3.0,
                                                   "tilt_x_deg": 0.0, "tilt_y_deg": 0.0}}
        with urllib.request.urlopen(base + "/truth", timeout=5) as r:
            assert json.load(r)["board"] == placed["pose"]
        # the snapshot shows it: the first square dark, its neighbour light
        import cv2
        import numpy as np

        with urllib.request.urlopen(base + "/snapshot.png", timeout=5) as r:
            image = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR)
        cam = rig.camera
        pose = placed["pose"]
        du, dv = np.round(cam.world_to_px(cam.board_points_xyz(pose, [[-5.0, -5.0]])[0])).astype(int)
        lu, lv = np.round(cam.world_to_px(cam.board_points_xyz(pose, [[5.0, -5.0]])[0])).astype(int)
        assert image[dv, du].mean() < 70 < 170 < image[lv, lu].mean()
        code, err = _post(base + "/board", {"pose": {"y_mm": 20.0}})
        assert code == 400 and err["error"] == "bad board request: board pose needs 'x_mm'"
        code, err = _post(base + "/board", {"x_mm": 1.0, "y_mm": 2.0})
        assert code == 400 and '{"pose": {...}}' in err["error"]
        code, err = _post(base + "/board", {"pose": None, "colour": "red"})
        assert code == 400 and "unknown key 'colour'" in err["error"]
        assert rig.truth().board == placed["pose"]  # a refused pose changes nothing
        code, removed = _post(base + "/board", {"pose": None})
        assert code == 200 and removed == {"pose": None} and rig.truth().board is None
    finally:
        rig.stop()
