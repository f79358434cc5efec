"""TMCL over RS-485: frames (tmcl), bus transactions (bus) and drives (drive)."""
from needlerig.errors import PortError
from needlerig.protocol.bus import BusCounters, ReplyMatcher, TmclBus
from needlerig.protocol.drive import DEG_PER_USTEP, Axis, AxisMotion, AxisUnits
from needlerig.protocol.tmcl import (
    AxisParameter,
    Command,
    FirmwareVersionType,
    GlobalBank,
    MoveType,
    Reply,
    Request,
    Status,
    VersionReply,
    checksum,
    status_name,
)

__all__ = [
    "Axis", "AxisMotion", "AxisParameter", "AxisUnits", "BusCounters", "Command", "DEG_PER_USTEP",
    "FirmwareVersionType", "GlobalBank", "MoveType", "PortError", "Reply", "ReplyMatcher", "Request",
    "Status", "TmclBus", "VersionReply", "checksum", "status_name",
]
