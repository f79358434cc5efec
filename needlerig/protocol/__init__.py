"""TMCL over RS-485: frames, bus transactions and drives."""
from needlerig.protocol.tmcl import AxisParameter, Command, Reply, Request, Status, VersionReply
__all__ = ["AxisParameter", "Command", "Reply", "Request", "Status", "VersionReply"]
