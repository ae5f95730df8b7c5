"""MAVLink 2 message signing: key derivation, configuration, and replay/signature state.

Rules implemented (MAVLink devguide, "Message Signing"):

- the secret key is 32 bytes; from a passphrase it is SHA-256 of the UTF-8 passphrase,
  as MAVProxy's ``signing setup PASSPHRASE`` derives it;
- the 48-bit timestamp counts 10 µs units since 2015-01-01 00:00:00 UTC;
- every outgoing packet carries a timestamp at least one more than the previous one, and
  never behind the wall clock; it is also past the newest correctly signed incoming
  timestamp (the MAVLink C library raises its own timestamp to every accepted one), so a
  peer whose clock was pushed ahead still accepts what we send;
- an incoming signed packet is accepted only if its signature matches, and its timestamp is
  greater than the last one seen on its ``(sysid, compid, link_id)`` stream, or, for a new
  stream, at most one minute behind our own timestamp.

One :class:`SigningState` serves every link of a process (ArduPilot keeps one
``signing_streams`` table for all its channels, GCS_Signing.cpp): a frame accepted on one link
is a replay on every other, since it still carries its stream's link id.

Unlike pymavlink's ``MAVLink.check_signature`` the signature is verified *before* any stream
state is touched, so a forged packet with a far-future timestamp cannot lock a stream out.
Time is always passed in (``now_us``, Unix µs); nothing here reads a clock.
"""

from __future__ import annotations

import hashlib
import hmac
from dataclasses import dataclass, field
from pathlib import Path

from gcs.files import read_regular_text
from gcs.mavlink import _frame
from gcs.mavlink.errors import SigningKeyError
from gcs.mavlink.events import RejectReason

__all__ = [
    "KEY_LEN",
    "NEW_STREAM_WINDOW",
    "SIGNING_EPOCH_US",
    "SigningConfig",
    "SigningState",
    "key_from_passphrase",
    "read_key_file",
    "signing_timestamp",
]

KEY_LEN = 32
SIGNING_EPOCH_US = 1_420_070_400 * 1_000_000
"""2015-01-01T00:00:00Z as Unix microseconds: the origin of signing timestamps."""
NEW_STREAM_WINDOW = 6_000_000
"""How far (10 µs units = one minute) a new stream may lag our timestamp."""


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte signing key for ``passphrase``: SHA-256 of its UTF-8 bytes.

    Matches MAVProxy's ``signing setup`` / ``signing key``, so a vehicle set up from
    MAVProxy with the same passphrase shares the key.

    Raises:
        SigningKeyError: the passphrase is empty.
    """
    if not passphrase:
        raise SigningKeyError("empty signing passphrase")
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def read_key_file(path: str | Path) -> bytes:
    """Read a passphrase file and return its signing key (shell side: this reads a file).

    The passphrase is the first line of the file without its line ending (``\\n`` or
    ``\\r\\n``); anything after the first line is ignored.

    Raises:
        OSError: the file cannot be read.
        SigningKeyError: the first line is empty.
    """
    text = read_regular_text(path)
    first_line = text.split("\n", 1)[0].removesuffix("\r")
    if not first_line:
        raise SigningKeyError(f"signing key file {str(path)!r} has an empty first line")
    return key_from_passphrase(first_line)


def signing_timestamp(now_us: int) -> int:
    """Signing timestamp (10 µs units since 2015-01-01 UTC) for Unix time ``now_us`` (µs)."""
    return max(0, (now_us - SIGNING_EPOCH_US) // 10)


@dataclass(frozen=True, slots=True)
class SigningConfig:
    """How a codec signs and authenticates.

    Attributes:
        key: the 32-byte secret key (see :func:`key_from_passphrase`). Not shown in repr.
        link_id: the link id written into outgoing signatures (0-255).
        accept_unsigned: deliver unsigned packets instead of rejecting them. Packets with a
            wrong signature or a replayed timestamp are rejected regardless.
        unsigned_message_ids: message ids accepted unsigned even when ``accept_unsigned``
            is False, e.g. ``{RADIO_STATUS}`` for SiK radios that inject it unsigned.
        sign_outgoing: sign packets we send (default True).
    """

    key: bytes = field(repr=False)
    link_id: int = 0
    accept_unsigned: bool = False
    unsigned_message_ids: frozenset[int] = frozenset()
    sign_outgoing: bool = True

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise SigningKeyError(f"signing key must be {KEY_LEN} bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise SigningKeyError(f"signing link_id must be 0-255, got {self.link_id}")

    def accepts_unsigned(self, msg_id: int) -> bool:
        """True if an unsigned packet of ``msg_id`` may be delivered."""
        return self.accept_unsigned or msg_id in self.unsigned_message_ids


class SigningState:
    """Timestamps of one signing participant: our outgoing clock and the incoming streams.

    Share one instance between every codec of a process (every link, every simulated
    vehicle's sender): the replay table then covers all of them, and the outgoing clock
    stays monotonic whichever link a frame leaves on.
    """

    def __init__(self, config: SigningConfig) -> None:
        self.config = config
        self._last_tx = -1
        self._newest_rx = 0
        self._streams: dict[tuple[int, int, int], int] = {}

    def local_timestamp(self, now_us: int) -> int:
        """Our current timestamp: wall clock, last sent, or newest verified incoming."""
        return max(signing_timestamp(now_us), self._last_tx, self._newest_rx)

    def next_tx_timestamp(self, now_us: int) -> int:
        """Claim the timestamp for the next outgoing packet (strictly increasing).

        Strictly past the newest accepted incoming timestamp too: a peer that accepted a
        frame stamped ahead of our clock signs its own frames from that stamp on (MAVLink C
        library, ``mavlink_signature_check``), and rejects ours until they pass it.
        """
        stamp = max(self._last_tx + 1, signing_timestamp(now_us), self._newest_rx + 1)
        self._last_tx = stamp
        return stamp

    def stream_timestamp(self, system_id: int, component_id: int, link_id: int) -> int | None:
        """The last accepted timestamp of a stream, None if the stream is new."""
        return self._streams.get((system_id, component_id, link_id))

    def verify(
        self, frame: bytes | bytearray, header: _frame.FrameHeader, *, now_us: int
    ) -> tuple[RejectReason, str] | None:
        """Check a signed frame; on success record its timestamp.

        Returns:
            None if the frame is authentic and fresh, else ``(reason, detail)``.
        """
        link_id, stamp, signature = _frame.signature_block(frame)
        source = f"{header.system_id}/{header.component_id} link {link_id}"
        expected = _frame.compute_signature(self.config.key, frame)
        if not hmac.compare_digest(expected, signature):
            return RejectReason.BAD_SIGNATURE, f"signature mismatch from {source}"
        stream = (header.system_id, header.component_id, link_id)
        last = self._streams.get(stream)
        if last is not None:
            if stamp <= last:
                return RejectReason.REPLAYED, f"timestamp {stamp} <= {last} from {source}"
        else:
            local = self.local_timestamp(now_us)
            if stamp + NEW_STREAM_WINDOW < local:
                return (
                    RejectReason.REPLAYED,
                    f"new stream {source} timestamp {stamp} is over 60 s behind {local}",
                )
        self._streams[stream] = stamp
        self._newest_rx = max(self._newest_rx, stamp)
        return None
