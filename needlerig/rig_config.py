"""The whole-rig configuration: one YAML file, validated once into frozen dataclasses.

Top-level sections (every key optional unless noted; unknown keys are errors naming the key
path, see :func:`needlerig.config.from_mapping`)::

    bus:        port url (/dev/ttyUSB0, a pty path, socket://.., tmclsim://..), baud, echo,
                timeout_s, retries, host_address (must differ from every drive's address: on
                RS-485 every module hears every reply), units (tmc429 | usteps: only for modules
                not in needlerig.protocol.units.MODULE_UNITS)
    axes:       insertion (address 1) and rotation (address 2): motor, lead_mm (insertion),
                soft limits (min_mm/max_mm, min_deg/max_deg), max_speed_mm_s / max_accel_mm_s2
                (rotation: max_speed_deg_s / max_accel_deg_s2; the old max_speed_usteps_s /
                max_accel_usteps_s2 still work, with a warning), currents, microsteps, units,
                invert (a stage wired the other way); rotation.left_bevel_deg (the angle at which
                the bevel curves left); boot_marker_variable (a user variable 56..255)
    camera:     source kind + parameters, calibration (board: measured by the camera-calibration
                phase; scale, points or a YAML file: the operator's choice), board (the
                calibration checkerboard and its poses)
    procedure:  closed_loop, radii, calibration insertion, entry range, depth limits, targets,
                phantom bounds, poll period, stall detection, mid-course correction
    journal:    path (None: no journal)
    control:    the daemon's control socket (path, mode, group; optional loopback TCP + token)
    view:       the daemon's live page (``http: "127.0.0.1:8080"``; off unless set; loopback only
                unless ``allow_remote``; every action needs control.token, abort none)
    sim:        the emulated rig, delegated to :mod:`needlerig.sim_firmware.config` (imported only
                when the file has a ``sim:`` section: a real rig's config never loads the emulator)

Units are in the names: mm (tissue frame), deg, s, usteps (microsteps), px.

Relative file paths in a file loaded with :func:`load_rig_config` (``journal.path``,
``control.socket_path``, ``camera.folder``, a ``camera.url`` without a scheme,
``camera.calibration.file`` and ``.image``) resolve against the directory of the config file,
not the working directory; ``RigConfig.as_written`` keeps the values as the file gives them
(the journal's config digest is taken over those, so it does not depend on where the file lies).
``bus.port`` is a device or URL and is used as given.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from needlerig.config import from_mapping, load_yaml
from needlerig.errors import ConfigError, LimitError
from needlerig.protocol.units import UnitModel, choose_motion, speed_range_text
from needlerig.rig_axes import (
    VOLATILE_USER_VARIABLES,
    AxesSection,
    InsertionAxisConfig,
    RotationAxisConfig,
)
from needlerig.tissue import ObstacleConfig, PhantomConfig, obstacle_problem, target_problem

Point = tuple[float, float]


@dataclass(frozen=True)
class RS485Section:
    """Direction control for an adapter without it (pyserial's RS-485 mode, see
    :mod:`needlerig.protocol.rs485`): RTS levels while sending and receiving, delays in s;
    ``mode`` "auto" (the kernel's where the driver has it, else pyserial's software toggling),
    "kernel" or "software"."""

    rts_level_for_tx: bool = True
    rts_level_for_rx: bool = False
    delay_before_tx_s: float = 0.0
    delay_before_rx_s: float = 0.0
    mode: Literal["auto", "kernel", "software"] = "auto"

    def __post_init__(self) -> None:
        for name in ("delay_before_tx_s", "delay_before_rx_s"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.rts_level_for_tx == self.rts_level_for_rx:
            raise ValueError("rts_level_for_tx and rts_level_for_rx must differ (the transceiver could "
                             "never switch)")


@dataclass(frozen=True)
class BusSection:
    """The RS-485 line: ``port`` for serial.serial_for_url (a device, or ``socket://HOST:PORT`` for an
    Ethernet-to-RS-485 gateway); timeouts per attempt in s; ``rs485`` for an adapter whose direction
    is switched by RTS (None: the adapter does it)."""

    port: str = "/dev/ttyUSB0"
    baud: int = 115200
    echo: Literal["auto", "on", "off"] = "auto"
    timeout_s: float = 0.2
    retries: int = 2
    host_address: int = 255
    rs485: RS485Section | None = None
    units: Literal["tmc429", "usteps"] | None = None

    def __post_init__(self) -> None:
        if not self.port:
            raise ValueError("port must not be empty")
        if self.baud <= 0:
            raise ValueError(f"baud must be > 0, got {self.baud}")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")
        if self.retries < 0:
            raise ValueError(f"retries must be >= 0, got {self.retries}")
        if not 1 <= self.host_address <= 255:
            raise ValueError(f"host_address must be 1..255, got {self.host_address}")
        if self.rs485 is not None and "://" in self.port:
            raise ValueError(f"rs485: {self.port!r} is a URL, not a serial device (a gateway switches the "
                             "direction itself): remove bus.rs485")


@dataclass(frozen=True)
class CalibrationSection:
    """px -> mm: ``kind`` "board" (measured by the procedure's camera-calibration phase from
    the poses of ``camera.board``: the lens and the phantom plane, saved as ``file``, default
    ``camera.yaml`` next to the journal or in the output directory; refused when its
    reprojection RMS exceeds ``max_rms_px``), or the operator's choice, not measured (the
    procedure warns): "scale" (mm_per_px, origin_px, x_axis_angle_deg, flip_y), "points"
    (px_points/mm_points, >= 2 pairs), "file" (a YAML written by CameraCalibration or
    CameraModel) or "checkerboard" (``image`` of a board with ``pattern`` inner corners and
    ``square_mm``)."""

    kind: Literal["board", "scale", "points", "file", "checkerboard"] = "scale"
    mm_per_px: float = 0.4265
    origin_px: Point = (20.0, 40.0)
    x_axis_angle_deg: float = 0.0
    flip_y: bool = False
    px_points: tuple[Point, ...] = ()
    mm_points: tuple[Point, ...] = ()
    file: str | None = None
    image: str | None = None
    pattern: tuple[int, int] = (9, 6)
    square_mm: float = 5.0
    max_rms_px: float = 0.5
    #: the needle and the beads lie this far below the gel's top surface (where the board is laid),
    #: seen through gel of ``refractive_index``: measured by the operator (the mould's depth); the
    #: needle's mapping is the board's scaled about the camera's nadir (vision.calibrate.needle_plane;
    #: needs a lens model, kind board or a lens file)
    needle_plane_depth_mm: float = 0.0
    refractive_index: float = 1.34

    def __post_init__(self) -> None:
        if not (math.isfinite(self.needle_plane_depth_mm) and 0 <= self.needle_plane_depth_mm <= 50):
            raise ValueError(f"needle_plane_depth_mm must be within 0..50, got {self.needle_plane_depth_mm}")
        if not (math.isfinite(self.refractive_index) and 1.0 <= self.refractive_index <= 2.0):
            raise ValueError(f"refractive_index must be within 1..2, got {self.refractive_index}")
        if not (math.isfinite(self.max_rms_px) and self.max_rms_px > 0):
            raise ValueError(f"max_rms_px must be > 0, got {self.max_rms_px}")
        if self.kind == "scale" and not self.mm_per_px > 0:
            raise ValueError(f"mm_per_px must be > 0, got {self.mm_per_px}")
        if self.kind == "points" and (len(self.px_points) < 2 or len(self.px_points) != len(self.mm_points)):
            raise ValueError("points: px_points and mm_points need the same number (>= 2) of pairs")
        if self.kind == "file" and not self.file:
            raise ValueError("kind file needs `file`")
        if self.kind == "checkerboard" and not self.image:
            raise ValueError("kind checkerboard needs `image`")


@dataclass(frozen=True)
class BoardPose:
    """Where the operator lays the checkerboard (the emulator's ``POST /board`` pose): inner
    corner (i, j) is the board point b = (i * square_mm, j * square_mm, 0); flat on the
    phantom (z_mm 0, no tilt) it lies at tissue (x_mm, y_mm) + Rot(angle_deg) @ b; ``z_mm``
    raises it towards the camera and ``tilt_x_deg``/``tilt_y_deg`` tilt it (lens poses)."""

    x_mm: float
    y_mm: float
    z_mm: float = 0.0
    angle_deg: float = 0.0
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0

    def __post_init__(self) -> None:
        for name in ("x_mm", "y_mm", "z_mm", "angle_deg", "tilt_x_deg", "tilt_y_deg"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number, got {getattr(self, name)}")
        if not (abs(self.tilt_x_deg) < 80 and abs(self.tilt_y_deg) < 80):
            raise ValueError(f"tilts must be within +-80 deg, got {self.tilt_x_deg}, {self.tilt_y_deg}")

    @property
    def flat(self) -> bool:
        """Lying on the phantom plane (a pose the tissue frame can be taken from)."""
        return self.z_mm == 0.0 and self.tilt_x_deg == 0.0 and self.tilt_y_deg == 0.0

    def to_dict(self) -> dict[str, float]:
        return {"x_mm": self.x_mm, "y_mm": self.y_mm, "z_mm": self.z_mm, "angle_deg": self.angle_deg,
                "tilt_x_deg": self.tilt_x_deg, "tilt_y_deg": self.tilt_y_deg}


@dataclass(frozen=True)
class BoardSection:
    """The calibration checkerboard: ``inner_corners`` (columns, rows), ``square_mm``, the
    ``poses`` the operator lays it at in turn (at least 3 for the lens), and which one
    (``phantom_pose``, 0-based index) lies flat on the phantom with its placement confirmed:
    the tissue frame is taken from it. ``port_line_tolerance_mm``: the confirmed placement
    is trusted while the phantom's edge found in the image lies within this of y = 0 over the
    phantom's width (the edge is then only reported: the edge detector's own bias, ~0.2 mm on
    the emulated camera, is larger than a placement's error on the emulator); an edge farther
    off moves the tissue frame onto it (a board placed off), with a warning."""

    inner_corners: tuple[int, int] = (9, 6)
    square_mm: float = 10.0
    poses: tuple[BoardPose, ...] = ()
    phantom_pose: int = 0
    port_line_tolerance_mm: float = 0.5

    def __post_init__(self) -> None:
        cols, rows = self.inner_corners
        if cols < 3 or rows < 3 or cols == rows:
            raise ValueError(f"inner_corners must be two different counts >= 3, "
                             f"got {list(self.inner_corners)}")
        if not (math.isfinite(self.square_mm) and self.square_mm > 0):
            raise ValueError(f"square_mm must be > 0, got {self.square_mm}")
        if not (math.isfinite(self.port_line_tolerance_mm) and self.port_line_tolerance_mm >= 0):
            raise ValueError(f"port_line_tolerance_mm must be >= 0, got {self.port_line_tolerance_mm}")
        if self.poses:
            if len(self.poses) < 3:
                raise ValueError(f"poses: the lens needs at least 3 board poses, got {len(self.poses)}")
            if not 0 <= self.phantom_pose < len(self.poses):
                raise ValueError(f"phantom_pose {self.phantom_pose} is not an index of the "
                                 f"{len(self.poses)} poses (0..{len(self.poses) - 1})")
            if not self.poses[self.phantom_pose].flat:
                raise ValueError(f"phantom_pose {self.phantom_pose}: that pose must lie flat on the phantom "
                                 "(z_mm 0, no tilt)")


@dataclass(frozen=True)
class CameraSection:
    """Frame source: ``source`` "sim" (the emulator's camera in this process), "device"
    (V4L2 ``device``: a path such as ``/dev/v4l/by-id/usb-...-video-index0``, which survives a
    reboot, or an index), "url" (``url``: file, a stream such as ``http://.../stream.mjpg`` or
    rtsp, or an HTTP snapshot), "folder" (``folder`` of images). ``place_url``: the emulator's
    placement endpoint (POST /place) when the emulator runs in another process.

    A device or a stream is read continuously by one reader; a measurement waits (up to
    ``timeout_s``) for a frame captured ``settle_s`` after its move ended (the capture time of a
    stream's frame is its arrival: ``settle_s`` also covers the camera's latency, exposure to
    delivery, ~0.05-0.1 s for a webcam or the emulator's stream). A device is asked for
    ``width``/``height`` (px), ``fps``, ``exposure`` ("auto" or a manual value, the driver's units:
    V4L2 100 us), ``white_balance`` ("auto" or a temperature in K) and a queue of ``buffer_size``
    frames; each is read back and one the driver ignored is named in a warning (None: left as the
    driver has it)."""

    source: Literal["sim", "device", "url", "folder"] = "device"
    device: int | str = 0
    url: str | None = None
    folder: str | None = None
    timeout_s: float = 2.0
    settle_s: float = 0.1
    width: int | None = None
    height: int | None = None
    fps: float | None = None
    exposure: Literal["auto"] | float | None = None
    white_balance: Literal["auto"] | float | None = None
    buffer_size: int | None = 1
    place_url: str | None = None
    calibration: CalibrationSection = field(default_factory=CalibrationSection)
    board: BoardSection = field(default_factory=BoardSection)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ValueError(f"settle_s must be >= 0, got {self.settle_s}")
        for name in ("width", "height", "buffer_size"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")
        if self.fps is not None and not 0 < self.fps <= 1000:
            raise ValueError(f"fps must be within 0..1000, got {self.fps}")
        if isinstance(self.white_balance, float) and not 1000 <= self.white_balance <= 20000:
            raise ValueError(f"white_balance must be 'auto' or a temperature 1000..20000 K, "
                             f"got {self.white_balance}")
        if isinstance(self.device, str) and not self.device.startswith("/dev/"):
            raise ValueError(f"device must be an index or a /dev path, got {self.device!r}")
        if self.calibration.kind == "board" and not self.board.poses:
            raise ValueError("calibration kind board needs camera.board.poses (at least 3)")
        if self.source == "url" and not self.url:
            raise ValueError("source url needs `url`")
        if self.source == "folder" and not self.folder:
            raise ValueError("source folder needs `folder`")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be > 0, got {self.timeout_s}")


@dataclass(frozen=True)
class CorrectionSection:
    """Closed-loop mid-course correction: each insertion stops ``lead_mm`` before its target
    (along the arc), measures, and finishes on the needle's measured state, flipping once if
    the target lies off the continuation. The insertion aims ``margin_mm`` to the inner
    side of the target so that the flip (which can only turn outwards) can correct it."""

    enabled: bool = True
    lead_mm: float = 22.0
    min_first_mm: float = 8.0
    margin_mm: float = 1.6
    continue_tolerance_mm: float = 0.05
    #: calibrate the tip's roll lag (torsion) in the calibration insertion and over-rotate each
    #: 180 deg rotation in the gel by the lag expected there, then come back (issue 21)
    torsion_compensation: bool = True
    #: how a compensated rotation in the gel settles the tip (issue 21): "dither" swings the hub
    #: about the new angle with decaying amplitude (from 1.5 times the expected static windup),
    #: which leaves the tip within about a tenth of the windup whatever the lag's estimate;
    #: "over" goes past by the expected lag and comes back once (as good as that estimate)
    torsion_settle: str = "dither"
    #: the finish's last insertion stops this far (mm) before its target for a second look and a
    #: second finish from there, when that insertion is at least second_look_mm + 4 mm long
    #: (0: one look): the curvature's variation along the track bends the path by about
    #: l^2 / 2r times its few %, l the length finished blind (issue 21)
    second_look_mm: float = 10.0
    #: a finish that stops for a second look is aimed this far (mm) inside its target (towards the
    #: centre of the arc it arrives on), so that the look's flip, which corrects outwards only,
    #: corrects the drift either way (0: at the target)
    look_margin_mm: float = 0.0
    #: a compensated rotation that follows a retraction (to a turning point) is made before it,
    #: where the retraction starts: the tip then rides back along its track, and moving along
    #: itself releases part of the windup that the settling leaves (issue 21). False: rotate at the
    #: turning point, after the retraction
    rotate_before_retract: bool = True
    #: before any target is reached, a first target that no finish from the needle's track reaches
    #: (it entered off its plan: the target inside its arc's circle, where no flip turns) is
    #: reached by entering again: the needle withdrawn, the targets planned again, the operator
    #: aligns once more (the withdrawn insertion's damage counts). False: a fault
    reenter: bool = True
    #: ... and so is one that the best finish from the track would miss by more than this (mm)
    reenter_miss_mm: float = 0.5
    #: at most this many re-entries a procedure (then the miss is taken, or the target faults): a
    #: cause the new entry meets again (the gel's curvature along the same way) ends there
    max_reentries: int = 1

    def __post_init__(self) -> None:
        for name in ("rotate_before_retract", "reenter"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if isinstance(self.max_reentries, bool) or not isinstance(self.max_reentries, int) \
                or self.max_reentries < 0:
            raise ValueError(f"max_reentries must be an integer >= 0, got {self.max_reentries!r}")
        if not (math.isfinite(self.reenter_miss_mm) and self.reenter_miss_mm >= 0):
            raise ValueError(f"reenter_miss_mm must be >= 0, got {self.reenter_miss_mm}")
        if not (math.isfinite(self.look_margin_mm) and self.look_margin_mm >= 0):
            raise ValueError(f"look_margin_mm must be >= 0, got {self.look_margin_mm}")
        if not (math.isfinite(self.second_look_mm) and self.second_look_mm >= 0):
            raise ValueError(f"second_look_mm must be >= 0, got {self.second_look_mm}")
        if self.torsion_settle not in ("dither", "over"):
            raise ValueError(f"torsion_settle must be 'dither' or 'over', got {self.torsion_settle!r}")
        for name in ("lead_mm", "min_first_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.margin_mm < 0 or self.continue_tolerance_mm < 0:
            raise ValueError("margin_mm and continue_tolerance_mm must be >= 0")


@dataclass(frozen=True)
class ProcedureSection:
    """The procedure's parameters (tissue mm, deg, s).

    ``nominal_radius_mm``: the needle's radius believed before calibration (the calibrated
    radius must lie within ``radius_tolerance_rel`` of it). ``calibration_*``: where and how
    deep the calibration insertion goes. ``entry_range_mm``: allowed port x.
    ``max_depth_mm``: the deepest planned insertion (needle length in the tissue).
    ``tolerance_mm``: a target counts as reached within this distance; in closed loop a measured
    tip farther than this from its target is a fault (the next steps would build on a miss).
    ``poll_s``: motion poll period; ``stall_s``: no progress for this long = a stall.
    ``stop_timeout_s``: after a stop (abort, fault), how long to wait for the axes to come to
    rest before their positions are journaled. ``settle_s``: after a move and before its
    measurement frame, how long to let the gel settle (0: measure at once).
    """

    closed_loop: bool = True
    nominal_radius_mm: float = 60.0
    radius_tolerance_rel: float = 0.3
    calibration_entry_x_mm: float = 100.0
    calibration_angle_deg: float = 90.0
    calibration_depth_mm: float = 50.0
    entry_range_mm: Point = (20.0, 230.0)
    max_depth_mm: float = 140.0
    min_turn_depth_mm: float | None = 2.0
    targets_mm: tuple[Point, ...] = ()
    phantom: PhantomConfig = field(default_factory=PhantomConfig)  # where targets may lie
    tolerance_mm: float = 1.0
    poll_s: float = 0.02
    stall_s: float = 0.5
    move_timeout_margin_s: float = 5.0
    stop_timeout_s: float = 5.0
    settle_s: float = 0.0
    correction: CorrectionSection = field(default_factory=CorrectionSection)
    obstacles: tuple[ObstacleConfig, ...] = ()
    clearance_mm: float = 1.0
    plan_radius_tolerance_pct: float = 0.0

    def __post_init__(self) -> None:
        for name in ("nominal_radius_mm", "calibration_depth_mm", "max_depth_mm", "tolerance_mm", "poll_s",
                     "stall_s", "move_timeout_margin_s", "stop_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not 0 < self.radius_tolerance_rel < 1:
            raise ValueError(f"radius_tolerance_rel must be within 0..1, got {self.radius_tolerance_rel}")
        if not 0 < self.calibration_angle_deg < 180:
            raise ValueError(f"calibration_angle_deg must point into the tissue, got "
                             f"{self.calibration_angle_deg}")
        lo, hi = self.entry_range_mm
        if not lo < hi:
            raise ValueError(f"entry_range_mm must be (low, high) with low < high, got {self.entry_range_mm}")
        if self.settle_s < 0:
            raise ValueError(f"settle_s must be >= 0, got {self.settle_s}")
        if not (math.isfinite(self.clearance_mm) and self.clearance_mm >= 0):
            raise ValueError(f"clearance_mm must be >= 0, got {self.clearance_mm}")
        if not (math.isfinite(self.plan_radius_tolerance_pct) and 0 <= self.plan_radius_tolerance_pct < 50):
            raise ValueError(f"plan_radius_tolerance_pct must be within 0..50, got "
                             f"{self.plan_radius_tolerance_pct}")


@dataclass(frozen=True)
class JournalSection:
    path: str | None = None


#: the shortest control.token accepted (the TCP listener's shared secret)
MIN_TOKEN_CHARS = 16


@dataclass(frozen=True)
class ControlSection:
    """The daemon's control socket (see issue 7): a Unix socket created with ``mode``
    (and ``group`` if set); a TCP listener only when ``tcp_port`` is set, on loopback, with
    ``token`` required."""

    socket_path: str | None = None  # None: the protocol's DEFAULT_SOCKET_PATH (needlerig.service.protocol)
    mode: str = "0600"  # octal text: "0600" or "0660"
    group: str | None = None
    tcp_port: int | None = None
    token: str | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("0600", "0660"):
            raise ValueError(f"mode must be '0600' or '0660', got {self.mode!r}")
        if self.mode == "0660" and not self.group:
            raise ValueError("mode 0660 needs a group")
        if self.tcp_port is not None and not self.token:
            raise ValueError("a TCP control port needs a token")

    @property
    def mode_bits(self) -> int:
        """The socket's permission bits (0o600 or 0o660)."""
        return int(self.mode, 8)


#: host names that are the loopback interface
LOOPBACK_HOSTS = ("127.0.0.1", "::1", "localhost")


@dataclass(frozen=True)
class ViewSection:
    """The daemon's live page (issue 14): ``http`` "HOST:PORT" (None: no page). Loopback only
    unless ``allow_remote`` (a remote operator uses an ssh tunnel). Reading is open on that
    address; every action needs ``control.token``, abort none. ``fps``: the live camera's rate
    (frames grabbed for the page only while a page watches); ``journal_records``: the last
    journal records shown."""

    http: str | None = None
    allow_remote: bool = False
    fps: float = 12.0
    journal_records: int = 30

    def __post_init__(self) -> None:
        if self.http is not None:
            host, port = self.address
            if not 0 <= port <= 65535:
                raise ValueError(f"http: port must be 0..65535, got {port}")
            if host not in LOOPBACK_HOSTS and not self.allow_remote:
                raise ValueError(f"http: {host!r} is not a loopback address (set view.allow_remote: true "
                                 "to serve the page beyond this machine)")
        if not (math.isfinite(self.fps) and 0 < self.fps <= 60):
            raise ValueError(f"fps must be within 0..60, got {self.fps}")
        if not 1 <= self.journal_records <= 1000:
            raise ValueError(f"journal_records must be 1..1000, got {self.journal_records}")

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) of ``http`` ("HOST:PORT", "[::1]:PORT")."""
        text = self.http or ""
        host, sep, port = text.rpartition(":")
        host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
        if not sep or not host or not port.isdigit():
            raise ValueError(f"http: expected HOST:PORT, got {text!r}")
        return host, int(port)


@dataclass(frozen=True)
class RigConfig:
    """The whole rig. ``sim`` (a :class:`needlerig.sim_firmware.config.SimConfig`) is None when the
    file has no ``sim:`` section (real hardware)."""

    bus: BusSection = field(default_factory=BusSection)
    axes: AxesSection = field(default_factory=AxesSection)
    camera: CameraSection = field(default_factory=CameraSection)
    procedure: ProcedureSection = field(default_factory=ProcedureSection)
    journal: JournalSection = field(default_factory=JournalSection)
    control: ControlSection = field(default_factory=ControlSection)
    view: ViewSection = field(default_factory=ViewSection)
    sim: Any = None  # SimConfig | None, typed loosely so that this module does not import the emulator
    #: (key path, value as written) of every path resolved against the config file's directory
    as_written: tuple[tuple[str, str], ...] = ()

    def with_port(self, port: str) -> "RigConfig":
        return replace(self, bus=replace(self.bus, port=port))

    def with_procedure(self, **changes: Any) -> "RigConfig":
        return replace(self, procedure=replace(self.procedure, **changes))

    def with_journal(self, path: str | None) -> "RigConfig":
        return replace(self, journal=JournalSection(path))

    def with_sim(self, sim: Any) -> "RigConfig":
        return replace(self, sim=sim)


    def calibration_as_written(self) -> CalibrationSection:
        """``camera.calibration`` with its paths as the file wrote them (for the config digest)."""
        prefix = "camera.calibration."
        changes = {k[len(prefix):]: v for k, v in self.as_written if k.startswith(prefix)}
        return replace(self.camera.calibration, **changes) if changes else self.camera.calibration


_SECTIONS = ("bus", "axes", "camera", "procedure", "journal", "control", "view", "sim")


def rig_config_from_mapping(data: Any, path: str = "") -> RigConfig:
    """Build a :class:`RigConfig` from the whole YAML mapping; ``sim:`` goes to the emulator's loader."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path or '<root>'}: expected a mapping, got {type(data).__name__}")
    unknown = sorted(set(map(str, data)) - set(_SECTIONS))
    if unknown:
        where = f"{path}.{unknown[0]}" if path else unknown[0]
        raise ConfigError(f"{where}: unknown section (known: {', '.join(_SECTIONS)})")
    rest = {k: v for k, v in data.items() if k != "sim"}
    config = from_mapping(RigConfig, rest, path)
    if "sim" in data:
        from needlerig.sim_firmware.config import (
            sim_config_from_mapping,  # only a config with a sim asks for it
        )

        sim_path = f"{path}.sim" if path else "sim"
        config = replace(config, sim=sim_config_from_mapping(data["sim"], sim_path))
    config = _with_bus_units(config)
    _cross_check(config)
    return config


def _with_bus_units(config: RigConfig) -> RigConfig:
    """``bus.units`` copied into each axis that names none (the rig reads the axes only)."""
    units = config.bus.units
    if units is None:
        return config
    axes = config.axes
    ins = axes.insertion if axes.insertion.units else replace(axes.insertion, units=units)
    rot = axes.rotation if axes.rotation.units else replace(axes.rotation, units=units)
    return replace(config, axes=replace(axes, insertion=ins, rotation=rot))


def axis_unit_model(config: RigConfig, name: str) -> UnitModel | None:
    """The unit model the config names for axis ``name`` (its own ``units``, else ``bus.units``)."""
    axis = config.axes.insertion if name == "insertion" else config.axes.rotation
    named = axis.units or config.bus.units
    return None if named is None else UnitModel(named)


def _check_bus_and_axes(config: RigConfig) -> None:
    for name in ("insertion", "rotation"):
        axis = config.axes.insertion if name == "insertion" else config.axes.rotation
        if config.bus.host_address == axis.address:
            raise ConfigError(f"bus.host_address: {config.bus.host_address} is also the address of "
                              f"axes.{name} "
                              "(on RS-485 every module hears every reply, so that drive would take the other "
                              "drive's replies as requests): give the host an address no drive has, e.g. 255")
        model = axis_unit_model(config, name)
        if model is None:
            continue
        m = axis.motion()
        unit = "mm" if name == "insertion" else "deg"
        try:
            choose_motion(model, m.max_speed_usteps_s, m.max_accel_usteps_s2)
        except LimitError as exc:
            per = axis.axis_units().units_per_ustep
            raise ConfigError(f"axes.{name}: max speed {m.max_speed_usteps_s * per:g} {unit}/s with "
                              f"acceleration {m.max_accel_usteps_s2 * per:g} {unit}/s^2 on a {model.value} "
                              f"module (speeds {speed_range_text(model, per, unit)}): {exc}") from None


def _cross_check(config: RigConfig) -> None:
    _check_bus_and_axes(config)
    p, ins = config.procedure, config.axes.insertion
    if p.max_depth_mm > ins.max_mm:
        raise ConfigError(f"procedure.max_depth_mm: {p.max_depth_mm:g} mm is beyond the insertion axis's "
                          f"soft limit axes.insertion.max_mm {ins.max_mm:g} mm")
    if p.calibration_depth_mm > p.max_depth_mm:
        raise ConfigError(f"procedure.calibration_depth_mm: {p.calibration_depth_mm:g} mm is beyond "
                          f"procedure.max_depth_mm {p.max_depth_mm:g} mm")
    for i, target in enumerate(p.targets_mm):
        problem = target_problem([target], p.phantom)
        if problem is not None:
            x, y = target
            raise ConfigError(f"procedure.targets_mm[{i}]: ({x:g}, {y:g}) mm is outside the phantom")
    problem = obstacle_problem(p.obstacles, p.clearance_mm, p.targets_mm)
    if problem is not None:
        raise ConfigError(f"procedure.obstacles: {problem}")
    if config.camera.source == "sim" and config.sim is None:
        raise ConfigError("camera.source: 'sim' needs a sim: section (the emulated rig)")
    token = config.control.token
    if config.view.http is not None and not token:
        raise ConfigError("view.http: the live page needs control.token (every action on the page asks "
                          "for it)")
    if token is not None and len(token) < MIN_TOKEN_CHARS:
        raise ConfigError(f"control.token: must be at least {MIN_TOKEN_CHARS} characters, got {len(token)} "
                          "(the value is not shown)")


def load_rig_config(path: str | Path) -> RigConfig:
    """Read and validate a whole rig YAML file (ConfigError names the file and the key path);
    relative paths in it resolve against the file's directory (module doc)."""
    data = load_yaml(path)
    try:
        config = rig_config_from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    return resolve_paths(config, Path(path).resolve().parent)


def _is_relative_path(value: str | None, *, url: bool = False) -> bool:
    if not value:
        return False
    if url and "://" in value:
        return False
    return not Path(value).is_absolute()


def resolve_paths(config: RigConfig, base_dir: str | Path) -> RigConfig:
    """``config`` with its relative file paths made absolute against ``base_dir`` (module doc);
    the values as written are kept in ``as_written``."""
    base = Path(base_dir)
    written = dict(config.as_written)

    def fix(key: str, value: str | None, *, url: bool = False) -> str | None:
        if not _is_relative_path(value, url=url):
            return value
        assert value is not None
        written.setdefault(key, value)
        return str(base / value)

    cam, cal = config.camera, config.camera.calibration
    cal = replace(cal, file=fix("camera.calibration.file", cal.file),
                  image=fix("camera.calibration.image", cal.image))
    cam = replace(cam, folder=fix("camera.folder", cam.folder),
                  url=fix("camera.url", cam.url, url=True) if cam.source == "url" else cam.url,
                  calibration=cal)
    journal = JournalSection(fix("journal.path", config.journal.path))
    control = replace(config.control, socket_path=fix("control.socket_path", config.control.socket_path))
    return replace(config, camera=cam, journal=journal, control=control,
                   as_written=tuple(sorted(written.items())))


__all__ = [
    "AxesSection", "BoardPose", "BoardSection", "BusSection", "CalibrationSection", "CameraSection",
    "ControlSection", "CorrectionSection", "InsertionAxisConfig", "JournalSection", "LOOPBACK_HOSTS",
    "MIN_TOKEN_CHARS", "ProcedureSection", "RS485Section", "RigConfig", "RotationAxisConfig",
    "VOLATILE_USER_VARIABLES", "ViewSection", "axis_unit_model", "load_rig_config", "resolve_paths",
    "rig_config_from_mapping",
]
