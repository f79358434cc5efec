"""``needlerig vision``: needle tip, radius of curvature and camera calibration from images.

    needlerig vision tip --frame F.png --reference R.png --port U,V [--json]
    needlerig vision radius --frame F.png --reference R.png --port U,V --mm-per-px S [--json]
    needlerig vision calibrate --checkerboard IMG --square-mm 5 --pattern 9x6 --out camera.yaml

Exit codes: 0 ok; 2 bad input (unreadable image, images of different sizes, bad option
values, port outside the image); 3 nothing found (no needle at the port, no checkerboard).
"""
from __future__ import annotations

import argparse
import json
import re
from typing import Any

from needlerig.cli import parse_numbers
from needlerig.errors import CommandError

EXIT_BAD_INPUT = 2
EXIT_NOT_FOUND = 3


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="vision_command", metavar="ACTION")
    sub.required = True

    def needle_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--frame", required=True, help="current image (needle inserted)")
        p.add_argument("--reference", required=True, help="reference image taken before insertion")
        p.add_argument("--port", required=True, help="port position in the image, px: U,V")
        p.add_argument("--into-tissue", default="0,1",
                       help="image direction into the tissue at the port, DU,DV (default 0,1: down)")
        p.add_argument("--json", action="store_true", help="print JSON")

    tip = sub.add_parser("tip", help="needle tip and track in px")
    needle_args(tip)
    radius = sub.add_parser("radius", help="radius of curvature of the inserted needle")
    needle_args(radius)
    radius.add_argument("--mm-per-px", required=True, type=str,
                        help="image scale S: radius_mm = radius_px * S")
    radius.add_argument("--ransac", action="store_true", help="reject outlying track points before the fit")
    cal = sub.add_parser("calibrate", help="camera calibration from a checkerboard image")
    cal.add_argument("--checkerboard", required=True, help="image of the checkerboard on the phantom")
    cal.add_argument("--square-mm", required=True, type=str, help="checkerboard square size, mm")
    cal.add_argument("--pattern", default="9x6", help="inner corners per row x per column (default 9x6)")
    cal.add_argument("--out", required=True, help="YAML file to write")
    cal.add_argument("--origin-mm", default="0,0",
                     help="tissue position X,Y (mm) of the board's top-left inner corner "
                          "(default 0,0)")
    cal.add_argument("--angle-deg", default="0",
                     help="direction of the board's x axis in the tissue frame, deg")
    cal.add_argument("--flip-y", action="store_true", help="the camera sees the tissue frame mirrored")
    cal.add_argument("--json", action="store_true", help="print JSON")


def _positive(text: str, name: str) -> float:
    (value,) = parse_numbers(text, count=1, name=name)
    if not value > 0:
        raise CommandError(f"bad {name} {text!r}: must be > 0", EXIT_BAD_INPUT)
    return value


def _load(path: str) -> Any:
    from needlerig.errors import VisionError
    from needlerig.vision.camera import read_image

    try:
        return read_image(path)
    except VisionError as exc:
        raise CommandError(str(exc), EXIT_BAD_INPUT) from None


def _detect(args: argparse.Namespace) -> Any:
    from needlerig.errors import VisionError
    from needlerig.vision.needle import NeedleDetector

    port = parse_numbers(args.port, count=2, name="--port")
    inward = parse_numbers(args.into_tissue, count=2, name="--into-tissue")
    if inward[0] == 0 and inward[1] == 0:
        raise CommandError(f"bad --into-tissue {args.into_tissue!r}: must be a non-zero direction",
                           EXIT_BAD_INPUT)
    frame = _load(args.frame)
    reference = _load(args.reference)
    if frame.shape[:2] != reference.shape[:2]:
        raise CommandError(f"image sizes differ: frame {args.frame!r} is {frame.shape[1]}x{frame.shape[0]}, "
                           f"reference {args.reference!r} is {reference.shape[1]}x{reference.shape[0]}",
                           EXIT_BAD_INPUT)
    h, w = frame.shape[:2]
    if not (0 <= port[0] <= w - 1 and 0 <= port[1] <= h - 1):
        raise CommandError(f"bad --port {args.port!r}: outside the {w}x{h} image", EXIT_BAD_INPUT)
    try:
        detector = NeedleDetector(reference, (port[0], port[1]), into_tissue_px=(inward[0], inward[1]))
        return detector.detect(frame)
    except VisionError as exc:
        raise CommandError(str(exc), EXIT_NOT_FOUND) from None


def _r(x: float, nd: int = 3) -> float:
    return round(float(x), nd)


def _tip(args: argparse.Namespace) -> int:
    det = _detect(args)
    out = {"tip_px": [_r(det.tip_px[0]), _r(det.tip_px[1])],
           "track_px": [[_r(u, 2), _r(v, 2)] for u, v in det.track_px],
           "confidence": _r(det.confidence)}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"tip_px {out['tip_px'][0]:.3f},{out['tip_px'][1]:.3f}  confidence {out['confidence']:.3f}  "
              f"track {len(out['track_px'])} points, {det.length_px:.1f} px")
    return 0


def _radius(args: argparse.Namespace) -> int:
    from needlerig.errors import VisionError
    from needlerig.vision.circle import fit_circle

    scale = _positive(args.mm_per_px, "--mm-per-px")
    det = _detect(args)
    if len(det.track_px) < 5:
        raise CommandError(f"no needle arc to fit: only {len(det.track_px)} track points", EXIT_NOT_FOUND)
    try:
        fit = fit_circle(det.track_px, ransac=args.ransac, ransac_threshold=1.0, ordered=True)
    except VisionError as exc:
        raise CommandError(f"no circle fits the needle track: {exc}", EXIT_NOT_FOUND) from None
    out = {"radius_mm": _r(fit.radius * scale, 4), "center_px": [_r(fit.center[0]), _r(fit.center[1])],
           "rms_px": _r(fit.rms, 4), "radius_stderr_mm": _r(fit.radius_stderr * scale, 4)}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"radius_mm {out['radius_mm']:.3f} +- {out['radius_stderr_mm']:.3f}  "
              f"center_px {out['center_px'][0]:.2f},{out['center_px'][1]:.2f}  rms_px {out['rms_px']:.3f}")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from needlerig.errors import VisionError
    from needlerig.vision.calibrate import CameraCalibration

    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", args.pattern)
    if not m or int(m.group(1)) < 2 or int(m.group(2)) < 2:
        raise CommandError(f"bad --pattern {args.pattern!r}: expected COLSxROWS inner corners, e.g. 9x6",
                           EXIT_BAD_INPUT)
    pattern = (int(m.group(1)), int(m.group(2)))
    square = _positive(args.square_mm, "--square-mm")
    origin = parse_numbers(args.origin_mm, count=2, name="--origin-mm")
    (angle,) = parse_numbers(args.angle_deg, count=1, name="--angle-deg")
    image = _load(args.checkerboard)
    try:
        cal = CameraCalibration.from_checkerboard(image, pattern, square, origin_mm=(origin[0], origin[1]),
                                                  angle_deg=angle, flip_y=args.flip_y)
    except VisionError as exc:
        raise CommandError(f"{args.checkerboard!r}: {exc}", EXIT_NOT_FOUND) from None
    try:
        cal.save_yaml(args.out)
    except OSError as exc:
        raise CommandError(f"cannot write {args.out!r}: {exc.strerror or exc}", EXIT_BAD_INPUT) from None
    out = {"out": args.out, "points": cal.points, "residual_px": _r(cal.residual_px, 4),
           "residual_mm": _r(cal.residual_mm, 4),
           "mm_per_px": _r(cal.mm_per_px_at((image.shape[1] / 2, image.shape[0] / 2)), 5)}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"wrote {args.out}: {cal.points} corners, residual {out['residual_px']:.3f} px "
              f"({out['residual_mm']:.3f} mm), {out['mm_per_px']:.4f} mm/px at the image centre")
    return 0


def run(args: argparse.Namespace) -> int:
    action = args.vision_command
    if action == "tip":
        return _tip(args)
    if action == "radius":
        return _radius(args)
    if action == "calibrate":
        return _calibrate(args)
    raise CommandError(f"unknown vision action {action!r}", EXIT_BAD_INPUT)
