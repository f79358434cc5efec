"""`needlerig plan` with obstacles: --obstacle, --clearance, --radius-tolerance, targets files,
the JSON keys, plots and the exit codes (2: bad input, 3: infeasible)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.support.needle_model import assert_plan_hits, sampled_clearance

ROOT = Path(__file__).resolve().parents[2]
T3 = ["--target", "60,40", "--target", "95,70", "--target", "130,55", "--radius", "150",
      "--entry-range", "-50,200"]
DISC = "circle:80,50,5"
NOTCH = "polygon:40,24,50,22,52,32,46,28,38,33"


def run(*args):
    return subprocess.run([sys.executable, "-m", "needlerig", "plan", *args], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


def as_json(r):
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_json_clearance_keys_and_default_clearance():
    d = as_json(run(*T3, "--obstacle", DISC, "--json"))
    assert_plan_hits(d)
    # default clearance 1 mm; the optimum sits on the clearance boundary
    assert d["min_clearance_mm"] == pytest.approx(1.0, abs=1e-6)
    assert d["worst_clearance_mm"] == d["min_clearance_mm"]
    sampled, _ = sampled_clearance(d, [{"circle": [80, 50, 5]}], spacing_mm=0.02)
    assert sampled == pytest.approx(d["min_clearance_mm"], abs=0.011)
    free = as_json(run(*T3, "--json"))
    assert free["min_clearance_mm"] is None and free["worst_clearance_mm"] is None
    assert d["tissue_damage_mm"] > free["tissue_damage_mm"]


def test_polygon_clearance_and_negative_coordinates():
    # a polygon with negative coordinates (above the surface and left of the port range) parses
    d = as_json(run(*T3, "--obstacle", NOTCH, "--obstacle", "polygon:-30,-5,-20,-5,-25,-1",
                    "--obstacle", "circle:-40.5,-3,1", "--clearance", "2.5", "--json"))
    assert_plan_hits(d)
    assert d["min_clearance_mm"] >= 2.5 - 1e-6
    obstacles = [{"polygon": [[40, 24], [50, 22], [52, 32], [46, 28], [38, 33]]},
                 {"polygon": [[-30, -5], [-20, -5], [-25, -1]]}, {"circle": [-40.5, -3, 1]}]
    assert sampled_clearance(d, obstacles, spacing_mm=0.02)[0] >= 2.5 - 1e-6


def test_radius_tolerance_percent():
    d0 = as_json(run(*T3, "--obstacle", DISC, "--json"))
    d5 = as_json(run(*T3, "--obstacle", DISC, "--radius-tolerance", "5", "--json"))
    assert d5["tissue_damage_mm"] >= d0["tissue_damage_mm"] - 1e-9
    assert 1.0 - 1e-6 <= d5["worst_clearance_mm"] <= d5["min_clearance_mm"]
    for r in np.linspace(142.5, 157.5, 16):
        dist, low = sampled_clearance(d5, [{"circle": [80, 50, 5]}], radius_mm=float(r), spacing_mm=0.05)
        assert dist >= 1.0 - 1e-6 and low >= -1e-6


def test_targets_file_with_obstacles_and_plots(tmp_path):
    cost, overlay = tmp_path / "cost.png", tmp_path / "plan.png"
    r = run("--targets-file", str(ROOT / "examples/targets/obstacles.yaml"), "--json", "--plot", str(cost),
            "--overlay", str(overlay))
    d = as_json(r)
    assert d["min_clearance_mm"] >= 1.5 - 1e-6  # clearance_mm: 1.5 from the file
    assert cost.read_bytes()[:4] == b"\x89PNG" and overlay.read_bytes()[:4] == b"\x89PNG"
    free = as_json(run("--targets-file", str(ROOT / "examples/targets/three-targets.yaml"), "--entry-range",
                       "-50,200", "--json"))
    assert d["tissue_damage_mm"] > free["tissue_damage_mm"] + 10.0  # the obstacles change the plan
    # --clearance on the command line wins over the file's
    d2 = as_json(run("--targets-file", str(ROOT / "examples/targets/obstacles.yaml"), "--clearance", "0.5",
                     "--json"))
    assert d2["tissue_damage_mm"] <= d["tissue_damage_mm"] + 1e-9


def test_table_shows_clearance():
    r = run(*T3, "--obstacle", DISC)
    assert r.returncode == 0 and "clearance to obstacles" in r.stdout and "1.000 mm" in r.stdout


@pytest.mark.parametrize("args, text", [
    (["--obstacle", "circle:80,50"], "--obstacle"),
    (["--obstacle", "square:1,2,3"], "--obstacle"),
    (["--obstacle", "circle:a,b,c"], "--obstacle"),
    (["--obstacle", "polygon:1,2,3,4"], "3 or more"),
    (["--obstacle", "polygon:1,2,3,4,5"], "3 or more"),
    (["--obstacle", "polygon:0,0,20,20,20,0,0,21"], "cross"),
    (["--obstacle", "circle:80,50,-1"], "radius"),
    (["--obstacle", "circle:60,42,5"], "P1 = (60, 40) lies inside obstacle O1"),
    (["--obstacle", "circle:60,46.5,5.8"], "within the 1 mm clearance of obstacle O1"),
    (["--obstacle", DISC, "--clearance", "-1"], "clearance"),
    (["--obstacle", DISC, "--clearance", "nan"], "clearance"),
    (["--radius-tolerance", "-5"], "--radius-tolerance"),
    (["--radius-tolerance", "60"], "--radius-tolerance"),
])
def test_bad_input_exits_2_with_one_line(args, text):
    r = run(*T3, *args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert text in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("content, text", [
    ("targets_mm: [[60, 40]]\nradius_mm: 150\nobstacles: [{circle: [1, 2]}]\n", "obstacles[0]"),
    ("targets_mm: [[60, 40]]\nradius_mm: 150\nobstacles: [{blob: [1, 2, 3]}]\n", "unknown obstacle kind"),
    ("targets_mm: [[60, 40]]\nradius_mm: 150\nobstacles: [{polygon: [[0, 0], [1, 1]]}]\n", "at least 3"),
    ("targets_mm: [[60, 40]]\nradius_mm: 150\nclearance_mm: -2\nobstacles: [{circle: [0, 50, 1]}]\n",
     "clearance"),
])
def test_bad_targets_file_exits_2(tmp_path, content, text):
    f = tmp_path / "t.yaml"
    f.write_text(content)
    r = run("--targets-file", str(f))
    assert r.returncode == 2 and text in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_infeasible_exits_3_naming_target_and_obstacle():
    r = run("--target", "60,40", "--radius", "150", "--obstacle", DISC,
            "--obstacle", "polygon:-600,20,600,20,600,30,-600,30")
    assert r.returncode == 3, (r.stdout, r.stderr)
    line = r.stderr.strip()
    assert len(line.splitlines()) == 1 and "no feasible plan" in line
    assert "P1" in line and "O2" in line and "polygon" in line
