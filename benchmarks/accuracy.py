"""Accuracy of the whole procedure on the emulated rig in three worlds: ideal, realistic, harsh.

Seeded procedures, each with random targets (a bead marks each; the controller is told neither
the camera nor the targets: it calibrates the camera with the board, 7 poses, and aims at the
beads it detects), run through the real serial client code (tmclsim://) on a stepped clock:

* ideal: the ideal camera, the ideal gel (no torsion, no push, no curvature field); 3 targets,
  true radius 5-10 % off the nominal, placement sigma 0.5 mm / 0.33 deg, curvature noise 0.01.
* realistic: as ideal, plus the gel (issue 21: the tip's roll lags the hub's by up to 45 deg at
  100 mm in the gel, drawn per seed; beads pushed ~1 mm; a 3 % curvature field) and a camera drawn
  per seed: tilt 0..3 deg, rotation +-1.5 deg, k1 -0.12..0.03, k2 +-0.05, scale +-2 %, light
  drift 0..0.05 and flicker 0..0.008; the needle and the beads 3 mm below the gel's surface, seen
  through it (issue 20: the controller is told the depth, ``--operator-depth-mm``), the board
  laid off by 0.5 mm / 0.5 deg at each pose, and every frame delivered as a network or UVC camera
  delivers it: JPEG (quality 95, colour at half resolution).
* harsh (a new user's rig): the realistic gel, a camera with tilt 0..5 deg, rotation +-3 deg,
  k1 -0.2..0.1, scale +-4 %; placement sigma 1 mm / 0.7 deg, curvature noise 0.02, the radius
  5-12 % off the nominal; 2 or 3 targets; the needle plane and the board as in realistic.

Errors are 3D distances from each TRUE bead, where it was when the tip arrived (the tip pushes
it), to the TRUE tip (out of the plane too: the beads lie in it); extra damage is the executed
insertion length beyond the plan's, as % of the plan's. ``--no-torsion-compensation`` runs the
same procedures with the controller's torsion compensation off (what it is worth).

SEEDS: the controller's constants were tuned on seeds 0-99 only; the figures in README and the
commit messages are on seeds 5000-5099 (the default), never used while writing or tuning.

    .venv/bin/python benchmarks/accuracy.py                       # seeds 5000-5099, all worlds
    .venv/bin/python benchmarks/accuracy.py --seeds 0-9 --world realistic --jobs 1
    .venv/bin/python benchmarks/accuracy.py --seeds 0-9 --world realistic --no-torsion-compensation
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

NOMINAL_RADIUS_MM = 60.0
PAPER_OPEN_LOOP_MM = (0.43, 2.73)
#: the realistic and harsh worlds' gel and board (issue 20): the needle and the beads this deep below
#: the gel's surface (n 1.34, the operator's config says the same depth), the board laid off by these
GEL_DEPTH_MM = 3.0
#: the realistic and harsh worlds' frames reach the controller as a network or UVC camera's do:
#: JPEG (colour at half resolution), at the emulator's stream's quality
JPEG_QUALITY = 95
BOARD_SIGMA_MM = 0.5
BOARD_SIGMA_DEG = 0.5
#: the seeds reported (never used to tune a constant); tuning: seeds 0-99
REPORT_SEEDS = range(5000, 5100)
QUICK_SEEDS = range(5000, 5005)
WORLDS = ("ideal", "realistic", "harsh")
#: per world: radius off the nominal (fraction range), placement sigma mm, angle sigma deg,
#: curvature noise, target counts
WORLD_NEEDLE = {
    "ideal": ((0.05, 0.10), 0.5, 0.33, 0.01, (3,)),
    "realistic": ((0.05, 0.10), 0.5, 0.33, 0.01, (3,)),
    "harsh": ((0.05, 0.12), 1.0, 0.7, 0.02, (2, 3)),
}
#: per world: camera error ranges (tilt deg 0..a, rotation +-deg, k1 (lo, hi), k2 +-, scale +-%,
#: light drift 0..a, flicker 0..a); None: the ideal camera
WORLD_CAMERA = {
    "ideal": None,
    "realistic": (3.0, 1.5, (-0.12, 0.03), 0.05, 2.0, 0.05, 0.008),
    "harsh": (5.0, 3.0, (-0.2, 0.1), 0.0, 4.0, 0.05, 0.008),
}


def random_case(seed: int, world: str = "realistic", nominal_mm: float = NOMINAL_RADIUS_MM) -> dict:
    """Targets, needle disturbances, camera and gel of procedure ``seed`` in ``world`` (deterministic)."""
    from needlerig.errors import PlanError
    from needlerig.planner import Constraints, plan

    (off_lo, off_hi), place_mm, angle_deg, noise, counts = WORLD_NEEDLE[world]
    rng = np.random.default_rng(10_000 + seed)
    off = rng.uniform(off_lo, off_hi) * rng.choice([-1.0, 1.0])
    n = int(rng.choice(counts))
    while True:
        targets = [(float(rng.uniform(70.0, 150.0)), float(rng.uniform(35.0, 95.0))) for _ in range(n)]
        if min(math.dist(a, b) for i, a in enumerate(targets) for b in targets[i + 1:]) < 8.0:
            continue
        try:
            plan(targets, nominal_mm * (1 + off), entry_range_mm=(20.0, 230.0),
                 constraints=Constraints(entry_range_mm=(20.0, 230.0), max_depth_mm=140.0,
                                         min_turn_depth_mm=2.0))
        except PlanError:
            continue
        break
    cam = WORLD_CAMERA[world]
    camera = None
    if cam is not None:
        crng = np.random.default_rng([20_000, seed])
        tilt, rot, (k1lo, k1hi), k2, scale, drift, flicker = cam
        camera = {"tilt_deg": float(crng.uniform(0.0, tilt)), "rotation_deg": float(crng.uniform(-rot, rot)),
                  "k1": float(crng.uniform(k1lo, k1hi)), "k2": float(crng.uniform(-k2, k2)) if k2 else 0.0,
                  "scale_error_pct": float(crng.uniform(-scale, scale)),
                  "illumination_drift": float(crng.uniform(0.0, drift)),
                  "flicker": float(crng.uniform(0.0, flicker))}
    return {"targets": targets, "true_radius_mm": nominal_mm * (1 + off), "nominal_radius_mm": nominal_mm,
            "seed": seed, "world": world, "placement_sigma_mm": place_mm, "angle_sigma_deg": angle_deg,
            "curvature_noise": noise, "camera": camera, "gel": world != "ideal"}


def build_config(case: dict, *, torsion_compensation: bool = True, correction: dict | None = None,
                 closed_loop: bool = True, operator_depth_mm: float = GEL_DEPTH_MM):
    """The RigConfig of ``case`` (the emulator's world and the controller's settings)."""
    from needlerig.procedure.emulated import CameraErrors, Disturbances, apply_camera, apply_disturbances
    from needlerig.rig_config import load_rig_config
    from needlerig.sim_firmware.config import GelConfig, camera_with_errors, realistic_gel

    config = load_rig_config(Path(__file__).resolve().parents[1] / "examples" / "sim.yaml")
    config = apply_disturbances(config, Disturbances(true_radius_mm=case["true_radius_mm"],
                                                     placement_sigma_mm=case["placement_sigma_mm"],
                                                     angle_sigma_deg=case["angle_sigma_deg"],
                                                     curvature_noise=case["curvature_noise"],
                                                     seed=case["seed"]))
    sim = config.sim
    cam = case["camera"]
    if cam is not None:
        camera = camera_with_errors(sim.camera, cam["tilt_deg"], cam["rotation_deg"], cam["k1"],
                                    cam["scale_error_pct"], illumination_drift=cam["illumination_drift"],
                                    flicker=cam["flicker"])
        sim = replace(sim, camera=replace(camera, k2=cam["k2"]))
    gel = realistic_gel(case["seed"]) if case["gel"] else GelConfig()
    config = config.with_sim(replace(sim, gel=gel, faults=replace(sim.faults, seed=case["seed"])))
    config = apply_camera(config, CameraErrors(0.0, 0.0, 0.0, 0.0), beads_mm=case["targets"])
    if case["world"] != "ideal":
        config = realistic_gel_and_board(config, case["seed"], operator_depth_mm)
    config = config.with_procedure(closed_loop=closed_loop, nominal_radius_mm=case["nominal_radius_mm"])
    changes = dict(correction or {})
    if not torsion_compensation:
        changes["torsion_compensation"] = False
    if changes:
        config = config.with_procedure(correction=replace(config.procedure.correction, **changes))
    return config


def realistic_gel_and_board(config, seed: int, operator_depth_mm: float = GEL_DEPTH_MM):
    """The needle plane GEL_DEPTH_MM below the surface (the emulator sees it through the gel; the
    controller is told ``operator_depth_mm``, as an operator measures the mould) and the board laid
    with BOARD_SIGMA_MM / BOARD_SIGMA_DEG errors at every pose (seeded per procedure)."""
    sim = config.sim
    board = replace(sim.camera.board, placement_sigma_mm=BOARD_SIGMA_MM, angle_sigma_deg=BOARD_SIGMA_DEG,
                    placement_seed=seed)
    phantom = replace(sim.phantom, needle_plane_depth_mm=GEL_DEPTH_MM, refractive_index=1.34)
    sim = replace(sim, phantom=phantom, camera=replace(sim.camera, board=board, jpeg_quality=JPEG_QUALITY))
    cam = config.camera
    cal = replace(cam.calibration, needle_plane_depth_mm=operator_depth_mm, refractive_index=1.34)
    return replace(config.with_sim(sim), camera=replace(cam, calibration=cal))


def run_case(case: dict, torsion_compensation: bool = True, correction: dict | None = None,
             closed_loop: bool = True, operator_depth_mm: float = GEL_DEPTH_MM) -> dict:
    from needlerig.procedure.emulated import run_on_emulator

    config = build_config(case, torsion_compensation=torsion_compensation, correction=correction,
                          closed_loop=closed_loop, operator_depth_mm=operator_depth_mm)
    t0 = time.perf_counter()
    try:
        report, proc, sim = run_on_emulator(config, targets_mm=case["targets"], transport="inprocess",
                                            targets_from="image")
    except Exception as exc:  # a failed procedure is a result, not a crash of the benchmark
        return {"ok": False, "reason": f"{type(exc).__name__}: {exc}", "errors": [], "z": [],
                "wall_s": time.perf_counter() - t0}
    ok = report.complete and len(report.targets) == len(case["targets"])
    return {"ok": ok, "reason": report.fault_reason,
            "errors": [t.error_mm for t in report.targets if t.error_mm is not None],
            "z": [abs(t.true_z_mm) for t in report.targets if t.error_mm is not None],
            "turns": report.turns, "extra_turns": report.extra_turns,
            "damage_mm": report.tissue_damage_mm, "planned_damage_mm": report.planned_damage_mm,
            "camera_rms_px": None if report.camera is None else report.camera["rms_px"],
            "lag_deg_at_100mm": config.sim.gel.torsion_lag_deg_at_100mm,
            "targets": len(report.targets), "reentries": report.reentries, "seed": case.get("seed"),
            "wall_s": time.perf_counter() - t0}


def _job(args: tuple[dict, bool, dict, bool, float]) -> dict:
    return run_case(*args)


def summarise(name: str, results: list[dict]) -> str:
    errs = [e for r in results for e in r["errors"]]
    ok = sum(1 for r in results if r["ok"])
    if not errs:
        return f"{name:<26} no target reached ({len(results) - ok} procedures failed)"
    done = [r for r in results if r["ok"]]
    extra = sum(r.get("extra_turns", 0) for r in done)
    pct = [100.0 * (r["damage_mm"] - r["planned_damage_mm"]) / r["planned_damage_mm"]
           for r in done if r.get("planned_damage_mm")]
    mm = [r["damage_mm"] - r["planned_damage_mm"] for r in done if r.get("planned_damage_mm")]
    zs = [z for r in results for z in r["z"]]
    return (f"{name:<26} {ok:>3}/{len(results)} complete  3D error max {max(errs):6.3f}  median "
            f"{statistics.median(errs):6.3f}  p95 {float(np.percentile(errs, 95)):6.3f} mm  "
            f"(|z| max {max(zs):.3f})  turns {statistics.fmean([r['turns'] for r in done] or [0]):.2f} "
            f"(+{extra / max(ok, 1):.2f} by correction)  extra damage "
            f"{statistics.fmean(pct) if pct else 0.0:5.2f} % ({statistics.fmean(mm) if mm else 0.0:.2f} mm)"
            + "".join(f"  re-entered: seed(s) {', '.join(str(r.get('seed')) for r in again)}"
                      for again in [[r for r in results if r.get("reentries")]] if again))


def _seeds(text: str) -> range:
    try:
        lo, _, hi = text.partition("-")
        return range(int(lo), int(hi or lo) + 1)
    except ValueError:
        raise SystemExit(f"bad --seeds {text!r}: expected A-B (e.g. 5000-5099)") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=_seeds, default=None, metavar="A-B",
                    help=f"seeds A..B (default {REPORT_SEEDS[0]}-{REPORT_SEEDS[-1]}; tune on 0-99 only)")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--world", choices=WORLDS, action="append", help="world (repeatable; default all)")
    ap.add_argument("--no-torsion-compensation", action="store_true",
                    help="the controller does not compensate the tip's roll lag (what it costs)")
    ap.add_argument("--quick", action="store_true", help=f"seeds {QUICK_SEEDS[0]}-{QUICK_SEEDS[-1]} only")
    ap.add_argument("--radius", type=float, default=NOMINAL_RADIUS_MM, metavar="MM",
                    help=f"nominal radius (default {NOMINAL_RADIUS_MM:g}; the paper's needle: 150)")
    ap.add_argument("--loop", choices=("closed", "open"), action="append",
                    help="loop (repeatable; default closed)")
    ap.add_argument("--lead-mm", type=float, default=None,
                    help="override procedure.correction.lead_mm (tuning: on seeds 0-99 only)")
    ap.add_argument("--margin-mm", type=float, default=None,
                    help="override procedure.correction.margin_mm (tuning: on seeds 0-99 only)")
    ap.add_argument("--operator-depth-mm", type=float, default=GEL_DEPTH_MM, metavar="MM",
                    help=f"the needle plane's depth the controller is told in the realistic and harsh "
                         f"worlds (default {GEL_DEPTH_MM:g}, theirs; 0: not handled)")
    args = ap.parse_args(argv)
    if args.jobs < 1:
        raise SystemExit(f"bad --jobs {args.jobs}: must be >= 1")
    seeds = args.seeds or (QUICK_SEEDS if args.quick else REPORT_SEEDS)
    loops = args.loop or ["closed"]
    worlds = args.world or list(WORLDS)
    comp = not args.no_torsion_compensation
    print(f"accuracy on the emulated rig (nominal radius {args.radius:g} mm): seeds {seeds[0]}-{seeds[-1]} "
          f"({len(seeds)} procedures per world){'' if comp else ', torsion compensation OFF'}; "
          f"realistic/harsh: needle plane {GEL_DEPTH_MM:g} mm deep in the gel (the controller told "
          f"{args.operator_depth_mm:g}), board laid off by {BOARD_SIGMA_MM:g} mm / {BOARD_SIGMA_DEG:g} deg; "
          "targets = the beads the controller detects; errors: 3D, true bead (when the tip arrived) to "
          "true tip", flush=True)
    t_all = time.perf_counter()
    correction = {k: v for k, v in (("lead_mm", args.lead_mm), ("margin_mm", args.margin_mm))
                  if v is not None}
    for world, loop in [(w, lp) for w in worlds for lp in loops]:
        cases = [random_case(seed, world, args.radius) for seed in seeds]
        jobs = [(c, comp, correction, loop == "closed", args.operator_depth_mm) for c in cases]
        t0 = time.perf_counter()
        if args.jobs > 1:
            with ProcessPoolExecutor(args.jobs) as pool:
                results = list(pool.map(_job, jobs))
        else:
            results = [_job(j) for j in jobs]
        wall = time.perf_counter() - t0
        print(summarise(f"{world} world, {loop}", results)
              + f"  [{wall:.0f} s wall, {wall / len(jobs):.1f} s per procedure, {args.jobs} worker(s)]")
        for c, r in zip(cases, results):
            if not r["ok"]:
                print(f"    seed {c['seed']} ({len(c['targets'])} targets): {r['reason']}")
        worst = sorted(((max(r["errors"]), c["seed"], r.get("lag_deg_at_100mm", 0.0))
                        for c, r in zip(cases, results) if r["errors"]), reverse=True)[:3]
        rms = [r["camera_rms_px"] for r in results if r.get("camera_rms_px") is not None]
        print("    worst: " + ", ".join(f"seed {s} {e:.3f} mm (lag {lag:.0f} deg/100 mm)"
                                   for e, s, lag in worst)
              + (f"; camera rms {min(rms):.3f}-{max(rms):.3f} px" if rms else ""), flush=True)
    print(f"paper's open-loop experiments: {PAPER_OPEN_LOOP_MM[0]}..{PAPER_OPEN_LOOP_MM[1]} mm; aims: "
          "realistic 100/100, max <= 0.5 mm, median <= 0.15 mm, extra damage <= 5 %; "
          "harsh 100/100, max <= 0.8 mm")
    print(f"wall time {time.perf_counter() - t_all:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
