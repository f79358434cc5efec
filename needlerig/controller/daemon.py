"""The rig service: owns the procedure (bus, machine, journal) and serves a control socket.

``needlerig daemon --config rig.yaml`` runs :func:`run_daemon` in the foreground. The
pieces, each usable on its own (tests drive :class:`ControlServer` with a fake service):

* :class:`RigService` - what the daemon needs from the procedure (``Procedure`` implements it).
* :class:`ControlServer` - the Unix control socket (mode 0600, or 0660 with a group), JSON
  lines per :mod:`needlerig.controller.control_protocol`, one thread pair per client.
  The first client to send ``trigger``/``set_targets`` becomes the *controlling* client until
  it disconnects; every other client is read-only (``status``, ``triggers``, ``subscribe``).
  ``abort`` is served to every client at any time, also while a trigger's motion runs (a
  stop is never refused). Malformed, unknown, wrongly typed requests get an error response;
  a line over 64 KiB, a partial line left hanging longer than ``line_timeout_s`` and a
  client that does not read its responses/events are dropped; the others are served on.
  A loopback TCP listener exists only if configured, and then every connection must send
  ``auth`` with the token first.
* Triggers run one at a time on a worker thread (``Procedure.trigger`` blocks until the
  phase's motion completes): the response comes when the trigger returns, or as soon as the
  machine enters a motion state (``"running": true``); its end is then published as a
  ``trigger_done`` event.
* :func:`recover_start` - at start the journal and the drives' counters and boot markers
  decide where to start (resume, or fault "position lost"); nothing is sent to the drives
  but reads, and no step is re-sent. An insertion step that the daemon's death interrupted
  (the drives at rest at the journal's confirmed or commanded positions) resumes at rest in
  ``aligned_for_next`` (``aligned`` with the needle at the port) with that step next: the
  operator's ``insert`` continues it with its journaled absolute targets (mid-course
  measurement and finish included). Another move that completed while the daemon was down
  has its completion fired only when it ended its step and the next state starts no move
  (rotating, withdrawing); otherwise the daemon resumes in ``stopping`` and the operator decides. :func:`build_service` then builds the Procedure in
  that state and calls ``Procedure.restore`` (plan, steps, measurements, vision reference).
* :class:`ProcedureService` - the Procedure as a RigService, plus a boot-marker watchdog: a
  drive that reboots while the daemon runs puts it in fault "position lost" (no jog then).
* SIGTERM/SIGINT: stop both axes if a motion runs (abort; the procedure journals where they
  came to rest), journal why the daemon stopped, exit 0.
"""
from __future__ import annotations

import errno
import grp
import hmac
import logging
import os
import queue
import select
import signal
import socket
import stat
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from needlerig.controller import control_protocol as cp
from needlerig.controller.control_protocol import ErrorCode, ProtocolError
from needlerig.errors import GuardError, RigError

__all__ = [
    "RigService", "DaemonError", "ServerLimits", "ControlServer", "bind_unix_socket", "peer_credentials",
    "MOTION_STATE_NAMES", "DaemonOptions", "run_daemon", "recover_start", "StartDecision", "sd_notify",
]

_LOG = logging.getLogger("needlerig.daemon")

#: the machine's motion states by name (kept here so the server does not import the machine)
MOTION_STATE_NAMES: frozenset[str] = frozenset({"calibrating", "inserting", "retracting", "rotating", "withdrawing"})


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


class DaemonError(RigError):
    """The daemon cannot start (socket in use, bad permissions, bad options)."""


@dataclass(frozen=True)
class ServerLimits:
    """Socket limits, all in real seconds (a client's timing does not follow the rig's clock).

    ``line_timeout_s``: a started line must be complete within this; ``send_timeout_s``: a
    client must take each response within this; ``queue_lines``: responses/events buffered
    per client before it counts as too slow; ``respond_within_s``: a trigger still running
    after this is answered ``running`` (even if no motion state was entered);
    ``progress_period_s``: status events to subscribers while a motion state lasts.
    """

    max_clients: int = 16
    line_timeout_s: float = 5.0
    send_timeout_s: float = 2.0
    queue_lines: int = 512
    respond_within_s: float = 5.0
    progress_period_s: float = 0.25
    max_line_bytes: int = cp.MAX_LINE_BYTES


# ====================================================================== socket helpers
def bind_unix_socket(path: str | os.PathLike[str], *, group: str | int | None = None,
                     backlog: int = 16) -> socket.socket:
    """Create, bind and listen on a Unix socket with mode 0600 (0660 and ``group`` if given).

    The mode is set by the umask at bind time, so the socket is never reachable with wider
    permissions. A stale socket left by a killed daemon is replaced; a live one (something
    accepts connections) or a non-socket file at ``path`` is a :class:`DaemonError`.
    """
    path = Path(path)
    gid = None
    if group is not None:
        try:
            gid = group if isinstance(group, int) else grp.getgrnam(group).gr_gid
        except KeyError:
            raise DaemonError(f"socket group {group!r} does not exist") from None
    if not path.parent.is_dir():
        raise DaemonError(f"{path}: directory {path.parent} does not exist")
    try:
        st = path.lstat()
    except FileNotFoundError:
        st = None
    if st is not None:
        if not stat.S_ISSOCK(st.st_mode):
            raise DaemonError(f"{path} exists and is not a socket: refusing to replace it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(1.0)
        try:
            probe.connect(os.fspath(path))
        except (ConnectionRefusedError, FileNotFoundError):
            path.unlink(missing_ok=True)  # stale: nobody accepts on it (a killed daemon)
            _LOG.info("removed stale socket %s", path)
        except OSError as exc:
            raise DaemonError(f"{path}: cannot tell whether the socket is in use ({exc.strerror or exc})") from None
        else:
            raise DaemonError(f"{path}: another daemon is serving on this socket")
        finally:
            probe.close()
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    mode = 0o600 if gid is None else 0o660
    old_umask = os.umask(0o777 & ~mode)
    try:
        sock.bind(os.fspath(path))
    except OSError as exc:
        sock.close()
        raise DaemonError(f"{path}: cannot bind the control socket: {exc.strerror or exc}") from None
    finally:
        os.umask(old_umask)
    try:
        if gid is not None:
            os.chown(path, -1, gid)
        os.chmod(path, mode)
        sock.listen(backlog)
    except OSError as exc:
        sock.close()
        path.unlink(missing_ok=True)
        raise DaemonError(f"{path}: cannot set up the control socket: {exc.strerror or exc}") from None
    return sock


def peer_credentials(sock: socket.socket) -> tuple[int, int, int] | None:
    """(pid, uid, gid) of a Unix socket peer (Linux SO_PEERCRED), None where unsupported."""
    opt = getattr(socket, "SO_PEERCRED", None)
    if opt is None or sock.family != socket.AF_UNIX:
        return None
    try:
        data = sock.getsockopt(socket.SOL_SOCKET, opt, struct.calcsize("3i"))
    except OSError:
        return None
    pid, uid, gid = struct.unpack("3i", data)
    return pid, uid, gid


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


# ====================================================================== per-client connection
_CLOSE = object()


@dataclass(frozen=True)
class _Drain:
    """Queued after the last line to send: the writer closes the connection when it gets here."""

    reason: str


class _Connection:
    """One client: a reader thread (requests) and a writer thread (responses and events)."""

    def __init__(self, server: "ControlServer", sock: socket.socket, peer: str, *, needs_auth: bool,
                 creds: tuple[int, int, int] | None) -> None:
        self.server = server
        self.sock = sock
        self.peer = peer
        self.creds = creds
        self.needs_auth = needs_auth
        self.subscribed = False
        self.closed = threading.Event()
        self._out: queue.Queue[Any] = queue.Queue(maxsize=server.limits.queue_lines)
        self._close_lock = threading.Lock()
        sock.settimeout(server.limits.send_timeout_s)
        self._reader = threading.Thread(target=self._read_loop, name=f"ctl-read {peer}", daemon=True)
        self._writer = threading.Thread(target=self._write_loop, name=f"ctl-write {peer}", daemon=True)

    def start(self) -> None:
        self._writer.start()
        self._reader.start()

    def __repr__(self) -> str:
        return f"<client {self.peer}>"

    # ---------------------------------------------------------------- output
    def push(self, line: bytes) -> bool:
        """Queue a line; a client whose queue is full is too slow and is dropped."""
        if self.closed.is_set():
            return False
        try:
            self._out.put_nowait(line)
            return True
        except queue.Full:
            self.close(f"too slow: {self._out.maxsize} lines not read")
            return False

    def _write_loop(self) -> None:
        while True:
            item = self._out.get()
            if item is _CLOSE:
                break
            if isinstance(item, _Drain):
                self.close(item.reason)
                break
            try:
                self.sock.sendall(item)
            except (socket.timeout, TimeoutError):
                self.close(f"too slow: a line not taken within {self.server.limits.send_timeout_s:g} s")
                break
            except OSError as exc:
                self.close(f"send failed: {exc.strerror or exc}")
                break

    def finish(self, line: bytes | None, reason: str) -> None:
        """Send ``line`` (an error response) and whatever is queued before it, then close."""
        if line is not None and not self.push(line):
            return
        try:
            self._out.put_nowait(_Drain(reason))
        except queue.Full:
            self.close(reason)

    def close(self, reason: str) -> None:
        with self._close_lock:
            if self.closed.is_set():
                return
            self.closed.set()
        _LOG.info("client %s closed: %s", self.peer, reason)
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            self._out.put_nowait(_CLOSE)
        except queue.Full:
            pass
        self.server._forget(self)

    def join(self, timeout_s: float) -> None:
        for t in (self._reader, self._writer):
            if t.is_alive() and t is not threading.current_thread():
                t.join(timeout_s)
        try:
            self.sock.close()
        except OSError:
            pass

    # ---------------------------------------------------------------- input
    def _read_loop(self) -> None:
        limits = self.server.limits
        buffer = bytearray()
        partial_since: float | None = None
        try:
            while not self.closed.is_set():
                timeout = None
                if buffer:
                    assert partial_since is not None
                    timeout = max(0.0, partial_since + limits.line_timeout_s - time.monotonic())
                try:
                    readable, _, _ = select.select([self.sock], [], [], timeout)
                except (OSError, ValueError):
                    break
                if not readable:
                    self.finish(cp.error_response(ErrorCode.SLOW, f"incomplete request line for more than "
                                                  f"{limits.line_timeout_s:g} s: closing"), "slow sender")
                    return
                try:
                    chunk = self.sock.recv(65536)
                except (BlockingIOError, socket.timeout):
                    continue
                except OSError:
                    break
                if not chunk:
                    break
                if not buffer:
                    partial_since = time.monotonic()
                buffer += chunk
                while True:
                    nl = buffer.find(b"\n")
                    if nl < 0:
                        break
                    line = bytes(buffer[:nl + 1])
                    del buffer[:nl + 1]
                    partial_since = time.monotonic() if buffer else None
                    if len(line) > limits.max_line_bytes:
                        self._too_long(len(line))
                        return
                    if not self._handle_line(line):
                        return
                if len(buffer) > limits.max_line_bytes:
                    self._too_long(len(buffer))
                    return
        except BaseException:
            self.close("reader failed")
            raise
        self.finish(None, "disconnected")  # answer what was asked before the client hung up

    def _too_long(self, n: int) -> None:
        self.finish(cp.error_response(ErrorCode.TOO_LONG, f"request line of {n}+ bytes exceeds "
                                      f"{self.server.limits.max_line_bytes}: closing"), "line too long")

    def _handle_line(self, line: bytes) -> bool:
        """Answer one line; False when the connection must end."""
        stripped = line.strip()
        if not stripped:
            return True  # blank lines are ignored (e.g. a human typing with socat)
        try:
            request = cp.parse_request(stripped)
        except ProtocolError as exc:
            self.server.counters["bad_requests"] += 1
            if self.needs_auth:
                self.finish(cp.error_response(ErrorCode.UNAUTHORIZED, "send auth with the token first"),
                            "unauthenticated")
                return False
            self.push(cp.error_response(exc.code, str(exc), exc.request_id))
            return True
        if self.needs_auth:
            if request.cmd != "auth" or not self.server._token_ok(request.args.get("token", "")):
                self.finish(cp.error_response(ErrorCode.UNAUTHORIZED, "bad or missing token", request.id),
                            "bad token")
                return False
            self.needs_auth = False
            self.push(cp.ok_response({"authenticated": True}, request.id))
            return True
        self.server._serve(self, request)
        return True


# ====================================================================== the server
class _TriggerRunner:
    """Runs one trigger at a time on a worker thread (see module doc)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.busy: str | None = None
        self.wake = threading.Event()
        self.thread: threading.Thread | None = None


class ControlServer:
    """Serve ``service`` on a Unix socket (and optionally a loopback TCP port with a token).

    ``start()`` binds and starts the threads; ``stop()`` closes every connection and removes
    the socket file. ``allowed_uids``: peers (SO_PEERCRED) allowed besides root and the
    daemon's own user (the socket mode is the first line of defence, this the second);
    with ``group`` the group's members are allowed too.
    """

    def __init__(self, service: RigService, socket_path: str | os.PathLike[str] | None, *,
                 group: str | int | None = None, tcp: tuple[str, int] | None = None,
                 token: str | None = None, limits: ServerLimits = ServerLimits(),
                 allowed_uids: Sequence[int] = ()) -> None:
        if socket_path is None and tcp is None:
            raise DaemonError("no control socket configured")
        if tcp is not None:
            host = tcp[0]
            if host not in ("127.0.0.1", "::1", "localhost"):
                raise DaemonError(f"TCP control listener must be on loopback, not {host!r}")
            if not token or len(token) < 16:
                raise DaemonError("a TCP control listener needs a token of at least 16 characters")
        self.service = service
        self.socket_path = Path(socket_path) if socket_path is not None else None
        self.group = group
        self.tcp = tcp
        self._token = token
        self.limits = limits
        self._allowed_uids = {os.geteuid(), 0, *allowed_uids}
        self._gid = None
        if group is not None:
            try:
                self._gid = group if isinstance(group, int) else grp.getgrnam(group).gr_gid
            except KeyError:
                raise DaemonError(f"socket group {group!r} does not exist") from None
        self._listeners: list[socket.socket] = []
        self._socket_ino: int | None = None
        self._conns: list[_Connection] = []
        self._lock = threading.Lock()
        self._controller: _Connection | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        self._threads: list[threading.Thread] = []
        self._runner = _TriggerRunner()
        self._unsubscribe: Any = None
        self.counters: dict[str, int] = {"connections": 0, "requests": 0, "bad_requests": 0, "refused_peers": 0,
                                         "dropped": 0}
        self.tcp_address: tuple[str, int] | None = None

    # ---------------------------------------------------------------- lifetime
    def start(self) -> "ControlServer":
        if self.socket_path is not None:
            sock = bind_unix_socket(self.socket_path, group=self.group)
            self._socket_ino = self.socket_path.lstat().st_ino
            self._listeners.append(sock)
        if self.tcp is not None:
            family = socket.AF_INET6 if ":" in self.tcp[0] else socket.AF_INET
            t = socket.socket(family, socket.SOCK_STREAM)
            t.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                t.bind(self.tcp)
                t.listen(16)
            except OSError as exc:
                t.close()
                self._close_listeners()
                raise DaemonError(f"cannot listen on {self.tcp[0]}:{self.tcp[1]}: {exc.strerror or exc}") from None
            self.tcp_address = t.getsockname()[:2]
            self._listeners.append(t)
        self._unsubscribe = self.service.add_listener(self._on_service_event)
        try:
            state = self.service.status().get("state")
            self._last_state = state if isinstance(state, str) else None
        except Exception as exc:  # a status that cannot be read yet is not fatal for serving
            _LOG.warning("initial status failed: %s", exc)
        for target, name in ((self._accept_loop, "ctl-accept"), (self._progress_loop, "ctl-progress")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Close every connection and the listeners; remove the socket file if it is still ours."""
        if self._stop.is_set():
            return
        self._stop.set()
        os.write(self._wake_w, b"x")
        for th in self._threads:
            th.join(timeout_s)
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            c.close("daemon stopping")
        for c in conns:
            c.join(timeout_s)
        runner = self._runner.thread
        if runner is not None and runner.is_alive():
            runner.join(timeout_s)
        if callable(self._unsubscribe):
            try:
                self._unsubscribe()
            except Exception:  # pragma: no cover - a service's unsubscribe failing is not ours to fix
                _LOG.exception("unsubscribe failed")
        self._close_listeners()
        os.close(self._wake_r)
        os.close(self._wake_w)

    def _close_listeners(self) -> None:
        for s in self._listeners:
            s.close()
        self._listeners.clear()
        if self.socket_path is not None and self._socket_ino is not None:
            try:
                if self.socket_path.lstat().st_ino == self._socket_ino:
                    self.socket_path.unlink()
            except FileNotFoundError:
                pass
            self._socket_ino = None

    def __enter__(self) -> "ControlServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def client_count(self) -> int:
        with self._lock:
            return len(self._conns)

    @property
    def trigger_running(self) -> str | None:
        """The trigger whose phase is running on the worker thread, if any."""
        return self._runner.busy

    def wait_trigger_done(self, timeout_s: float) -> bool:
        """Wait until no trigger runs (tests, shutdown); True if none runs."""
        th = self._runner.thread
        if th is not None:
            th.join(timeout_s)
        return self._runner.busy is None

    # ---------------------------------------------------------------- accepting
    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                readable, _, _ = select.select([*self._listeners, self._wake_r], [], [])
            except (OSError, ValueError):
                return
            for lsock in readable:
                if lsock == self._wake_r or self._stop.is_set():
                    continue
                try:
                    conn_sock, addr = lsock.accept()
                except OSError as exc:
                    if exc.errno not in (errno.EAGAIN, errno.ECONNABORTED, errno.EINTR):
                        _LOG.warning("accept failed: %s", exc)
                    continue
                self._admit(conn_sock, addr, tcp=lsock.family != socket.AF_UNIX)

    def _admit(self, sock: socket.socket, addr: Any, *, tcp: bool) -> None:
        creds = None if tcp else peer_credentials(sock)
        peer = f"tcp {addr[0]}:{addr[1]}" if tcp else (f"pid {creds[0]} uid {creds[1]}" if creds else "unix")
        if creds is not None and not self._peer_allowed(creds):
            self.counters["refused_peers"] += 1
            _LOG.warning("refused client %s: not the daemon's user, root or group", peer)
            self._reject(sock, ErrorCode.UNAUTHORIZED, "permission denied")
            return
        with self._lock:
            if len(self._conns) >= self.limits.max_clients:
                full = True
            else:
                full = False
                conn = _Connection(self, sock, peer, needs_auth=tcp, creds=creds)
                self._conns.append(conn)
                self.counters["connections"] += 1
        if full:
            _LOG.warning("refused client %s: %d clients connected", peer, self.limits.max_clients)
            self._reject(sock, ErrorCode.BUSY, f"too many clients ({self.limits.max_clients})")
            return
        _LOG.info("client %s connected", peer)
        conn.start()

    def _peer_allowed(self, creds: tuple[int, int, int]) -> bool:
        _, uid, gid = creds
        if uid in self._allowed_uids:
            return True
        if self._gid is not None:
            if gid == self._gid:
                return True
            try:
                import pwd
                name = pwd.getpwuid(uid).pw_name
                return name in grp.getgrgid(self._gid).gr_mem
            except KeyError:
                return False
        return False

    @staticmethod
    def _reject(sock: socket.socket, code: str, message: str) -> None:
        try:
            sock.settimeout(0.5)
            sock.sendall(cp.error_response(code, message))
        except OSError:
            pass
        finally:
            sock.close()

    def _forget(self, conn: _Connection) -> None:
        with self._lock:
            if conn in self._conns:
                self._conns.remove(conn)
            if self._controller is conn:
                self._controller = None
                _LOG.info("client %s released control", conn.peer)

    def _token_ok(self, token: str) -> bool:
        return self._token is not None and hmac.compare_digest(token.encode(), self._token.encode())

    # ---------------------------------------------------------------- requests
    def _serve(self, conn: _Connection, request: cp.Request) -> None:
        self.counters["requests"] += 1
        rid = request.id
        if request.cmd == "trigger" and request.args["name"] == "abort" and not request.args.get("args"):
            request = cp.Request("abort", {}, rid)  # a stop is served like the abort command: always
        try:
            if request.cmd in cp.CONTROL_COMMANDS:
                self._claim(conn)
            if request.cmd == "status":
                conn.push(cp.ok_response(self._status(conn), rid))
            elif request.cmd == "triggers":
                st = self.service.status()
                conn.push(cp.ok_response({"state": st.get("state"), "triggers": list(self.service.triggers()),
                                          "running": self._runner.busy}, rid))
            elif request.cmd == "subscribe":
                conn.subscribed = True
                conn.push(cp.ok_response(self._status(conn), rid))
            elif request.cmd == "abort":
                _LOG.warning("abort from client %s", conn.peer)
                self.service.abort()
                conn.push(cp.ok_response(self._status(conn), rid))
            elif request.cmd == "trigger":
                name = request.args["name"]
                kwargs = dict(request.args.get("args", {}))
                self._run_trigger(conn, rid, name, lambda: self.service.trigger(name, **kwargs))
            elif request.cmd == "set_targets":
                targets = [tuple(t) for t in request.args["targets_mm"]]
                self._run_trigger(conn, rid, "set_targets", lambda: self.service.set_targets(targets))
            elif request.cmd == "auth":
                conn.push(cp.ok_response({"authenticated": True}, rid))  # Unix sockets need none
            else:  # pragma: no cover - parse_request knows the same commands
                raise ProtocolError(ErrorCode.UNKNOWN_COMMAND, f"unknown command {request.cmd!r}")
        except ProtocolError as exc:
            conn.push(cp.error_response(exc.code, str(exc), rid))
        except Exception as exc:
            code, message = self._classify(exc)
            conn.push(cp.error_response(code, message, rid))

    @staticmethod
    def _classify(exc: BaseException) -> tuple[str, str]:
        """An exception from the service -> (error code, message)."""
        name = type(exc).__name__
        if isinstance(exc, ProtocolError):
            return exc.code, str(exc)
        if isinstance(exc, GuardError):
            return ErrorCode.REFUSED, str(exc)
        if name == "TriggerError":
            return ErrorCode.NOT_ALLOWED, str(exc)
        if isinstance(exc, (RigError, ValueError)):
            return ErrorCode.RIG, f"{name}: {exc}" if not isinstance(exc, RigError) else str(exc)
        _LOG.error("internal error serving a request", exc_info=exc)
        return ErrorCode.INTERNAL, f"{name}: {exc}"

    def _claim(self, conn: _Connection) -> None:
        with self._lock:
            holder = self._controller
            if holder is None or holder.closed.is_set():
                self._controller = conn
                _LOG.info("client %s controls the rig", conn.peer)
                return
            if holder is conn:
                return
        raise ProtocolError(ErrorCode.NOT_CONTROLLER, f"read-only: client {holder.peer} controls the rig "
                            "(abort, status, triggers and subscribe are allowed)")

    def _status(self, conn: _Connection) -> dict[str, Any]:
        st = dict(self.service.status())
        with self._lock:
            holder = self._controller
            n = len(self._conns)
        st["client"] = {"controller": holder is conn, "controlled": holder is not None, "clients": n,
                        "running": self._runner.busy}
        return st

    def _run_trigger(self, conn: _Connection, rid: Any, name: str, call: Callable[[], Any]) -> None:
        runner = self._runner
        with runner.lock:
            if runner.busy is not None:
                raise ProtocolError(ErrorCode.NOT_ALLOWED, f"{runner.busy!r} is still running: wait for it "
                                    "or abort")
            runner.busy = name
            runner.wake.clear()
        outcome: dict[str, Any] = {}
        answered = threading.Event()
        answer_lock = threading.Lock()

        def work() -> None:
            try:
                outcome["result"] = call()
            except BaseException as exc:  # reported to the client, never kills the daemon
                outcome["error"] = exc
            finally:
                with runner.lock:
                    runner.busy = None
                runner.wake.set()
                with answer_lock:
                    late = answered.is_set()
                    answered.set()
                if late:
                    self._publish_done(name, outcome)
                else:
                    self._answer(conn, rid, outcome)

        th = threading.Thread(target=work, name=f"trigger {name}", daemon=True)
        runner.thread = th
        _LOG.info("trigger %s from client %s", name, conn.peer)
        th.start()
        deadline = time.monotonic() + self.limits.respond_within_s
        while True:
            runner.wake.wait(max(0.0, deadline - time.monotonic()))
            runner.wake.clear()  # before checking: a later wake-up is never lost
            with answer_lock:
                if answered.is_set():
                    return  # the worker answered: the trigger is done
                if self._moving_now() or time.monotonic() >= deadline:
                    answered.set()
                    break
        st = self._status(conn)
        conn.push(cp.ok_response({**st, "running": True, "trigger": name}, rid))

    def _moving_now(self) -> bool:
        return self._last_state in MOTION_STATE_NAMES

    _last_state: str | None = None

    def _answer(self, conn: _Connection, rid: Any, outcome: Mapping[str, Any]) -> None:
        if "error" in outcome:
            code, message = self._classify(outcome["error"])
            conn.push(cp.error_response(code, message, rid))
            return
        try:
            conn.push(cp.ok_response({**self._status(conn), "running": False}, rid))
        except Exception as exc:
            code, message = self._classify(exc)
            conn.push(cp.error_response(code, message, rid))

    def _publish_done(self, name: str, outcome: Mapping[str, Any]) -> None:
        event: dict[str, Any] = {"event": "trigger_done", "trigger": name, "succeeded": "error" not in outcome}
        if "error" in outcome:
            code, message = self._classify(outcome["error"])
            event["error"] = {"code": code, "message": message}
            _LOG.warning("trigger %s ended with %s: %s", name, code, message)
        try:
            event["state"] = self.service.status().get("state")
        except Exception as exc:  # the status read itself failing is reported in the event
            event["status_error"] = str(exc)
        self._broadcast(cp.event_line(event))

    # ---------------------------------------------------------------- events
    def _on_service_event(self, event: Any) -> None:
        """Service listener: runs in the firing thread under the machine's lock; only queues."""
        data = event.to_dict() if hasattr(event, "to_dict") else event
        if isinstance(data, Mapping):
            dest = data.get("to")
            if isinstance(dest, str):
                self._last_state = dest
                if dest in MOTION_STATE_NAMES:
                    self._runner.wake.set()
        try:
            line = cp.event_line(event)
        except Exception:
            _LOG.exception("cannot encode event %r", event)
            return
        self._broadcast(line)

    def _broadcast(self, line: bytes) -> None:
        with self._lock:
            targets = [c for c in self._conns if c.subscribed]
        for c in targets:
            if not c.push(line):
                self.counters["dropped"] += 1

    def _progress_loop(self) -> None:
        period = self.limits.progress_period_s
        while not self._stop.wait(period):
            with self._lock:
                any_subscriber = any(c.subscribed for c in self._conns)
            if not any_subscriber:
                continue
            try:
                st = self.service.status()
            except Exception as exc:
                _LOG.debug("status for progress failed: %s", exc)
                continue
            state = st.get("state")
            if isinstance(state, str):
                self._last_state = state
            if state in MOTION_STATE_NAMES or st.get("moving"):
                self._broadcast(cp.event_line({"event": "status", "status": st}))


# ====================================================================== start-up recovery
#: rest states whose data (radius, targets, plan, vision reference) live in the procedure only;
#: without Procedure.restore the daemon resumes them in ``ready`` (the needle is outside)
_OUTSIDE_STATES = frozenset({"calibrated", "targeted", "planned", "aligned", "done"})


@dataclass(frozen=True)
class StartDecision:
    """Where the daemon starts: ``state`` (a machine state name), why, and what the journal knew.

    ``complete_move``: the recovered motion state's move completed while the daemon was down
    (its completion trigger may be fired: that moves nothing). ``degraded``: the procedure
    cannot restore its plan, so a state was replaced by a safe one (``ready`` or ``stopping``).
    """

    state: str
    reason: str
    position_lost: bool = False
    complete_move: bool = False
    degraded: bool = False
    positions_trusted: bool = False  # the drives' counters agree with the journal: moves may start from them
    recovered_state: str | None = None
    next_step: int | None = None
    step_in_progress: int | None = None
    plan_steps: int | None = None
    positions_usteps: Mapping[str, int] = field(default_factory=dict)
    resume_step: int | None = None  # the interrupted insertion step the operator's insert continues

    def to_dict(self) -> dict[str, Any]:
        return {"state": self.state, "reason": self.reason, "position_lost": self.position_lost,
                "resume_step": self.resume_step,
                "complete_move": self.complete_move, "degraded": self.degraded,
                "positions_trusted": self.positions_trusted,
                "recovered_state": self.recovered_state, "next_step": self.next_step,
                "step_in_progress": self.step_in_progress, "plan_steps": self.plan_steps,
                "positions_usteps": dict(self.positions_usteps)}


def recover_start(recovered: Any, rig: Any, *, config_digest: str | None = None, clock: Any = None,
                  wait_timeout_s: float = 60.0, poll_s: float = 0.05, can_restore: bool = False,
                  journal: Any = None) -> StartDecision:
    """Decide the start state from the journal's :class:`RecoveredState` and the drives (``rig``).

    Only reads the drives (positions, position-reached, boot markers) - except that axes still
    moving after ``wait_timeout_s`` are stopped (MST), which is always safe. Never sends a move.
    Confirmed positions the drives agree with are journaled (``journal.confirmed``), a fault
    decision as a ``fault`` record.
    """
    from needlerig.clock import MonotonicClock
    from needlerig.controller.journal import check_against_drives
    from needlerig.controller.machine import State

    clock = clock or MonotonicClock()
    state = recovered.state
    plan_steps = len(recovered.plan.get("steps", [])) if isinstance(recovered.plan, Mapping) else None
    info = dict(recovered_state=None if state is None else state.value, next_step=recovered.next_step,
                step_in_progress=recovered.step_in_progress, plan_steps=plan_steps)
    if state in (None, State.disconnected, State.idle):
        return StartDecision("disconnected", "the journal holds no set-up axes: connect and set up", **info)
    try:
        deadline = clock.now() + wait_timeout_s
        while True:
            usteps = rig.read_usteps()
            markers = rig.boot_markers_present()
            moving = rig.moving()
            decision = check_against_drives(recovered, usteps, markers, moving_by_axis=moving,
                                            config_digest=config_digest)
            if decision.action != "wait":
                break
            if clock.now() >= deadline:
                problems = rig.stop_all()
                reason = (f"axes still moving {wait_timeout_s:g} s after the restart: stopped"
                          + (f" ({'; '.join(problems)})" if problems else "") + f"; {decision.reason}")
                if journal is not None:
                    journal.fault(reason)
                return StartDecision("fault", reason, positions_usteps=usteps, **info)
            _LOG.info("recovery: %s", decision.reason)
            clock.sleep(poll_s)
    except RigError as exc:
        reason = f"position unknown: cannot read the drives at start ({exc})"
        if journal is not None:
            journal.fault(reason)
        return StartDecision("fault", reason, position_lost=True, **info)
    positions = dict(decision.positions_usteps)
    if decision.action == "fault":
        if journal is not None and recovered.state is not State.fault:
            journal.fault(decision.reason, positions_usteps=positions)
        return StartDecision("fault", decision.reason, position_lost=decision.position_lost,
                             positions_usteps=positions, **info)
    if journal is not None:
        for name, value in decision.confirm_usteps.items():
            unit = recovered.axes[name].unit if name in recovered.axes else ""
            axis = rig.axis(name)
            journal.confirmed(name, value, axis.units.from_usteps(value), unit or axis.units.name)
    target = decision.state.value
    reason = decision.reason
    trusted = dict(positions_usteps=positions, positions_trusted=True, **info)
    if can_restore:
        resumed = _resume_at_rest(recovered, rig, positions)
        if resumed is not None:
            return StartDecision(resumed[0], resumed[1], resume_step=resumed[2], **trusted)
    if decision.last_move_complete and target in MOTION_STATE_NAMES:
        why_not = _completion_unsafe(recovered, target)
        if why_not is not None:
            return StartDecision("stopping", f"{reason}, but {why_not}: resumed in stopping (the operator "
                                 "decides: withdraw, jog or release)", **trusted)
    if can_restore or target in ("ready", "stopping", "fault"):
        return StartDecision(target, reason, complete_move=decision.last_move_complete, **trusted)
    if target in _OUTSIDE_STATES:
        why = (f"{reason}; the procedure cannot restore its calibration and plan after a restart: "
               "resumed in ready (calibrate again)")
        return StartDecision("ready", why, degraded=True, **trusted)
    what = "the move completed while the daemon was down" if decision.last_move_complete else reason
    why = (f"restarted in {target} ({what}); the procedure cannot restore its plan after a restart: "
           "resumed in stopping (withdraw, jog or release)")
    return StartDecision("stopping", why, degraded=True, **trusted)


def _resume_at_rest(recovered: Any, rig: Any, positions: Mapping[str, int]) -> tuple[str, str, int | None] | None:
    """(state, reason, step) to resume at rest a step the daemon's death interrupted, or None.
    Only when every axis is where the journal put it (its confirmed position or its last
    commanded target, i.e. at rest and not stopped half way). An insertion: the machine starts
    in ``aligned_for_next`` (``aligned`` if the needle is still at the port) with that step
    next, and the operator's ``insert`` continues it (``Procedure.restore``); a retraction (or
    a rotation not yet commanded): ``at_target``, the operator's ``retract``/``rotate``
    continues it. Nothing moves here. A measurement interrupted after its re-plan was
    journaled resumes at the target."""
    from needlerig.controller.machine import State
    from needlerig.controller.procedure import interrupted_step

    if recovered.state not in (State.inserting, State.measuring, State.retracting, State.rotating):
        return None
    for name, axis in recovered.axes.items():
        actual, tol = positions.get(name), 1
        if actual is None:
            return None
        if axis.pending_usteps and not (abs(actual - axis.pending_usteps[-1]) <= tol or
                                        (axis.confirmed_usteps is not None and abs(actual - axis.confirmed_usteps) <= tol)):
            return None  # stopped between the confirmed position and the target: the operator decides
    found = interrupted_step(recovered)
    if found is not None and found[1] != "insert":
        index, op = found
        return ("at_target", f"the daemon stopped while {recovered.state.value} (step {index}: {op}); the drives "
                "are at rest where the journal says: resumed in at_target, the operator's "
                f"{op} continues step {index}" + (" with its journaled absolute target" if op == "retract" else ""),
                index)
    index = None if found is None else found[0]
    if index is None:
        if recovered.state is State.measuring and recovered.step_in_progress is None and recovered.next_step == 0 \
                and recovered.plan is not None:
            return ("at_target", "the daemon stopped after the measurement at the target and its re-plan: "
                    "resumed in at_target", None)
        return None
    step = recovered.plan["steps"][index]
    ins = positions.get("insertion", 0)
    depth_mm = rig.axis("insertion").units.from_usteps(ins) if "insertion" in positions else 0.0
    outside = abs(ins) <= 1 and recovered.previous_state is State.aligned
    state = "aligned" if outside else "aligned_for_next"
    towards = f" towards P{step['target']}" if step.get("target") else ""
    what = "measuring" if recovered.state is State.measuring else "inserting"
    return (state, f"the daemon stopped while {what} (step {index}: insert{towards}); the drives are at rest "
            f"where the journal says (depth {depth_mm:.3f} mm): resumed in {state}, the operator's insert "
            f"continues step {index} with its journaled absolute targets", index)


def _completion_unsafe(recovered: Any, state: str, tolerance_mm: float = 0.01) -> str | None:
    """Why firing ``reached`` for a motion that completed while the daemon was down is not safe
    (None when it is): the completion must not start another move, and the completed move must
    be the end of the step in progress, not a part of it (a mid-course stop)."""
    if state == "retracting":
        return "its completion would start the rotation on its own"
    if state == "calibrating":
        return "an interrupted calibration must be redone"
    ins = recovered.axes.get("insertion")
    if state == "withdrawing":
        if ins is None or ins.commanded_units is None or abs(ins.commanded_units) > tolerance_mm:
            return "the completed move did not end at the port"
        return None
    if state == "inserting":
        plan, index = recovered.plan, recovered.step_in_progress
        steps = plan.get("steps") if isinstance(plan, Mapping) else None
        if not isinstance(steps, list) or index is None or not 0 <= index < len(steps):
            return "the journal does not say which step was running"
        step = steps[index]
        if not isinstance(step, Mapping) or step.get("op") != "insert" or step.get("length_mm") is None:
            return f"step {index} is not an insertion"
        if ins is None or ins.commanded_units is None or ins.confirmed_units is None:
            return "the insertion's start and target are not both in the journal"
        end = ins.confirmed_units + float(step["length_mm"])
        if abs(ins.commanded_units - end) > tolerance_mm:
            return (f"the completed move to {ins.commanded_units:.3f} mm was only part of step {index} "
                    f"(insert to {end:.3f} mm)")
    return None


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
