"""The live page's camera rate on the emulated rig (issue 14: >= 10 frames/s).

Starts ``needlerig rig --emulated`` (emulator + daemon, two processes) in a temporary directory,
reads ``/stream.mjpg`` for ``--seconds`` (while an SSE page is open too) and prints the frames per
second received, the mean JPEG size and the daemon's status latency seen meanwhile by a control
client (``ctl status`` round trips), so that a slower page does not hide a slower control socket.
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from needlerig.clients.connection import ControlClient  # noqa: E402
from tests.hil.test_rig_command import RigRun  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    d = Path(tempfile.mkdtemp(prefix="nrfps", dir="/tmp"))
    run = RigRun(d / "rig", d)
    try:
        events = urllib.request.urlopen(run.page + "events", timeout=10)
        stop = threading.Event()
        threading.Thread(target=lambda: [events.readline() for _ in iter(stop.is_set, True)],
                         daemon=True).start()
        latencies = []

        def poll_status() -> None:
            with ControlClient(run.socket, timeout_s=5.0) as c:
                while not stop.is_set():
                    t0 = time.perf_counter()
                    c.request("status")
                    latencies.append(time.perf_counter() - t0)
                    time.sleep(0.05)

        threading.Thread(target=poll_status, daemon=True).start()
        stream = urllib.request.urlopen(run.page + "stream.mjpg", timeout=10)
        frames, sizes = 0, []
        t_end = time.monotonic() + 1.0  # warm-up
        while time.monotonic() < t_end:
            stream.readline()
        start = time.monotonic()
        while time.monotonic() - start < args.seconds:
            line = stream.readline()
            if line.startswith(b"Content-Length:"):
                sizes.append(int(line.split(b":")[1]))
                frames += 1
        elapsed = time.monotonic() - start
        stop.set()
        print(f"live camera: {frames / elapsed:.1f} frames/s over {elapsed:.1f} s "
              f"(target >= 10), mean JPEG {statistics.mean(sizes) / 1024:.1f} KiB")
        if latencies:
            lat = sorted(latencies)
            print(f"control status round trip meanwhile: median {1000 * lat[len(lat) // 2]:.1f} ms, "
                  f"max {1000 * lat[-1]:.1f} ms ({len(lat)} requests)")
        return 0 if frames / elapsed >= 10 else 1
    finally:
        run.stop()
        shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
