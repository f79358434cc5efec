"""``needlerig demo``: the whole procedure on the emulated rig, through the real serial code.

Starts the emulator (``sim:`` section of the config) on a pty with a stepped simulated clock
(fast: simulated time only passes when the controller waits), runs every phase of the state
machine automatically, prints progress phase by phase and ends with the report table.
Without ``--target`` it reaches the paper's Example 1 targets (89.1, 68.2) and (102.4, 64.0).

The disturbance flags override the sim config: ``--true-radius`` (the needle's real radius),
``--nominal-radius`` (what the rig believes before calibration), ``--placement-sigma`` /
``--angle-sigma`` (port and angle placement errors, standard deviations) and
``--curvature-noise`` (relative curvature noise). ``--json FILE`` writes the keys listed in
issue 6 (+ ``camera``: the measured camera's rms_px, rms_mm, poses); ``--out DIR`` the overlays
of each phase, the plan plot, camera.yaml and the journal.

The camera (issue 11): the emulated camera is made imperfect by ``--camera-tilt-deg`` (2.0),
``--camera-rotation-deg`` (0.7), ``--camera-k1`` (-0.05) and ``--camera-scale-error`` (1.5 %:
the true mm/px above the nominal), with a slow illumination drift and flicker; all four zero is
the ideal camera. The controller is told none of it: the demo runs the camera-calibration phase
first (the board poses of the config's ``camera.board``). Beads mark the targets (``--target``
places one at each, true tissue mm); ``--targets-from image`` (default) makes the controller
use the beads it detects, in the order of tissue x, and ``mm`` gives it the positions.
Exit 0 when every target was reached and the needle withdrawn, 1 otherwise, 2 for bad input.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from needlerig.cli import parse_numbers
from needlerig.errors import CommandError
from needlerig.jsonable import to_jsonable

EXAMPLE_1_TARGETS_MM: tuple[tuple[float, float], ...] = ((89.1, 68.2), (102.4, 64.0))
#: the embedded default: the emulated rig's config shipped inside the package
#: (examples/sim.yaml in the repository is a link to it)
_DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "data" / "sim.yaml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=str(_DEFAULT_CONFIG), metavar="YAML",
                   help="rig config with a sim: section (default: the embedded emulated rig, "
                        "examples/sim.yaml)")
    p.add_argument("--target", action="append", nargs="+", metavar="X,Y",
                   help="target in tissue mm (repeatable; default: the paper's Example 1)")
    p.add_argument("--open-loop", action="store_true", help="the paper's open loop (no re-planning)")
    p.add_argument("--seed", type=int, default=None, help="seed of the emulated needle and camera")
    p.add_argument("--json", metavar="FILE", help="write the report as JSON")
    p.add_argument("--out", metavar="DIR", help="write overlays, plots and the journal here")
    p.add_argument("--true-radius", type=float, metavar="MM", help="the needle's real radius of curvature")
    p.add_argument("--nominal-radius", type=float, metavar="MM",
                   help="the radius the rig believes before calibration")
    p.add_argument("--placement-sigma", type=float, metavar="MM",
                   help="port placement error (standard deviation)")
    p.add_argument("--angle-sigma", type=float, metavar="DEG",
                   help="insertion angle error (standard deviation)")
    p.add_argument("--curvature-noise", type=float, metavar="SIGMA", help="relative curvature noise")
    p.add_argument("--obstacle", action="append", metavar="SPEC",
                   help="an inclusion in the gel the needle must keep clear of (true tissue mm), also "
                        "given to the procedure: circle:X,Y,R or polygon:X1,Y1,X2,Y2,X3,Y3[,...] (repeat)")
    p.add_argument("--clearance", type=float, metavar="MM",
                   help="smallest distance from the track to any obstacle (mm; default: the config's, 1.0)")
    p.add_argument("--camera-tilt-deg", type=float, default=2.0, metavar="DEG",
                   help="the emulated camera's tilt from overhead (default 2.0)")
    p.add_argument("--camera-rotation-deg", type=float, default=0.7, metavar="DEG",
                   help="the emulated camera's rotation in the image (default 0.7)")
    p.add_argument("--camera-k1", type=float, default=-0.05, metavar="K1",
                   help="the emulated lens's radial distortion k1 (default -0.05)")
    p.add_argument("--camera-scale-error", type=float, default=1.5, metavar="PCT",
                   help="the true mm/px this many percent above the nominal (default 1.5)")
    p.add_argument("--targets-from", choices=("mm", "image"), default="image",
                   help="image (default): the controller uses the beads it detects; mm: it is given "
                        "the target positions")
    p.add_argument("--quiet", action="store_true", help="print only the report table")


def _targets(args: argparse.Namespace, config: Any) -> tuple[tuple[float, float], ...]:
    if args.target:
        flat = [t for group in args.target for t in group]
        return tuple(tuple(parse_numbers(t, count=2, name="--target")) for t in flat)  # type: ignore[misc]
    return tuple(config.procedure.targets_mm) or EXAMPLE_1_TARGETS_MM


def run(args: argparse.Namespace) -> int:
    from needlerig.errors import ConfigError, RigError
    from needlerig.procedure.emulated import (
        CameraErrors,
        Disturbances,
        apply_camera,
        apply_disturbances,
        run_on_emulator,
    )
    from needlerig.rig_config import load_rig_config

    path = Path(args.config)
    try:
        config = load_rig_config(path)
    except ConfigError as exc:
        raise CommandError(str(exc), 2) from None
    if config.sim is None:
        raise CommandError(f"{path}: no sim: section (needlerig demo runs on the emulated rig)", 2)
    for name in ("true_radius", "nominal_radius", "placement_sigma", "angle_sigma", "curvature_noise"):
        v = getattr(args, name)
        if v is not None and (v != v or v < 0 or (name.endswith("radius") and v <= 0)):
            raise CommandError(f"bad --{name.replace('_', '-')} {v!r}: must be a number > 0"
                               + ("" if name.endswith("radius") else " or 0"), 2)
    targets = _targets(args, config)
    try:
        config = apply_disturbances(config, Disturbances(args.true_radius, args.placement_sigma,
                                                         args.angle_sigma, args.curvature_noise, args.seed))
    except ValueError as exc:
        raise CommandError(f"bad disturbance: {exc}", 2) from None
    changes: dict[str, Any] = {"closed_loop": not args.open_loop}
    if args.nominal_radius is not None:
        changes["nominal_radius_mm"] = args.nominal_radius
    config = _with_obstacles(config, args)
    config = config.with_procedure(**changes)
    problem = _target_problem(config, targets)
    if problem:
        raise CommandError(f"bad --target: {problem}", 2)
    for name in ("camera_tilt_deg", "camera_rotation_deg", "camera_k1", "camera_scale_error"):
        v = getattr(args, name)
        if not math.isfinite(v):
            raise CommandError(f"bad --{name.replace('_', '-')} {v!r}: must be a finite number", 2)
    errors = CameraErrors(args.camera_tilt_deg, args.camera_rotation_deg, args.camera_k1,
                          args.camera_scale_error)
    try:
        config = apply_camera(config, errors, beads_mm=targets)
    except ValueError as exc:
        raise CommandError(f"bad camera: {exc}", 2) from None
    out = Path(args.out) if args.out else None
    say = (lambda text: None) if args.quiet else (lambda text: print(text, flush=True))
    if not args.quiet:
        n = config.sim.needle
        print(f"emulated rig: true radius {n.true_radius_mm:g} mm, "
              f"nominal {config.procedure.nominal_radius_mm:g} mm, "
              f"placement sigma {n.placement_sigma_x_mm:g} mm / {n.placement_sigma_angle_deg:g} deg, "
              f"curvature noise {n.curvature_noise_rel:g}; "
              f"{'closed' if config.procedure.closed_loop else 'open'} loop", flush=True)
        cam = ("ideal camera" if errors.ideal else
               f"camera tilted {errors.tilt_deg:g} deg, rotated {errors.rotation_deg:g} deg, "
               f"k1 {errors.k1:g}, "
               f"scale {errors.scale_error_pct:+g} %, illumination drift and flicker")
        print(f"emulated camera: {cam} (the controller calibrates it: camera calibration "
              f"{config.camera.calibration.kind}); beads at the targets, targets from {args.targets_from}",
              flush=True)
    try:
        report, _, _ = run_on_emulator(config, targets_mm=targets, out_dir=out,
                                       journal_path=None if out is None else out / "journal.jsonl",
                                       progress=say, targets_from=args.targets_from)
    except (RigError, OSError) as exc:
        raise CommandError(f"demo failed: {exc}", 1) from None
    print(report.table())
    if config.sim.inclusions:
        c = report.min_clearance_mm
        print(f"obstacles: {len(config.sim.inclusions)}, contacts {report.obstacle_contacts}, smallest true "
              f"clearance {'-' if c is None else f'{c:.2f} mm'}")
    if out is not None:  # the run record: run.json, report.json, config.yaml next to the journal and overlays
        from needlerig.procedure.runs import write_run

        try:
            write_run(out, report, config, source="demo")
        except OSError as exc:
            raise CommandError(f"cannot write the run record in {out}: {exc.strerror or exc}", 1) from None
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(to_jsonable(report.to_json_dict()), indent=2) + "\n",
                                       encoding="utf-8")
        except OSError as exc:
            raise CommandError(f"cannot write --json {args.json}: {exc.strerror or exc}", 1) from None
    if out is not None and not args.quiet:
        print(f"overlays, plots and journal in {out}/", file=sys.stderr)
    return 0 if report.complete else 1


def _with_obstacles(config: Any, args: argparse.Namespace) -> Any:
    """``--obstacle``: inclusions in the emulated gel and the same regions for the procedure to keep
    clear of (on a real rig the operator knows them from imaging); ``--clearance``."""
    from dataclasses import replace

    from needlerig.cli import parse_obstacle_spec
    from needlerig.tissue import ObstacleConfig, obstacle_problem

    specs = [parse_obstacle_spec(o) for o in args.obstacle or []]
    clearance = config.procedure.clearance_mm if args.clearance is None else args.clearance
    problem = obstacle_problem(specs, clearance)
    if problem is not None:
        raise CommandError(f"bad --obstacle/--clearance: {problem}", 2)
    if not specs and args.clearance is None:
        return config
    shapes = tuple(ObstacleConfig(circle=tuple(s["circle"])) if "circle" in s
                   else ObstacleConfig(polygon=tuple(tuple(v) for v in s["polygon"])) for s in specs)
    config = config.with_sim(replace(config.sim, inclusions=config.sim.inclusions + shapes))
    return config.with_procedure(obstacles=config.procedure.obstacles + shapes, clearance_mm=clearance)


def _target_problem(config: Any, targets: Any) -> str | None:
    """The procedure's own target check (needlerig.tissue), with the radius believed before calibration."""
    from needlerig.tissue import obstacle_problem, target_problem

    p = config.procedure
    return (target_problem(targets, p.phantom, entry_range_mm=tuple(p.entry_range_mm),
                           radius_mm=p.nominal_radius_mm)
            or obstacle_problem(p.obstacles, p.clearance_mm, targets))
