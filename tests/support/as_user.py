"""Talk to a Unix socket as another user: fork, drop to ``uid`` (no setuid bit involved), connect."""
from __future__ import annotations

import os
import socket
from pathlib import Path


def connect_as(uid: int, path: Path, send: bytes | None = None) -> str:
    """Fork, drop to ``uid``, connect to ``path`` (and send ``send``); the child reports what happened:
    ``reply:<first bytes it got>``, ``permission-denied`` or ``oserror:<errno>``."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        os.close(r)
        try:
            os.setgroups([])
            os.setgid(uid)
            os.setuid(uid)
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(2.0)
            try:
                s.connect(str(path))
                if send is not None:
                    s.sendall(send)
                reply = s.recv(65536)  # a refused peer is told why at once, before it sends anything
                result = "reply:" + reply.decode(errors="replace")
            except PermissionError:
                result = "permission-denied"
            except OSError as exc:
                result = f"oserror:{exc.errno}"
            os.write(w, result.encode())
        finally:
            os._exit(0)
    os.close(w)
    data = b""
    while chunk := os.read(r, 65536):
        data += chunk
    os.close(r)
    os.waitpid(pid, 0)
    return data.decode()
