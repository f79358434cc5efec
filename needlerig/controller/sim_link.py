"""The emulator's placement and truth endpoints over HTTP, for a Procedure whose emulated rig runs in
another process (``needlerig sim-firmware --camera-http``; config ``camera.place_url``).

``place(entry_x_mm, angle_deg)`` POSTs /place (the needle at a port, tissue mm / deg);
``true_tip_mm()`` GETs /truth (the emulated tip, tissue mm). The in-process ``SimRig`` offers the same two.
"""
from __future__ import annotations

import json
import urllib.request
from typing import Any


class HttpSimLink:
    """The emulator's placement/truth endpoints when it runs in another process (POST /place, GET /truth)."""

    def __init__(self, base_url: str, timeout_s: float = 2.0) -> None:
        self.base = base_url.rstrip("/")
        if self.base.endswith("/place"):
            self.base = self.base[: -len("/place")]
        self.timeout_s = timeout_s

    def place(self, entry_x_mm: float, angle_deg: float) -> Any:
        body = json.dumps({"entry_x_mm": entry_x_mm, "angle_deg": angle_deg}).encode()
        req = urllib.request.Request(self.base + "/place", body, {"Content-Type": "application/json"})
        with urllib.request.urlopen(req, timeout=self.timeout_s) as r:
            return json.loads(r.read())

    def true_tip_mm(self) -> tuple[float, float]:
        with urllib.request.urlopen(self.base + "/truth", timeout=self.timeout_s) as r:
            tip = json.loads(r.read())["needle"]["tip_mm"]
        return float(tip[0]), float(tip[1])


__all__ = ["HttpSimLink"]
