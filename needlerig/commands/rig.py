"""``needlerig rig --emulated [--dir DIR]``: the emulated rig and its daemon, with one command.

Starts the emulator (``needlerig sim-firmware --pty --camera-http``) and the daemon as two
processes on configs it writes into DIR (default ``./rig``, made if missing):

* ``DIR/sim.yaml`` - the emulated world (written once from the package's sim.yaml; edit it to
  change the needle or the phantom),
* ``DIR/rig.yaml`` - the controller's config (rewritten at every start: the emulator's pty and
  camera port, the camera read as a network camera's MJPEG stream ``/stream.mjpg``, the page on a
  free loopback port; the journal ``journal.jsonl`` and the socket ``ctl.sock`` as paths relative
  to DIR),
* ``DIR/token`` - the control token the page's actions ask for (made once, mode 0600),
* logs ``DIR/emulator.log``, ``DIR/daemon.log``; ``DIR/runs/`` the run records.

It prints, each on its own line and before anything else, ``socket: PATH``, ``page: URL``,
``config: PATH``, then the ``menu`` and ``ctl`` commands to use, and runs until Ctrl-C or SIGTERM,
which stop the daemon (it stops both axes if a motion runs) and then the emulator, and exit 0.

The emulator stands for the drives: if this command is killed (SIGKILL) the daemon stops with it
but the emulator is left running, as real drives keep their power when the rig PC dies; the next
run on the same DIR finds it (``DIR/emulator.json``) and the daemon resumes from its journal with
the drives where they are. After a clean stop the next run starts fresh drives (the daemon then
sees rebooted drives: fault "position lost" if the needle had been set up). Exit 2 for bad
options, 1 when a process cannot start or dies.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

from needlerig.clock import SignalStop
from needlerig.errors import CommandError

#: AF_UNIX socket paths are limited to 108 bytes (with the terminating NUL)
MAX_SOCKET_PATH = 107
#: how long the daemon may take to serve its socket (s)
READY_TIMEOUT_S = 60.0
#: how long each process may take to stop after SIGTERM (s)
STOP_TIMEOUT_S = 20.0
#: the emulated world (DIR/sim.yaml, written once): the needle and the beads this far below the
#: gel's surface (gelatin, n 1.34), and the board laid at each pose with these errors
WORLD_NEEDLE_PLANE_DEPTH_MM = 3.0
WORLD_BOARD_SIGMA_MM = 0.5
WORLD_BOARD_SIGMA_DEG = 0.5
#: the operator's measurement of that depth (the mould's), in the controller's config
OPERATOR_NEEDLE_PLANE_DEPTH_MM = 3.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--emulated", action="store_true", required=True,
                   help="the emulated rig (the only kind this command starts)")
    p.add_argument("--dir", default="rig", metavar="DIR",
                   help="configs, journal, socket, logs and run records (default ./rig)")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (the kernel's pick; another process could take it later)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _set_parent_death_signal() -> None:  # pragma: no cover - runs in the child before exec
    """The daemon gets SIGTERM when this command dies (Linux prctl PR_SET_PDEATHSIG)."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass
    os.setpgid(0, 0)  # Ctrl-C on the terminal reaches this command only: it stops the daemon first


def _needlerig_command() -> str:
    exe = Path(sys.executable).parent / "needlerig"
    return str(exe) if exe.exists() else f"{sys.executable} -m needlerig"


class EmulatedRig:
    """The emulator and daemon processes of one DIR (module doc)."""

    def __init__(self, directory: Path) -> None:
        self.dir = directory
        self.sim_yaml = directory / "sim.yaml"
        self.rig_yaml = directory / "rig.yaml"
        self.socket_path = directory / "ctl.sock"
        self.token_path = directory / "token"
        self.state_path = directory / "emulator.json"
        self.emulator: subprocess.Popen[str] | None = None
        self.emulator_pid: int | None = None
        self.daemon: subprocess.Popen[bytes] | None = None
        self.pty = ""
        self.camera = ""
        self.page_url = ""

    # ---------------------------------------------------------------- files
    def prepare(self) -> None:
        if len(str(self.socket_path)) > MAX_SOCKET_PATH:
            raise CommandError(f"bad --dir {str(self.dir)!r}: the socket path {self.socket_path} is longer "
                               f"than {MAX_SOCKET_PATH} bytes (AF_UNIX); use a shorter directory", 2)
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CommandError(f"bad --dir {str(self.dir)!r}: {exc.strerror or exc}", 2) from None
        if not self.sim_yaml.exists():
            import yaml

            self.sim_yaml.write_text("# The emulated world of `needlerig rig --emulated` (edit freely): the\n"
                                     "# demo's realistic camera (tilt, rotation, lens, scale error, light\n"
                                     "# drift and flicker), which the daemon measures with the board, laid\n"
                                     "# with an error at each pose, beads at the paper's Example 1 targets,\n"
                                     "# and the needle and beads 3 mm below the gel's surface.\n"
                                     + yaml.safe_dump({"sim": _realistic_sim()}, sort_keys=False))
        if not self.token_path.exists():
            fd = os.open(self.token_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as f:
                f.write(secrets.token_urlsafe(24) + "\n")

    def token(self) -> str:
        return self.token_path.read_text().strip()

    def write_rig_yaml(self, page_port: int) -> None:
        import yaml

        data = {k: v for k, v in _package_sim().items() if k != "sim"}
        # measured by calibrate_camera from the board poses (the projection is the emulator's alone)
        cal = {"kind": "board", "file": "camera.yaml",
               "max_rms_px": data["camera"]["calibration"]["max_rms_px"],
               "needle_plane_depth_mm": OPERATOR_NEEDLE_PLANE_DEPTH_MM, "refractive_index": 1.34}
        board = data["camera"]["board"]
        data["bus"]["port"] = self.pty
        # the camera as a network camera serves it: a continuous MJPEG stream, read through
        # cv2.VideoCapture by the daemon's one reader (the snapshot URL stays for tools)
        data["camera"] = {"source": "url", "url": f"{self.camera}/stream.mjpg", "place_url": self.camera,
                          "timeout_s": 2.0, "settle_s": 0.3, "calibration": cal, "board": board}
        data["journal"] = {"path": "journal.jsonl"}  # relative: resolved against this file's directory
        data["control"] = {"socket_path": "ctl.sock", "mode": "0600", "token": self.token()}
        data["view"] = {"http": f"127.0.0.1:{page_port}"}
        self.page_url = f"http://127.0.0.1:{page_port}/"
        tmp = self.rig_yaml.with_suffix(".yaml.tmp")
        tmp.write_text("# Written by `needlerig rig --emulated` at every start (ports change).\n"
                       + yaml.safe_dump(data, sort_keys=False))
        os.chmod(tmp, 0o600)  # it holds the token
        os.replace(tmp, self.rig_yaml)

    # ---------------------------------------------------------------- the emulator
    def find_emulator(self) -> bool:
        """The emulator a killed run left (its pid alive, its pty there, its camera answering)."""
        try:
            st = json.loads(self.state_path.read_text())
            pid, pty, camera = int(st["pid"]), str(st["pty"]), str(st["camera"])
            os.kill(pid, 0)
            if not Path(pty).exists():
                return False
            with urllib.request.urlopen(f"{camera}/truth", timeout=2.0) as r:
                r.read()
        except (OSError, ValueError, KeyError, TypeError):
            return False
        self.emulator_pid, self.pty, self.camera = pid, pty, camera
        return True

    def start_emulator(self) -> None:
        port = free_port()
        log = open(self.dir / "emulator.log", "ab")
        cmd = [sys.executable, "-m", "needlerig", "sim-firmware", "--config", str(self.sim_yaml), "--pty",
               "--camera-http", f"127.0.0.1:{port}"]
        # its own session: it outlives a killed run (the drives keep their power), see the module doc
        self.emulator = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True,
                                         start_new_session=True)
        log.close()
        assert self.emulator.stdout is not None
        lines = [self.emulator.stdout.readline().strip() for _ in range(2)]
        if not (lines[0].startswith("pty: ") and lines[1].startswith("camera: ")):
            self.emulator.wait(5.0)
            raise CommandError(f"the emulator did not start (exit {self.emulator.returncode}): "
                               f"see {self.dir / 'emulator.log'}", 1)
        self.emulator_pid = self.emulator.pid
        self.pty = lines[0][len("pty: "):]
        self.camera = lines[1][len("camera: "):].rsplit("/", 1)[0]
        self.state_path.write_text(json.dumps({"pid": self.emulator_pid, "pty": self.pty,
                                               "camera": self.camera}))

    # ---------------------------------------------------------------- the daemon
    def start_daemon(self) -> None:
        log = open(self.dir / "daemon.log", "ab")
        cmd = [sys.executable, "-m", "needlerig", "daemon", "--config", str(self.rig_yaml)]
        self.daemon = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                       preexec_fn=_set_parent_death_signal)
        log.close()

    def wait_ready(self, stop: threading.Event) -> None:
        from needlerig.clients.connection import ControlClient
        from needlerig.errors import ControlError

        assert self.daemon is not None
        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline and not stop.is_set():
            if self.daemon.poll() is not None:
                log = _tail(self.dir / "daemon.log")
                raise CommandError(f"the daemon exited {self.daemon.returncode}: {log}", 1)
            try:
                with ControlClient(str(self.socket_path), timeout_s=5.0) as c:
                    c.request("status")
                return
            except ControlError:
                time.sleep(0.1)
        if not stop.is_set():
            raise CommandError(f"the daemon did not serve within {READY_TIMEOUT_S:g} s: see "
                               f"{self.dir / 'daemon.log'}", 1)

    # ---------------------------------------------------------------- stopping
    def stop(self, *, emulator: bool = True) -> None:
        if self.daemon is not None and self.daemon.poll() is None:
            self.daemon.send_signal(signal.SIGTERM)
            try:
                self.daemon.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.daemon.kill()
                self.daemon.wait()
        if emulator and self.emulator_pid is not None:
            _stop_pid(self.emulator_pid, self.emulator)
            with contextlib.suppress(FileNotFoundError):
                self.state_path.unlink()

    def dead(self) -> str | None:
        """Which process died unexpectedly, if any."""
        if self.daemon is not None and self.daemon.poll() is not None:
            return f"the daemon exited {self.daemon.returncode}: {_tail(self.dir / 'daemon.log')}"
        if self.emulator is not None and self.emulator.poll() is not None:
            return f"the emulator exited {self.emulator.returncode}: {_tail(self.dir / 'emulator.log')}"
        if self.emulator is None and self.emulator_pid is not None:
            try:
                os.kill(self.emulator_pid, 0)
            except OSError:
                return "the emulator is gone"
        return None


def _stop_pid(pid: int, proc: subprocess.Popen[Any] | None) -> None:
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + STOP_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc is not None:
            if proc.poll() is not None:
                return
        else:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                return
        time.sleep(0.05)
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)
    if proc is not None:
        proc.wait()


def _tail(path: Path, lines: int = 1) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return f"(no {path})"
    return " | ".join(text[-lines:]) if text else f"(empty {path})"


def _package_sim() -> dict[str, Any]:
    import yaml

    return yaml.safe_load((Path(__file__).resolve().parents[1] / "data" / "sim.yaml").read_text())


def _realistic_sim() -> dict[str, Any]:
    """The package's ``sim:`` section with the demo's realistic camera and beads at the targets."""
    from needlerig.jsonable import to_jsonable
    from needlerig.procedure.emulated import CameraErrors, apply_camera
    from needlerig.rig_config import rig_config_from_mapping

    package = _package_sim()
    config = rig_config_from_mapping(package)
    config = apply_camera(config, CameraErrors(), beads_mm=config.procedure.targets_mm, calibrate=False)
    sim = to_jsonable(config.sim)
    sim["phantom"].update(needle_plane_depth_mm=WORLD_NEEDLE_PLANE_DEPTH_MM, refractive_index=1.34)
    sim["camera"]["board"].update(placement_sigma_mm=WORLD_BOARD_SIGMA_MM,
                                  angle_sigma_deg=WORLD_BOARD_SIGMA_DEG)
    return sim


def run(args: argparse.Namespace) -> int:
    if not args.emulated:  # pragma: no cover - argparse requires it
        raise CommandError("only --emulated is supported")
    rig = EmulatedRig(Path(args.dir).resolve())
    rig.prepare()
    stop = threading.Event()
    signals = SignalStop(stop).install()
    try:
        reused = rig.find_emulator()
        if not reused:
            rig.start_emulator()
        rig.write_rig_yaml(free_port())
        rig.start_daemon()
        rig.wait_ready(stop)
        if stop.is_set():
            rig.stop()
            return 0
        cmd = _needlerig_command()
        print(f"socket: {rig.socket_path}", flush=True)
        print(f"page: {rig.page_url}", flush=True)
        print(f"config: {rig.rig_yaml}", flush=True)
        print(f"menu: {cmd} menu --socket {rig.socket_path}", flush=True)
        print(f"ctl: {cmd} ctl --socket {rig.socket_path} status", flush=True)
        print(f"token: {rig.token_path}  (the page's buttons ask for it)", flush=True)
        print(f"emulator: {rig.pty} ({'found running' if reused else 'started'}; logs in {rig.dir}); "
              "stop with Ctrl-C", flush=True)
        problem = None
        while not stop.wait(0.2):
            problem = rig.dead()
            if problem:
                break
        rig.stop()
        if problem:
            raise CommandError(problem, 1)
        return 0
    except BaseException:
        rig.stop(emulator=rig.emulator is not None)  # an emulator found running is left as it was found
        raise
    finally:
        signals.restore()
