"""Sans-I/O MAVLink codec: bytes in, events out; messages in, bytes out.

In the manner of websockets' ``protocol.py``: the codec never touches a socket, a file or a
clock. The shell feeds it whatever bytes arrived with :meth:`MavlinkCodec.receive_data`,
collects :meth:`MavlinkCodec.events_received`, and writes what :meth:`MavlinkCodec.encode`
returns. The wall time each call needs (signing timestamps) is passed in as ``now_us``.

Framing is done here rather than by pymavlink's ``parse_buffer``: that parser raises on some
garbage, leaves its state half-updated when it does, and reports every failure as one
exception type whose message must be parsed to tell a CRC error from a bad signature. Here
every byte received ends up in exactly one event (or waits in the buffer for the rest of its
frame), each rejection carries a :class:`~gcs.mavlink.events.RejectReason`, and decoding of
a checked frame is left to the generated dialect (``MAVLink.decode``). Resynchronisation
follows the MAVLink C library: a frame that fails its CRC is consumed whole, and scanning
resumes after it.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.mavlink import _frame
from gcs.mavlink.errors import EncodeError
from gcs.mavlink.events import Event, MessageReceived, PacketRejected, RejectReason
from gcs.mavlink.signing import SigningConfig, SigningState

__all__ = [
    "DEFAULT_COMPONENT_ID",
    "DEFAULT_SYSTEM_ID",
    "CodecStats",
    "MavlinkCodec",
]

DEFAULT_SYSTEM_ID = 255
"""Ground stations conventionally use system id 255."""
DEFAULT_COMPONENT_ID = int(dialect.MAV_COMP_ID_MISSIONPLANNER)
"""MAV_COMP_ID_MISSIONPLANNER (190): the component id of a ground control station."""

_STX = re.compile(b"[\xfd\xfe]")


@dataclass(frozen=True, slots=True)
class CodecStats:
    """A snapshot of a codec's counters.

    Attributes:
        messages_received: frames delivered as :class:`MessageReceived`.
        packets_sent: frames produced by :meth:`MavlinkCodec.encode`.
        bytes_received: every byte given to the codec.
        bytes_sent: every byte returned by :meth:`MavlinkCodec.encode`.
        rejected: rejection events by reason (reasons never seen are absent).
    """

    messages_received: int = 0
    packets_sent: int = 0
    bytes_received: int = 0
    bytes_sent: int = 0
    rejected: Mapping[RejectReason, int] = field(default_factory=dict)

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


class MavlinkCodec:
    """MAVLink 2 encoder and MAVLink 1/2 decoder for one link, with optional signing.

    Args:
        system_id: our source system id (1-255), written into every packet sent.
        component_id: our source component id (0-255).
        signing: signing key and acceptance rules; None disables signing (every
            CRC-valid packet is delivered, signed or not, and nothing is signed).
        signing_state: the replay table and outgoing clock to use, shared with the other
            codecs of the process (every link); None: a state of this codec's own. Its key
            must be ``signing``'s.

    The codec holds its own pymavlink ``MAVLink`` objects (they carry the sequence number),
    so two codecs share nothing but the ``signing_state`` they are given.

    Raises:
        ValueError: an id out of range, or a ``signing_state`` without ``signing`` or with
            another key.
    """

    def __init__(
        self,
        *,
        system_id: int = DEFAULT_SYSTEM_ID,
        component_id: int = DEFAULT_COMPONENT_ID,
        signing: SigningConfig | None = None,
        signing_state: SigningState | None = None,
    ) -> None:
        if not 1 <= system_id <= 255:
            raise ValueError(f"system_id must be 1-255, got {system_id}")
        if not 0 <= component_id <= 255:
            raise ValueError(f"component_id must be 0-255, got {component_id}")
        self._system_id = system_id
        self._component_id = component_id
        self._signing = signing
        if signing_state is not None and (signing is None
                                          or signing_state.config.key != signing.key):
            raise ValueError("signing_state needs the codec's signing config, with its key")
        if signing_state is None and signing is not None:
            signing_state = SigningState(signing)
        self._signing_state = signing_state
        # Two MAVLink objects: the packer may hold a secret key (pymavlink then signs in
        # pack()); the parser never does, so its decode() never runs pymavlink's own
        # signature check -- ours runs before decode().
        self._packer: Any = dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._parser: Any = dialect.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if signing is not None and signing.sign_outgoing:
            self._packer.signing.secret_key = signing.key
            self._packer.signing.link_id = signing.link_id
            self._packer.signing.sign_outgoing = True
        self._buffers: dict[object, bytearray] = {}  # partial frames, per input stream
        self._events: list[Event] = []
        self._rejected: Counter[RejectReason] = Counter()
        self._messages_received = 0
        self._packets_sent = 0
        self._bytes_received = 0
        self._bytes_sent = 0

    @property
    def system_id(self) -> int:
        return self._system_id

    @property
    def component_id(self) -> int:
        return self._component_id

    @property
    def signing(self) -> SigningConfig | None:
        return self._signing

    @property
    def signing_state(self) -> SigningState | None:
        """Stream and outgoing timestamps, None when signing is off."""
        return self._signing_state

    @property
    def stats(self) -> CodecStats:
        return CodecStats(
            messages_received=self._messages_received,
            packets_sent=self._packets_sent,
            bytes_received=self._bytes_received,
            bytes_sent=self._bytes_sent,
            rejected=dict(self._rejected),
        )

    # -- receiving -------------------------------------------------------------------------

    def receive_data(
        self, data: bytes | bytearray | memoryview, *, now_us: int, stream: object = None
    ) -> None:
        """Feed bytes from a byte stream (serial, TCP); frames may span calls.

        Never raises for any content of ``data``. Events are queued for
        :meth:`events_received`.

        Args:
            data: the bytes, in arrival order.
            now_us: wall time, Unix microseconds (judges new signing streams).
            stream: which input stream the bytes belong to, when one codec serves several
                (the clients of a TCP server): each has its own partial frame, while the
                signing state, sequence numbers and counters stay shared.
        """
        self._bytes_received += len(data)
        buf = self._buffers.setdefault(stream, bytearray())
        buf.extend(data)
        pos = 0
        end = len(buf)
        while pos < end:
            stx = buf[pos]
            if stx != _frame.STX_V2 and stx != _frame.STX_V1:
                found = _STX.search(buf, pos)
                junk_end = found.start() if found is not None else end
                self._reject(RejectReason.UNPARSABLE, buf[pos:junk_end], "bytes outside a frame")
                pos = junk_end
                continue
            length = _frame.frame_length(buf, pos)
            if length is None:
                break
            if _frame.unsupported_flags(buf, pos):
                # Not a frame we may parse (MAVLink 2: drop unknown incompat flags); it may
                # not be a frame at all, so only its STX is discarded.
                self._reject(
                    RejectReason.UNPARSABLE,
                    buf[pos : pos + 1],
                    f"unsupported incompat_flags 0x{buf[pos + 2]:02x}",
                )
                pos += 1
                continue
            if end - pos < length:
                break
            self._receive_frame(bytes(buf[pos : pos + length]), now_us)
            pos += length
        del buf[:pos]
        if not buf:
            del self._buffers[stream]

    def receive_eof(self, *, stream: object = None) -> None:
        """The byte stream ended (connection closed); a partial frame is rejected.

        The codec stays usable: a following :meth:`receive_data` starts a new stream.
        """
        partial = self._buffers.pop(stream, None)
        if partial:
            self._reject(RejectReason.TRUNCATED, partial, "stream ended inside a frame")

    def receive_datagram(self, data: bytes | bytearray | memoryview, *, now_us: int) -> None:
        """Feed one datagram (UDP): it holds whole frames, a partial one at its end is rejected.

        MAVLink over UDP sends whole packets per datagram (ArduPilot, MAVProxy, QGC), so a
        frame is never completed by a later datagram, which may come from another peer.
        """
        self.receive_data(data, now_us=now_us)
        self.receive_eof()

    def events_received(self) -> list[Event]:
        """Return and forget the events produced since the last call, in arrival order."""
        events, self._events = self._events, []
        return events

    def _reject(self, reason: RejectReason, raw: bytes | bytearray, detail: str) -> None:
        self._rejected[reason] += 1
        self._events.append(PacketRejected(reason, bytes(raw), detail))

    def _receive_frame(self, frame: bytes, now_us: int) -> None:
        header = _frame.parse_header(frame)
        source = f"{header.system_id}/{header.component_id}"
        extra = _frame.crc_extra(header.msg_id)
        if extra is None:
            self._reject(
                RejectReason.UNKNOWN_MESSAGE, frame, f"message id {header.msg_id} from {source}"
            )
            return
        name = dialect.mavlink_map[header.msg_id].msgname
        if not _frame.checksum_ok(frame, header, extra):
            self._reject(RejectReason.BAD_CRC, frame, f"{name} from {source}")
            return
        signed = False
        link_id: int | None = None
        if self._signing_state is not None:
            if header.signed:
                failure = self._signing_state.verify(frame, header, now_us=now_us)
                if failure is not None:
                    reason, detail = failure
                    self._reject(reason, frame, f"{name}: {detail}")
                    return
                signed = True
                link_id = frame[-_frame.SIGNATURE_BLOCK_LEN]
            elif not self._signing_state.config.accepts_unsigned(header.msg_id):
                version = "MAVLink 1 " if header.version == 1 else ""
                self._reject(RejectReason.UNSIGNED, frame, f"{version}{name} from {source}")
                return
        try:
            msg = self._parser.decode(bytearray(frame))
        except Exception as exc:  # pymavlink raises MAVError, struct.error... on bad payloads
            self._reject(RejectReason.UNPARSABLE, frame, f"{name} from {source}: {exc}")
            return
        self._messages_received += 1
        self._events.append(MessageReceived(msg, frame, signed, link_id))

    # -- sending ---------------------------------------------------------------------------

    def encode(self, msg: Any, *, now_us: int) -> bytes:
        """Pack ``msg`` as a MAVLink 2 frame from our system/component, signed if configured.

        Args:
            msg: a pymavlink dialect message, e.g.
                ``dialect.MAVLink_heartbeat_message(type=6, autopilot=8, ...)``.
            now_us: wall time, Unix microseconds; the signing timestamp follows it.

        Returns:
            The complete frame. The sequence number advances by one per call.

        Raises:
            EncodeError: a field does not fit its wire type, or ``msg`` is not a message.
        """
        try:
            if self._signing_state is not None and self._packer.signing.sign_outgoing:
                self._packer.signing.timestamp = self._signing_state.next_tx_timestamp(now_us)
            raw = bytes(msg.pack(self._packer))
        except Exception as exc:  # struct.error for out-of-range fields, AttributeError...
            get_type = getattr(msg, "get_type", None)
            name = get_type() if callable(get_type) else type(msg).__name__
            raise EncodeError(str(name), str(exc)) from exc
        self._packer.seq = (self._packer.seq + 1) % 256
        self._packets_sent += 1
        self._bytes_sent += len(raw)
        return raw
