"""Frame sources: simulated, image folder, HTTP snapshot, OpenCV VideoCapture; timeouts."""
from __future__ import annotations

import http.server
import threading

import cv2
import numpy as np
import pytest

from needlerig.clock import FakeClock
from needlerig.errors import CameraTimeout, VisionError
from needlerig.vision.camera import (
    Frame,
    FrameSource,
    HttpSnapshotSource,
    ImageFolderSource,
    SimulatedSource,
    VideoCaptureSource,
    open_source,
    read_image,
)


def img(value: int, w: int = 64, h: int = 48) -> np.ndarray:
    a = np.full((h, w, 3), value, np.uint8)
    a[0, 0] = (value, 255 - value, 7)
    return a


class ScriptedCamera:
    """frame() returns the scripted items in turn (None = no frame yet); then None forever."""

    def __init__(self, items):
        self.items = list(items)
        self.closed = False

    def frame(self):
        if not self.items:
            return None
        item = self.items.pop(0)
        if isinstance(item, Exception):
            raise item
        return item

    def close(self):
        self.closed = True


def test_simulated_source_keeps_the_camera_timestamps_and_counts_frames():
    cam = ScriptedCamera([(img(10), 1.5), None, TimeoutError("busy"), (img(20), 2.5)])
    clock = FakeClock()
    with SimulatedSource(cam, timeout_s=1.0, poll_s=0.1, clock=clock) as src:
        assert isinstance(src, FrameSource)
        a = src.read()
        b = src.read()
        assert (a.timestamp_s, a.index, int(a.image[1, 1, 0])) == (1.5, 0, 10)
        assert (b.timestamp_s, b.index, int(b.image[1, 1, 0])) == (2.5, 1, 20)
        assert clock.now() == pytest.approx(0.2)  # polled twice
        t0 = clock.now()
        with pytest.raises(CameraTimeout, match="no frame within 0.5 s"):
            src.read(timeout_s=0.5)
        assert clock.now() - t0 == pytest.approx(0.5, abs=0.11)
    assert cam.closed
    with pytest.raises(VisionError, match="closed"):
        src.read()


def test_simulated_source_converts_grey_and_rejects_bad_returns():
    src = SimulatedSource(ScriptedCamera([(np.zeros((4, 5), np.uint8), 0.0), ("junk",)]), clock=FakeClock())
    assert src.read().image.shape == (4, 5, 3)
    with pytest.raises(VisionError, match=r"frame\(\) must return"):
        src.read()
    with pytest.raises(VisionError, match="no frame"):
        SimulatedSource(object())


def test_image_folder_in_name_order_picks_up_new_files_and_times_out(tmp_path):
    for name, v in (("b.png", 20), ("a.png", 10)):
        cv2.imwrite(str(tmp_path / name), img(v))
    (tmp_path / "notes.txt").write_text("not an image")
    clock = FakeClock()
    src = ImageFolderSource(tmp_path, timeout_s=1.0, poll_s=0.25, fps=10.0, clock=clock)
    a, b = src.read(), src.read()
    assert [int(a.image[1, 1, 0]), int(b.image[1, 1, 0])] == [10, 20]
    assert (a.timestamp_s, b.timestamp_s) == (0.0, 0.1)
    cv2.imwrite(str(tmp_path / "c.png"), img(30))
    assert int(src.read().image[1, 1, 0]) == 30
    with pytest.raises(CameraTimeout, match="image folder"):
        src.read()
    (tmp_path / "d.png").write_bytes(b"garbage")
    with pytest.raises(VisionError, match="cannot read image"):
        src.read()


def test_image_folder_loop_and_missing_folder(tmp_path):
    cv2.imwrite(str(tmp_path / "x.png"), img(5))
    src = ImageFolderSource(tmp_path, loop=True, clock=FakeClock())
    assert [src.read().index for _ in range(3)] == [0, 1, 2]
    with pytest.raises(VisionError, match="does not exist"):
        ImageFolderSource(tmp_path / "nope")


class _Handler(http.server.BaseHTTPRequestHandler):
    mode = "ok"
    body = b""

    def do_GET(self):  # noqa: N802 (http.server API)
        if self.server.mode == "ok":
            self.send_response(200)
            self.send_header("Content-Type", "image/png")
            self.send_header("X-Timestamp-S", "12.25")
            self.end_headers()
            self.wfile.write(self.server.body)
        elif self.server.mode == "garbage":
            self.send_response(200)
            self.end_headers()
            self.wfile.write(b"<html>not an image</html>")
        else:
            self.send_error(503, "camera busy")

    def log_message(self, *args):
        pass


@pytest.fixture()
def http_server():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    server.mode = "ok"
    server.body = cv2.imencode(".png", img(77))[1].tobytes()
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


def test_http_snapshot_source(http_server):
    url = f"http://127.0.0.1:{http_server.server_address[1]}/snapshot.png"
    src = open_source(url, timeout_s=0.5)
    assert isinstance(src, HttpSnapshotSource)
    f = src.read()
    assert int(f.image[1, 1, 0]) == 77 and f.timestamp_s == 12.25
    http_server.mode = "busy"
    with pytest.raises(CameraTimeout, match="HTTP 503"):
        src.read(timeout_s=0.3)
    http_server.mode = "garbage"
    with pytest.raises(VisionError, match="not a decodable image"):
        src.read()


def test_http_snapshot_source_with_nobody_listening():
    server = http.server.HTTPServer(("127.0.0.1", 0), _Handler)
    port = server.server_address[1]
    server.server_close()  # the port is now closed
    src = HttpSnapshotSource(f"http://127.0.0.1:{port}/snapshot.png", timeout_s=0.3, poll_s=0.05)
    with pytest.raises(CameraTimeout, match="no frame within 0.3 s"):
        src.read()
    with pytest.raises(VisionError, match="http"):
        HttpSnapshotSource("ftp://x/snapshot.png")


def test_video_file_frames_then_end_of_video(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    assert writer.isOpened()
    for v in (40, 120, 200):
        writer.write(img(v))
    writer.release()
    src = open_source(str(path), timeout_s=1.0)
    assert isinstance(src, VideoCaptureSource)
    frames = [src.read() for _ in range(3)]
    assert [abs(int(f.image[20, 20, 0]) - v) <= 6 for f, v in zip(frames, (40, 120, 200))] == [True] * 3
    assert frames[2].timestamp_s > frames[0].timestamp_s
    with pytest.raises(CameraTimeout, match="end of video after 3 frames"):
        src.read()
    src.close()
    src.close()  # idempotent


class StallingCapture:
    """A VideoCapture stand-in that delivers ``good`` frames and then nothing."""

    def __init__(self, good: int):
        self.good = good
        self.released = False

    def isOpened(self):  # noqa: N802 (OpenCV API)
        return True

    def read(self):
        if self.good > 0:
            self.good -= 1
            return True, img(90)
        return False, None

    def release(self):
        self.released = True


def test_a_camera_that_stops_delivering_raises_camera_timeout():
    clock = FakeClock()
    cap = StallingCapture(good=1)
    src = VideoCaptureSource(0, timeout_s=2.0, poll_s=0.5, clock=clock, capture_factory=lambda s: cap)
    assert isinstance(src.read(), Frame)
    with pytest.raises(CameraTimeout, match="video source 0: no frame within 2 s"):
        src.read()
    assert clock.now() == pytest.approx(2.0)
    src.close()
    assert cap.released


def test_unopenable_device_and_unreadable_image(tmp_path):
    class Closed(StallingCapture):
        def isOpened(self):  # noqa: N802
            return False

    with pytest.raises(VisionError, match="cannot open video source 7"):
        VideoCaptureSource(7, capture_factory=lambda s: Closed(0))
    with pytest.raises(VisionError, match="No such file"):
        read_image(tmp_path / "none.png")
    assert isinstance(open_source(str(tmp_path)), ImageFolderSource)
