"""``needlerig vision calibrate-camera|beads|port-line``: output, files and exit codes."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from needlerig.cli import main
from needlerig.vision.calibrate import load_calibration
from needlerig.vision.lens import CameraModel
from tests.support.lens_render import (
    BoardPose,
    PhantomScene,
    TrueCamera,
    lens_poses,
    render_board,
    render_phantom,
)

CAM = TrueCamera()
BEADS = ((60.0, 40.0), (150.0, 100.0), (210.0, 30.0))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("lens_cli")
    poses = []
    for i, (name, pose, placement) in enumerate(lens_poses()[1:6]):
        path = d / f"{name}.png"
        cv2.imwrite(str(path), render_board(CAM, pose, seed=40 + i))
        poses.append(str(path))
    # the board on the phantom turned by -3 deg: a negative number on the command line
    on_phantom = BoardPose((70.0, 45.0, 0.0), angle_deg=-3.0)
    cv2.imwrite(str(d / "phantom.png"), render_board(CAM, on_phantom, seed=50))
    cv2.imwrite(str(d / "gel.png"), render_phantom(CAM, PhantomScene(beads_mm=BEADS, seed=51)))
    return d, poses


def run(capsys, *argv):
    code = main(["vision", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_calibrate_camera_beads_and_port_line(files, capsys):
    d, poses = files
    out_path = d / "camera.yaml"
    code, out, err = run(capsys, "calibrate-camera", *poses, "--phantom", str(d / "phantom.png"),
                         "--placement", "70,45,-3", "--out", str(out_path), "--json")
    assert code == 0, err
    res = json.loads(out)
    assert set(res) == {"out", "rms_px", "rms_mm", "poses", "fx_px", "fy_px", "cx_px", "cy_px", "k1", "k2",
                        "per_pose"}
    assert res["poses"] == 6 and res["rms_px"] <= 0.3 and res["per_pose"][0]["on_phantom"] is True
    model = load_calibration(out_path)
    assert isinstance(model, CameraModel)
    code, out, err = run(capsys, "beads", "--frame", str(d / "gel.png"), "--calibration", str(out_path),
                         "--json")
    assert code == 0, err
    beads = json.loads(out)["beads"]
    assert len(beads) == 3
    for b, t in zip(sorted(beads, key=lambda b: b["px"][0]), BEADS):
        assert np.hypot(b["mm"][0] - t[0], b["mm"][1] - t[1]) < 0.3
    code, out, err = run(capsys, "port-line", "--frame", str(d / "gel.png"), "--calibration", str(out_path),
                         "--json")
    assert code == 0, err
    line = json.loads(out)
    assert abs(line["offset_mm"]) < 0.15 and abs(line["angle_deg"]) < 0.1


def test_refusals_and_exit_codes(files, capsys, tmp_path):
    d, poses = files
    out_path = str(tmp_path / "camera.yaml")
    base = ["calibrate-camera", *poses, "--phantom", str(d / "phantom.png"), "--placement", "70,45,-3",
            "--out", out_path]
    code, out, err = run(capsys, *base, "--max-rms-px", "0.001")
    assert code == 4 and "reprojection RMS" in err and "exceeds the limit 0.001 px" in err
    code, out, err = run(capsys, "calibrate-camera", *poses[:3], str(d / "gel.png"), "--phantom",
                         str(d / "phantom.png"), "--placement", "70,45,-3", "--out", out_path)
    assert code == 3 and "gel.png" in err and "no 9x6 checkerboard" in err
    code, out, err = run(capsys, *base, "--placement", "70,45")
    assert code == 2 and "--placement" in err
    code, out, err = run(capsys, *base, "--pattern", "6x6")
    assert code == 2 and "square board" in err
    code, out, err = run(capsys, "port-line", "--frame", str(d / "gel.png"), "--calibration",
                         str(d / "nope.yaml"))
    assert code == 2
