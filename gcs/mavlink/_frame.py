"""MAVLink wire framing: header layout, checksum, signature block (pure, bytes only).

Frame layouts (MAVLink devguide, "Packet Serialization"):

- MAVLink 1: ``STX(0xFE) len seq sysid compid msgid payload[len] crc16``
- MAVLink 2: ``STX(0xFD) len incompat compat seq sysid compid msgid(3, LE) payload[len] crc16
  [link_id timestamp(6, LE) signature(6)]`` — the 13-byte signature block is present when
  ``incompat & MAVLINK_IFLAG_SIGNED``.

The checksum is CRC-16/MCRF4XX over everything after STX up to the payload end, followed by
the message's CRC_EXTRA byte; pymavlink's generated dialect supplies both the CRC and the
per-message CRC_EXTRA, so this module only knows where the bytes are.
"""

from __future__ import annotations

import hashlib
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as dialect

STX_V1 = 0xFE
STX_V2 = 0xFD
HEADER_LEN_V1 = 6
HEADER_LEN_V2 = 10
CHECKSUM_LEN = 2
SIGNATURE_BLOCK_LEN = 13  # link_id(1) + timestamp(6) + signature(6)
SIGNATURE_LEN = 6
IFLAG_SIGNED = 0x01
MAX_FRAME_LEN = HEADER_LEN_V2 + 255 + CHECKSUM_LEN + SIGNATURE_BLOCK_LEN

_SETUP_SIGNING_ID = int(dialect.MAVLINK_MSG_ID_SETUP_SIGNING)
# SETUP_SIGNING wire order: initial_timestamp (uint64), target_system, target_component,
# secret_key[32] (fields sorted by type size, MAVLink serialization rules).
_SETUP_SIGNING_KEY = slice(10, 42)


@dataclass(frozen=True, slots=True)
class FrameHeader:
    """The header fields of one complete frame."""

    version: int  # 1 or 2
    payload_len: int
    incompat_flags: int
    seq: int
    system_id: int
    component_id: int
    msg_id: int

    @property
    def header_len(self) -> int:
        return HEADER_LEN_V2 if self.version == 2 else HEADER_LEN_V1

    @property
    def signed(self) -> bool:
        return bool(self.incompat_flags & IFLAG_SIGNED)

    @property
    def payload_end(self) -> int:
        return self.header_len + self.payload_len


def frame_length(buf: bytes | bytearray, start: int = 0) -> int | None:
    """Total length of the frame whose STX is ``buf[start]``, or None if too few bytes.

    The caller has checked that ``buf[start]`` is STX_V1 or STX_V2.
    """
    available = len(buf) - start
    if buf[start] == STX_V2:
        if available < 3:
            return None
        signed = buf[start + 2] & IFLAG_SIGNED
        return (
            HEADER_LEN_V2 + buf[start + 1] + CHECKSUM_LEN + (SIGNATURE_BLOCK_LEN if signed else 0)
        )
    if available < 2:
        return None
    return HEADER_LEN_V1 + buf[start + 1] + CHECKSUM_LEN


def unsupported_flags(buf: bytes | bytearray, start: int = 0) -> bool:
    """True if a MAVLink 2 STX at ``start`` carries incompat flags we do not implement.

    MAVLink 2 requires a receiver to drop packets whose incompat flags it does not understand;
    the only flag defined is MAVLINK_IFLAG_SIGNED. Needs ``start + 3 <= len(buf)``.
    """
    return buf[start] == STX_V2 and bool(buf[start + 2] & ~IFLAG_SIGNED)


def parse_header(frame: bytes | bytearray) -> FrameHeader:
    """Header fields of a complete frame (as delimited by :func:`frame_length`)."""
    if frame[0] == STX_V2:
        return FrameHeader(
            version=2,
            payload_len=frame[1],
            incompat_flags=frame[2],
            seq=frame[4],
            system_id=frame[5],
            component_id=frame[6],
            msg_id=frame[7] | (frame[8] << 8) | (frame[9] << 16),
        )
    return FrameHeader(
        version=1,
        payload_len=frame[1],
        incompat_flags=0,
        seq=frame[2],
        system_id=frame[3],
        component_id=frame[4],
        msg_id=frame[5],
    )


def crc_extra(msg_id: int) -> int | None:
    """CRC_EXTRA of ``msg_id`` in the ardupilotmega dialect, None for an unknown message."""
    msg_type = dialect.mavlink_map.get(msg_id)
    return None if msg_type is None else int(msg_type.crc_extra)


def _checksum(frame: bytes | bytearray, header: FrameHeader, extra: int) -> int:
    crc = dialect.x25crc(bytes(frame[1 : header.payload_end]))
    crc.accumulate(bytes((extra,)))
    return int(crc.crc)


def checksum_ok(frame: bytes | bytearray, header: FrameHeader, extra: int) -> bool:
    """True if the frame's CRC-16 matches its header + payload + CRC_EXTRA."""
    end = header.payload_end
    received: int = struct.unpack_from("<H", frame, end)[0]
    return received == _checksum(frame, header, extra)


def signature_block(frame: bytes | bytearray) -> tuple[int, int, bytes]:
    """``(link_id, timestamp, signature)`` of a signed MAVLink 2 frame."""
    link_id = frame[-SIGNATURE_BLOCK_LEN]
    low, high = struct.unpack_from("<IH", frame, len(frame) - SIGNATURE_BLOCK_LEN + 1)
    return link_id, low | (high << 32), bytes(frame[-SIGNATURE_LEN:])


def compute_signature(key: bytes, frame: bytes | bytearray) -> bytes:
    """The 48-bit signature of a signed frame: ``sha256(key + frame[:-6])[:6]``.

    MAVLink devguide, "Message Signing": the hash covers header, payload, CRC, link id and
    timestamp, prefixed by the 32-byte secret key.
    """
    return hashlib.sha256(key + bytes(frame[:-SIGNATURE_LEN])).digest()[:SIGNATURE_LEN]


def _reframe(frame: bytes | bytearray, header: FrameHeader, payload: bytes, extra: int) -> bytes:
    """An unsigned MAVLink 2 frame with ``frame``'s header fields and a new payload."""
    head = bytearray(frame[: header.header_len])
    head[1] = len(payload)
    head[2] = header.incompat_flags & ~IFLAG_SIGNED
    body = bytes(head) + payload
    new_header = parse_header(body + b"\x00\x00")
    crc = _checksum(body, new_header, extra)
    return body + struct.pack("<H", crc)


def sanitized_for_log(frame: bytes | bytearray) -> bytes:
    """The frame as a telemetry log should hold it (MAVLink devguide, "Message Signing: Logging").

    - a signed frame loses its signature block and the SIGNED flag (the CRC is recomputed),
      so a log does not hand an attacker a corpus of signatures;
    - SETUP_SIGNING has its secret key replaced by 32 bytes of 0xFF.

    Frames of unknown messages and MAVLink 1 frames are returned unchanged.
    """
    header = parse_header(frame)
    extra = crc_extra(header.msg_id)
    if header.version != 2 or extra is None:
        return bytes(frame)
    if header.msg_id == _SETUP_SIGNING_ID:
        payload = bytearray(frame[header.header_len : header.payload_end])
        payload.extend(bytes(max(0, 42 - len(payload))))  # undo MAVLink 2 zero truncation
        payload[_SETUP_SIGNING_KEY] = b"\xff" * 32
        return _reframe(frame, header, bytes(payload), extra)
    if header.signed:
        return _reframe(frame, header, bytes(frame[header.header_len : header.payload_end]), extra)
    return bytes(frame)
