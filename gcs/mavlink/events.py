"""What the codec reports: a message received, or a run of bytes rejected and why."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, TypeAlias

__all__ = [
    "Direction",
    "Event",
    "MessageReceived",
    "PacketRejected",
    "RejectReason",
]


class RejectReason(enum.StrEnum):
    """Why received bytes were not delivered as a message."""

    UNPARSABLE = "unparsable"
    """Bytes that do not start a frame, a frame with incompat flags we do not implement,
    or a payload the dialect cannot decode."""
    TRUNCATED = "truncated"
    """A partial frame left when the stream ended (connection closed, datagram ended)."""
    BAD_CRC = "bad_crc"
    """A complete frame whose CRC-16 (with the message's CRC_EXTRA) does not match."""
    UNKNOWN_MESSAGE = "unknown_message"
    """A frame whose message id is not in the ardupilotmega dialect: its CRC cannot be
    checked, so it is not trusted."""
    UNSIGNED = "unsigned"
    """An unsigned frame (or any MAVLink 1 frame) while a signing key is configured."""
    BAD_SIGNATURE = "bad_signature"
    """A signed frame whose signature does not match our key."""
    REPLAYED = "replayed"
    """A correctly signed frame whose timestamp does not advance its (sysid, compid, link_id)
    stream, or that opens a new stream more than one minute behind our timestamp."""


class Direction(enum.StrEnum):
    """Which way a packet travelled, for the raw-packet hook (telemetry log)."""

    RX = "rx"
    TX = "tx"


@dataclass(frozen=True, slots=True)
class MessageReceived:
    """A frame that passed framing, CRC and (if a key is configured) signature checks.

    Attributes:
        msg: the decoded pymavlink message (``msg.get_type()``, fields as attributes).
            Its ``get_signed()`` is always False: signature checks are done by the codec,
            and their outcome is ``signed``.
        raw: the frame exactly as received, signature block included.
        signed: True if the frame carried a signature that the codec verified.
        link_id: the signature's link id, None for an unsigned frame.
    """

    msg: Any
    raw: bytes
    signed: bool = False
    link_id: int | None = None


@dataclass(frozen=True, slots=True)
class PacketRejected:
    """Received bytes that are not delivered, with the reason.

    Attributes:
        reason: the category, also the key of the codec's rejection counters.
        raw: the rejected bytes (a junk run, a truncated tail, or a whole frame).
        detail: a human-readable specific, e.g. the message id or the stale timestamp.
    """

    reason: RejectReason
    raw: bytes
    detail: str = ""


Event: TypeAlias = MessageReceived | PacketRejected
