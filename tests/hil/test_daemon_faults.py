"""The real daemon (separate process) against the emulator on a pty: faults and hostile clients.

* an emulated module reboots mid-procedure (``POST /fault`` to the emulator's own process):
  the daemon reports "position lost" and refuses to move, also after a restart;
* another user cannot connect (mode 0600; checked as root with a forked child of another uid);
  a second client cannot trigger; 1,000 malformed requests from a seeded fuzzer leave the
  daemon serving and the needle still.
"""
from __future__ import annotations

import json
import os
import random
import socket
import stat
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from needlerig.errors import ControlError
from needlerig.procedure.journal import read_journal
from needlerig.service.protocol import MAX_LINE_BYTES, ErrorCode
from tests.hil.test_daemon_process import PY, REPO, Rigged, fire, walk
from tests.hil.test_daemon_socket import _connect_as

pytestmark = pytest.mark.hil


def _physical(sim_truth: dict) -> list[tuple[float, int]]:
    return [(a["physical_usteps"], a["counter_usteps"]) for a in sim_truth["axes"]]


def inject_fault(camera_url: str, kind: str, **params: object) -> dict:
    """``POST /fault`` to an emulator running in another process
    (``needlerig sim-firmware --camera-http``)."""
    body = json.dumps({"kind": kind, **params}).encode()
    req = urllib.request.Request(f"{camera_url}/fault", body, {"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=5.0) as r:
        return json.loads(r.read())


def test_module_reboot_mid_procedure_is_position_lost_and_nothing_moves() -> None:
    # the emulator is its own process (needlerig sim-firmware --pty --camera-http), as the real
    # drives are: the test reboots a module through the emulator's POST /fault
    rig = Rigged(factor=20.0)
    try:
        rig.start_daemon(watchdog_s=0.1)
        with rig.client(timeout_s=30) as op:
            op.request("subscribe")
            walk(op, until="at_target")
            assert rig.sim.axis(1)["reboots"] == 0
            assert inject_fault(rig.sim.camera, "reboot", address=1) == {"injected": "reboot"}
            deadline = time.monotonic() + 10
            while (st := op.request("status"))["state"] != "fault":
                assert time.monotonic() < deadline, "the reboot was not noticed"
                time.sleep(0.05)
            assert "position lost" in st["fault_reason"] and "insertion" in st["fault_reason"]
            assert rig.sim.axis(1)["reboots"] == 1 and rig.sim.axis(2)["reboots"] == 0
            before = _physical(rig.sim.truth())
            assert set(op.request("triggers")["triggers"]) <= {"reset", "abort"}
            for name, args in (("retract", {}), ("insert", {}), ("withdraw", {}),
                               ("jog", {"axis": "insertion", "step": -1.0})):
                with pytest.raises(ControlError) as info:
                    op.request("trigger", name=name, **({"args": args} if args else {}))
                assert info.value.code in (ErrorCode.NOT_ALLOWED, ErrorCode.REFUSED), (name, info.value)
            op.request("abort")  # allowed, and only stops
            time.sleep(0.2)
            assert _physical(rig.sim.truth()) == before
        assert rig.daemon is not None
        rig.daemon.kill9()
        records = read_journal(rig.journal).records
        commanded = sum(1 for r in records if r.type == "commanded")
        # a restarted daemon reads the lost boot marker and starts in fault too
        st = rig.start_daemon(watchdog_s=0.1)
        assert st["state"] == "fault" and "position lost" in st["fault_reason"]
        assert (st["recovery"]["position_lost"] is True
                and "insertion drive rebooted" in st["recovery"]["reason"])
        with rig.client(timeout_s=30) as op:
            with pytest.raises(ControlError):
                op.request("trigger", name="retract")
        after = read_journal(rig.journal).records
        assert sum(1 for r in after if r.type == "commanded") == commanded
        assert _physical(rig.sim.truth()) == before
        assert rig.daemon.terminate() == 0
    finally:
        rig.close()


def test_the_emulator_process_refuses_a_bad_fault_request(rigged: Rigged) -> None:
    with pytest.raises(urllib.error.HTTPError) as info:
        inject_fault(rigged.sim.camera, "reboot", adress=1)
    assert info.value.code == 400 and "adress" in info.value.read().decode()
    assert all(a["reboots"] == 0 for a in rigged.sim.truth()["axes"])


# ------------------------------------------------------------------ hostile clients
def malformed_requests(n: int, seed: int) -> list[bytes]:
    """``n`` request lines that are each invalid (never a valid request), from a seeded generator."""
    rng = random.Random(seed)
    alphabet = "abcdefghijklmnopqrstuvwxyz_"

    def word() -> str:
        return "x_" + "".join(rng.choice(alphabet) for _ in range(rng.randint(1, 10)))

    def bad_value():
        return rng.choice([True, None, "80,40", [1], [[1, 2, 3]], [[1, "2"]], {"a": 1}, -1e400, []])

    makers = [
        lambda: bytes(rng.randrange(256) for _ in range(rng.randint(1, 200))).replace(b"\n", b" ")
        + b"{",  # random bytes, made to never be a JSON object
        lambda: json.dumps({"cmd": "status"}).encode()[: rng.randint(1, 14)],  # truncated
        lambda: json.dumps(rng.choice([1, -2.5, "status", ["status"], None, True])).encode(),  # not an object
        lambda: json.dumps({"cmd": word()}).encode(),  # unknown command
        lambda: json.dumps({"cmd": rng.choice([1, None, ["trigger"], {"x": 1}])}).encode(),  # cmd wrong type
        lambda: json.dumps({"id": rng.randint(0, 9)}).encode(),  # no cmd
        lambda: json.dumps({"cmd": rng.choice(["status", "abort", "triggers", "subscribe"]),
                            word(): 1}).encode(),  # valid command, unknown field: refused as a whole
        lambda: json.dumps({"cmd": "trigger",
                            "name": rng.choice(["in sert", "", 5, None, "-x", "a" * 70])}).encode(),
        lambda: json.dumps({"cmd": "trigger", "name": "jog", "args": bad_value()
                            if rng.random() < 0.5 else [1, 2]}).encode(),
        lambda: json.dumps({"cmd": "trigger", "name": "jog",
                            "args": {"axis": "insertion", "step": {"nested": True}}}).encode(),
        lambda: json.dumps({"cmd": "set_targets", "targets_mm": bad_value()}).encode(),
        lambda: b'{"cmd": "set_targets", "targets_mm": [[NaN, 1]]}',
        lambda: json.dumps({"cmd": "trigger"}).encode(),  # missing name
        lambda: json.dumps({"cmd": "status", "id": rng.choice([[1], {"a": 1}, 1.5, "i" * 80])}).encode(),
    ]
    out = []
    for i in range(n):
        if i % 250 == 249:
            out.append(b'{"cmd": "status", "pad": "' + b"z" * (MAX_LINE_BYTES + rng.randint(0, 100)) + b'"}')
        else:
            out.append(rng.choice(makers)())
    return [line + b"\n" for line in out]


def _fuzz(socket_path: Path, lines: list[bytes]) -> list[dict]:
    """Send the lines, reconnecting whenever the daemon closes (after an over-long line)."""
    replies: list[dict] = []
    pending = list(lines)
    while pending:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(10.0)
        s.connect(str(socket_path))
        batch = []
        while pending:
            line = pending.pop(0)
            batch.append(line)
            if len(line) > MAX_LINE_BYTES:
                break  # the daemon answers it and closes: start a new connection after it
        s.sendall(b"".join(batch))
        s.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := s.recv(1 << 16):
            data += chunk
        s.close()
        got = [json.loads(x) for x in data.splitlines() if x.strip()]
        assert len(got) == len(batch), (len(got), len(batch))
        replies += got
    return replies


def test_permissions_second_client_and_a_fuzzer_on_the_real_daemon(rigged: Rigged) -> None:
    rigged.start_daemon()
    path = rigged.socket_path
    st = path.lstat()
    assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o600 and st.st_uid == os.geteuid()
    if os.geteuid() == 0:
        os.chmod(rigged.dir, 0o755)  # the directory would block others anyway: test the socket's mode
        assert _connect_as(65534, path) == "permission-denied"
    with rigged.client(timeout_s=30) as op:
        op.request("subscribe")
        walk(op, until="ready")
        # a second client (ctl) is read-only while the operator holds control
        r = subprocess.run([PY, "-m", "needlerig", "ctl", "--socket", str(path), "trigger", "calibrate"],
                           cwd=REPO, capture_output=True, text=True, timeout=30)
        assert r.returncode == 1 and "not_controller" in r.stderr, r.stderr
        r = subprocess.run([PY, "-m", "needlerig", "ctl", "--socket", str(path), "status"], cwd=REPO,
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 0 and "state: ready" in r.stdout
        records_before = read_journal(rigged.journal).records
        truth_before = _physical(rigged.sim.truth())
        lines = malformed_requests(1000, seed=20261213)
        replies = _fuzz(path, lines)
        assert len(replies) == 1000
        assert all(r["ok"] is False for r in replies)
        codes = {r["error"]["code"] for r in replies}
        assert {ErrorCode.MALFORMED, ErrorCode.BAD_REQUEST, ErrorCode.UNKNOWN_COMMAND,
                ErrorCode.TOO_LONG} <= codes
        # still serving, still in control, nothing moved, nothing journaled but what was there
        st = op.request("status")
        assert st["state"] == "ready" and st["client"]["controller"] is True
        assert _physical(rigged.sim.truth()) == truth_before
        records_after = read_journal(rigged.journal).records
        assert [r.type for r in records_after[len(records_before):]] == []
        st = fire(op, "calibrate")  # and the operator goes on
        assert st["state"] == "calibrated"


def test_abort_from_a_second_client_during_motion_stops_both_axes() -> None:
    rig = Rigged(factor=5.0)
    try:
        rig.start_daemon()
        with rig.client(timeout_s=30) as op:
            op.request("subscribe")
            walk(op, until="ready")
            assert op.request("trigger", name="calibrate")["running"] is True
            while rig.sim.axis(1)["counter_usteps"] < 2.0 * 25600:  # 2 mm into the calibration insertion
                time.sleep(0.01)
            r = subprocess.run([PY, "-m", "needlerig", "ctl", "--socket", str(rig.socket_path), "abort"],
                               cwd=REPO, capture_output=True, text=True, timeout=30)
            assert r.returncode == 0 and "state: stopping" in r.stdout, r.stderr
            msg = op.read_message(10.0)
            while msg is not None and msg.get("event") != "trigger_done":
                msg = op.read_message(10.0)
            assert msg is not None and msg["trigger"] == "calibrate" and msg["state"] == "stopping"
            deadline = time.monotonic() + 5
            while any(a["speed_usteps_s"] != 0 for a in rig.sim.truth()["axes"]):
                assert time.monotonic() < deadline, "the axes did not stop"
                time.sleep(0.01)
            stopped = _physical(rig.sim.truth())
            assert 2.0 * 25600 <= stopped[0][1] < 45.0 * 25600  # short of the calibration depth
            time.sleep(0.3)
            assert _physical(rig.sim.truth()) == stopped
            st = op.request("status")
            assert st["state"] == "stopping" and st["depth_mm"] == pytest.approx(stopped[0][1] / 25600)
            assert set(op.request("triggers")["triggers"]) >= {"withdraw", "release"}
    finally:
        rig.close()
