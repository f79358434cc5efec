"""``needlerig sim-firmware``: serve the emulated drives (and optionally the camera).

``--pty`` prints exactly ``pty: /dev/pts/N`` as the first stdout line; ``--tcp HOST:PORT``
prints ``tcp: socket://HOST:PORT`` (port 0 picks a free one); ``--camera-http HOST:PORT``
then prints ``camera: http://HOST:PORT/snapshot.png``. Serves until SIGINT or SIGTERM and
exits 0. Exit 2 for a bad option or config, 1 when the port cannot be opened.
"""
from __future__ import annotations

import argparse
import sys
import threading

from needlerig.clock import SignalStop
from needlerig.errors import CommandError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="examples/sim.yaml", metavar="YAML",
                   help="rig config whose 'sim:' section describes the emulator (default: examples/sim.yaml)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal")
    where.add_argument("--tcp", metavar="HOST:PORT", help="serve on TCP (for pyserial's socket:// URL)")
    p.add_argument("--camera-http", metavar="HOST:PORT",
                   help="serve GET /snapshot.png, GET /truth, POST /place on loopback HTTP")


def parse_host_port(text: str, option: str) -> tuple[str, int]:
    """``"127.0.0.1:5000"`` -> ("127.0.0.1", 5000); CommandError (exit 2) naming the bad text."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise CommandError(f"bad {option} {text!r}: expected HOST:PORT with a port 0..65535")
    return host, int(port)


def run(args: argparse.Namespace) -> int:
    from needlerig.errors import ConfigError
    from needlerig.sim_firmware import SimRig, load_sim_config

    tcp = parse_host_port(args.tcp, "--tcp") if args.tcp else None
    camera = parse_host_port(args.camera_http, "--camera-http") if args.camera_http else None
    try:
        config = load_sim_config(args.config)
    except ConfigError as exc:
        raise CommandError(str(exc), 2) from None
    if config.clock.kind == "fake":
        raise CommandError("sim.clock.kind: 'fake' needs a test to step it; use 'real' or 'scaled' here", 2)

    stop = threading.Event()
    signals = SignalStop(stop).install()
    try:
        try:
            if tcp is not None:
                rig = SimRig.start(config, transport="tcp", host=tcp[0], port=tcp[1])
            else:
                rig = SimRig.start(config, transport="pty")
            if camera is not None:
                rig.serve_camera(*camera)
        except OSError as exc:
            raise CommandError(f"cannot serve the emulator: {exc.strerror or exc}", 1) from None
        try:
            print(f"pty: {rig.url}" if tcp is None else f"tcp: {rig.url}", flush=True)
            if camera is not None:
                print(f"camera: {rig.camera_url}/snapshot.png", flush=True)
            addresses = ", ".join(str(m.address) for m in rig.modules)
            print(f"serving modules {addresses}; clock {config.clock.kind}; stop with Ctrl-C",
                  file=sys.stderr, flush=True)
            while not stop.wait(0.2):
                pass
        finally:
            rig.stop()
    finally:
        signals.restore()
    return 0
