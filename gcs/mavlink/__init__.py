"""The persense MAVLink stack, shared by the ground-control daemon and the simulator bridge.

Layers (see docs/mavlink.md):

- :mod:`gcs.mavlink.codec` -- sans-I/O codec: bytes in, events out; messages in, bytes out;
  MAVLink 2 signing (:mod:`gcs.mavlink.signing`).
- :mod:`gcs.mavlink.commands` -- pure COMMAND_LONG/COMMAND_INT -> COMMAND_ACK bookkeeping.
- :mod:`gcs.mavlink.urls` -- link URLs (``udpin:``, ``tcp:``, ``/dev/ttyUSB0,57600`` ...).
- :mod:`gcs.mavlink.transport` -- the asyncio shell: :class:`MavlinkLink` over UDP, TCP and
  serial; the only place a clock is read.
- :mod:`gcs.mavlink.tlog` -- telemetry logs in pymavlink's tlog format.
- :mod:`gcs.mavlink.errors` -- the exception tree rooted at :class:`MavlinkError`.

Messages are the classes of pymavlink's generated ardupilotmega dialect, re-exported here as
:data:`dialect` so that every user builds them from the same module.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.mavlink.codec import DEFAULT_COMPONENT_ID, DEFAULT_SYSTEM_ID, CodecStats, MavlinkCodec
from gcs.mavlink.commands import (
    CommandAck,
    CommandDue,
    CommandKey,
    Expired,
    PendingCommands,
    Resend,
    RetryPolicy,
    Wait,
)
from gcs.mavlink.errors import (
    CommandFailed,
    CommandInFlight,
    CommandTimeout,
    EncodeError,
    LinkClosed,
    LinkUrlError,
    MavlinkError,
    SigningKeyError,
)
from gcs.mavlink.events import Direction, Event, MessageReceived, PacketRejected, RejectReason
from gcs.mavlink.signing import (
    SigningConfig,
    SigningState,
    key_from_passphrase,
    read_key_file,
    signing_timestamp,
)
from gcs.mavlink.tlog import TlogRecord, TlogWriter, read_tlog, segment_path, tlog_segments
from gcs.mavlink.transport import (
    Clock,
    LinkStats,
    MavlinkLink,
    PacketHook,
    wall_clock_us,
)
from gcs.mavlink.urls import (
    LinkUrl,
    SerialUrl,
    TcpInUrl,
    TcpUrl,
    UdpInUrl,
    UdpOutUrl,
    parse_link_url,
)

__all__ = [
    "DEFAULT_COMPONENT_ID",
    "DEFAULT_SYSTEM_ID",
    "Clock",
    "CodecStats",
    "CommandAck",
    "CommandDue",
    "CommandFailed",
    "CommandInFlight",
    "CommandKey",
    "CommandTimeout",
    "Direction",
    "EncodeError",
    "Event",
    "Expired",
    "LinkClosed",
    "LinkStats",
    "LinkUrl",
    "LinkUrlError",
    "MavlinkCodec",
    "MavlinkError",
    "MavlinkLink",
    "MessageReceived",
    "PacketHook",
    "PacketRejected",
    "PendingCommands",
    "RejectReason",
    "Resend",
    "RetryPolicy",
    "SerialUrl",
    "SigningConfig",
    "SigningKeyError",
    "SigningState",
    "TcpInUrl",
    "TcpUrl",
    "TlogRecord",
    "TlogWriter",
    "UdpInUrl",
    "UdpOutUrl",
    "Wait",
    "dialect",
    "key_from_passphrase",
    "parse_link_url",
    "read_key_file",
    "read_tlog",
    "segment_path",
    "signing_timestamp",
    "tlog_segments",
    "wall_clock_us",
]
