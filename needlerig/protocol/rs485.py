"""RS-485 direction control for adapters without it (a UART with a MAX485 on a rig PC's GPIO).

:func:`open_rs485_port` opens a serial device with pyserial's RS-485 mode: the kernel's
(``TIOCSRS485``: the driver switches the transceiver, exactly around each frame) where the driver
has it, otherwise pyserial's software toggling (:class:`serial.rs485.RS485`: RTS is set to the TX
level before each write, the write is flushed out, then RTS goes to the RX level, each with its
optional delay). A port that supports neither (no kernel mode, and its RTS line cannot be set) is
a :class:`~needlerig.errors.PortError` naming both reasons. A URL (``socket://`` to an
Ethernet-to-RS-485 gateway, ``tmclsim://``) has no RTS line: the gateway switches direction itself.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import serial
import serial.rs485

from needlerig.errors import PortError

__all__ = ["RS485Options", "open_rs485_port"]

Mode = Literal["auto", "kernel", "software"]


@dataclass(frozen=True)
class RS485Options:
    """pyserial's :class:`serial.rs485.RS485Settings`, delays in s; ``mode`` which to use."""

    rts_level_for_tx: bool = True
    rts_level_for_rx: bool = False
    delay_before_tx_s: float = 0.0
    delay_before_rx_s: float = 0.0
    mode: Mode = "auto"

    def settings(self) -> serial.rs485.RS485Settings:
        return serial.rs485.RS485Settings(rts_level_for_tx=self.rts_level_for_tx,
                                          rts_level_for_rx=self.rts_level_for_rx,
                                          delay_before_tx=self.delay_before_tx_s or None,
                                          delay_before_rx=self.delay_before_rx_s or None)


def _why(exc: BaseException) -> str:
    return str(exc) or type(exc).__name__


def open_rs485_port(port: str, options: RS485Options, *, baudrate: int, timeout_s: float,
                    serial_class: Any = serial.Serial, rs485_class: Any = serial.rs485.RS485) -> Any:
    """An open serial port in RS-485 mode (module doc); ``.rs485_kind`` says "kernel" or "software".

    ``serial_class``/``rs485_class``: the pyserial classes (tests give fakes built on them).
    """
    if "://" in port:
        raise PortError(f"RS-485 direction control (bus.rs485, --rs485): {port!r} is a URL, not a serial "
                        "device: the gateway or emulator behind it switches the line's direction itself")
    def open_with(cls: Any) -> Any:
        try:
            return cls(port, baudrate=baudrate, timeout=timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortError(f"cannot open serial port {port!r}: {_why(exc)}") from None

    kernel_problem = software_problem = None
    if options.mode in ("auto", "kernel"):
        ser = open_with(serial_class)
        try:
            ser.rs485_mode = options.settings()
            ser.rs485_kind = "kernel"
            return ser
        except (serial.SerialException, OSError, ValueError, NotImplementedError) as exc:
            kernel_problem = _why(exc)
            ser.close()
        if options.mode == "kernel":
            raise PortError(f"serial port {port!r}: the driver has no kernel RS-485 mode ({kernel_problem}); "
                            "use bus.rs485.mode software (RTS toggled by pyserial)")
    ser = open_with(rs485_class)
    try:
        ser.rts = options.rts_level_for_rx  # the line must be settable, and idle in receive
        ser.rs485_mode = options.settings()
        ser.rs485_kind = "software"
        return ser
    except (serial.SerialException, OSError, ValueError, NotImplementedError) as exc:
        software_problem = _why(exc)
        ser.close()
    kernel = f"no kernel RS-485 mode ({kernel_problem}); " if kernel_problem else ""
    raise PortError(f"serial port {port!r} supports no RS-485 direction control: {kernel}its RTS line "
                    f"cannot be set for software toggling ({software_problem})")
