"""Vision benchmark: tip error, radius error and frames per second on one core.

    .venv/bin/python benchmarks/vision.py [--quick] [--seed N]

Frames come from the independent test renderer (tests/support/vision_render.py) and, when
it exists, from the emulator's SimCamera (needlerig.sim_firmware.camera); 640x480 at
0.4265 mm/px. Prints:
- tip error (px): median and 95th percentile over random arcs, noise levels, illumination
  changes and bubbles (aim: p95 <= 0.5 px);
- radius error (%) of the circle fit to the detected track for arcs of 40..120 mm length at
  several radii, and the headline 70 mm arc of radius 150 mm (aim: <= 0.5 %);
- frames per second of NeedleDetector.detect (reference prepared once) and of
  detect_needle (reference prepared per call) with cv2.setNumThreads(1) (aim: >= 100);
- with a lens (tests/support/lens_render.py: tilted pinhole, k1 -0.05, k2 0.01): bead
  detection error (px) over random phantoms with the needle's tip on one bead (aim: every
  bead within 0.3 px, none false), its time per frame, and the undistort path: the tip
  detector with the track and tip mapped through CameraModel.px_to_mm (luma and max-channel
  grey), and CameraModel.undistort of a whole frame (frames per second).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from needlerig.errors import VisionError  # noqa: E402
from needlerig.vision import NeedleDetector, detect_needle, fit_circle  # noqa: E402
from tests.support.vision_render import NeedleScene, render_pair  # noqa: E402

MM_PER_PX = 0.4265


def random_scene(rng: np.random.Generator, seed: int) -> NeedleScene:
    """A random arc that stays inside the 640x480 image."""
    while True:
        r = float(rng.uniform(40, 200))
        length = float(rng.uniform(20, 120))
        angle = float(rng.uniform(30, 150))
        scene = NeedleScene(radius_mm=r, length_mm=length, insertion_angle_deg=angle,
                            bevel=str(rng.choice(["left", "right"])), port_x_mm=float(rng.uniform(20, 240)),
                            noise_sigma=float(rng.uniform(1, 5)),
                            illumination_change=float(rng.uniform(-0.1, 0.1)),
                            bubbles=int(rng.integers(0, 6)), seed=seed)
        from tests.support.vision_render import arc_point_mm, to_px

        pts = to_px(scene, arc_point_mm(scene, np.linspace(0, length, 50)))
        if (pts[:, 0].min() > 5 and pts[:, 0].max() < 634
                and pts[:, 1].max() < 474 and pts[:, 1].min() >= 39.9):
            return scene


def tip_errors(n: int, seed: int) -> tuple[np.ndarray, int]:
    rng = np.random.default_rng(seed)
    errs, failures = [], 0
    for i in range(n):
        pair = render_pair(random_scene(rng, seed * 100_000 + i))
        try:
            det = detect_needle(pair.frame, pair.reference, pair.port_px)
        except VisionError:
            failures += 1
            continue
        errs.append(math.hypot(det.tip_px[0] - pair.tip_px[0], det.tip_px[1] - pair.tip_px[1]))
    return np.array(errs), failures


def radius_errors(radius_mm: float, length_mm: float, n: int, noise: float, seed: int) -> np.ndarray:
    errs = []
    for i in range(n):
        scene = NeedleScene(radius_mm=radius_mm, length_mm=length_mm,
                            insertion_angle_deg=45.0 + 90.0 * (i % 7) / 6,
                            bevel="left" if i % 2 else "right", port_x_mm=60.0 + 20.0 * (i % 8),
                            noise_sigma=noise, illumination_change=0.05 * ((i % 3) - 1), bubbles=2,
                            seed=seed * 1000 + i)
        pair = render_pair(scene)
        det = detect_needle(pair.frame, pair.reference, pair.port_px)
        fit = fit_circle(det.track_px, ordered=True)
        errs.append(100.0 * (fit.radius * MM_PER_PX / radius_mm - 1.0))
    return np.array(errs)


def sim_camera_errors(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    try:
        from needlerig.clock import FakeClock
        from needlerig.sim_firmware.camera import SimCamera
        from needlerig.sim_firmware.config import CameraConfig, NeedleConfig, PhantomConfig
        from needlerig.sim_firmware.needle import NeedleSim
    except ImportError:
        return None

    from tests.support.still_axis import StillAxis as StubAxis

    rng = np.random.default_rng(5)
    along, across, rad = [], [], []
    for i in range(n):
        r = float(rng.uniform(40, 200))
        clock, ins, rot = FakeClock(), StubAxis(), StubAxis()
        cfg = NeedleConfig(true_radius_mm=r, curvature_noise_rel=0.0, placement_sigma_x_mm=0.0,
                           placement_sigma_angle_deg=0.0, initial_entry_x_mm=float(rng.uniform(60, 190)),
                           initial_angle_deg=float(rng.uniform(50, 130)), seed=i)
        needle = NeedleSim(cfg, PhantomConfig(), ins, rot, clock)
        cam = SimCamera(CameraConfig(seed=i), needle)
        ref, _ = cam.frame()
        ins.usteps = float(rng.uniform(30, 90)) / cfg.insertion_mm_per_ustep
        clock.advance(1.0)
        img, _ = cam.frame()
        truth = needle.truth()
        port = cam.mm_to_px((truth.entry_mm[0], 0.0))
        try:
            det = NeedleDetector(ref, (float(port[0]), float(port[1]))).detect(img)
        except VisionError:
            continue
        tip = cam.mm_to_px(truth.tip_mm)
        h = math.radians(truth.heading_deg)
        d = np.array([math.cos(h), math.sin(h)])
        e = np.array(det.tip_px) - tip
        along.append(float(e @ d))
        across.append(float(e @ np.array([-d[1], d[0]])))
        rad.append(100.0 * (fit_circle(det.track_px, ordered=True).radius * cam.config.mm_per_px / r - 1.0))
    return np.array(along), np.array(across), np.array(rad)


def frames_per_second(duration_s: float) -> tuple[float, float]:
    pair = render_pair(NeedleScene(radius_mm=150.0, length_mm=120.0, noise_sigma=3.0, bubbles=4, seed=1))
    detector = NeedleDetector(pair.reference, pair.port_px)
    detector.detect(pair.frame)
    rates = []
    for fn in (lambda: detector.detect(pair.frame),
               lambda: detect_needle(pair.frame, pair.reference, pair.port_px)):
        count, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < duration_s:
            fn()
            count += 1
        rates.append(count / (time.perf_counter() - t0))
    return rates[0], rates[1]


def lens_model_and_camera():
    """The renderer's true camera and a CameraModel built from its true K, k1, k2 (the speed
    figures do not depend on how well it was calibrated; tests/unit/test_vision_lens.py
    measures that)."""
    from needlerig.vision.lens import CameraModel
    from tests.support.lens_render import TrueCamera

    cam = TrueCamera()
    px = np.array([[20.0, 40.0], [620.0, 40.0], [20.0, 460.0], [620.0, 460.0]])
    und = cam.K[:2, :2].diagonal() * cam.undistort((px - [cam.cx, cam.cy]) / cam.K[:2, :2].diagonal()) \
        + [cam.cx, cam.cy]
    h, _ = cv2.findHomography(und, cam.px_to_tissue(px), 0)
    return cam, CameraModel(cam.K, (cam.k1, cam.k2, 0.0, 0.0, 0.0), h, 0.0, 0.0, 0, cam.size)


def bead_errors(n: int, seed: int) -> tuple[np.ndarray, int, int, float]:
    from needlerig.vision.beads import detect_beads
    from tests.support.lens_render import PhantomScene, render_phantom

    cam, _ = lens_model_and_camera()
    rng = np.random.default_rng(seed + 77)
    errs, false, missed, times = [], 0, 0, []
    for i in range(n):
        beads: list[tuple[float, float]] = []
        while len(beads) < 8:
            b = (float(rng.uniform(15, 250)), float(rng.uniform(8, 175)))
            if all(math.hypot(b[0] - c[0], b[1] - c[1]) > 8 for c in beads):
                beads.append(b)
        tip = beads[0]
        scene = PhantomScene(beads_mm=tuple(beads),
                             needle_from_mm=(tip[0] + float(rng.uniform(-40, 40)), 0.0),
                             needle_to_mm=tip, seed=seed * 1000 + i, texture_seed=i,
                             gain=float(rng.uniform(0.85, 1.1)), gradient=float(rng.uniform(0.1, 0.35)),
                             noise_sigma=float(rng.uniform(1.5, 4.0)))
        img = render_phantom(cam, scene, ss=3)
        truth = cam.tissue_to_px(np.array(beads))
        t0 = time.perf_counter()
        found = detect_beads(img)
        times.append(time.perf_counter() - t0)
        got = np.array([b.px for b in found]).reshape(-1, 2)
        for g in got:
            if np.hypot(*(truth - g).T).min() > 2.0:
                false += 1
        for t in truth:
            d = np.hypot(*(got - t).T).min() if len(got) else np.inf
            if d > 2.0:
                missed += 1
            else:
                errs.append(float(d))
    return np.array(errs), false, missed, float(np.median(times))


def undistort_path_rates(duration_s: float) -> dict[str, float]:
    from needlerig.vision.needle import DetectorParams
    from tests.support.lens_render import PhantomScene, render_phantom

    cam, model = lens_model_and_camera()
    port, tip = (90.0, 0.0), (150.0, 110.0)
    scene = PhantomScene(beads_mm=(tip,), needle_from_mm=port, needle_to_mm=tip, seed=1,
                         needle_inserted=False)
    ref = render_phantom(cam, scene, ss=2)
    cur = render_phantom(cam, PhantomScene(beads_mm=(tip,), needle_from_mm=port, needle_to_mm=tip, seed=2),
                         ss=2)
    rates = {}
    for grey in ("luma", "max"):
        det = NeedleDetector(ref, model.port_px(port[0]), into_tissue_px=model.into_tissue_px(port[0]),
                             params=DetectorParams(grey=grey))

        def step():
            d = det.detect(cur)
            model.px_to_mm(np.asarray(d.track_px))
            return model.px_to_mm(np.asarray(d.tip_px))

        t_mm = step()
        rates[f"tip_err_mm_{grey}"] = math.hypot(t_mm[0] - tip[0], t_mm[1] - tip[1])
        count, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < duration_s:
            step()
            count += 1
        rates[grey] = count / (time.perf_counter() - t0)
    model.undistort(cur)
    count, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < duration_s:
        model.undistort(cur)
        count += 1
    rates["undistort"] = count / (time.perf_counter() - t0)
    return rates


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a few seconds: fewer frames")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    n_tip = 20 if args.quick else 300
    n_rad = 2 if args.quick else 30
    print(f"vision benchmark ({'quick' if args.quick else 'full'}), 640x480, {MM_PER_PX} mm/px, "
          f"cv2 threads {cv2.getNumThreads()}")

    errs, failures = tip_errors(n_tip, args.seed)
    print(f"tip error (renderer, {len(errs)} random arcs, {failures} not found): "
          f"median {np.median(errs):.3f} px, "
          f"p95 {np.percentile(errs, 95):.3f} px, max {errs.max():.3f} px   [aim p95 <= 0.5]")

    sim = sim_camera_errors(5 if args.quick else 60)
    if sim is None:
        print("tip error (SimCamera): needlerig.sim_firmware.camera not available")
    else:
        along, across, rad = sim
        tot = np.hypot(along, across)
        print(f"tip error (SimCamera, {len(tot)} arcs): median {np.median(tot):.3f} px, p95 "
              f"{np.percentile(tot, 95):.3f} px; along-track mean {along.mean():+.3f} px, "
              f"across-track p95 {np.percentile(np.abs(across), 95):.3f} px; "
              f"radius error mean {rad.mean():+.3f} %, p95 |err| {np.percentile(np.abs(rad), 95):.3f} %")

    print(f"radius error (%) by arc length (rows) and radius (columns), noise sigma 3, {n_rad} arcs each; "
          "mean |err| / p95 |err|:")
    radii = (40.0, 80.0, 150.0) if args.quick else (40.0, 60.0, 80.0, 100.0, 120.0, 150.0)
    print("  length_mm " + "".join(f"{f'r={r:g}':>16}" for r in radii))
    for length in (40.0, 70.0, 120.0):
        cells = []
        for r in radii:
            e = np.abs(radius_errors(r, length, n_rad, 3.0, args.seed))
            cells.append(f"{e.mean():7.3f}/{np.percentile(e, 95):<7.3f} ")
        print(f"  {length:9g} " + "".join(f"{c:>16}" for c in cells))
    for noise in (1.0, 3.0, 5.0):
        e = radius_errors(150.0, 70.0, 3 * n_rad, noise, args.seed + 7)
        print(f"70 mm arc of radius 150 mm, noise sigma {noise:g}: mean {e.mean():+.3f} %, "
              f"std {e.std():.3f} %, p95 |err| {np.percentile(np.abs(e), 95):.3f} %   [aim <= 0.5]")

    fps_prepared, fps_each = frames_per_second(1.0 if args.quick else 4.0)
    print(f"frames per second, one core: {fps_prepared:.0f} (NeedleDetector.detect, reference prepared), "
          f"{fps_each:.0f} (detect_needle, reference each call)   [aim >= 100]")

    n_beads = 4 if args.quick else 40
    berr, false, missed, t_bead = bead_errors(n_beads, args.seed)
    print(f"beads (lens renderer, {n_beads} phantoms x 8 beads, the needle's tip on one): median "
          f"{np.median(berr):.3f} px, p95 {np.percentile(berr, 95):.3f} px, max {berr.max():.3f} px, "
          f"{false} false, {missed} missed; {1000 * t_bead:.1f} ms per frame   [aim max <= 0.3, 0 false]")
    rates = undistort_path_rates(1.0 if args.quick else 3.0)
    print(f"lens path, one core: tip + track through CameraModel.px_to_mm {rates['luma']:.0f} frames/s "
          "(luma), "
          f"{rates['max']:.0f} (max-channel grey); tip error with its tip on a bead "
          f"{rates['tip_err_mm_luma']:.3f} mm (luma), {rates['tip_err_mm_max']:.3f} mm (max); "
          f"CameraModel.undistort of a frame {rates['undistort']:.0f} frames/s   [aim >= 100]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
