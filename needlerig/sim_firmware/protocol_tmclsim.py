"""pyserial URL handler ``tmclsim://``: the emulated bus in process, beneath real serial code.

Importing :mod:`needlerig.sim_firmware` adds it to ``serial.protocol_handler_packages``,
so ``serial.serial_for_url(url)`` accepts:

- ``tmclsim://NAME``: attach to a rig started with ``SimRig.start(transport="inprocess")``
  (its ``.url``); tests then step its clock, inject faults and read its truth.
- ``tmclsim://`` or ``tmclsim://?config=PATH&clock=real|scaled|fake&factor=F``: a private
  rig for this port (defaults, or the ``sim:`` section of PATH), reachable as ``port.rig``
  and stopped when the port closes.

Bytes written go to the bus at once; replies become readable at their due time (turnaround
and optional wire timing in real time), like a serial port with a device on it.
``reset_input_buffer`` discards what has arrived, not what is still on its way.
"""
from __future__ import annotations

import heapq
import itertools
import threading
import time
import urllib.parse

from serial.serialutil import PortNotOpenError, SerialBase, SerialException, to_bytes

from needlerig.errors import ConfigError


class Serial(SerialBase):
    """A serial port whose other end is an emulated TMCL bus."""

    BAUDRATES = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600, 1000000)

    def __init__(self, *args, **kwargs) -> None:
        self.rig = None
        self._own_rig = False
        self._rx = bytearray()
        self._pending: list[tuple[float, int, bytes]] = []
        self._seq = itertools.count()
        self._cond = threading.Condition()
        self._cancel = False
        super().__init__(*args, **kwargs)

    # ------------------------------------------------------------ open/close
    def open(self) -> None:
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        self._attach(self.port)
        self.is_open = True
        self.reset_input_buffer()

    def _attach(self, url: str) -> None:
        from needlerig.sim_firmware.config import ClockConfig, SimConfig, load_sim_config
        from needlerig.sim_firmware.serve import SimRig, make_clock, registered_rig

        parts = urllib.parse.urlsplit(url)
        if parts.scheme.lower() != "tmclsim":
            raise SerialException(f"expected a tmclsim:// URL, got {url!r}")
        name = parts.netloc or parts.path.strip("/")
        options = urllib.parse.parse_qs(parts.query, keep_blank_values=True)
        if name:
            if options:
                raise SerialException(f"{url}: options are only for a private rig (tmclsim://?config=...)")
            rig = registered_rig(name)
            if rig is None:
                raise SerialException(f"{url}: no in-process rig named {name!r} (start one with "
                                      "SimRig.start(transport='inprocess'))")
            self.rig, self._own_rig = rig, False
            return
        known = {"config", "clock", "factor"}
        for key in options:
            if key not in known:
                raise SerialException(f"{url}: unknown option {key!r} (known: {', '.join(sorted(known))})")
        try:
            config = load_sim_config(options["config"][0]) if "config" in options else SimConfig()
            clock = None
            if "clock" in options:
                factor = float(options.get("factor", ["1"])[0])
                clock = make_clock(ClockConfig(kind=options["clock"][0], factor=factor))  # type: ignore[arg-type]
        except (ConfigError, ValueError) as exc:
            raise SerialException(f"{url}: {exc}") from None
        self.rig, self._own_rig = SimRig(config, clock), True

    def close(self) -> None:
        if self.is_open:
            self.is_open = False
            with self._cond:
                self._cancel = True
                self._cond.notify_all()
            if self._own_rig and self.rig is not None:
                self.rig.stop()
        super().close()

    def _reconfigure_port(self) -> None:
        if not isinstance(self._baudrate, int) or self._baudrate <= 0:
            raise ValueError(f"invalid baudrate: {self._baudrate!r}")

    # ------------------------------------------------------------------ data
    def _collect(self) -> None:
        now = time.monotonic()
        while self._pending and self._pending[0][0] <= now:
            self._rx += heapq.heappop(self._pending)[2]

    @property
    def in_waiting(self) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        with self._cond:
            self._collect()
            return len(self._rx)

    def write(self, data) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        data = to_bytes(data)
        items = self.rig.bus.feed(data)
        with self._cond:
            for due, chunk in items:
                heapq.heappush(self._pending, (due, next(self._seq), chunk))
            self._cond.notify_all()
        return len(data)

    def read(self, size: int = 1) -> bytes:
        if not self.is_open:
            raise PortNotOpenError()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        with self._cond:
            self._cancel = False
            while True:
                self._collect()
                if len(self._rx) >= size or self._cancel:
                    break
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                waits = [t - now for t in ([self._pending[0][0]] if self._pending else [])]
                if deadline is not None:
                    waits.append(deadline - now)
                self._cond.wait(max(0.0, min(waits)) if waits else None)
            out = bytes(self._rx[:size])
            del self._rx[:size]
            return out

    def cancel_read(self) -> None:
        with self._cond:
            self._cancel = True
            self._cond.notify_all()

    def reset_input_buffer(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()
        with self._cond:
            self._collect()
            self._rx.clear()

    def reset_output_buffer(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()

    @property
    def out_waiting(self) -> int:
        return 0

    def flush(self) -> None:
        return

    def _update_break_state(self) -> None:
        return

    def _update_rts_state(self) -> None:
        return

    def _update_dtr_state(self) -> None:
        return

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True
