"""``needlerig tmcl``: send one TMCL request, or scan the bus for modules (rig bring-up).

    needlerig tmcl --port URL [--baud 115200] [--echo auto|on|off] [--timeout 0.2] [--rs485 MODE]
                   ADDRESS COMMAND TYPE MOTOR VALUE
    needlerig tmcl --port URL scan [--max-address 16]

COMMAND may be a number or a name (``gap``, ``sap``, ``mvp``, ``firmware_version`` ...); TYPE
may name an axis parameter for GAP/SAP/STAP/RSAP (``actual_position``), a move type for MVP
(``absolute``, ``relative``) or ``ascii``/``binary`` for the firmware version; MOTOR may name
a global parameter bank for GGP/SGP (``module``, ``user_variables``). The reply is printed as
one JSON line. Exit 0 on an ok reply, 2 on bad input or a port that cannot be opened, 4 on an
error status, 5 on a timeout or no valid reply.
"""
from __future__ import annotations

import argparse
import enum
import json
from typing import Any

EXIT_STATUS = 4
EXIT_NO_REPLY = 5

_COMMAND_ALIASES = {"firmware_version": 136, "version": 136, "get_firmware_version": 136}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--port", required=True,
                        help="serial port or pyserial URL (/dev/ttyUSB0, socket://h:p, tmclsim://)")
    parser.add_argument("--baud", type=int, default=115200, help="baud rate (default 115200)")
    parser.add_argument("--echo", choices=("auto", "on", "off"), default="auto",
                        help="adapter echo handling (default auto)")
    parser.add_argument("--timeout", type=float, default=0.2, help="reply timeout in seconds (default 0.2)")
    parser.add_argument("--retries", type=int, default=2,
                        help="extra attempts for idempotent requests (default 2)")
    parser.add_argument("--rs485", choices=("auto", "kernel", "software"),
                        help="switch an RTS-driven transceiver (bus.rs485 in the rig config; RTS high "
                             "while sending): the kernel's RS-485 mode, pyserial's toggling, or either")
    parser.add_argument("--max-address", type=int, default=16,
                        help="scan: highest module address (default 16)")
    parser.add_argument("words", nargs="*", metavar="ADDRESS COMMAND TYPE MOTOR VALUE | scan",
                        help="one request, or 'scan'")


def _int(text: str, what: str) -> int:
    from needlerig.errors import CommandError

    try:
        return int(text, 0)
    except ValueError:
        raise CommandError(f"bad {what} {text!r}: expected an integer") from None


def _by_name(text: str, what: str, enums: tuple[type[enum.IntEnum], ...],
             aliases: dict[str, int] | None = None) -> int:
    from needlerig.errors import CommandError

    if text.lstrip("+-").isdigit() or text.lower().startswith(("0x", "-0x")):
        return _int(text, what)
    key = text.strip().lower().replace("-", "_")
    if aliases and key in aliases:
        return aliases[key]
    names: list[str] = sorted(aliases or {})
    for e in enums:
        for member in e:
            if member.name.lower() == key:
                return int(member)
            names.append(member.name.lower())
    known = ", ".join(dict.fromkeys(names)) if names else "numbers only"
    raise CommandError(f"bad {what} {text!r}: expected a number or one of: {known}")


def parse_request(words: list[str]) -> Any:
    """``[ADDRESS, COMMAND, TYPE, MOTOR, VALUE]`` (numbers or names) -> Request."""
    from needlerig.errors import CommandError, LimitError
    from needlerig.protocol.tmcl import (
        AxisParameter,
        Command,
        FirmwareVersionType,
        GlobalBank,
        MoveType,
        Request,
    )

    if len(words) != 5:
        raise CommandError(f"expected ADDRESS COMMAND TYPE MOTOR VALUE or 'scan', "
                           f"got {' '.join(words) or 'nothing'!r}")
    address = _int(words[0], "ADDRESS")
    command = _by_name(words[1], "COMMAND", (Command,), _COMMAND_ALIASES)
    type_enums: dict[int, tuple[type[enum.IntEnum], ...]] = {
        Command.GAP: (AxisParameter,), Command.SAP: (AxisParameter,), Command.STAP: (AxisParameter,),
        Command.RSAP: (AxisParameter,), Command.MVP: (MoveType,),
        Command.GET_FIRMWARE_VERSION: (FirmwareVersionType,),
    }
    type_ = _by_name(words[2], "TYPE", type_enums.get(command, ()))
    bank_commands = (Command.GGP, Command.SGP, Command.STGP, Command.RSGP)
    motor = _by_name(words[3], "MOTOR", (GlobalBank,) if command in bank_commands else ())
    value = _int(words[4], "VALUE")
    try:
        return Request(address, command, type_, motor, value)
    except LimitError as exc:
        raise CommandError(str(exc)) from None


def _open_bus(args: argparse.Namespace, **overrides: Any) -> Any:
    from needlerig.errors import CommandError, PortError
    from needlerig.protocol.bus import TmclBus

    if not args.timeout > 0:
        raise CommandError(f"bad --timeout {args.timeout!r}: must be > 0")
    if args.retries < 0:
        raise CommandError(f"bad --retries {args.retries!r}: must be >= 0")
    kwargs: dict[str, Any] = dict(baudrate=args.baud, echo=args.echo, timeout_s=args.timeout,
                                  retries=args.retries)
    kwargs.update(overrides)
    try:
        port: Any = args.port
        if getattr(args, "rs485", None):
            from needlerig.protocol.rs485 import RS485Options, open_rs485_port

            port = open_rs485_port(args.port, RS485Options(mode=args.rs485), baudrate=args.baud,
                                   timeout_s=args.timeout)
            kwargs["close_port"] = True
        return TmclBus(port, **kwargs)
    except PortError as exc:
        raise CommandError(str(exc)) from None
    except ValueError as exc:
        raise CommandError(f"bad port settings: {exc}") from None


def _reply_json(reply: Any) -> str:
    from needlerig.protocol.tmcl import VersionReply

    if isinstance(reply, VersionReply):
        return json.dumps({"reply_address": reply.reply_address, "version": reply.version})
    return json.dumps({
        "reply_address": reply.reply_address, "module_address": reply.module_address,
        "status": reply.status, "command": reply.command, "value": reply.value,
    })


def _send(args: argparse.Namespace) -> int:
    from needlerig.errors import CommandError, FrameError, PortError, TmclTimeout
    from needlerig.protocol.tmcl import Reply, Status

    request = parse_request(args.words)
    with _open_bus(args) as bus:
        try:
            reply = bus.transact(request, check_status=False)  # an error status is printed, then exit 4
        except (TmclTimeout, FrameError, PortError) as exc:
            raise CommandError(str(exc), EXIT_NO_REPLY) from None
    print(_reply_json(reply), flush=True)
    if isinstance(reply, Reply) and not reply.is_ok:
        from needlerig.protocol.tmcl import status_name

        name = status_name(reply.status)
        hint = "" if reply.status in Status._value2member_map_ else " (unknown status)"
        raise CommandError(f"module {request.address} answered with status {name}{hint}", EXIT_STATUS)
    return 0


def _scan(args: argparse.Namespace) -> int:
    from needlerig.errors import CommandError, FrameError, TmclStatusError, TmclTimeout
    from needlerig.protocol.tmcl import Command, FirmwareVersionType, Request, VersionReply

    if len(args.words) != 1:
        raise CommandError(f"'scan' takes no further words, got {' '.join(args.words[1:])!r}")
    if not 1 <= args.max_address <= 255:
        raise CommandError(f"bad --max-address {args.max_address}: expected 1..255")
    found = 0
    # A late answer from one address cannot pass the module-address check at the next one, so a
    # short quiet period suffices between addresses.
    with _open_bus(args, retries=0, quiet_s=min(args.timeout, 0.05)) as bus:
        for address in range(1, args.max_address + 1):
            # The binary version reply carries the module address (checked); the ASCII one does
            # not, so it is only asked of a module that has just answered.
            try:
                bus.transact(Request(address, Command.GET_FIRMWARE_VERSION, FirmwareVersionType.BINARY, 0, 0),
                             check_status=False)
            except (TmclTimeout, FrameError, TmclStatusError):
                continue
            firmware: str | None
            try:
                reply = bus.transact(Request(address, Command.GET_FIRMWARE_VERSION,
                                             FirmwareVersionType.ASCII, 0, 0))
                firmware = reply.version if isinstance(reply, VersionReply) else None
            except (TmclTimeout, FrameError, TmclStatusError):
                firmware = None
            print(json.dumps({"address": address, "firmware": firmware}), flush=True)
            found += 1
    if not found:
        raise CommandError(f"no module answered at addresses 1..{args.max_address} on {args.port}",
                           EXIT_NO_REPLY)
    return 0


def run(args: argparse.Namespace) -> int:
    if args.words[:1] == ["scan"]:
        return _scan(args)
    return _send(args)
