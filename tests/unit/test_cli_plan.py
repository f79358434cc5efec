"""`needlerig plan`: the JSON contract, exit codes and one-line errors."""
import json
import subprocess
import sys

import pytest

from tests.support.needle_model import assert_plan_hits

KEYS = ["radius_mm", "targets_mm", "order", "entry_mm", "insertion_angle_deg", "initial_bevel",
        "turning_points_mm", "steps", "tissue_damage_mm", "min_clearance_mm", "worst_clearance_mm"]


def run(*args):
    return subprocess.run([sys.executable, "-m", "needlerig", "plan", *args], capture_output=True, text=True,
                          timeout=120)


def test_json_shape_example_1():
    r = run("--radius", "157", "--target", "89.1,68.2", "--target", "102.4,64.0", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert list(d) == KEYS
    assert d["min_clearance_mm"] is None and d["worst_clearance_mm"] is None  # no obstacles
    assert d["order"] == [1, 2] and d["initial_bevel"] == "left"
    assert round(d["entry_mm"][0], 2) == 109.41 and d["entry_mm"][1] == 0.0
    assert [s["op"] for s in d["steps"]] == ["insert", "retract", "rotate", "insert"]
    assert d["steps"][0]["target"] == 1 and d["steps"][2] == {"op": "rotate", "angle_deg": 180}
    assert_plan_hits(d)


def test_fixed_order_negative_range_and_files(tmp_path):
    cost, overlay = tmp_path / "cost.png", tmp_path / "plan.png"
    r = run("--radius", "124.8", "--target", "102.4,61.0", "--target", "128.8,68.7", "--order", "2,1",
            "--bevel", "right", "--entry-range", "-50,150", "--json", "--plot", str(cost),
            "--overlay", str(overlay))
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["order"] == [2, 1]
    assert cost.read_bytes()[:4] == b"\x89PNG" and overlay.read_bytes()[:4] == b"\x89PNG"


def test_table_output():
    r = run("--radius", "157", "--target", "89.1,68.2", "--target", "102.4,64.0")
    assert r.returncode == 0
    assert "total tissue damage" in r.stdout and "111.701 mm" in r.stdout


@pytest.mark.parametrize(
    "args, code, text",
    [
        (["--radius", "157", "--target", "89.1;68.2"], 2, "--target"),
        (["--radius", "0", "--target", "1,2"], 2, "radius"),
        (["--radius", "nan", "--target", "1,2"], 2, "radius"),
        (["--radius", "100", "--target", "1,2", "--entry-range", "5,1"], 2, "entry range"),
        (["--radius", "100", "--target", "1,2", "--order", "1,1"], 2, "order"),
        (["--radius", "10", "--target", "100,50"], 3, "no feasible plan"),
        (["--target", "1,2"], 2, "radius"),
    ],
)
def test_errors_are_one_line(args, code, text):
    r = run(*args)
    assert r.returncode == code
    assert text in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_targets_file(tmp_path):
    f = tmp_path / "t.yaml"
    f.write_text("radius_mm: 157\ntargets_mm: [[89.1, 68.2], [102.4, 64.0]]\n")
    r = run("--targets-file", str(f), "--json")
    assert r.returncode == 0, r.stderr
    assert round(json.loads(r.stdout)["tissue_damage_mm"], 1) == 111.7
    f.write_text("radius_mm: 157\ntargetz: []\n")
    r = run("--targets-file", str(f))
    assert r.returncode == 2 and "targetz" in r.stderr
