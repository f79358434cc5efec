"""``needlerig menu``: the operator's terminal menu for the rig service.

``needlerig menu [--socket PATH]`` shows the state and the triggers allowed now; type a
number. Works over ssh and from a pipe (each line waits for the previous command to end).
Exit codes: 0 quit or end of input; 1 a scripted command was refused; 3 the daemon could
not be reached (a pipe gives up after --give-up seconds; a terminal retries until q).
"""
from __future__ import annotations

import argparse

from needlerig.cli import add_tcp_arguments, address_of
from needlerig.errors import CommandError
from needlerig.service.protocol import DEFAULT_SOCKET_PATH


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", default=DEFAULT_SOCKET_PATH, metavar="PATH",
                   help=f"the daemon's control socket (default {DEFAULT_SOCKET_PATH})")
    p.add_argument("--reconnect", type=float, default=0.5, metavar="S",
                   help="seconds between reconnection attempts when the daemon is gone (default 0.5)")
    p.add_argument("--give-up", type=float, default=None, metavar="S",
                   help="stop reconnecting after S seconds (default: never on a terminal, 30 from a pipe)")
    add_tcp_arguments(p)


def run(args: argparse.Namespace) -> int:
    from needlerig.clients.menu import Menu

    if not args.reconnect > 0:
        raise CommandError(f"bad --reconnect {args.reconnect!r}: must be > 0")
    if args.give_up is not None and not args.give_up > 0:
        raise CommandError(f"bad --give-up {args.give_up!r}: must be > 0")
    address, token = address_of(args)
    return Menu(address, token=token, reconnect_s=args.reconnect, give_up_s=args.give_up).run()
