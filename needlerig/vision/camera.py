"""Frame sources: one interface for every camera the rig can use.

A :class:`FrameSource` delivers :class:`Frame` objects (BGR uint8 image plus a timestamp in
seconds) from ``read(timeout_s)`` and is released with ``close()`` (or a ``with`` block).
A source that delivers nothing within the timeout raises :class:`CameraTimeout`; a frame
that cannot be decoded raises :class:`VisionError`. Waiting goes through a clock, so tests
can use ``FakeClock``.

Sources: :class:`VideoCaptureSource` (OpenCV device index, video file or stream URL),
:class:`ImageFolderSource` (a folder of image files, in name order, also picking up files
that appear later), :class:`HttpSnapshotSource` (``GET`` a PNG/JPEG snapshot URL) and
:class:`SimulatedSource` (any object with ``frame() -> (image, timestamp_s)``, e.g. the
emulator's SimCamera). :func:`open_source` picks one from a text spec.
"""
from __future__ import annotations

import urllib.error
import urllib.request
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol, runtime_checkable

import cv2
import numpy as np

from needlerig.clock import Clock, MonotonicClock
from needlerig.errors import CameraTimeout, VisionError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass(frozen=True)
class Frame:
    """One camera frame: ``image`` BGR uint8 (H, W, 3), ``timestamp_s`` on the source's clock
    (or the camera's own time base), ``index`` counting frames from 0 per source."""

    image: np.ndarray = field(repr=False)
    timestamp_s: float
    index: int = 0

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in px."""
        return int(self.image.shape[1]), int(self.image.shape[0])


@runtime_checkable
class FrameSource(Protocol):
    def read(self, timeout_s: float | None = None) -> Frame:
        """Next frame; CameraTimeout if none arrives within ``timeout_s`` (the source's default if None)."""

    def close(self) -> None:
        """Release the device / connection (idempotent)."""


def as_bgr(image: Any, what: str = "frame") -> np.ndarray:
    """Validate and convert a grey / BGR / BGRA image to BGR uint8."""
    if not isinstance(image, np.ndarray) or image.size == 0 or image.ndim not in (2, 3):
        raise VisionError(f"{what} is not an image")
    if image.dtype != np.uint8:
        if image.dtype.kind == "f":
            image = np.clip(np.rint(image), 0, 255)
        image = image.astype(np.uint8)
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 3:
        return image
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.shape[2] == 1:
        return cv2.cvtColor(image[:, :, 0], cv2.COLOR_GRAY2BGR)
    raise VisionError(f"{what} has {image.shape[2]} channels")


def decode_image(data: bytes, what: str = "image") -> np.ndarray:
    """Decode PNG/JPEG/... bytes to BGR uint8; VisionError if they are not an image."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if img is None:
        raise VisionError(f"{what}: not a decodable image ({len(data)} bytes)")
    return img


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as BGR uint8; VisionError naming the file if it cannot be read."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise VisionError(f"cannot read image {str(p)!r}: {exc.strerror or exc}") from None
    try:
        return decode_image(data, f"image {str(p)!r}")
    except VisionError:
        raise VisionError(f"cannot read image {str(p)!r}: not a decodable image") from None


class _PollingSource(ABC):
    """Shared loop: call ``_try_read`` until it gives an image or the timeout passes."""

    name = "camera"

    def __init__(self, timeout_s: float, poll_s: float, clock: Clock | None) -> None:
        if not timeout_s > 0:
            raise VisionError(f"timeout_s must be > 0, got {timeout_s!r}")
        self.timeout_s = float(timeout_s)
        self.poll_s = float(poll_s)
        self.clock: Clock = clock or MonotonicClock()
        self._index = 0
        self._closed = False
        self._last_problem = "no frame"
        self._deadline = 0.0

    @abstractmethod
    def _try_read(self) -> tuple[np.ndarray, float | None] | None:
        """One attempt: (image, timestamp_s or None) or None when no frame is there yet."""

    def read(self, timeout_s: float | None = None) -> Frame:
        if self._closed:
            raise VisionError(f"{self.name} is closed")
        limit = self.timeout_s if timeout_s is None else float(timeout_s)
        deadline = self.clock.now() + limit
        self._deadline = deadline
        while True:
            got = self._try_read()
            if got is not None:
                image, ts = got
                frame = Frame(as_bgr(image, f"{self.name} frame"),
                              self.clock.now() if ts is None else float(ts), self._index)
                self._index += 1
                return frame
            if self.clock.now() >= deadline:
                raise CameraTimeout(f"{self.name}: no frame within {limit:g} s ({self._last_problem})")
            self.clock.sleep(self.poll_s)

    def close(self) -> None:
        self._closed = True

    def __enter__(self) -> "_PollingSource":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class VideoCaptureSource(_PollingSource):
    """OpenCV ``VideoCapture``: a device index, a video file or a stream URL.

    For a file, the end of the video raises CameraTimeout at once. For streams, OpenCV's
    own open/read timeouts are set to ``timeout_s``, so a stalled stream cannot block
    ``read`` much longer than that. Timestamps are the clock's time at delivery, except
    for files, where they are the position in the video (s).
    """

    def __init__(self, source: int | str, *, timeout_s: float = 2.0, poll_s: float = 0.01,
                 clock: Clock | None = None,
                 capture_factory: Callable[..., Any] | None = None) -> None:
        super().__init__(timeout_s, poll_s, clock)
        self.source = source
        self.name = f"video source {source!r}"
        self._is_file = isinstance(source, str) and Path(source).is_file()
        if capture_factory is not None:
            self._cap = capture_factory(source)
        elif isinstance(source, str) and "://" in source:
            ms = int(self.timeout_s * 1000)
            self._cap = cv2.VideoCapture(source, cv2.CAP_ANY,
                                         [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms,
                                          cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms])
        else:
            self._cap = cv2.VideoCapture(source)
        if not self._cap.isOpened():
            raise VisionError(f"cannot open {self.name}")

    def _try_read(self) -> tuple[np.ndarray, float | None] | None:
        ok, image = self._cap.read()
        if ok and image is not None:
            if self._is_file:
                return image, float(self._cap.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
            return image, None
        if self._is_file:
            raise CameraTimeout(f"{self.name}: end of video after {self._index} frames")
        self._last_problem = "the capture returned no image"
        return None

    def close(self) -> None:
        if not self._closed:
            self._cap.release()
        super().close()


class ImageFolderSource(_PollingSource):
    """Image files of a folder in name order, one per ``read``.

    Files that appear later (another program saving snapshots) are picked up; when none is
    left, ``read`` waits up to its timeout and raises CameraTimeout. With ``fps`` the
    timestamp is ``index / fps``, else the clock's time at delivery.
    """

    def __init__(self, folder: str | Path, *, pattern: str = "*", timeout_s: float = 1.0,
                 poll_s: float = 0.05, fps: float | None = None, loop: bool = False,
                 clock: Clock | None = None) -> None:
        super().__init__(timeout_s, poll_s, clock)
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise VisionError(f"image folder {str(self.folder)!r} does not exist")
        self.pattern = pattern
        self.fps = fps
        self.loop = loop
        self.name = f"image folder {str(self.folder)!r}"
        self._done: set[str] = set()
        self._files: list[Path] = self._list()
        if loop and not self._files:
            raise VisionError(f"{self.name} has no images")

    def _list(self) -> list[Path]:
        return sorted(p for p in self.folder.glob(self.pattern)
                      if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)

    def _try_read(self) -> tuple[np.ndarray, float | None] | None:
        if self.loop:
            path = self._files[self._index % len(self._files)]
        else:
            pending = [p for p in self._list() if p.name not in self._done]
            if not pending:
                self._last_problem = f"no new image after {len(self._done)}"
                return None
            path = pending[0]
            self._done.add(path.name)
        image = read_image(path)
        return image, (self._index / self.fps if self.fps else None)


class HttpSnapshotSource(_PollingSource):
    """``GET url`` for every frame (e.g. the emulator's ``/snapshot.png``).

    Connection errors and HTTP errors are retried until the timeout (then CameraTimeout);
    a response that is not an image raises VisionError. The timestamp is the
    ``X-Timestamp-S`` (or ``X-Timestamp``) response header if the server sends one (the
    emulator does: simulation time), else the clock's time.
    """

    def __init__(self, url: str, *, timeout_s: float = 2.0, poll_s: float = 0.05,
                 clock: Clock | None = None) -> None:
        super().__init__(timeout_s, poll_s, clock)
        if not url.startswith(("http://", "https://")):
            raise VisionError(f"snapshot URL must be http(s)://, got {url!r}")
        self.url = url
        self.name = f"snapshot URL {url}"

    def _try_read(self) -> tuple[np.ndarray, float | None] | None:
        remaining = max(self._deadline - self.clock.now(), 0.05)
        try:
            with urllib.request.urlopen(self.url, timeout=remaining) as resp:
                data = resp.read()
                stamp = resp.headers.get("X-Timestamp-S") or resp.headers.get("X-Timestamp")
        except urllib.error.HTTPError as exc:
            self._last_problem = f"HTTP {exc.code}"
            return None
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            self._last_problem = f"{reason}"
            return None
        image = decode_image(data, self.name)
        ts: float | None = None
        if stamp is not None:
            try:
                ts = float(stamp)
            except ValueError:
                ts = None
        return image, ts


class SimulatedSource(_PollingSource):
    """Wraps any object with ``frame() -> (image, timestamp_s)`` (the emulator's SimCamera).

    A ``frame()`` that returns None or raises TimeoutError counts as "no frame yet" and is
    polled again until the timeout; the camera's own timestamp is kept.
    """

    def __init__(self, camera: Any, *, timeout_s: float = 1.0, poll_s: float = 0.01,
                 clock: Clock | None = None) -> None:
        super().__init__(timeout_s, poll_s, clock)
        if not callable(getattr(camera, "frame", None)):
            raise VisionError(f"{camera!r} has no frame() method")
        self.camera = camera
        self.name = f"simulated camera {type(camera).__name__}"

    def _try_read(self) -> tuple[np.ndarray, float | None] | None:
        try:
            got = self.camera.frame()
        except TimeoutError as exc:
            self._last_problem = str(exc) or "camera timed out"
            return None
        if got is None:
            self._last_problem = "camera returned no frame"
            return None
        try:
            image, ts = got
        except (TypeError, ValueError):
            raise VisionError(f"{self.name}: frame() must return (image, timestamp_s)") from None
        return image, float(ts)

    def close(self) -> None:
        if not self._closed:
            closer = getattr(self.camera, "close", None)
            if callable(closer):
                closer()
        super().close()


def open_source(spec: str | int, *, timeout_s: float = 2.0, clock: Clock | None = None) -> FrameSource:
    """Open a source from a spec: an integer (or digits) = device index; ``http(s)://...``
    ending in an image suffix or containing "snapshot" = HTTP snapshots; an existing folder
    = image folder; anything else (file, rtsp://...) = VideoCapture."""
    if isinstance(spec, int) or (isinstance(spec, str) and spec.isdigit()):
        return VideoCaptureSource(int(spec), timeout_s=timeout_s, clock=clock)
    text = str(spec)
    low = text.lower().split("?")[0]
    if low.startswith(("http://", "https://")) and (low.endswith(IMAGE_SUFFIXES) or "snapshot" in low):
        return HttpSnapshotSource(text, timeout_s=timeout_s, clock=clock)
    if Path(text).is_dir():
        return ImageFolderSource(text, timeout_s=timeout_s, clock=clock)
    return VideoCaptureSource(text, timeout_s=timeout_s, clock=clock)
