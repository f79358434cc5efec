"""One exception tree for needlerig.

Every error the package raises on purpose derives from :class:`RigError`, with a
built-in base where one fits, so callers may catch either.
"""
from __future__ import annotations

from typing import Any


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


class PortError(ConnectionError, RigError):
    """The serial port could not be opened, or failed while reading or writing."""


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


class BoardNotFound(VisionError):
    """A calibration board pose whose checkerboard is not seen (the message names the pose)."""


class CalibrationRefused(VisionError):
    """A camera calibration that does not meet its limit (the message gives the figure)."""


class GuardError(RigError):
    """A state-machine trigger was refused by a guard; the message names the guard."""


class InfeasiblePlanError(PlanError):
    """The input is valid but no plan reaches every target under the constraints."""


class ObstacleBlockedError(InfeasiblePlanError):
    """No plan keeps the clearance: ``.target`` (1-based) cannot be reached because of obstacle
    ``.obstacle`` (1-based, in the order given); the message names both."""

    def __init__(self, message: str, target: int, obstacle: int) -> None:
        self.target = target
        self.obstacle = obstacle
        super().__init__(message)


class StallError(MoveTimeout):
    """An axis made no progress towards its target for the stall time (it is stalled)."""


class PositionLost(RigError):
    """A drive's position can no longer be trusted (it rebooted, or its counter disagrees with the
    journal)."""


# ---------------------------------------------------------------------- the procedure's state machine
class TriggerError(RigError):
    """A trigger is unknown, or not allowed in the current state (nothing happened).

    ``state`` is the machine's state (a ``needlerig.procedure.states.State``), ``allowed`` the
    triggers allowed in it.
    """

    def __init__(self, message: str, trigger: str, state: Any, allowed: tuple[str, ...]) -> None:
        self.trigger = trigger
        self.state = state
        self.allowed = allowed
        super().__init__(message)


class TriggerArgumentError(ValueError, RigError):
    """A trigger was given an argument it does not take, or one of the wrong kind (nothing happened)."""


class GuardRefused(GuardError):
    """A guard refused a trigger; ``.guard`` names it and ``.refusal`` is the machine's event
    (nothing happened)."""

    def __init__(self, refusal: Any) -> None:
        self.refusal = refusal
        self.trigger = refusal.trigger
        self.state = refusal.state
        self.guard = refusal.guard
        super().__init__(refusal.message)


# ---------------------------------------------------------------------- the journal
class JournalError(RigError):
    """The journal cannot be opened, written or interpreted."""


class JournalCorrupt(JournalError):
    """A line before the last one is damaged; ``.line`` is its 1-based number."""

    def __init__(self, message: str, line: int) -> None:
        self.line = line
        super().__init__(message)


# ---------------------------------------------------------------------- the daemon and its clients
class ProtocolError(RigError):
    """A control request is invalid; ``code`` is a ``needlerig.service.protocol.ErrorCode`` string."""

    def __init__(self, code: str, message: str, request_id: Any = None) -> None:
        self.code = code
        self.request_id = request_id
        super().__init__(message)


class ControlError(RigError):
    """The daemon answered with an error, or could not be reached (``code`` "unreachable" or "timeout")."""

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        super().__init__(message)


class DaemonError(RigError):
    """The daemon cannot start (socket in use, bad permissions, bad options)."""


class RunsError(RigError):
    """A run record cannot be found or read (``needlerig runs``)."""


class CommandError(RigError):
    """Raised by a ``needlerig`` subcommand to exit with ``exit_code`` and a one-line message."""

    def __init__(self, message: str, exit_code: int = 2) -> None:
        self.exit_code = exit_code
        super().__init__(message)
