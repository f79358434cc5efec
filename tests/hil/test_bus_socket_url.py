"""``bus.port: socket://HOST:PORT`` (an Ethernet-to-RS-485 gateway): ``needlerig tmcl`` and the daemon
against ``needlerig sim-firmware --tcp`` (real processes, pyserial's socket:// URL)."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.hil.test_daemon_process import REPO, DaemonProcess, fire, rig_yaml, run_cli

pytestmark = pytest.mark.hil


@pytest.fixture
def tcp_emulator(short_dir: Path):
    config = rig_yaml(short_dir, factor=20.0, name="sim.yaml")
    cmd = [sys.executable, "-m", "needlerig", "sim-firmware", "--config", str(config), "--tcp", "127.0.0.1:0",
           "--camera-http", "127.0.0.1:0"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        tcp = proc.stdout.readline().strip()
        camera = proc.stdout.readline().strip()
        assert tcp.startswith("tcp: socket://127.0.0.1:"), tcp
        assert camera.startswith("camera: http://127.0.0.1:"), camera
        yield tcp[len("tcp: "):], camera[len("camera: "):].rsplit("/", 1)[0]
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_tmcl_over_a_socket_url(tcp_emulator) -> None:
    url, _ = tcp_emulator
    r = run_cli("tmcl", "--port", url, "--echo", "off", "1", "firmware_version", "ascii", "0", "0")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["version"].startswith("1161")
    r = run_cli("tmcl", "--port", url, "--echo", "off", "scan", "--max-address", "3")
    assert r.returncode == 0, r.stderr
    assert "1" in r.stdout and "2" in r.stdout


def test_the_daemon_on_a_socket_url(tcp_emulator, short_dir: Path) -> None:
    url, camera = tcp_emulator
    config = rig_yaml(short_dir, factor=20.0, camera=camera)
    text = config.read_text().replace("port: /dev/null", f"port: {url}")
    assert url in text
    config.write_text(text)
    daemon = DaemonProcess(config, url, short_dir / "ctl.sock", short_dir / "daemon.log")
    try:
        daemon.wait_ready()
        from needlerig.clients.connection import ControlClient

        with ControlClient(short_dir / "ctl.sock", timeout_s=10.0) as c:
            c.request("subscribe")
            fire(c, "connect")
            st = fire(c, "setup")
            assert st["state"] == "ready" and st["bus"]["transactions"] > 0
            st = fire(c, "jog", axis="insertion", step=2.0)
            assert abs(st["depth_mm"] - 2.0) < 1e-3
        assert "connect: bus socket://" in daemon.log.read_text()
        assert daemon.terminate() == 0
    finally:
        daemon.stop()
