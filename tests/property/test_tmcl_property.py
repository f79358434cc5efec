"""Property tests: frame round trips, single-byte corruption, and fuzzing the resynchroniser."""
from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from needlerig.errors import ChecksumError, FrameError
from needlerig.protocol.bus import ReplyMatcher
from needlerig.protocol.tmcl import INT32_MAX, INT32_MIN, Command, Reply, Request, Status, VersionReply

byte = st.integers(0, 255)
int32 = st.integers(INT32_MIN, INT32_MAX)
status = st.sampled_from(list(Status))
requests = st.builds(Request, byte, byte, byte, byte, int32)
replies = st.builds(Reply, byte, byte, status, byte, int32)
SETTINGS = settings(deadline=None, max_examples=300, derandomize=True)


@SETTINGS
@given(requests)
def test_request_round_trip(req: Request) -> None:
    data = req.to_bytes()
    assert len(data) == 9 and Request.from_bytes(data) == req


@SETTINGS
@given(replies)
def test_reply_round_trip(reply: Reply) -> None:
    assert Reply.from_bytes(reply.to_bytes()) == reply


@SETTINGS
@given(replies, st.integers(0, 8), st.integers(1, 255))
def test_every_single_byte_corruption_of_a_reply_is_detected(reply: Reply, index: int, delta: int) -> None:
    data = bytearray(reply.to_bytes())
    data[index] = (data[index] + delta) % 256
    try:
        Reply.from_bytes(bytes(data))
    except ChecksumError:
        return
    raise AssertionError(f"corruption at byte {index} by {delta} not detected: {bytes(data).hex(' ')}")


@SETTINGS
@given(requests, st.integers(0, 8), st.integers(1, 255))
def test_every_single_byte_corruption_of_a_request_is_detected(req: Request, index: int, delta: int) -> None:
    data = bytearray(req.to_bytes())
    data[index] = (data[index] + delta) % 256
    try:
        Request.from_bytes(bytes(data))
    except ChecksumError:
        return
    raise AssertionError(f"corruption at byte {index} by {delta} not detected")


@SETTINGS
@given(st.binary(max_size=200))
def test_reply_parser_raises_only_frame_errors(data: bytes) -> None:
    try:
        Reply.from_bytes(data)
    except FrameError:
        pass
    try:
        VersionReply.from_bytes(data)
    except FrameError:
        pass


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in zip(points, points[1:])]


def _feed_all(matcher: ReplyMatcher, parts: list[bytes]) -> Reply | VersionReply | None:
    for part in parts:
        found = matcher.feed(part)
        if found is not None:
            return found
    return None


gap_like = st.builds(Request, st.integers(1, 16),
                     st.sampled_from([Command.GAP, Command.SAP, Command.MVP, Command.GGP]),
                     st.integers(0, 15), st.integers(0, 2), int32)


@settings(deadline=None, max_examples=400, derandomize=True)
@given(gap_like, st.binary(max_size=60), st.binary(max_size=20), int32, st.booleans(),
       st.lists(st.integers(0, 200), max_size=8), st.sampled_from(["auto", "on", "off"]))
def test_resync_finds_the_reply_in_garbage_and_never_returns_a_mismatch(
    req: Request, garbage: bytes, tail: bytes, value: int, with_echo: bool, cuts: list[int], echo: str
) -> None:
    true_reply = Reply(2, req.address, Status.OK, req.command, value)
    echo_bytes = req.to_bytes() if with_echo else b""
    # a late reply (other command byte) and a reply from another module, both well formed
    late = Reply(2, req.address, Status.OK, (req.command + 1) % 256, value ^ 1).to_bytes()
    foreign = Reply(2, (req.address % 16) + 1, Status.OK, req.command, value ^ 2).to_bytes()
    garbage = garbage[: len(garbage) // 2] + late + foreign + garbage[len(garbage) // 2:]
    stream = echo_bytes + garbage + true_reply.to_bytes() + tail
    m = ReplyMatcher(req, host_address=2, echo=echo)  # type: ignore[arg-type]
    found = _feed_all(m, _chunks(stream, cuts))
    if found is not None:
        assert isinstance(found, Reply)
        assert (found.reply_address, found.module_address, found.command) == (2, req.address, req.command)
        assert found.status in Status._value2member_map_
    if echo == "on" and not with_echo:
        # without the echo first, the true reply counts as late and is dropped
        assert found is None or found.to_bytes() in garbage + true_reply.to_bytes()[:8]
        return
    if found != true_reply:
        prefix = echo_bytes + garbage
        if found is not None:  # a frame in the garbage that fits the request (checksum and all)
            assert found.to_bytes() in garbage + true_reply.to_bytes()[:8]
        else:  # a checksum-valid foreign frame straddling the start of the reply was dropped whole
            assert any(_valid_frame_at(stream, i) for i in range(max(0, len(prefix) - 8), len(prefix)))


def _valid_frame_at(stream: bytes, i: int) -> bool:
    w = stream[i:i + 9]
    return len(w) == 9 and sum(w[:8]) % 256 == w[8]


@settings(deadline=None, max_examples=300, derandomize=True)
@given(gap_like, st.binary(min_size=0, max_size=300), st.lists(st.integers(0, 300), max_size=10))
def test_random_bytes_never_yield_a_mismatched_reply(req: Request, noise: bytes, cuts: list[int]) -> None:
    for echo in ("auto", "on", "off"):
        m = ReplyMatcher(req, host_address=2, echo=echo)  # type: ignore[arg-type]
        found = _feed_all(m, _chunks(noise, cuts))
        if found is not None:
            assert isinstance(found, Reply)
            assert (found.reply_address, found.module_address, found.command) == (2, req.address, req.command)
            assert found.to_bytes() in noise
        assert m.error is None or isinstance(m.error, FrameError)


@settings(deadline=None, max_examples=200, derandomize=True)
@given(st.integers(1, 16), st.binary(max_size=40),
       st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E), min_size=8, max_size=8))
def test_version_reply_is_found_after_noise_without_printable_runs(
    address: int, noise: bytes, version: str
) -> None:
    req = Request(address, Command.GET_FIRMWARE_VERSION, 0, 0, 0)
    noise = bytes(b for b in noise if b < 0x20)  # control bytes cannot start a false version reply
    m = ReplyMatcher(req, host_address=2)
    found = m.feed(noise + VersionReply(2, version).to_bytes())
    assert found == VersionReply(2, version)
