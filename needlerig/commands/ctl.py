"""``needlerig ctl``: send one request to the rig service and print its answer.

::

    needlerig ctl --socket PATH status [--json]
    needlerig ctl --socket PATH triggers
    needlerig ctl --socket PATH trigger NAME [KEY=VALUE ...] [--wait]
    needlerig ctl --socket PATH abort
    needlerig ctl --socket PATH set-targets X,Y X,Y ...      (tissue frame, mm)
    needlerig ctl --tcp PORT --token-file FILE ...           (the optional loopback TCP listener)

Exit codes: 0 ok; 1 the daemon answered with an error (its message is printed); 2 bad
input; 3 the daemon cannot be reached or did not answer in time.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from needlerig.cli import CommandError, parse_numbers

DEFAULT_SOCKET = "/run/needlerig/control.sock"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--socket", default=DEFAULT_SOCKET, metavar="PATH",
                   help=f"the daemon's control socket (default {DEFAULT_SOCKET})")
    p.add_argument("--timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for the daemon's answer (default 10)")
    add_tcp_arguments(p)
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    st = sub.add_parser("status", help="state, depth, bevel, target, plan, measurements")
    st.add_argument("--json", action="store_true", help="print the whole status as JSON")
    sub.add_parser("triggers", help="the triggers allowed now")
    tr = sub.add_parser("trigger", help="fire one trigger (needs control of the rig)")
    tr.add_argument("name")
    tr.add_argument("args", nargs="*", metavar="KEY=VALUE",
                    help="trigger arguments, e.g. axis=insertion step=1 (numbers are sent as numbers)")
    tr.add_argument("--wait", action="store_true", help="if the trigger starts a motion, wait until it ends")
    sub.add_parser("abort", help="stop both axes now (allowed to every client)")
    ts = sub.add_parser("set-targets", help="set the targets (tissue mm)")
    ts.add_argument("targets", nargs="+", metavar="X,Y")


def add_tcp_arguments(p: argparse.ArgumentParser) -> None:
    """``--tcp PORT --token-file FILE``: the daemon's optional loopback TCP listener instead of the socket."""
    p.add_argument("--tcp", type=int, metavar="PORT", help="connect to 127.0.0.1:PORT instead of --socket")
    p.add_argument("--token-file", metavar="FILE", help="file holding the TCP token (needed with --tcp)")


def address_of(args: argparse.Namespace) -> tuple[Any, str | None]:
    """(address, token) from --socket or --tcp/--token-file; CommandError (exit 2) for bad values."""
    if args.tcp is None:
        if args.token_file:
            raise CommandError("--token-file is for --tcp only")
        return args.socket, None
    if not 1 <= args.tcp <= 65535:
        raise CommandError(f"bad --tcp {args.tcp!r}: a port 1..65535")
    if not args.token_file:
        raise CommandError("--tcp needs --token-file")
    try:
        with open(args.token_file, encoding="utf-8") as f:
            token = f.read().strip()
    except OSError as exc:
        raise CommandError(f"bad --token-file {args.token_file!r}: {exc.strerror or exc}") from None
    if not token:
        raise CommandError(f"bad --token-file {args.token_file!r}: empty")
    return ("127.0.0.1", args.tcp), token


def parse_kv(items: list[str]) -> dict[str, Any]:
    """``["axis=insertion", "step=1"]`` -> {"axis": "insertion", "step": 1.0}; CommandError on bad text."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise CommandError(f"bad trigger argument {item!r}: expected KEY=VALUE")
        if value in ("true", "false"):
            out[key] = value == "true"
            continue
        try:
            number = float(value)
        except ValueError:
            out[key] = value
            continue
        if number != number or number in (float("inf"), float("-inf")):
            raise CommandError(f"bad trigger argument {item!r}: values must be finite")
        out[key] = number
    return out


def _fmt(value: Any, unit: str = "", digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return f"{value:.{digits}f}{(' ' + unit) if unit else ''}"
    return str(value)


def format_status(st: dict[str, Any]) -> str:
    """A few human-readable lines of a status dict (also used by the menu's header).

    Targets are numbered from 1 (``target`` is the number of the current/next target).
    """
    lines = [f"state: {st.get('state')}"]
    if st.get("fault_reason"):
        lines.append(f"fault: {st['fault_reason']}")
    lines.append(f"depth: {_fmt(st.get('depth_mm'), 'mm')}   bevel: {_fmt(st.get('bevel_deg'), 'deg', 2)}"
                 f"   moving: {'yes' if st.get('moving') else 'no'}")
    targets = st.get("targets_mm") or []
    target = st.get("target")
    if targets:
        where = ""
        if isinstance(target, int) and 1 <= target <= len(targets):
            x, y = targets[target - 1]
            where = f"   target: P{target} at ({x:g}, {y:g}) mm"
        lines.append(f"targets: {len(targets)}{where}")
    plan = st.get("plan")
    steps = st.get("next_steps")
    if isinstance(plan, dict) and isinstance(plan.get("steps"), list):
        text = f"plan: {len(plan['steps'])} steps"
        if isinstance(steps, list):
            text += f", {len(steps)} to go" + (f", next: {describe_step(steps[0])}" if steps else "")
        lines.append(text)
    if st.get("next_trigger"):
        lines.append(f"next: {st['next_trigger']}")
    meas = st.get("measurements") or []
    if meas:
        lines.append(f"last measurement: {describe_measurement(meas[-1], targets)} ({len(meas)} so far)")
    bus = st.get("bus")
    if isinstance(bus, dict) and bus:
        lines.append("bus: " + ", ".join(f"{k} {v}" for k, v in bus.items()))
    if st.get("last_error"):
        lines.append(f"last error: {st['last_error']}")
    rec = st.get("recovery")
    if isinstance(rec, dict) and rec.get("recovered_state"):
        lines.append(f"restart: {rec.get('reason')}")
    return "\n".join(lines)


def describe_step(step: Any) -> str:
    """A plan step dict as short text (``insert 13.98 mm to P1``, ``rotate 180 deg``)."""
    if not isinstance(step, dict):
        return str(step)
    op = step.get("op", "?")
    if step.get("length_mm") is not None:
        text = f"{op} {step['length_mm']:.2f} mm"
    elif step.get("angle_deg") is not None:
        text = f"{op} {step['angle_deg']:g} deg"
    else:
        text = str(op)
    return text + (f" to P{step['target']}" if step.get("target") else "")


def describe_measurement(m: Any, targets: list[Any] | None = None) -> str:
    """One measurement dict as short text: the tip (mm) and, for a target, its distance to it."""
    if not isinstance(m, dict):
        return str(m)
    values = m.get("values") if isinstance(m.get("values"), dict) else m
    parts = []
    tip = values.get("tip_mm")
    if isinstance(tip, (list, tuple)) and len(tip) == 2:
        parts.append(f"tip ({tip[0]:.2f}, {tip[1]:.2f}) mm")
        k = m.get("target")
        if isinstance(k, int) and targets and 1 <= k <= len(targets):
            x, y = targets[k - 1]
            parts.append(f"P{k} error {((tip[0] - x) ** 2 + (tip[1] - y) ** 2) ** 0.5:.2f} mm")
    err = values.get("error_mm")
    if isinstance(err, (int, float)) and not isinstance(err, bool):
        parts.append(f"error {err:.2f} mm")
    fit = values.get("fit")
    radius = fit.get("radius_mm") if isinstance(fit, dict) else values.get("radius_mm")
    if isinstance(radius, (int, float)) and not isinstance(radius, bool):
        parts.append(f"radius {radius:.2f} mm")
    kind = m.get("kind")
    text = ", ".join(parts) if parts else json.dumps(values, default=str)[:120]
    return f"{kind}: {text}" if kind else text


def run(args: argparse.Namespace) -> int:
    from needlerig.controller.control_protocol import ControlClient, ControlError, targets_arg

    if not args.timeout > 0:
        raise CommandError(f"bad --timeout {args.timeout!r}: must be > 0")
    request: dict[str, Any]
    if args.action == "status":
        request = {"cmd": "status"}
    elif args.action == "triggers":
        request = {"cmd": "triggers"}
    elif args.action == "abort":
        request = {"cmd": "abort"}
    elif args.action == "trigger":
        request = {"cmd": "trigger", "name": args.name}
        kwargs = parse_kv(args.args)
        if kwargs:
            request["args"] = kwargs
    else:
        pairs = [parse_numbers(t, count=2, name="target") for t in args.targets]
        request = {"cmd": "set_targets", "targets_mm": targets_arg(pairs)}

    address, token = address_of(args)
    client = ControlClient(address, timeout_s=args.timeout, token=token)
    try:
        client.connect()
        if args.action == "trigger" and args.wait:
            client.request("subscribe")
        cmd = request.pop("cmd")
        result = client.request(cmd, **request)
        if args.action == "trigger" and args.wait and isinstance(result, dict) and result.get("running"):
            result = _wait_done(client, args.name)
    except ControlError as exc:
        code = 3 if exc.code in ("unreachable", "timeout") else 1
        raise CommandError(f"{exc}" if code == 3 else f"{exc.code}: {exc}", code) from None
    finally:
        client.close()
    _print_result(args, result)
    return 0


def _wait_done(client: Any, name: str) -> dict[str, Any]:
    """Wait (no time limit: a motion's length is the rig's) for the trigger_done event."""
    from needlerig.controller.control_protocol import ControlError

    while True:
        msg = client.read_message(None)
        if msg is None or msg.get("event") != "trigger_done":
            continue
        if not msg.get("succeeded"):
            err = msg.get("error") or {}
            raise ControlError(str(err.get("code", "rig_error")), str(err.get("message", f"{name} failed")))
        return client.request("status")


def _print_result(args: argparse.Namespace, result: Any) -> None:
    if args.action == "status":
        if args.json:
            print(json.dumps(result, indent=2, sort_keys=True))
        else:
            print(format_status(result))
    elif args.action == "triggers":
        names = result.get("triggers", []) if isinstance(result, dict) else []
        print("\n".join(names) if names else "(none)")
    else:
        st = result if isinstance(result, dict) else {}
        running = " (running)" if st.get("running") else ""
        print(f"state: {st.get('state')}{running}")
        if st.get("fault_reason"):
            print(f"fault: {st['fault_reason']}", file=sys.stderr)
