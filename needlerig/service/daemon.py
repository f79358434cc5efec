"""The rig service: loads the config, decides where to start, and serves the control socket.

* :func:`build_service` - opens the journal and lets :mod:`~needlerig.procedure.recovery.restart`
  recover, decide from the journal and the drives where to start (resume, or fault "position
  lost"), build the Procedure in that state and restore what it knew; then serves it.
* :func:`run_daemon` - serves :class:`~needlerig.service.server.ControlServer` until SIGTERM or
  SIGINT; :func:`shutdown` then stops both axes if a motion runs (abort; the procedure journals
  where they came to rest) and journals why the daemon stopped. :func:`sd_notify` tells systemd.
"""
from __future__ import annotations

import logging
import os
import signal
import socket
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from needlerig.clock import SignalStop
from needlerig.errors import RigError
from needlerig.procedure.recovery.startup import WAIT_TIMEOUT_S
from needlerig.rig_config import RigConfig
from needlerig.service.protocol import DEFAULT_SOCKET_PATH, MOTION_STATE_NAMES
from needlerig.service.rig_service import WATCHDOG_S, ProcedureService
from needlerig.service.server import ControlServer, ServerLimits

__all__ = ["DaemonOptions", "ProcedureService", "build_service", "run_daemon", "sd_notify", "setup_logging",
           "shutdown"]

_LOG = logging.getLogger("needlerig.daemon")

#: how long shutdown waits for a running trigger to end after stopping the axes (s)
SHUTDOWN_WAIT_S = 5.0


@dataclass(frozen=True)
class DaemonOptions:
    """``needlerig daemon`` options; ``socket_path``/``port`` override the config's."""

    config_path: str
    socket_path: str | None = None
    port: str | None = None
    out_dir: str | None = None
    runs_dir: str | None = None
    limits: ServerLimits = ServerLimits()
    watchdog_s: float = WATCHDOG_S
    recovery_wait_s: float = WAIT_TIMEOUT_S


def setup_logging(level: int = logging.INFO) -> None:
    """Timestamped log lines on stderr (journald keeps them under systemd)."""
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


def build_service(options: DaemonOptions) -> tuple[ProcedureService, RigConfig]:
    """Load the config, open journal and bus, decide the start state, build the Procedure.

    Returns the service and the effective RigConfig. Raises ConfigError / DaemonError / RigError.
    """
    from needlerig.procedure.journal import Journal, config_digest
    from needlerig.procedure.recovery.restart import restart
    from needlerig.rig_config import load_rig_config

    config = load_rig_config(options.config_path)
    if options.port:
        config = config.with_port(options.port)
    digest = config_digest(_digest_view(config))
    journal = None
    if config.journal.path:
        Path(config.journal.path).parent.mkdir(parents=True, exist_ok=True)
        journal = Journal.open(config.journal.path)
    else:
        _LOG.warning("no journal.path configured: a restarted daemon will not know where the needle is")
    bus = None
    try:
        restarted = restart(config, journal=journal, config_digest=digest, out_dir=options.out_dir,
                            wait_timeout_s=options.recovery_wait_s)
        proc, bus = restarted.procedure, restarted.bus
        service = ProcedureService(proc, bus=bus, start=restarted.start, watchdog_s=options.watchdog_s)
        runs_root = runs_dir_of(config, options.runs_dir)
        if runs_root is not None:
            from needlerig.procedure.runs import RunRecorder

            service.runs = RunRecorder(proc, runs_root, config).attach()
        restarted.complete_move()
        return service, config
    except BaseException:
        if bus is not None:
            bus.close()
        if journal is not None:
            journal.close()
        raise


def runs_dir_of(config: RigConfig, runs_dir: str | None = None) -> Path | None:
    """Where the daemon keeps its run records: ``runs_dir``, else ``runs/`` next to the journal
    (the state directory), else nowhere (no journal: no record of where a run was)."""
    if runs_dir:
        return Path(runs_dir)
    if config.journal.path:
        return Path(config.journal.path).parent / "runs"
    return None


def _digest_view(config: RigConfig) -> dict[str, Any]:
    """The parts of the config that give the journal's numbers their meaning: the axes (usteps ->
    mm/deg, limits), the procedure and the camera calibration. Ports, URLs, the socket and the
    emulator may change between runs. The calibration's paths as the file wrote them (relative
    ones resolve against the config file's directory): the digest does not depend on the working
    directory nor on where the config file lies."""
    return {"axes": config.axes, "procedure": config.procedure,
            "calibration": config.calibration_as_written()}


def _warm_planner() -> None:
    """The planner's compiled kernels loaded (or, the first time after an install, compiled: 45-60 s) while
    the operator sets up, so that the first plan does not wait for them; a failure only means the
    first plan loads them itself."""
    try:
        from needlerig.planner.warm import warm

        seconds = warm()
    except Exception as exc:  # the planner still works: it loads them on its first plan
        _LOG.warning("planner kernels not loaded ahead: %s", exc)
        return
    if seconds:
        _LOG.info("planner kernels ready in %.1f s", seconds)


def run_daemon(options: DaemonOptions, *, stop: threading.Event | None = None) -> int:
    """Run until SIGTERM/SIGINT (or ``stop``); 0 on a clean stop. Raises DaemonError and the like."""
    stop = stop or threading.Event()
    service, config = build_service(options)
    ctl = config.control
    socket_path = options.socket_path or ctl.socket_path or DEFAULT_SOCKET_PATH
    tcp = ("127.0.0.1", ctl.tcp_port) if ctl.tcp_port is not None else None
    signals = SignalStop(stop, (signal.SIGTERM, signal.SIGINT))
    if threading.current_thread() is threading.main_thread():
        signals.install()
    server = None
    view = None
    try:
        group = ctl.group if ctl.mode_bits == 0o660 else None  # 0660: the group may connect
        server = ControlServer(service, socket_path, group=group, tcp=tcp, token=ctl.token,
                               limits=options.limits).start()
        service.start_watchdog()
        threading.Thread(target=_warm_planner, name="planner-kernels", daemon=True).start()
        tcp_bound = server.tcp_address
        _LOG.info("serving on %s%s", socket_path, f" and 127.0.0.1:{tcp_bound[1]}" if tcp_bound else "")
        if config.view.http is not None:
            from needlerig.service.view import ViewServer

            view = ViewServer(service, config, config.view.address, endpoints=server.endpoints,
                              hub=server.hub, token=ctl.token,
                              runs_dir=runs_dir_of(config, options.runs_dir)).start()
            _LOG.info("live page on %s", view.url)
        sd_notify("READY=1")
        stop.wait()
        name = signal.Signals(signals.caught[0]).name if signals.caught else "request"
        sd_notify("STOPPING=1")
        shutdown(service, server, reason=f"daemon stopped by {name}")
        return 0
    finally:
        if view is not None:
            view.stop()
        if server is not None:
            server.stop()
        service.close()
        bus = service.bus
        if bus is not None:
            bus.close()
        journal = service.procedure.journal
        if journal is not None:
            journal.close()
        signals.restore()


def shutdown(service: ProcedureService, server: ControlServer | None, *, reason: str) -> None:
    """Stop both axes if a motion runs (abort: journaled as the transition to stopping), journal why."""
    proc = service.procedure
    state = proc.state.value
    moving = state in MOTION_STATE_NAMES or bool(server is not None and server.trigger_running)
    try:
        rig = proc.rig
        moving = moving or bool(rig is not None and rig.is_moving())
    except RigError as exc:
        _LOG.warning("cannot read whether the axes move: %s", exc)
        moving = True  # unknown: stop to be safe
    if moving:
        _LOG.warning("%s during %s: stopping both axes", reason, state)
        proc.abort()  # stops both axes and journals their positions once at rest
        if server is not None:
            server.wait_trigger_done(SHUTDOWN_WAIT_S)
    journal = proc.journal
    if journal is not None:
        journal.note(reason, state=proc.state.value, stopped_motion=moving)
    _LOG.info("%s in state %s", reason, proc.state.value)


def sd_notify(message: str) -> bool:
    """Tell systemd (``Type=notify``) e.g. ``READY=1``; False when not run by systemd."""
    address = os.environ.get("NOTIFY_SOCKET")
    if not address:
        return False
    if address.startswith("@"):
        address = "\0" + address[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
            s.connect(address)
            s.sendall(message.encode())
        return True
    except OSError:
        return False
