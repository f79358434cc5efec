"""``needlerig vision tip|radius|calibrate``: output shapes and exit codes."""
from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

from needlerig.cli import main
from needlerig.vision.calibrate import CameraCalibration
from tests.support.vision_render import NeedleScene, render_checkerboard, render_pair

S = 0.4265


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    d = tmp_path_factory.mktemp("vision_cli")
    pair = render_pair(NeedleScene(radius_mm=150.0, length_mm=70.0, noise_sigma=2.0, seed=31))
    cv2.imwrite(str(d / "frame.png"), pair.frame)
    cv2.imwrite(str(d / "ref.png"), pair.reference)
    cv2.imwrite(str(d / "small.png"), pair.frame[:240, :320])
    (d / "junk.png").write_bytes(b"not a png")
    return d, pair


def run(capsys, *argv):
    code = main(["vision", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_tip_json(images, capsys):
    d, pair = images
    port = f"{pair.port_px[0]},{pair.port_px[1]}"
    code, out, err = run(capsys, "tip", "--frame", str(d / "frame.png"), "--reference", str(d / "ref.png"),
                         "--port", port, "--json")
    assert code == 0, err
    data = json.loads(out)
    assert set(data) == {"tip_px", "track_px", "confidence"}
    assert len(data["tip_px"]) == 2 and all(len(p) == 2 for p in data["track_px"])
    assert math.hypot(data["tip_px"][0] - pair.tip_px[0], data["tip_px"][1] - pair.tip_px[1]) < 0.5
    assert 0.0 <= data["confidence"] <= 1.0
    code, out, _ = run(capsys, "tip", "--frame", str(d / "frame.png"), "--reference", str(d / "ref.png"),
                       "--port", port)
    assert code == 0 and out.startswith("tip_px ")


def test_radius_json(images, capsys):
    d, pair = images
    code, out, err = run(capsys, "radius", "--frame", str(d / "frame.png"), "--reference", str(d / "ref.png"),
                         "--port", f"{pair.port_px[0]},{pair.port_px[1]}", "--mm-per-px", str(S), "--json")
    assert code == 0, err
    data = json.loads(out)
    assert set(data) == {"radius_mm", "center_px", "rms_px", "radius_stderr_mm"}
    assert data["radius_mm"] == pytest.approx(150.0, rel=0.005)
    assert data["center_px"] == pytest.approx(list(pair.center_px), abs=3.0)
    assert 0.0 < data["rms_px"] < 0.2 and 0.0 < data["radius_stderr_mm"] < 1.0


@pytest.mark.parametrize("args,code,message", [
    (["--frame", "{d}/junk.png"], 2, "cannot read image"),
    (["--frame", "{d}/missing.png"], 2, "cannot read image"),
    (["--frame", "{d}/small.png"], 2, "image sizes differ"),
    (["--frame", "{d}/ref.png"], 3, "no needle found"),
    (["--port", "700,40"], 2, "bad --port '700,40': outside the 640x480 image"),
    (["--port", "1,2,3"], 2, "bad --port"),
])
def test_tip_errors(images, capsys, args, code, message):
    d, pair = images
    base = {"--frame": str(d / "frame.png"), "--reference": str(d / "ref.png"),
            "--port": f"{pair.port_px[0]},{pair.port_px[1]}"}
    for k, v in zip(args[::2], args[1::2]):
        base[k] = v.format(d=d)
    argv = [x for kv in base.items() for x in kv]
    got, out, err = run(capsys, "tip", *argv)
    assert got == code
    assert out == ""
    assert message in err and len(err.strip().splitlines()) == 1


def test_radius_rejects_a_bad_scale(images, capsys):
    d, pair = images
    code, _, err = run(capsys, "radius", "--frame", str(d / "frame.png"), "--reference", str(d / "ref.png"),
                       "--port", f"{pair.port_px[0]},{pair.port_px[1]}", "--mm-per-px", "0")
    assert code == 2 and "bad --mm-per-px '0'" in err


def test_calibrate_writes_a_loadable_yaml(tmp_path, capsys):
    h = np.array([[1 / S, 0.0, 150.0], [0.0, 1 / S, 100.0], [0.0, 0.0, 1.0]])
    cv2.imwrite(str(tmp_path / "board.png"), render_checkerboard(h, (9, 6), 10.0, seed=9))
    out_yaml = tmp_path / "camera.yaml"
    code, out, err = run(capsys, "calibrate", "--checkerboard", str(tmp_path / "board.png"),
                         "--square-mm", "10", "--pattern", "9x6", "--out", str(out_yaml),
                         "--origin-mm", "-5,2", "--json")
    assert code == 0, err
    data = json.loads(out)
    assert data["points"] == 54 and data["residual_px"] < 0.1
    assert data["mm_per_px"] == pytest.approx(S, rel=1e-3)
    cal = CameraCalibration.load_yaml(out_yaml)
    assert cal.px_to_mm([150.0, 100.0]) == pytest.approx([-5.0, 2.0], abs=0.03)


@pytest.mark.parametrize("extra,code,message", [
    (["--pattern", "9by6"], 2, "bad --pattern"),
    (["--square-mm", "-3"], 2, "bad --square-mm"),
    (["--checkerboard", "{d}/nothing.png"], 2, "cannot read image"),
    (["--checkerboard", "{d}/grey.png"], 3, "no 9x6 checkerboard found"),
])
def test_calibrate_errors(tmp_path, capsys, extra, code, message):
    cv2.imwrite(str(tmp_path / "grey.png"), np.full((480, 640), 128, np.uint8))
    base = {"--checkerboard": str(tmp_path / "grey.png"), "--square-mm": "5",
            "--out": str(tmp_path / "c.yaml")}
    for k, v in zip(extra[::2], extra[1::2]):
        base[k] = v.format(d=tmp_path)
    got, _, err = run(capsys, "calibrate", *[x for kv in base.items() for x in kv])
    assert got == code and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "c.yaml").exists()
