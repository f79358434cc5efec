"""ControlClient.connect retries while the daemon's accept queue is full (EAGAIN on a Unix socket)."""
from __future__ import annotations

import socket
import tempfile
import threading
import time
from pathlib import Path

import pytest

from needlerig.clients.connection import ControlClient
from needlerig.errors import ControlError


def _full_listener(path: Path) -> tuple[socket.socket, list[socket.socket]]:
    """A listener with a backlog of 0 whose queue is filled by non-blocking connections."""
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(0)
    fillers = []
    for _ in range(64):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.setblocking(False)
        try:
            s.connect(str(path))
        except BlockingIOError:
            s.close()
            break
        fillers.append(s)
    return server, fillers


def test_a_full_queue_is_retried_until_a_slot_frees() -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "ctl.sock"
        server, fillers = _full_listener(path)
        try:
            def free_a_slot() -> None:
                time.sleep(0.2)
                server.accept()[0].close()

            threading.Thread(target=free_a_slot, daemon=True).start()
            client = ControlClient(str(path), timeout_s=3.0)
            client.connect()  # would fail at once with "Resource temporarily unavailable" without retrying
            assert client.connected
            client.close()
        finally:
            for s in fillers:
                s.close()
            server.close()


def test_a_queue_that_stays_full_is_unreachable_after_the_timeout() -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "ctl.sock"
        server, fillers = _full_listener(path)
        try:
            t0 = time.monotonic()
            with pytest.raises(ControlError, match="cannot connect to the daemon") as info:
                ControlClient(str(path), timeout_s=0.3).connect()
            assert info.value.code == "unreachable" and 0.3 <= time.monotonic() - t0 < 2.0
        finally:
            for s in fillers:
                s.close()
            server.close()
