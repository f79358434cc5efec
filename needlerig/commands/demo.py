"""``needlerig demo``: the whole procedure on the emulated rig, through the real serial code.

Starts the emulator (``sim:`` section of the config) on a pty with a stepped simulated clock
(fast: simulated time only passes when the controller waits), runs every phase of the state
machine automatically, prints progress phase by phase and ends with the report table.
Without ``--target`` it reaches the paper's Example 1 targets (89.1, 68.2) and (102.4, 64.0).

The disturbance flags override the sim config: ``--true-radius`` (the needle's real radius),
``--nominal-radius`` (what the rig believes before calibration), ``--placement-sigma`` /
``--angle-sigma`` (port and angle placement errors, standard deviations) and
``--curvature-noise`` (relative curvature noise). ``--json FILE`` writes the keys listed in
issue 6; ``--out DIR`` the overlays of each phase, the plan plot and the journal.
Exit 0 when every target was reached and the needle withdrawn, 1 otherwise, 2 for bad input.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

from needlerig.cli import CommandError, parse_numbers

EXAMPLE_1_TARGETS_MM: tuple[tuple[float, float], ...] = ((89.1, 68.2), (102.4, 64.0))
#: the embedded default: the emulated rig's config shipped inside the package
#: (examples/sim.yaml in the repository is a link to it)
_DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "data" / "sim.yaml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default=str(_DEFAULT_CONFIG), metavar="YAML",
                   help="rig config with a sim: section (default: the embedded emulated rig, examples/sim.yaml)")
    p.add_argument("--target", action="append", nargs="+", metavar="X,Y",
                   help="target in tissue mm (repeatable; default: the paper's Example 1)")
    p.add_argument("--open-loop", action="store_true", help="the paper's open loop (no re-planning)")
    p.add_argument("--seed", type=int, default=None, help="seed of the emulated needle and camera")
    p.add_argument("--json", metavar="FILE", help="write the report as JSON")
    p.add_argument("--out", metavar="DIR", help="write overlays, plots and the journal here")
    p.add_argument("--true-radius", type=float, metavar="MM", help="the needle's real radius of curvature")
    p.add_argument("--nominal-radius", type=float, metavar="MM", help="the radius the rig believes before calibration")
    p.add_argument("--placement-sigma", type=float, metavar="MM", help="port placement error (standard deviation)")
    p.add_argument("--angle-sigma", type=float, metavar="DEG", help="insertion angle error (standard deviation)")
    p.add_argument("--curvature-noise", type=float, metavar="SIGMA", help="relative curvature noise")
    p.add_argument("--quiet", action="store_true", help="print only the report table")


@dataclass(frozen=True)
class Disturbances:
    """Overrides of the emulated needle (None: keep the config's value)."""

    true_radius_mm: float | None = None
    placement_sigma_mm: float | None = None
    angle_sigma_deg: float | None = None
    curvature_noise: float | None = None
    seed: int | None = None


def apply_disturbances(config: Any, d: Disturbances) -> Any:
    """The RigConfig with the sim's needle (and seeds) overridden; the camera shows no target markers
    (a marker under the tip would bias the detection)."""
    sim = config.sim
    needle = sim.needle
    changes: dict[str, Any] = {}
    if d.true_radius_mm is not None:
        changes["true_radius_mm"] = d.true_radius_mm
    if d.placement_sigma_mm is not None:
        changes["placement_sigma_x_mm"] = d.placement_sigma_mm
    if d.angle_sigma_deg is not None:
        changes["placement_sigma_angle_deg"] = d.angle_sigma_deg
    if d.curvature_noise is not None:
        changes["curvature_noise_rel"] = d.curvature_noise
    camera = replace(sim.camera, show_targets=False, targets_mm=())
    if d.seed is not None:
        changes["seed"] = d.seed
        camera = replace(camera, seed=d.seed + 11)
    try:
        needle = replace(needle, **changes)
    except ValueError as exc:
        raise CommandError(f"bad disturbance: {exc}", 2) from None
    return config.with_sim(replace(sim, needle=needle, camera=camera))


def start_on_emulator(config: Any, *, transport: str = "pty", out_dir: str | Path | None = None,
                      journal_path: str | Path | None = None, progress: Callable[[str], None] | None = None):
    """Start the emulator (``config.sim``) with a stepped clock and a Procedure on it; returns
    (procedure, sim). ``transport`` "pty" (the real serial path over a pseudo-terminal) or
    "inprocess" (tmclsim://). The caller closes both (``proc.close(); sim.stop()``)."""
    from needlerig.clock import FakeClock
    from needlerig.controller.journal import Journal
    from needlerig.controller.procedure import Procedure
    from needlerig.sim_firmware import SimRig

    clock = FakeClock()
    sim = SimRig.start(config.sim, transport=transport, clock=clock)
    try:
        journal = None
        if journal_path is not None:
            Path(journal_path).parent.mkdir(parents=True, exist_ok=True)
            journal = Journal.open(journal_path)
        proc = Procedure(config.with_port(sim.url), clock=clock, sim=sim, journal=journal, out_dir=out_dir,
                         on_progress=progress)
        proc._own_journal = journal is not None  # the procedure closes it
    except BaseException:
        sim.stop()
        raise
    return proc, sim


def run_on_emulator(config: Any, *, targets_mm: Any, transport: str = "pty", out_dir: str | Path | None = None,
                    journal_path: str | Path | None = None, progress: Callable[[str], None] | None = None):
    """Run the whole procedure on a fresh emulator (see :func:`start_on_emulator`); returns
    (report, procedure, sim), both already closed."""
    proc, sim = start_on_emulator(config, transport=transport, out_dir=out_dir, journal_path=journal_path,
                                  progress=progress)
    try:
        proc.targets_mm = tuple((float(x), float(y)) for x, y in targets_mm)
        report = proc.run_all()
        return report, proc, sim
    finally:
        proc.close()
        sim.stop()


def _targets(args: argparse.Namespace, config: Any) -> tuple[tuple[float, float], ...]:
    if args.target:
        flat = [t for group in args.target for t in group]
        return tuple(tuple(parse_numbers(t, count=2, name="--target")) for t in flat)  # type: ignore[misc]
    return tuple(config.procedure.targets_mm) or EXAMPLE_1_TARGETS_MM


def run(args: argparse.Namespace) -> int:
    from needlerig.controller.rig_config import load_rig_config
    from needlerig.errors import ConfigError, RigError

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
    config = apply_disturbances(config, Disturbances(args.true_radius, args.placement_sigma, args.angle_sigma,
                                                     args.curvature_noise, args.seed))
    changes: dict[str, Any] = {"closed_loop": not args.open_loop}
    if args.nominal_radius is not None:
        changes["nominal_radius_mm"] = args.nominal_radius
    config = config.with_procedure(**changes)
    problem = _target_problem(config, targets)
    if problem:
        raise CommandError(f"bad --target: {problem}", 2)
    out = Path(args.out) if args.out else None
    say = (lambda text: None) if args.quiet else (lambda text: print(text, flush=True))
    if not args.quiet:
        n = config.sim.needle
        print(f"emulated rig: true radius {n.true_radius_mm:g} mm, nominal {config.procedure.nominal_radius_mm:g} mm, "
              f"placement sigma {n.placement_sigma_x_mm:g} mm / {n.placement_sigma_angle_deg:g} deg, curvature noise "
              f"{n.curvature_noise_rel:g}; {'closed' if config.procedure.closed_loop else 'open'} loop", flush=True)
    try:
        report, _, _ = run_on_emulator(config, targets_mm=targets, out_dir=out,
                                       journal_path=None if out is None else out / "journal.jsonl", progress=say)
    except (RigError, OSError) as exc:
        raise CommandError(f"demo failed: {exc}", 1) from None
    print(report.table())
    if args.json:
        try:
            Path(args.json).write_text(json.dumps(report.to_json_dict(), indent=2) + "\n", encoding="utf-8")
        except OSError as exc:
            raise CommandError(f"cannot write --json {args.json}: {exc.strerror or exc}", 1) from None
    if out is not None and not args.quiet:
        print(f"overlays, plots and journal in {out}/", file=sys.stderr)
    return 0 if report.complete else 1


def _target_problem(config: Any, targets: Any) -> str | None:
    from needlerig.controller.procedure import Procedure

    class _Probe:  # the procedure's own validation, without a rig
        p = config.procedure
        radius_mm = None

    return Procedure.target_problem(_Probe(), targets)  # type: ignore[arg-type]
