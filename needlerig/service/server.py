"""The daemon's control socket: serves a :class:`RigService` to clients.

* :class:`ControlServer` - the Unix control socket (mode 0600, or 0660 with a group), JSON
  lines per :mod:`needlerig.service.protocol`, one thread pair per admitted client.
  The first client to send ``trigger``/``set_targets`` becomes the *controlling* client until
  it disconnects; every other client is read-only (``status``, ``triggers``, ``subscribe``).
  ``abort`` is served to every client at any time, also while a trigger's motion runs (a
  stop is never refused). Malformed, unknown, wrongly typed requests get an error response;
  a line over 64 KiB, a partial line left hanging longer than ``line_timeout_s`` and a
  client that does not read its responses/events are dropped; the others are served on.
  A loopback TCP listener exists only if configured, and then every connection must send
  ``auth`` with the token first.
* Admission (:class:`ServerLimits`): at most ``max_clients`` clients, ``max_clients_per_peer``
  of them from one peer (a Unix peer's uid, a TCP peer's address). A client that sends no
  request within ``hello_timeout_s`` of connecting is closed. When there is no room, the
  read-only client idle longest (not the controlling one, not subscribed, quiet for at least
  ``evict_idle_s``) is told ``too_many_clients`` and closed to make room. Otherwise the new
  connection is *refused*, but an abort still gets through: a refused connection is held by
  the accept thread (one ``selectors`` loop for all of them, no thread each) for up to
  ``refused_wait_s``; if its first request is ``abort`` (on TCP after ``auth``), the abort is
  served by a small pool of threads and answered with the status; anything else, or
  nothing, is answered ``too_many_clients``. At most ``max_refused`` are held: a new one
  pushes out the oldest. No connection limit can block a stop.
* Triggers run one at a time on a worker thread (``Procedure.trigger`` blocks until the
  phase's motion completes): the response comes when the trigger returns, or as soon as the
  machine enters a motion state (``"running": true``); its end is then published as a
  ``trigger_done`` event.
* :class:`ServerLimits` (real seconds, bytes) and the socket helpers :func:`bind_unix_socket` and
  :func:`peer_credentials` (SO_PEERCRED); a socket that cannot be set up is a
  :class:`~needlerig.errors.DaemonError`.

The service is anything with the :class:`RigService` methods (tests drive it with a fake service);
errors it raises are told apart by type (:func:`classify`).
"""
from __future__ import annotations

import errno
import grp
import hmac
import logging
import math
import os
import queue
import select
import selectors
import socket
import stat
import struct
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from needlerig.errors import (
    DaemonError,
    GuardError,
    ProtocolError,
    RigError,
    TriggerArgumentError,
    TriggerError,
)
from needlerig.service import protocol as cp
from needlerig.service.protocol import MOTION_STATE_NAMES, ErrorCode

__all__ = ["ControlServer", "RigService", "ServerLimits", "bind_unix_socket", "classify", "peer_credentials"]

_LOG = logging.getLogger("needlerig.daemon")  # the daemon's log (one name for all its parts)

#: connections the kernel queues until the accept thread takes them (capped by net.core.somaxconn):
#: a client connecting with a timeout (ControlClient) fails at once (EAGAIN) when this queue is full,
#: so it is deep enough for a flood of connections to leave room for an abort
LISTEN_BACKLOG = 4096


@runtime_checkable
class RigService(Protocol):
    """What the control socket serves (``needlerig.service.rig_service.ProcedureService`` around a
    ``needlerig.procedure.Procedure``).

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
    # optional (issue 11; answered not_allowed without them): detect_targets() -> [bead dicts],
    # set_targets_px(points_px) -> like set_targets, the image positions through the camera model



@dataclass(frozen=True)
class ServerLimits:
    """Socket limits, all in real seconds (a client's timing does not follow the rig's clock).

    ``line_timeout_s``: a started line must be complete within this; ``send_timeout_s``: a
    client must take each response within this; ``queue_lines``: responses/events buffered
    per client before it counts as too slow; ``respond_within_s``: a trigger still running
    after this is answered ``running`` (even if no motion state was entered);
    ``progress_period_s``: status events to subscribers while a motion state lasts.

    Admission (see the module doc): ``max_clients`` in all and ``max_clients_per_peer`` from
    one uid (Unix) or address (TCP); ``hello_timeout_s``: a client must send its first request
    within this; ``evict_idle_s``: a read-only, unsubscribed client quiet this long may be
    closed to make room for a new one (``math.inf``: never); ``refused_wait_s``: how long a
    connection refused for lack of room may take to send ``abort``; ``max_refused``: refused
    connections held meanwhile.
    """

    max_clients: int = 32
    line_timeout_s: float = 5.0
    send_timeout_s: float = 2.0
    queue_lines: int = 512
    respond_within_s: float = 5.0
    progress_period_s: float = 0.25
    max_line_bytes: int = cp.MAX_LINE_BYTES
    max_clients_per_peer: int = 16
    hello_timeout_s: float = 5.0
    evict_idle_s: float = 30.0
    refused_wait_s: float = 1.0
    max_refused: int = 64

    def __post_init__(self) -> None:
        for name in ("max_clients", "max_clients_per_peer", "max_refused", "queue_lines"):
            if getattr(self, name) < 1:
                raise ValueError(f"ServerLimits.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("hello_timeout_s", "refused_wait_s", "line_timeout_s", "send_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ServerLimits.{name} must be > 0 s, got {getattr(self, name)}")


# ====================================================================== socket helpers
def bind_unix_socket(path: str | os.PathLike[str], *, group: str | int | None = None,
                     backlog: int | None = None) -> socket.socket:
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
            raise DaemonError(f"{path}: cannot tell whether the socket is in use "
                              f"({exc.strerror or exc})") from None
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
        sock.listen(LISTEN_BACKLOG if backlog is None else backlog)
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


def classify(exc: BaseException) -> tuple[str, str]:
    """An exception from the service -> (error code, message)."""
    name = type(exc).__name__
    if isinstance(exc, ProtocolError):
        return exc.code, str(exc)
    if isinstance(exc, GuardError):
        return ErrorCode.REFUSED, str(exc)
    if isinstance(exc, TriggerError):
        return ErrorCode.NOT_ALLOWED, str(exc)
    if isinstance(exc, TriggerArgumentError):
        return ErrorCode.BAD_REQUEST, str(exc)
    if isinstance(exc, (RigError, ValueError)):
        return ErrorCode.RIG, f"{name}: {exc}" if not isinstance(exc, RigError) else str(exc)
    _LOG.error("internal error serving a request", exc_info=exc)
    return ErrorCode.INTERNAL, f"{name}: {exc}"


# ====================================================================== per-client connection
_CLOSE = object()


@dataclass(frozen=True)
class _Drain:
    """Queued after the last line to send: the writer closes the connection when it gets here."""

    reason: str


class _Connection:
    """One client: a reader thread (requests) and a writer thread (responses and events)."""

    def __init__(self, server: "ControlServer", sock: socket.socket, peer: str, *, needs_auth: bool,
                 creds: tuple[int, int, int] | None, peer_key: str = "") -> None:
        self.server = server
        self.sock = sock
        self.peer = peer
        self.peer_key = peer_key  # what the per-peer limit counts: "uid N" or "tcp ADDRESS"
        self.creds = creds
        self.needs_auth = needs_auth
        self.subscribed = False
        # admission: read by the accept thread (hello timeout, eviction), written by the reader
        self.connected_at = time.monotonic()
        self.last_active = self.connected_at  # the last complete request line
        self.heard = False  # a complete request line came
        self.partial = False  # a started line is waiting for its end
        self.in_request = False  # a request is being served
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
        poller = select.poll()  # not select(): a daemon holding many sockets has fds >= FD_SETSIZE
        poller.register(self.sock, select.POLLIN)
        try:
            while not self.closed.is_set():
                deadline = None
                if buffer:
                    assert partial_since is not None
                    deadline = partial_since + limits.line_timeout_s
                if not self.heard:
                    hello = self.connected_at + limits.hello_timeout_s
                    deadline = hello if deadline is None else min(deadline, hello)
                timeout_ms = None
                if deadline is not None:
                    timeout_ms = max(0, math.ceil((deadline - time.monotonic()) * 1000))
                try:
                    events = poller.poll(timeout_ms)
                except (OSError, ValueError):
                    break
                if not events:
                    now = time.monotonic()
                    if deadline is not None and now < deadline:
                        continue
                    slow = partial_since is not None and now >= partial_since + limits.line_timeout_s
                    if not self.heard and not slow:
                        self.server.counters["silent_closed"] += 1
                        self.finish(cp.error_response(ErrorCode.SLOW, f"no request within "
                                                      f"{limits.hello_timeout_s:g} s of connecting: closing"),
                                    "sent no request")
                        return
                    self.finish(cp.error_response(ErrorCode.SLOW, f"incomplete request line for more than "
                                                  f"{limits.line_timeout_s:g} s: closing"), "slow sender")
                    return
                if any(ev & select.POLLNVAL for _, ev in events):
                    break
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
                    if not line.strip():
                        continue  # blank lines are ignored (e.g. a human typing with socat)
                    self.heard = True
                    self.in_request = True
                    try:
                        served = self._handle_line(line)
                    finally:
                        self.in_request = False
                        self.last_active = time.monotonic()
                    if not served:
                        return
                self.partial = bool(buffer)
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


# ====================================================================== refused connections
#: longest first line a refused connection may send (an abort, or a TCP auth, is far shorter)
_REFUSED_LINE_BYTES = 4096
#: threads serving the aborts of refused connections
_ABORT_WORKERS = 2
#: a refusal is logged at most once per this many seconds (a flood would fill the log)
_REFUSED_LOG_PERIOD_S = 5.0
_LISTENER = object()
_WAKE = object()


class _Refused:
    """A connection refused for lack of room, held by the accept thread: it may still send abort."""

    __slots__ = ("sock", "fd", "peer", "needs_auth", "why", "deadline", "buffer")

    def __init__(self, sock: socket.socket, peer: str, *, needs_auth: bool, why: str,
                 deadline: float) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.peer = peer
        self.needs_auth = needs_auth
        self.why = why
        self.deadline = deadline
        self.buffer = bytearray()


def _send_now(sock: socket.socket, line: bytes) -> None:
    """Send a short line without waiting (a fresh socket's buffer always takes it); errors are ignored."""
    try:
        sock.setblocking(False)
        sock.send(line)
    except OSError:
        pass


def _is_abort(request: cp.Request) -> bool:
    return request.cmd == "abort" or (request.cmd == "trigger" and request.args["name"] == "abort"
                                      and not request.args.get("args"))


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
        # refused connections: only the accept thread touches these (oldest first)
        self._refused: dict[int, _Refused] = {}
        self._selector: selectors.BaseSelector | None = None
        self._refused_log_at = 0.0
        self._accept_warned_at = 0.0
        self._refused_unlogged = 0
        self._aborts: queue.Queue[tuple[socket.socket, str, Any] | None] = queue.Queue()
        self.counters: dict[str, int] = {"connections": 0, "requests": 0, "bad_requests": 0,
                                         "refused_peers": 0, "dropped": 0, "silent_closed": 0,
                                         "evicted": 0, "refused_busy": 0, "refused_aborts": 0}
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
                t.listen(LISTEN_BACKLOG)
            except OSError as exc:
                t.close()
                self._close_listeners()
                raise DaemonError(f"cannot listen on {self.tcp[0]}:{self.tcp[1]}: "
                                  f"{exc.strerror or exc}") from None
            self.tcp_address = t.getsockname()[:2]
            self._listeners.append(t)
        self._unsubscribe = self.service.add_listener(self._on_service_event)
        try:
            state = self.service.status().get("state")
            self._last_state = state if isinstance(state, str) else None
        except Exception as exc:  # a status that cannot be read yet is not fatal for serving
            _LOG.warning("initial status failed: %s", exc)
        for lsock in self._listeners:
            lsock.setblocking(False)  # the accept loop takes what is there and goes back to its selector
        workers = [(self._abort_loop, f"ctl-abort {i + 1}") for i in range(_ABORT_WORKERS)]
        for target, name in ((self._accept_loop, "ctl-accept"), (self._progress_loop, "ctl-progress"),
                             *workers):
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
        for _ in range(_ABORT_WORKERS):
            self._aborts.put(None)
        for th in self._threads:
            th.join(timeout_s)
        while True:  # aborts still queued (the workers are gone): the connections are closed
            try:
                item = self._aborts.get_nowait()
            except queue.Empty:
                break
            if item is not None:
                item[0].close()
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
        """Accept connections, and hold the refused ones until they send abort or their time is up.

        One selector for the listeners and every refused connection: nothing here waits on a
        client (sends are short lines on fresh sockets, made without waiting)."""
        sel = selectors.DefaultSelector()  # epoll: no FD_SETSIZE limit, cheap with many sockets
        self._selector = sel
        try:
            for lsock in self._listeners:
                sel.register(lsock, selectors.EVENT_READ, _LISTENER)
            sel.register(self._wake_r, selectors.EVENT_READ, _WAKE)
            while not self._stop.is_set():
                timeout = None
                if self._refused:
                    oldest = next(iter(self._refused.values()))
                    timeout = max(0.0, oldest.deadline - time.monotonic())
                try:
                    events = sel.select(timeout)
                except (OSError, ValueError):
                    return
                if self._stop.is_set():
                    return
                try:
                    ready = []
                    for key, _ in events:
                        if key.data is _LISTENER:
                            ready.append(key.fileobj)
                        elif isinstance(key.data, _Refused):
                            self._refused_read(key.data)  # before accepting: a waiting abort goes first
                    self._refused_expire(time.monotonic())
                    for lsock in ready:
                        self._accept_from(lsock)
                except Exception:  # the accept loop is how an abort gets in: it must go on
                    _LOG.exception("accept loop error")
                    time.sleep(0.05)
        finally:
            for r in list(self._refused.values()):
                self._refused_close(r, cp.error_response(ErrorCode.BUSY, "daemon stopping"))
            self._selector = None
            sel.close()

    def _accept_from(self, lsock: Any) -> None:
        for _ in range(64):  # then back to the selector: the refused connections' lines come first
            try:
                conn_sock, addr = lsock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    if self._refused:  # out of descriptors: the oldest refused connection makes room
                        oldest = next(iter(self._refused.values()))
                        self._refused_close(oldest, cp.error_response(ErrorCode.BUSY, oldest.why))
                        continue
                    now = time.monotonic()
                    if now >= self._accept_warned_at:
                        _LOG.warning("accept failed: %s", exc)
                        self._accept_warned_at = now + _REFUSED_LOG_PERIOD_S
                    time.sleep(0.05)  # nothing to free: do not spin (the connection waits in the backlog)
                elif exc.errno not in (errno.EAGAIN, errno.ECONNABORTED, errno.EINTR):
                    _LOG.warning("accept failed: %s", exc)
                return
            try:
                self._admit(conn_sock, addr, tcp=lsock.family != socket.AF_UNIX)
            except Exception:  # one connection must not end the accept loop
                _LOG.exception("admitting a client failed")
                conn_sock.close()

    def _admit(self, sock: socket.socket, addr: Any, *, tcp: bool) -> None:
        creds = None if tcp else peer_credentials(sock)
        peer = f"tcp {addr[0]}:{addr[1]}" if tcp else (f"pid {creds[0]} uid {creds[1]}" if creds else "unix")
        key = f"tcp {addr[0]}" if tcp else (f"uid {creds[1]}" if creds else "unix")
        if creds is not None and not self._peer_allowed(creds):
            self.counters["refused_peers"] += 1
            _LOG.warning("refused client %s: not the daemon's user, root or group", peer)
            self._reject(sock, ErrorCode.UNAUTHORIZED, "permission denied")
            return
        victim = None
        with self._lock:
            why, same_peer = self._no_room(key)
            if why is not None:
                victim = self._idlest(key if same_peer else None)
                if victim is not None:
                    self._conns.remove(victim)  # its slot is the new client's now; it closes meanwhile
                    why = None
            if why is None:
                conn = _Connection(self, sock, peer, needs_auth=tcp, creds=creds, peer_key=key)
                self._conns.append(conn)
                self.counters["connections"] += 1
        if victim is not None:
            self.counters["evicted"] += 1
            idle = time.monotonic() - victim.last_active
            _LOG.warning("client %s evicted (idle %.1f s) to admit %s", victim.peer, idle, peer)
            victim.finish(cp.error_response(ErrorCode.BUSY, f"too many clients: closing this one, idle for "
                                            f"{idle:.1f} s, to admit another"), "evicted")
        if why is not None:
            self._refuse(sock, peer, why, tcp=tcp)
            return
        _LOG.info("client %s connected", peer)
        try:
            conn.start()
        except RuntimeError as exc:  # no thread to be had: the client is told so and closed
            _LOG.error("cannot serve client %s: %s", peer, exc)
            _send_now(sock, cp.error_response(ErrorCode.BUSY, f"cannot serve another client: {exc}"))
            conn.close("no thread")
            sock.close()

    def _no_room(self, key: str) -> tuple[str | None, bool]:
        """(why a client from ``key`` cannot be admitted, whether its own peer is full); under _lock."""
        limits = self.limits
        if sum(1 for c in self._conns if c.peer_key == key) >= limits.max_clients_per_peer:
            return f"too many clients from {key} ({limits.max_clients_per_peer})", True
        if len(self._conns) >= limits.max_clients:
            return f"too many clients ({limits.max_clients})", False
        return None, False

    def _idlest(self, key: str | None) -> _Connection | None:
        """The read-only client (of peer ``key`` if given) quiet longest, if quiet for at least
        evict_idle_s; under _lock."""
        now = time.monotonic()
        best, best_idle = None, self.limits.evict_idle_s
        for c in self._conns:
            if (c is self._controller or c.subscribed or c.in_request or c.partial or c.closed.is_set()
                    or (key is not None and c.peer_key != key)):
                continue
            idle = now - c.last_active
            if idle >= best_idle:
                best, best_idle = c, idle
        return best

    # ---------------------------------------------------------------- refused connections
    def _refuse(self, sock: socket.socket, peer: str, why: str, *, tcp: bool) -> None:
        """No room: hold the connection for refused_wait_s, in case its request is an abort."""
        self.counters["refused_busy"] += 1
        self._log_refused(peer, why)
        sel = self._selector
        if sel is None:
            self._reject(sock, ErrorCode.BUSY, why)
            return
        if len(self._refused) >= self.limits.max_refused:
            oldest = next(iter(self._refused.values()))
            self._refused_close(oldest, cp.error_response(ErrorCode.BUSY, oldest.why))
        sock.setblocking(False)
        r = _Refused(sock, peer, needs_auth=tcp, why=why,
                     deadline=time.monotonic() + self.limits.refused_wait_s)
        try:
            sel.register(sock, selectors.EVENT_READ, r)
        except (OSError, ValueError):
            self._reject(sock, ErrorCode.BUSY, why)
            return
        self._refused[r.fd] = r
        self._refused_read(r)  # a client that sent at once (ctl abort) is served at once

    def _log_refused(self, peer: str, why: str) -> None:
        now = time.monotonic()
        if now < self._refused_log_at:
            self._refused_unlogged += 1
            return
        more = f" ({self._refused_unlogged} more refused before)" if self._refused_unlogged else ""
        _LOG.warning("refused client %s: %s; only an abort is served to it%s", peer, why, more)
        self._refused_unlogged = 0
        self._refused_log_at = now + _REFUSED_LOG_PERIOD_S

    def _refused_close(self, r: _Refused, line: bytes | None) -> None:
        self._refused.pop(r.fd, None)
        sel = self._selector
        if sel is not None:
            try:
                sel.unregister(r.sock)
            except (KeyError, ValueError, OSError):
                pass
        if line is not None:
            _send_now(r.sock, line)
        r.sock.close()

    def _refused_expire(self, now: float) -> None:
        while self._refused:
            oldest = next(iter(self._refused.values()))
            if oldest.deadline > now:
                return
            self._refused_close(oldest, cp.error_response(ErrorCode.BUSY, oldest.why))

    def _refused_read(self, r: _Refused) -> None:
        try:
            chunk = r.sock.recv(_REFUSED_LINE_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._refused_close(r, None)
            return
        if not chunk:  # the client stopped sending: tell it why it was not served
            self._refused_close(r, cp.error_response(ErrorCode.BUSY, r.why))
            return
        r.buffer += chunk
        while (nl := r.buffer.find(b"\n")) >= 0:
            line = bytes(r.buffer[:nl]).strip()
            del r.buffer[:nl + 1]
            if line and not self._refused_line(r, line):
                return
        if len(r.buffer) > _REFUSED_LINE_BYTES:
            self._refused_close(r, cp.error_response(ErrorCode.BUSY, r.why))

    def _refused_line(self, r: _Refused, line: bytes) -> bool:
        """One request of a refused connection; False when it is done with (closed or handed on)."""
        try:
            request: cp.Request | None = cp.parse_request(line)
        except ProtocolError as exc:
            request, rid = None, exc.request_id
        else:
            rid = request.id
        if r.needs_auth:
            if request is None or request.cmd != "auth" or not self._token_ok(request.args.get("token", "")):
                self._refused_close(r, cp.error_response(ErrorCode.UNAUTHORIZED, "bad or missing token", rid))
                return False
            r.needs_auth = False
            _send_now(r.sock, cp.ok_response({"authenticated": True}, rid))
            return True
        if request is None or not _is_abort(request):
            self._refused_close(r, cp.error_response(ErrorCode.BUSY, r.why, rid))
            return False
        waiting = self._aborts.qsize()
        if waiting >= self.limits.max_refused:  # an abort flood: the stops already queued will be made
            self._refused_close(r, cp.error_response(ErrorCode.BUSY, f"{waiting} aborts are waiting to be "
                                                     "served: closing", rid))
            return False
        self._refused.pop(r.fd, None)
        sel = self._selector
        if sel is not None:
            try:
                sel.unregister(r.sock)
            except (KeyError, ValueError, OSError):
                pass
        self._aborts.put((r.sock, r.peer, rid))
        return False

    def _abort_loop(self) -> None:
        """Serve the aborts of refused connections: stop, answer with the status, close."""
        while True:
            item = self._aborts.get()
            if item is None:
                return
            sock, peer, rid = item
            try:
                self.counters["requests"] += 1
                self.counters["refused_aborts"] += 1
                _LOG.warning("abort from client %s (refused for lack of room)", peer)
                try:
                    self.service.abort()
                    line = cp.ok_response(self._status(None), rid)
                except Exception as exc:
                    code, message = classify(exc)
                    line = cp.error_response(code, message, rid)
                sock.setblocking(True)
                sock.settimeout(self.limits.send_timeout_s)
                sock.sendall(line)
            except OSError as exc:
                _LOG.info("client %s gone before its abort was answered: %s", peer, exc)
            except Exception:  # the worker must keep serving
                _LOG.exception("serving an abort failed")
            finally:
                sock.close()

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
        _send_now(sock, cp.error_response(code, message))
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
            elif request.cmd == "set_targets" and "targets_px" in request.args:
                points = [tuple(t) for t in request.args["targets_px"]]
                self._run_trigger(conn, rid, "set_targets",
                                  lambda: self._service_call("set_targets_px", points))
            elif request.cmd == "set_targets":
                targets = [tuple(t) for t in request.args["targets_mm"]]
                self._run_trigger(conn, rid, "set_targets", lambda: self.service.set_targets(targets))
            elif request.cmd == "set_obstacles":
                kwargs = {k: request.args[k] for k in ("obstacles", "clearance_mm") if k in request.args}
                self._run_trigger(conn, rid, "set_obstacles",
                                  lambda: self.service.trigger("set_obstacles", **kwargs))
            elif request.cmd == "detect_targets":
                if self._runner.busy is not None:
                    raise ProtocolError(ErrorCode.NOT_ALLOWED,
                                        f"detect_targets: {self._runner.busy!r} is running "
                                        "(the camera is the phase's): wait for it")
                beads = self._service_call("detect_targets")
                conn.push(cp.ok_response({"beads": beads, "order": "x"}, rid))
            elif request.cmd == "auth":
                conn.push(cp.ok_response({"authenticated": True}, rid))  # Unix sockets need none
            else:  # pragma: no cover - parse_request knows the same commands
                raise ProtocolError(ErrorCode.UNKNOWN_COMMAND, f"unknown command {request.cmd!r}")
        except ProtocolError as exc:
            conn.push(cp.error_response(exc.code, str(exc), rid))
        except Exception as exc:
            code, message = classify(exc)
            conn.push(cp.error_response(code, message, rid))


    def _service_call(self, name: str, *args: Any) -> Any:
        """An optional RigService method (detect_targets, set_targets_px): not_allowed without it."""
        method = getattr(self.service, name, None)
        if method is None:
            raise ProtocolError(ErrorCode.NOT_ALLOWED, f"this rig service has no {name}")
        return method(*args)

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

    def _status(self, conn: _Connection | None) -> dict[str, Any]:
        """The service's status and this client's view (``conn`` None: a refused connection's abort)."""
        st = dict(self.service.status())
        with self._lock:
            holder = self._controller
            n = len(self._conns)
        st["client"] = {"controller": holder is not None and holder is conn, "controlled": holder is not None,
                        "clients": n, "running": self._runner.busy}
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
            code, message = classify(outcome["error"])
            conn.push(cp.error_response(code, message, rid))
            return
        try:
            conn.push(cp.ok_response({**self._status(conn), "running": False}, rid))
        except Exception as exc:
            code, message = classify(exc)
            conn.push(cp.error_response(code, message, rid))

    def _publish_done(self, name: str, outcome: Mapping[str, Any]) -> None:
        event: dict[str, Any] = {"event": "trigger_done", "trigger": name,
                                 "succeeded": "error" not in outcome}
        if "error" in outcome:
            code, message = classify(outcome["error"])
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
