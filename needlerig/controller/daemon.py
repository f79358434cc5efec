"""The rig service: owns the procedure (bus, machine, journal) and serves a control socket.

``needlerig daemon --config rig.yaml`` runs :func:`run_daemon` in the foreground. The
pieces, each usable on its own (tests drive the server with a fake service):

* :class:`RigService` - what the daemon needs from the procedure (``Procedure`` implements it).
* :mod:`~needlerig.controller.control_server` - :class:`ControlServer`, the Unix control
  socket (JSON lines per :mod:`needlerig.controller.control_protocol`, one controlling client,
  ``abort`` from any client at any time, triggers one at a time on a worker thread), its
  :class:`ServerLimits` and socket helpers, and ``DaemonError`` (the daemon cannot start).
* :mod:`~needlerig.controller.recovery` - :func:`recover_start`: at start the journal and the
  drives' counters and boot markers decide where to start (resume, or fault "position lost");
  nothing is sent to the drives but reads, and no step is re-sent. An interrupted step resumes
  at rest with that step next, a move that completed while the daemon was down has its
  completion fired only when that is safe, else the daemon resumes in ``stopping``.
  :func:`build_service` then builds the Procedure in that state and calls
  ``Procedure.restore`` (plan, steps, measurements, vision reference).
* :class:`ProcedureService` - the Procedure as a RigService, plus a boot-marker watchdog: a
  drive that reboots while the daemon runs puts it in fault "position lost" (no jog then).
* :class:`DaemonOptions`, :func:`build_service`, :func:`run_daemon` and :func:`shutdown` -
  SIGTERM/SIGINT: stop both axes if a motion runs (abort; the procedure journals where they
  came to rest), journal why the daemon stopped, exit 0.
"""
from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from needlerig.controller.control_server import MOTION_STATE_NAMES, ControlServer, ServerLimits, sd_notify
from needlerig.controller.recovery import StartDecision, recover_start
from needlerig.errors import GuardError, RigError

__all__ = ["RigService", "ProcedureService", "DaemonOptions", "build_service", "run_daemon", "setup_logging",
           "shutdown"]

_LOG = logging.getLogger("needlerig.daemon")


@runtime_checkable
class RigService(Protocol):
    """What the control socket serves (``needlerig.controller.procedure.Procedure``).

    ``status()`` must be JSON-able and hold at least ``"state"``; ``trigger`` may block until
    the phase's motion is done; ``abort`` must be thread-safe and callable during ``trigger``;
    listeners get machine events (objects with ``to_dict()`` or dicts with ``"event"``).
    """

    def status(self) -> dict[str, Any]: ...
    def triggers(self) -> list[str]: ...
    def trigger(self, name: str, **kwargs: Any) -> Any: ...
    def set_targets(self, targets_mm: list[tuple[float, float]]) -> Any: ...
    def abort(self) -> Any: ...
    def add_listener(self, callback: Callable[[Any], None]) -> Any: ...
    def close(self) -> None: ...


# ====================================================================== the procedure as a service
class ProcedureService:
    """:class:`RigService` around a ``Procedure``: drive checks, the start decision, shutdown.

    Before every trigger and every ``watchdog_s`` while the axes are set up, the boot markers
    are read: a drive that rebooted (marker gone) puts the machine in fault "position lost"
    and the axes are stopped; nothing moves until the operator's reset and a new setup.
    """

    def __init__(self, procedure: Any, *, bus: Any = None, start: StartDecision | None = None,
                 watchdog_s: float = 1.0) -> None:
        self.procedure = procedure
        self.bus = bus
        self.start = start
        self.watchdog_s = watchdog_s
        self._running: str | None = None
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._check_lock = threading.Lock()

    # ---------------------------------------------------------------- RigService
    def status(self) -> dict[str, Any]:
        st = dict(self.procedure.status())
        if st.get("bus") is None and self.bus is not None:
            st["bus"] = dict(vars(self.bus.counters))
        if self.start is not None:
            st["recovery"] = self.start.to_dict()
        return st

    def position_lost(self) -> bool:
        """In fault because a drive's position is no longer known (its counter cannot be trusted)."""
        m = self.procedure.machine
        return m.state.value == "fault" and "position lost" in (m.fault_reason or "")

    def triggers(self) -> list[str]:
        names = list(self.procedure.triggers())
        return [n for n in names if n != "jog"] if self.position_lost() else names

    def trigger(self, name: str, **kwargs: Any) -> Any:
        self.check_drives()
        if name == "jog" and self.position_lost():
            raise GuardError("position lost: jogging is refused (the soft limits would be measured from a "
                             "restarted counter); take the needle out by hand, then reset and set up again")
        self._running = name
        try:
            return self.procedure.trigger(name, **kwargs)
        finally:
            self._running = None

    def set_targets(self, targets_mm: list[tuple[float, float]]) -> Any:
        self._running = "set_targets"
        try:
            return self.procedure.set_targets(targets_mm)
        finally:
            self._running = None

    def abort(self) -> Any:
        """Stop both axes now (the procedure journals where they come to rest)."""
        return self.procedure.abort()

    def add_listener(self, callback: Callable[[Any], None]) -> Any:
        return self.procedure.add_listener(callback)

    def close(self) -> None:
        self._stop.set()
        if self._watchdog is not None and self._watchdog is not threading.current_thread():
            self._watchdog.join(max(1.0, 2 * self.watchdog_s))
        self.procedure.close()

    # ---------------------------------------------------------------- drive checks
    def start_watchdog(self) -> None:
        if self.watchdog_s > 0 and self._watchdog is None:
            self._watchdog = threading.Thread(target=self._watch, name="drive-watchdog", daemon=True)
            self._watchdog.start()

    def _watch(self) -> None:
        while not self._stop.wait(self.watchdog_s):
            try:
                self.check_drives()
            except Exception:  # the watchdog must keep watching
                _LOG.exception("drive check failed")

    def check_drives(self) -> bool:
        """False (and fault "position lost", axes stopped) if a set-up drive lost its boot marker."""
        proc = self.procedure
        rig = getattr(proc, "rig", None)
        state = proc.machine.state.value
        if rig is None or not rig.is_set_up or state in ("disconnected", "idle", "fault") \
                or self._running in ("setup", "reset"):
            return True
        with self._check_lock:
            try:
                markers = rig.boot_markers_present()
            except RigError as exc:
                _LOG.warning("boot marker check failed: %s", exc)
                return True  # a bus error is the procedure's to handle (it faults during motion)
            lost = sorted(n for n, ok in markers.items() if not ok)
            if not lost or proc.machine.state.value in ("fault", "idle", "disconnected"):
                return True
            if self._running == "setup":
                return True
            reason = f"position lost: {', '.join(lost)} drive rebooted (boot marker gone)"
            _LOG.error("%s", reason)
            try:
                proc.machine.fire("fault", reason=reason)
            except Exception as exc:  # e.g. the machine moved to fault meanwhile
                _LOG.warning("could not enter fault: %s", exc)
            proc.abort()  # ends a running motion wait; in fault it only stops the axes
            return False


# ====================================================================== run
@dataclass(frozen=True)
class DaemonOptions:
    """``needlerig daemon`` options; ``socket_path``/``port`` override the config's."""

    config_path: str
    socket_path: str | None = None
    port: str | None = None
    out_dir: str | None = None
    limits: ServerLimits = ServerLimits()
    watchdog_s: float = 1.0
    recovery_wait_s: float = 60.0


def setup_logging(level: int = logging.INFO) -> None:
    """Timestamped log lines on stderr (journald keeps them under systemd)."""
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


def build_service(options: DaemonOptions) -> tuple[ProcedureService, Any]:
    """Load the config, open journal and bus, decide the start state, build the Procedure.

    Returns the service and the effective RigConfig. Raises ConfigError / DaemonError / RigError.
    """
    from needlerig.controller.journal import Journal, config_digest, recover
    from needlerig.controller.machine import State
    from needlerig.controller.procedure import Procedure
    from needlerig.controller.rig import Rig
    from needlerig.controller.rig_config import load_rig_config
    from needlerig.protocol.bus import TmclBus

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
        recovered = recover(journal.existing.records) if journal is not None else None
        if journal is not None:
            journal.session_start(digest)
        b = config.bus
        bus = TmclBus(b.port, baudrate=b.baud, echo=b.echo, timeout_s=b.timeout_s, retries=b.retries,
                      host_address=b.host_address)
        can_restore = hasattr(Procedure, "restore")
        if recovered is None:
            start = StartDecision("disconnected", "no journal")
        else:
            rig = Rig(bus, config.axes, journal=journal)
            start = recover_start(recovered, rig, config_digest=digest, wait_timeout_s=options.recovery_wait_s,
                                  can_restore=can_restore, journal=journal)
        _LOG.info("start: %s (%s)", start.state, start.reason)
        if journal is not None:
            journal.note("daemon start decision", **start.to_dict())
        proc = Procedure(config, bus=bus, journal=journal, out_dir=options.out_dir, initial=State(start.state),
                         fault_reason=start.reason if start.state == "fault" else None)
        if start.state != "disconnected":
            if can_restore and start.positions_trusted:
                proc.restore(recovered, journal.existing.records if journal is not None else ())
            if getattr(proc, "rig", None) is None:
                # the drives are there: status reads them and abort can stop them; moves only
                # once the counters are adopted (they agreed with the journal) or after a new setup
                proc.rig = Rig(bus, config.axes, journal=journal)
            if start.positions_trusted and not proc.rig.is_set_up:
                proc.rig.adopt_positions()  # e.g. an old fault whose positions agree: jog out is possible
        service = ProcedureService(proc, bus=bus, start=start, watchdog_s=options.watchdog_s)
        if start.complete_move and start.state in ("inserting", "calibrating", "retracting", "rotating",
                                                    "withdrawing"):
            _LOG.info("the %s move completed while the daemon was down: firing its completion", start.state)
            proc.machine.fire("reached")
        return service, config
    except BaseException:
        if bus is not None:
            bus.close()
        if journal is not None:
            journal.close()
        raise


def _digest_view(config: Any) -> dict[str, Any]:
    """The parts of the config that give the journal's numbers their meaning: the axes (usteps ->
    mm/deg, limits), the procedure and the camera calibration. Ports, URLs, the socket and the
    emulator may change between runs."""
    return {"axes": config.axes, "procedure": config.procedure, "calibration": config.camera.calibration}


def run_daemon(options: DaemonOptions, *, stop: threading.Event | None = None) -> int:
    """Run until SIGTERM/SIGINT (or ``stop``); 0 on a clean stop. Raises DaemonError and the like."""
    stop = stop or threading.Event()
    service, config = build_service(options)
    ctl = config.control
    socket_path = options.socket_path or ctl.socket_path
    tcp = ("127.0.0.1", ctl.tcp_port) if ctl.tcp_port is not None else None
    caught: list[int] = []

    def on_signal(signum: int, _frame: Any) -> None:
        caught.append(signum)
        stop.set()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGTERM, signal.SIGINT)}
    server = None
    try:
        server = ControlServer(service, socket_path, group=ctl.group if ctl.mode == 0o660 else None, tcp=tcp,
                               token=ctl.token, limits=options.limits).start()
        service.start_watchdog()
        _LOG.info("serving on %s%s", socket_path, f" and 127.0.0.1:{server.tcp_address[1]}" if tcp else "")
        sd_notify("READY=1")
        stop.wait()
        name = signal.Signals(caught[0]).name if caught else "request"
        sd_notify("STOPPING=1")
        shutdown(service, server, reason=f"daemon stopped by {name}")
        return 0
    finally:
        if server is not None:
            server.stop()
        service.close()
        bus = service.bus
        if bus is not None:
            bus.close()
        journal = getattr(service.procedure, "journal", None)
        if journal is not None:
            journal.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def shutdown(service: ProcedureService, server: ControlServer | None, *, reason: str) -> None:
    """Stop both axes if a motion runs (abort: journaled as the transition to stopping), journal why."""
    proc = service.procedure
    state = proc.machine.state.value
    moving = state in MOTION_STATE_NAMES or bool(server is not None and server.trigger_running)
    try:
        rig = getattr(proc, "rig", None)
        moving = moving or bool(rig is not None and rig.is_moving())
    except RigError as exc:
        _LOG.warning("cannot read whether the axes move: %s", exc)
        moving = True  # unknown: stop to be safe
    if moving:
        _LOG.warning("%s during %s: stopping both axes", reason, state)
        proc.abort()  # stops both axes and journals their positions once at rest
        if server is not None:
            server.wait_trigger_done(5.0)
    journal = getattr(proc, "journal", None)
    if journal is not None:
        journal.note(reason, state=proc.machine.state.value, stopped_motion=moving)
    _LOG.info("%s in state %s", reason, proc.machine.state.value)
