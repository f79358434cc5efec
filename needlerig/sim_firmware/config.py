"""Configuration of the emulated rig: the ``sim:`` section of a rig YAML file.

Every value is validated once by :func:`needlerig.config.from_mapping`; unknown keys are
errors naming the key path (``sim.needle.true_radius_mm``). Units are in the names:
``_s`` seconds, ``_mm`` tissue millimetres, ``_deg`` degrees, ``_usteps`` microsteps,
``_px`` image pixels. Frames follow DESIGN.md (tissue x along the surface, y into the tissue).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from needlerig.config import from_mapping, load_yaml
from needlerig.tissue import ObstacleConfig, PhantomConfig

_FIRMWARE = re.compile(r"^\d{4}V\d{3}$")


@dataclass(frozen=True)
class ModuleConfig:
    """One emulated TMCL module (a single-axis stepper drive).

    The ``*_usteps_s`` values are the power-on values of axis parameters 4 (max
    positioning speed, usteps/s) and 5 (max acceleration, usteps/s^2).
    """

    address: int
    firmware: str = "1161V130"
    host_address: int = 2
    max_speed_usteps_s: int = 51200
    max_accel_usteps_s2: int = 102400
    max_current: int = 128
    standby_current: int = 8
    microstep_resolution: int = 8
    boot_time_s: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= self.address <= 255:
            raise ValueError(f"address must be 1..255, got {self.address}")
        if not _FIRMWARE.match(self.firmware):
            raise ValueError(f"firmware must look like '1161V130' (4 digits, V, 3 digits), "
                             f"got {self.firmware!r}")
        if not 1 <= self.host_address <= 255:
            raise ValueError(f"host_address must be 1..255, got {self.host_address}")
        if self.boot_time_s < 0:
            raise ValueError(f"boot_time_s must be >= 0, got {self.boot_time_s}")


def _default_modules() -> tuple[ModuleConfig, ...]:
    return (ModuleConfig(address=1), ModuleConfig(address=2))


@dataclass(frozen=True)
class FaultConfig:
    """Faults injected on the emulated line (all off by default).

    ``*_nth`` fires once on the n-th reply counted from start (1 = the first reply);
    ``*_probability`` fires on each reply with that probability (seeded by ``seed``).
    ``reboot_at_request``: the module addressed by the n-th request reboots on receiving it
    (the request is neither executed nor answered).
    """

    seed: int = 1
    drop_probability: float = 0.0
    drop_nth: int | None = None
    corrupt_probability: float = 0.0
    corrupt_nth: int | None = None
    corrupt_byte_index: int = 4
    delay_probability: float = 0.0
    delay_nth: int | None = None
    delay_s: float = 1.0
    noise_probability: float = 0.0
    noise_nth: int | None = None
    noise_bytes: int = 3
    stall_addresses: tuple[int, ...] = ()
    reboot_at_request: int | None = None

    def __post_init__(self) -> None:
        for name in ("drop", "corrupt", "delay", "noise"):
            p = getattr(self, f"{name}_probability")
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name}_probability must be within 0..1, got {p}")
            n = getattr(self, f"{name}_nth")
            if n is not None and n < 1:
                raise ValueError(f"{name}_nth must be >= 1, got {n}")
        if not 0 <= self.corrupt_byte_index <= 8:
            raise ValueError(f"corrupt_byte_index must be 0..8, got {self.corrupt_byte_index}")
        if self.delay_s < 0:
            raise ValueError(f"delay_s must be >= 0, got {self.delay_s}")
        if self.noise_bytes < 1:
            raise ValueError(f"noise_bytes must be >= 1, got {self.noise_bytes}")
        if self.reboot_at_request is not None and self.reboot_at_request < 1:
            raise ValueError(f"reboot_at_request must be >= 1, got {self.reboot_at_request}")


@dataclass(frozen=True)
class BusConfig:
    """The emulated RS-485 line.

    ``turnaround_s``: delay between the end of a request and the start of the reply.
    ``wire_timing``: add 10 bits per byte at ``baud`` for the request and the reply.
    ``echo``: every byte written is read back first (as some RS-485 adapters do).
    ``frame_gap_s``: a pause longer than this between bytes discards a partial frame.
    """

    baud: int = 115200
    turnaround_s: float = 0.0005
    wire_timing: bool = False
    echo: bool = False
    frame_gap_s: float = 0.05
    modules: tuple[ModuleConfig, ...] = field(default_factory=_default_modules)

    def __post_init__(self) -> None:
        if self.baud <= 0:
            raise ValueError(f"baud must be > 0, got {self.baud}")
        if self.turnaround_s < 0:
            raise ValueError(f"turnaround_s must be >= 0, got {self.turnaround_s}")
        if self.frame_gap_s <= 0:
            raise ValueError(f"frame_gap_s must be > 0, got {self.frame_gap_s}")
        addresses = [m.address for m in self.modules]
        if not addresses:
            raise ValueError("modules: at least one module is needed")
        duplicates = sorted({a for a in addresses if addresses.count(a) > 1})
        if duplicates:
            raise ValueError(f"modules: address {duplicates[0]} is used twice")


@dataclass(frozen=True)
class ClockConfig:
    """Time base of the motion: ``real``, ``scaled`` (``factor`` x real time) or ``fake``
    (stepped by a test; only meaningful in process)."""

    kind: Literal["real", "scaled", "fake"] = "real"
    factor: float = 1.0

    def __post_init__(self) -> None:
        if not self.factor > 0:
            raise ValueError(f"factor must be > 0, got {self.factor}")


@dataclass(frozen=True)
class NeedleConfig:
    """The needle's true behaviour (the controller never reads these).

    Insertion depth = (insertion axis microsteps since placement) * ``insertion_mm_per_ustep``
    * ``insertion_sign``. Bevel angle = rotation axis microsteps since power-on *
    ``rotation_deg_per_ustep``; at 0 deg the bevel faces ``bevel_at_zero``, and the curvature
    is kappa * cos(bevel angle) (positive = left = counter-clockwise).
    ``curvature_noise_rel``: relative curvature error drawn per ``noise_bin_mm`` of insertion.
    The initial placement is (``initial_entry_x_mm``, ``initial_angle_deg``) plus the
    seeded placement error, until the controller places the needle.
    """

    true_radius_mm: float = 60.0
    bevel_at_zero: Literal["left", "right"] = "left"
    insertion_address: int = 1
    rotation_address: int = 2
    insertion_mm_per_ustep: float = 2.0 / (200 * 256)
    insertion_sign: int = 1
    rotation_deg_per_ustep: float = 360.0 / (200 * 256)
    placement_sigma_x_mm: float = 0.2
    placement_sigma_angle_deg: float = 0.5
    curvature_noise_rel: float = 0.01
    noise_bin_mm: float = 1.0
    initial_entry_x_mm: float = 100.0
    initial_angle_deg: float = 90.0
    sample_step_mm: float = 0.25
    sample_step_deg: float = 2.0
    diameter_mm: float = 0.71  # a contact with an inclusion is the centre line within half of it
    seed: int = 7

    def __post_init__(self) -> None:
        if not self.true_radius_mm > 0:
            raise ValueError(f"true_radius_mm must be > 0, got {self.true_radius_mm}")
        if self.insertion_sign not in (1, -1):
            raise ValueError(f"insertion_sign must be 1 or -1, got {self.insertion_sign}")
        for name in ("insertion_mm_per_ustep", "rotation_deg_per_ustep", "noise_bin_mm",
                     "sample_step_mm", "sample_step_deg", "diameter_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("placement_sigma_x_mm", "placement_sigma_angle_deg", "curvature_noise_rel"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 < self.initial_angle_deg < 180.0:
            raise ValueError(f"initial_angle_deg must point into the tissue (0..180), "
                             f"got {self.initial_angle_deg}")


@dataclass(frozen=True)
class CameraConfig:
    """The simulated camera looking down on the phantom.

    Pose: tissue point (0, 0) is at pixel ``origin_px`` (u, v); x maps to +u and y to +v,
    then rotated by ``rotation_deg`` (counter-clockwise in the image as seen on screen is
    negative here: u = u0 + (x cos r - y sin r) / s, v = v0 + (x sin r + y cos r) / s).
    """

    width_px: int = 640
    height_px: int = 480
    mm_per_px: float = 0.4265
    origin_px: tuple[float, float] = (20.0, 40.0)
    rotation_deg: float = 0.0
    needle_width_mm: float = 0.71
    sheath_length_mm: float = 12.0
    sheath_width_mm: float = 2.4
    noise_sigma: float = 2.0
    texture_sigma: float = 6.0
    illumination_gradient: float = 0.18
    show_targets: bool = True
    targets_mm: tuple[tuple[float, float], ...] = ()
    target_radius_mm: float = 1.0
    supersample: int = 4
    seed: int = 3

    def __post_init__(self) -> None:
        if self.width_px < 16 or self.height_px < 16:
            raise ValueError(f"image size must be at least 16x16 px, got {self.width_px}x{self.height_px}")
        for name in ("mm_per_px", "needle_width_mm", "sheath_length_mm", "sheath_width_mm",
                     "target_radius_mm"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.noise_sigma < 0 or self.texture_sigma < 0:
            raise ValueError("noise_sigma and texture_sigma must be >= 0")
        if not 1 <= self.supersample <= 8:
            raise ValueError(f"supersample must be 1..8, got {self.supersample}")
        if not math.isfinite(self.rotation_deg) or abs(self.rotation_deg) > 45:
            raise ValueError(f"rotation_deg must be within -45..45, got {self.rotation_deg}")


@dataclass(frozen=True)
class SimConfig:
    """The whole emulated rig (the ``sim:`` section)."""

    clock: ClockConfig = field(default_factory=ClockConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    faults: FaultConfig = field(default_factory=FaultConfig)
    phantom: PhantomConfig = field(default_factory=PhantomConfig)
    needle: NeedleConfig = field(default_factory=NeedleConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    #: inclusions in the gel that the needle must not touch (the camera shows them; the needle
    #: records every contact, see NeedleSim.contacts); same form as procedure.obstacles
    inclusions: tuple[ObstacleConfig, ...] = ()

    def __post_init__(self) -> None:
        addresses = {m.address for m in self.bus.modules}
        for name in ("insertion_address", "rotation_address"):
            a = getattr(self.needle, name)
            if a not in addresses:
                raise ValueError(f"needle.{name} {a} is not a module on the bus ({sorted(addresses)})")
        for a in self.faults.stall_addresses:
            if a not in addresses:
                raise ValueError(f"faults.stall_addresses: {a} is not a module on the bus")


def sim_config_from_mapping(data: Any, path: str = "sim") -> SimConfig:
    """Build a :class:`SimConfig` from the mapping under ``sim:`` (None = all defaults)."""
    return from_mapping(SimConfig, data, path)


def load_sim_config(path: str | Path) -> SimConfig:
    """Read the ``sim:`` section of a rig YAML file (other top-level sections are ignored)."""
    data = load_yaml(path)
    return sim_config_from_mapping(data.get("sim"), "sim")
