"""``needlerig daemon``: the rig service (foreground; logs to stderr with timestamps).

``needlerig daemon --config rig.yaml [--socket PATH] [--port URL] [--out DIR]`` opens the
journal and the bus, decides from the journal and the drives where to start (resume, or
fault "position lost"), and serves the control socket until SIGTERM or SIGINT, which stop
both axes if a motion runs and exit 0. Exit 2 for a bad option or config, 1 when the
daemon cannot start (socket in use, bus or journal unavailable).
"""
from __future__ import annotations

import argparse
import logging

from needlerig.errors import CommandError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, metavar="YAML",
                   help="the rig config (bus, axes, journal, control)")
    p.add_argument("--socket", metavar="PATH", help="control socket path (default: control.socket_path)")
    p.add_argument("--port", metavar="URL", help="serial port or URL of the bus (default: bus.port)")
    p.add_argument("--out", metavar="DIR", help="save overlays and plots of each phase here")
    p.add_argument("--runs", metavar="DIR",
                   help="keep a run folder per procedure here (default: runs/ next to journal.path)")
    p.add_argument("--watchdog", type=float, default=1.0, metavar="S",  # = service.rig_service.WATCHDOG_S
                   help="seconds between boot-marker checks of the drives (0: off; default 1)")
    p.add_argument("--verbose", action="store_true", help="debug logging")


def run(args: argparse.Namespace) -> int:
    from needlerig.errors import ConfigError, DaemonError, RigError
    from needlerig.service.daemon import DaemonOptions, run_daemon, setup_logging

    if args.watchdog < 0 or args.watchdog != args.watchdog:
        raise CommandError(f"bad --watchdog {args.watchdog!r}: must be >= 0")
    setup_logging(logging.DEBUG if args.verbose else logging.INFO)
    options = DaemonOptions(config_path=args.config, socket_path=args.socket, port=args.port,
                            out_dir=args.out, runs_dir=args.runs, watchdog_s=args.watchdog)
    try:
        return run_daemon(options)
    except ConfigError as exc:
        raise CommandError(str(exc), 2) from None
    except (DaemonError, RigError, OSError) as exc:
        raise CommandError(str(exc), 1) from None
