"""The emulated multi-drop bus: addressing, timing, echo, framing and every fault."""
from __future__ import annotations

import pytest

from needlerig.clock import FakeClock
from needlerig.errors import ChecksumError
from needlerig.protocol.tmcl import AxisParameter as P
from needlerig.protocol.tmcl import Command, Reply, Request, Status
from needlerig.sim_firmware.bus import EmulatedBus
from needlerig.sim_firmware.config import BusConfig, FaultConfig, ModuleConfig
from needlerig.sim_firmware.module import EmulatedModule


def make_bus(faults: FaultConfig | None = None, **bus_kw) -> tuple[EmulatedBus, FakeClock, FakeClock]:
    clock, wire = FakeClock(), FakeClock(100.0)
    config = BusConfig(modules=(ModuleConfig(address=1), ModuleConfig(address=2)), **bus_kw)
    modules = [EmulatedModule(m, clock) for m in config.modules]
    return EmulatedBus(modules, config, faults, wire_clock=wire), clock, wire


def gap(address: int, param: int = P.ACTUAL_POSITION) -> Request:
    return Request(address, Command.GAP, param, 0, 0)


def test_only_the_addressed_module_answers():
    bus, _, _ = make_bus()
    for address in (1, 2):
        out = bus.feed(gap(address).to_bytes())
        assert len(out) == 1
        assert Reply.from_bytes(out[0][1]).module_address == address
    assert bus.feed(gap(9).to_bytes()) == []


def test_turnaround_and_wire_timing():
    bus, _, wire = make_bus(turnaround_s=0.002)
    [(due, _)] = bus.feed(gap(1).to_bytes())
    assert due == pytest.approx(wire.now() + 0.002)
    bus, _, wire = make_bus(turnaround_s=0.002, wire_timing=True, baud=9600)
    [(due, _)] = bus.feed(gap(1).to_bytes())
    assert due == pytest.approx(wire.now() + 0.002 + 2 * 90 / 9600)


def test_echo_comes_before_the_reply():
    bus, _, _ = make_bus(echo=True)
    req = gap(2).to_bytes()
    out = bus.feed(req)
    assert out[0][1] == req
    assert Reply.from_bytes(out[1][1]).module_address == 2
    assert out[0][0] <= out[1][0]


def test_bytes_split_across_writes_form_one_frame_and_a_long_gap_resyncs():
    bus, _, wire = make_bus(frame_gap_s=0.05)
    req = gap(1).to_bytes()
    assert bus.feed(req[:4]) == []
    assert len(bus.feed(req[4:])) == 1
    assert bus.feed(b"\x55\x66") == []  # noise from the host side
    wire.advance(0.2)
    assert len(bus.feed(req)) == 1  # the stale partial frame was discarded
    assert bus.stats.discarded_bytes == 2


def test_bad_checksum_gets_status_1():
    bus, _, _ = make_bus()
    bad = bytearray(gap(1).to_bytes())
    bad[8] ^= 0x01
    reply = Reply.from_bytes(b"".join(d for _, d in bus.feed(bytes(bad))))
    assert reply.status == Status.WRONG_CHECKSUM and reply.command == Command.GAP


def test_drop_nth_loses_one_reply_but_executes_the_request():
    bus, clock, _ = make_bus()
    bus.inject("drop", nth=2)
    assert bus.transact(gap(1)) != b""
    assert bus.transact(Request(1, Command.MVP, 0, 0, 500)) == b""  # executed, reply lost
    clock.advance(10)
    assert Reply.from_bytes(bus.transact(gap(1))).value == 500
    assert bus.stats.dropped == 1


def test_drop_probability_is_seeded_and_reproducible():
    def pattern() -> list[bool]:
        bus, _, _ = make_bus(FaultConfig(seed=42, drop_probability=0.3))
        return [bus.transact(gap(1)) == b"" for _ in range(200)]

    a, b = pattern(), pattern()
    assert a == b
    assert 30 < sum(a) < 90


def test_corrupt_reply_has_a_bad_checksum():
    bus, _, _ = make_bus(FaultConfig(corrupt_nth=1, corrupt_byte_index=6))
    data = bus.transact(gap(1))
    with pytest.raises(ChecksumError):
        Reply.from_bytes(data)
    assert Reply.from_bytes(bus.transact(gap(1))).is_ok  # one-shot


def test_delay_and_noise_faults():
    bus, _, wire = make_bus(turnaround_s=0.0)
    bus.inject("delay", nth=1, delay_s=0.7)
    [(due, _)] = bus.feed(gap(1).to_bytes())
    assert due == pytest.approx(wire.now() + 0.7)
    bus.inject("noise", nth=1, count=5)
    out = bus.feed(gap(1).to_bytes())
    assert [len(d) for _, d in out] == [5, 9]
    assert Reply.from_bytes(out[1][1]).is_ok


def test_stall_and_reboot_from_config_and_at_run_time():
    bus, clock, _ = make_bus(FaultConfig(stall_addresses=(2,)))
    bus.transact(Request(2, Command.MVP, 0, 0, 1000))
    clock.advance(10)
    assert Reply.from_bytes(bus.transact(gap(2, P.POSITION_REACHED))).value == 0
    bus.inject("stall", address=2, on=False)
    clock.advance(10)
    assert Reply.from_bytes(bus.transact(gap(2))).value == 1000
    bus.transact(Request(2, Command.SGP, 0, 2, 1234))
    bus.inject("reboot", address=2)
    assert Reply.from_bytes(bus.transact(gap(2))).value == 0
    assert Reply.from_bytes(bus.transact(Request(2, Command.GGP, 0, 2, 0))).value == 0


def test_reboot_at_request_swallows_that_request():
    bus, clock, _ = make_bus(FaultConfig(reboot_at_request=2))
    bus.transact(Request(1, Command.MVP, 0, 0, 800))
    clock.advance(10)
    assert bus.transact(gap(1)) == b""  # rebooted on this one
    assert Reply.from_bytes(bus.transact(gap(1))).value == 0
    assert bus.stats.reboots == 1


def test_clear_removes_pending_faults_and_bad_fault_names_are_refused():
    bus, _, _ = make_bus()
    bus.inject("drop", nth=1)
    bus.inject("clear")
    assert bus.transact(gap(1)) != b""
    with pytest.raises(ValueError, match="unknown fault"):
        bus.inject("explode")
    with pytest.raises(ValueError, match="unknown parameter"):
        bus.inject("drop", nth=1, colour="red")
    with pytest.raises(ValueError, match="byte_index must be 0..8"):
        bus.inject("corrupt", byte_index=9)
    with pytest.raises(ValueError, match="nth must be an integer"):
        bus.inject("delay", nth=0)
    assert bus.transact(gap(1)) != b""  # a refused fault changes nothing
    with pytest.raises(KeyError):
        bus.inject("stall", address=9)
