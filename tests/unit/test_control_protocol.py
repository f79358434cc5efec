"""The control protocol's schema and validation (pure, no sockets), with hypothesis properties."""
from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlerig.errors import ControlError, ProtocolError
from needlerig.service import protocol as cp
from needlerig.service.protocol import ErrorCode, parse_request

PROPS = settings(deadline=None, max_examples=150)


def code_of(line: bytes | str) -> str:
    with pytest.raises(ProtocolError) as info:
        parse_request(line)
    return info.value.code


# ------------------------------------------------------------------ valid requests
def test_each_command_parses() -> None:
    assert parse_request(b'{"cmd": "status"}\n') == cp.Request("status", {}, None)
    assert parse_request('{"cmd": "triggers", "id": 7}').id == 7
    r = parse_request(b'{"cmd": "trigger", "name": "jog", '
                      b'"args": {"axis": "insertion", "step": -1, "fast": true}}')
    assert r.cmd == "trigger" and r.args == {"name": "jog",
                                             "args": {"axis": "insertion", "step": -1, "fast": True}}
    r = parse_request(b'{"cmd": "trigger", "name": "insert"}')
    assert r.args == {"name": "insert", "args": {}}
    r = parse_request(b'{"cmd": "set_targets", "targets_mm": [[89.1, 68.2], [102, 64]], "id": "a1"}')
    assert r.args["targets_mm"] == ((89.1, 68.2), (102.0, 64.0)) and r.id == "a1"
    r = parse_request(b'{"cmd": "set_targets", "targets_px": [[320.5, 240], [100, 7]]}')
    assert r.args == {"targets_px": ((320.5, 240.0), (100.0, 7.0))} and parse_request(r.to_line()) == r
    assert parse_request(b'{"cmd": "detect_targets", "id": 3}') == cp.Request("detect_targets", {}, 3)
    assert parse_request(b'{"cmd": "abort"}').cmd == "abort"
    assert parse_request(b'{"cmd": "subscribe"}').cmd == "subscribe"
    assert parse_request(b'{"cmd": "auth", "token": "t"}').args == {"token": "t"}


def test_trigger_args_lists_become_tuples() -> None:
    r = parse_request(b'{"cmd": "trigger", "name": "set_targets", "args": {"targets_mm": [[1, 2], [3, 4]]}}')
    assert r.args["args"]["targets_mm"] == ((1.0, 2.0), (3.0, 4.0))
    r = parse_request(b'{"cmd": "trigger", "name": "x", "args": {"v": [1, 2.5]}}')
    assert r.args["args"]["v"] == (1.0, 2.5)


def test_control_commands_are_the_ones_that_change_the_procedure() -> None:
    assert cp.CONTROL_COMMANDS == {"trigger", "set_targets", "set_obstacles"}
    assert "abort" not in cp.CONTROL_COMMANDS  # anyone may stop the rig


def test_set_obstacles_request_is_checked() -> None:
    req = cp.parse_request(b'{"cmd": "set_obstacles", "obstacles": [{"circle": [1, 2, 3]}, '
                           b'{"polygon": [[0, 0], [1, 0], [0, 1]]}], "clearance_mm": 2}\n')
    assert req.args == {"obstacles": [{"circle": [1.0, 2.0, 3.0]},
                                      {"polygon": [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]}], "clearance_mm": 2.0}
    assert cp.parse_request(b'{"cmd": "set_obstacles", "obstacles": []}\n').args == {"obstacles": []}
    for bad in (b'{"cmd": "set_obstacles"}', b'{"cmd": "set_obstacles", "obstacles": {"circle": [1, 2, 3]}}',
                b'{"cmd": "set_obstacles", "obstacles": [{"circle": [1, 2]}]}',
                b'{"cmd": "set_obstacles", "obstacles": [{"circle": [1, 2, 3], "polygon": []}]}',
                b'{"cmd": "set_obstacles", "obstacles": [{"polygon": [[0, 0], [1, 0]]}]}',
                b'{"cmd": "set_obstacles", "obstacles": [{"circle": [1, 2, 1e999]}]}',
                b'{"cmd": "set_obstacles", "obstacles": [], "clearance_mm": "1"}'):
        with pytest.raises(ProtocolError) as info:
            cp.parse_request(bad + b"\n")
        assert info.value.code == cp.ErrorCode.BAD_REQUEST


# ------------------------------------------------------------------ invalid requests
@pytest.mark.parametrize("line, code", [
    (b"", ErrorCode.MALFORMED),
    (b"{", ErrorCode.MALFORMED),
    (b"\xc3\x28", ErrorCode.MALFORMED),
    (b'"status"', ErrorCode.MALFORMED),
    (b"[]", ErrorCode.MALFORMED),
    (b'{"cmd": "status", "v": Infinity}', ErrorCode.MALFORMED),
    (b'{"cmd": "status", "v": NaN}', ErrorCode.MALFORMED),
    (b"[" * 30000 + b"]" * 30000, ErrorCode.MALFORMED),  # deep nesting: an error, never a crash
    (b"{}", ErrorCode.BAD_REQUEST),
    (b'{"cmd": null}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": ["status"]}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "STATUS"}', ErrorCode.UNKNOWN_COMMAND),
    (b'{"cmd": "status", "verbose": true}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "status", "id": true}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "status", "id": 1.5}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "status", "id": 99999999999999999999999}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "trigger", "name": "ins\\u00e9rt"}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "trigger", "name": "2go"}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "trigger", "name": "go", "args": {"1x": 1}}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "trigger", "name": "go", "args": {"x": [[1, 2, 3]]}}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "trigger", "name": "go", "args": {"x": [true]}}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "set_targets", "targets_mm": [[1, 2, 3]]}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "set_targets", "targets_mm": [[1, false]]}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "set_targets", "targets_mm": [[1, 1e999]]}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "set_targets"}', ErrorCode.BAD_REQUEST),
    (b'{"cmd": "auth", "token": 5}', ErrorCode.BAD_REQUEST),
])
def test_invalid_lines_get_the_right_code(line: bytes, code: str) -> None:
    assert code_of(line) == code


def test_error_messages_name_what_is_wrong() -> None:
    with pytest.raises(ProtocolError, match=r"'targets_mm'\[1\] must be \[x_mm, y_mm\]"):
        parse_request(b'{"cmd": "set_targets", "targets_mm": [[1, 2], [3]]}')
    with pytest.raises(ProtocolError, match="unknown command 'launch' .known: status"):
        parse_request(b'{"cmd": "launch"}')
    with pytest.raises(ProtocolError, match="set_targets: give exactly one of 'targets_mm' and 'targets_px'"):
        parse_request(b'{"cmd": "set_targets"}')
    with pytest.raises(ProtocolError, match="give exactly one of"):
        parse_request(b'{"cmd": "set_targets", "targets_mm": [[1, 2]], "targets_px": [[3, 4]]}')
    with pytest.raises(ProtocolError, match=r"'targets_px'\[0\] must be \[u, v\]"):
        parse_request(b'{"cmd": "set_targets", "targets_px": [[1, "a"]]}')
    with pytest.raises(ProtocolError, match="detect_targets: unknown field 'px'"):
        parse_request(b'{"cmd": "detect_targets", "px": 1}')
    with pytest.raises(ProtocolError, match="status: unknown field 'x'"):
        parse_request(b'{"cmd": "status", "x": 1}')


def test_error_keeps_the_request_id() -> None:
    with pytest.raises(ProtocolError) as info:
        parse_request(b'{"cmd": "nope", "id": "r-9"}')
    assert info.value.request_id == "r-9"
    with pytest.raises(ProtocolError) as info:
        parse_request(b'{"cmd": "nope", "id": [1]}')
    assert info.value.request_id is None


def test_line_length_limit_is_64_kib_with_the_newline() -> None:
    head = b'{"cmd": "status", "p": "'
    exact = head + b"x" * (cp.MAX_LINE_BYTES - len(head) - 3) + b'"}\n'
    assert len(exact) == cp.MAX_LINE_BYTES
    assert code_of(exact) == ErrorCode.BAD_REQUEST  # parsed: refused for the unknown field only
    assert code_of(exact[:-3] + b'x"}\n') == ErrorCode.TOO_LONG


def test_too_many_targets_and_args() -> None:
    many = json.dumps({"cmd": "set_targets", "targets_mm": [[1, 1]] * (cp.MAX_TARGETS + 1)})
    assert code_of(many) == ErrorCode.BAD_REQUEST
    args = {f"a{i}": i for i in range(17)}
    assert code_of(json.dumps({"cmd": "trigger", "name": "x", "args": args})) == ErrorCode.BAD_REQUEST


# ------------------------------------------------------------------ encoding
def test_responses_and_events_are_one_json_line() -> None:
    line = cp.ok_response({"depth_mm": 1.5, "t": (1, 2), "nan": float("nan")}, 3)
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    assert json.loads(line) == {"ok": True, "id": 3, "result": {"depth_mm": 1.5, "t": [1, 2], "nan": None}}
    err = json.loads(cp.error_response(ErrorCode.REFUSED, "no", "x"))
    assert err == {"ok": False, "id": "x", "error": {"code": "refused", "message": "no"}}
    ev = json.loads(cp.event_line({"event": "status", "ok": True, "status": {"state": "idle"}}))
    assert ev == {"event": "status", "status": {"state": "idle"}}  # an event never carries "ok"


def test_event_from_a_machine_event() -> None:
    from needlerig.procedure.machine import StateChange
    from needlerig.procedure.states import State

    change = StateChange("insert", State.aligned, State.inserting, {"x": (1, 2)})
    ev = json.loads(cp.event_line(change))
    assert ev["event"] == "transition" and ev["from"] == "aligned" and ev["to"] == "inserting"
    assert ev["kwargs"] == {"x": [1, 2]}


def test_parse_message_tells_responses_from_events() -> None:
    assert cp.parse_message(b'{"ok": true, "result": 1}')["result"] == 1
    assert cp.parse_message(b'{"event": "status"}')["event"] == "status"
    for bad in (b"nope", b"[1]", b'{"neither": 1}'):
        with pytest.raises(ControlError):
            cp.parse_message(bad)


# ------------------------------------------------------------------ properties
_names = st.from_regex(r"[A-Za-z_][A-Za-z0-9_]{0,20}", fullmatch=True)
_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**9, 10**9), _finite, st.text(max_size=30))
_requests = st.one_of(
    st.builds(lambda: {"cmd": "status"}),
    st.builds(lambda: {"cmd": "abort"}),
    st.builds(lambda n, a: {"cmd": "trigger", "name": n, "args": a}, _names,
              st.dictionaries(_names, _scalars, max_size=5)),
    st.builds(lambda t: {"cmd": "set_targets", "targets_mm": t},
              st.lists(st.tuples(_finite, _finite).map(list), min_size=1, max_size=cp.MAX_TARGETS)),
    st.builds(lambda t: {"cmd": "set_targets", "targets_px": t},
              st.lists(st.tuples(_finite, _finite).map(list), min_size=1, max_size=cp.MAX_TARGETS)),
    st.builds(lambda: {"cmd": "detect_targets"}),
)


@PROPS
@given(_requests, st.one_of(st.none(), st.integers(-1000, 1000), st.text(max_size=20)))
def test_valid_requests_round_trip(obj: dict, rid) -> None:
    if rid is not None:
        obj = {**obj, "id": rid}
    line = cp.encode(obj)
    req = parse_request(line)
    assert req.cmd == obj["cmd"] and req.id == rid
    again = parse_request(req.to_line())
    assert again == req
    if obj["cmd"] == "set_targets":
        key = "targets_mm" if "targets_mm" in obj else "targets_px"
        assert req.args[key] == tuple((float(x), float(y)) for x, y in obj[key])


@PROPS
@given(st.binary(max_size=300))
def test_arbitrary_bytes_never_crash_the_parser(data: bytes) -> None:
    try:
        req = parse_request(data)
    except ProtocolError as exc:
        assert exc.code in {ErrorCode.MALFORMED, ErrorCode.BAD_REQUEST, ErrorCode.UNKNOWN_COMMAND,
                            ErrorCode.TOO_LONG}
        assert str(exc)
    else:
        assert req.cmd in cp.COMMANDS


@PROPS
@given(st.recursive(st.one_of(_scalars, st.floats()), lambda c: st.one_of(
    st.lists(c, max_size=4), st.dictionaries(st.text(max_size=8), c, max_size=4)), max_leaves=20))
def test_arbitrary_json_is_accepted_or_refused_with_a_code(value) -> None:
    for obj in (value, {"cmd": "trigger", "name": "x", "args": value},
                {"cmd": "set_targets", "targets_mm": value}):
        try:
            text = json.dumps(obj)
        except ValueError:
            continue
        try:
            req = parse_request(text)
        except ProtocolError as exc:
            assert exc.code in {ErrorCode.MALFORMED, ErrorCode.BAD_REQUEST, ErrorCode.UNKNOWN_COMMAND}
            continue
        if req.cmd == "set_targets":
            assert all(math.isfinite(c) for t in req.args["targets_mm"] for c in t)
