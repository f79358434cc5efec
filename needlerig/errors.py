"""One exception tree for needlerig.

Every error the package raises on purpose derives from :class:`RigError`, with a
built-in base where one fits, so callers may catch either.
"""
from __future__ import annotations


class RigError(Exception):
    """Root of every needlerig error."""


class ConfigError(ValueError, RigError):
    """A configuration value is missing, unknown or invalid; the message names the key path."""


class LimitError(ValueError, RigError):
    """A commanded value lies outside a soft limit or a valid range; nothing was sent."""


class PlanError(ValueError, RigError):
    """No feasible plan exists for the targets and constraints (the message says which and why)."""


class FrameError(RigError):
    """A TMCL frame could not be decoded."""

    def __init__(self, message: str, data: bytes = b"") -> None:
        self.data = bytes(data)
        if data:
            message = f"{message} [{self.data.hex(' ')}]"
        super().__init__(message)


class FrameLengthError(FrameError):
    """A frame does not have 9 bytes."""


class ChecksumError(FrameError):
    """A frame's checksum byte does not match the sum of its first 8 bytes."""


class UnknownStatusError(FrameError):
    """A reply carries a status code that TMCL does not define."""


class ReplyMismatchError(FrameError):
    """A well-formed reply does not answer the request (wrong address or command byte)."""


class TmclStatusError(RigError):
    """A module answered with a status other than ok; ``.status`` holds the code."""

    def __init__(self, message: str, status: int) -> None:
        self.status = status
        super().__init__(message)


class TmclTimeout(TimeoutError, RigError):
    """No valid reply arrived within the bus timeout (after any retries)."""


class MoveTimeout(TimeoutError, RigError):
    """An axis did not reach its target within the move's own timeout (device-level)."""


class NotReadyError(RigError):
    """An operation needs a step that has not run yet (e.g. "run setup first")."""


class VisionError(RigError):
    """The camera or image analysis failed (no frame, no needle found, bad image)."""


class CameraTimeout(TimeoutError, VisionError):
    """A camera stopped delivering frames."""


class GuardError(RigError):
    """A state-machine trigger was refused by a guard; the message names the guard."""


class InfeasiblePlanError(PlanError):
    """The input is valid but no plan reaches every target under the constraints."""
