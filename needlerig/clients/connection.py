"""A client's connection to the daemon's control socket: one request at a time, events queued between.

The lines are encoded and decoded by :mod:`needlerig.service.protocol`; this module only moves them.
"""
from __future__ import annotations

import os
import socket
import time
from collections import deque
from typing import Any

from needlerig.errors import ControlError
from needlerig.service.protocol import MAX_LINE_BYTES, ErrorCode, encode, parse_message

#: a daemon line longer than this many protocol lines' worth of bytes is refused (a broken daemon)
MAX_BUFFERED_LINES = 16
#: seconds between connection attempts while the daemon's accept queue is full
CONNECT_RETRY_S = 0.01


class ControlClient:
    """A connection to the daemon: ``request()`` one at a time, events queued between them.

    ``address`` is a Unix socket path, or ``(host, port)`` for the loopback TCP listener (then
    ``token`` is sent first). ``timeout_s`` bounds connecting and each response (real time: the
    daemon's answer does not follow a simulated clock).
    """

    def __init__(self, address: str | os.PathLike[str] | tuple[str, int], *, timeout_s: float = 10.0,
                 token: str | None = None) -> None:
        self.address = address
        self.timeout_s = timeout_s
        self._token = token
        self._sock: socket.socket | None = None
        self._buffer = b""
        self._events: deque[dict[str, Any]] = deque()
        self._next_id = 1

    # ------------------------------------------------------------ connection
    def connect(self) -> "ControlClient":
        """Connect (and authenticate on TCP). A Unix socket whose accept queue is full (a flood of
        connections) refuses at once with EAGAIN: that is retried until ``timeout_s``, so that an
        abort gets to the daemon's own admission, which always serves it."""
        self.close()
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                sock = self._open()
                break
            except BlockingIOError as exc:
                if time.monotonic() >= deadline:
                    raise self._unreachable(exc) from None
                time.sleep(CONNECT_RETRY_S)
            except OSError as exc:
                raise self._unreachable(exc) from None
        self._sock = sock
        self._buffer = b""
        self._events.clear()
        if self._token is not None:
            self.request("auth", token=self._token)
        return self

    def _open(self) -> socket.socket:
        if isinstance(self.address, tuple):
            return socket.create_connection(self.address, timeout=self.timeout_s)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.settimeout(self.timeout_s)
            sock.connect(os.fspath(self.address))
        except BaseException:
            sock.close()
            raise
        return sock

    def _unreachable(self, exc: OSError) -> ControlError:
        where = self.address if isinstance(self.address, tuple) else os.fspath(self.address)
        return ControlError("unreachable", f"cannot connect to the daemon at {where}: {exc.strerror or exc}")

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def fileno(self) -> int:
        if self._sock is None:
            raise ControlError("unreachable", "not connected")
        return self._sock.fileno()

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def __enter__(self) -> "ControlClient":
        if self._sock is None:
            self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------ requests
    def send_raw(self, data: bytes) -> None:
        """Send bytes as they are (tests, fuzzing)."""
        if self._sock is None:
            raise ControlError("unreachable", "not connected")
        try:
            self._sock.sendall(data)
        except OSError as exc:
            self.close()
            raise ControlError("unreachable", f"daemon connection lost: {exc.strerror or exc}") from None

    def request(self, cmd: str, **args: Any) -> Any:
        """Send one request and return its ``result``; ControlError with the daemon's message."""
        rid = self._next_id
        self._next_id += 1
        body: dict[str, Any] = {"cmd": cmd, "id": rid, **args}
        self.send_raw(encode(body))
        deadline = time.monotonic() + self.timeout_s
        while True:
            line = self._read_line(deadline - time.monotonic())
            msg = None if line is None else parse_message(line)
            if msg is None:
                raise ControlError("timeout", f"no answer to {cmd!r} within {self.timeout_s:g} s")
            if "ok" not in msg:
                self._events.append(msg)
                continue
            if msg.get("id") not in (rid, None):
                continue  # a stale answer to an earlier, timed-out request
            if msg["ok"]:
                return msg.get("result")
            err = msg.get("error") or {}
            raise ControlError(str(err.get("code", ErrorCode.INTERNAL)), str(err.get("message", "error")))

    def pending_event(self) -> dict[str, Any] | None:
        """An event already received (while waiting for a response), or None."""
        return self._events.popleft() if self._events else None

    def read_message(self, timeout_s: float | None) -> dict[str, Any] | None:
        """The next line from the daemon (queued events first); None on timeout.

        ControlError "unreachable" when the daemon closed the connection.
        """
        if self._events:
            return self._events.popleft()
        line = self._read_line(timeout_s)
        return None if line is None else parse_message(line)

    def _read_line(self, timeout_s: float | None) -> bytes | None:
        if self._sock is None:
            raise ControlError("unreachable", "not connected")
        deadline = None if timeout_s is None else time.monotonic() + max(0.0, timeout_s)
        while b"\n" not in self._buffer:
            if len(self._buffer) > MAX_BUFFERED_LINES * MAX_LINE_BYTES:
                self.close()
                raise ControlError(ErrorCode.TOO_LONG, "daemon sent an over-long line")
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None
            self._sock.settimeout(remaining)
            try:
                chunk = self._sock.recv(65536)
            except (socket.timeout, BlockingIOError):
                return None
            except OSError as exc:
                self.close()
                raise ControlError("unreachable", f"daemon connection lost: {exc.strerror or exc}") from None
            if not chunk:
                self.close()
                raise ControlError("unreachable", "the daemon closed the connection")
            self._buffer += chunk
        line, _, self._buffer = self._buffer.partition(b"\n")
        return line

    def has_buffered_line(self) -> bool:
        """True if a complete line (or a queued event) can be read without waiting."""
        return bool(self._events) or b"\n" in self._buffer


__all__ = ["ControlClient", "ControlError"]
