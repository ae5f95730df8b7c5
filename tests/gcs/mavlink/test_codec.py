"""MavlinkCodec with bytes alone: framing, rejection reasons, counters, encoding."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.mavlink.codec import DEFAULT_COMPONENT_ID, DEFAULT_SYSTEM_ID, MavlinkCodec
from gcs.mavlink.errors import EncodeError
from gcs.mavlink.events import MessageReceived, PacketRejected, RejectReason

from .helpers import NOW_US, global_position, heartbeat, messages, rejections, vehicle_codec


def test_round_trip_delivers_fields_source_and_raw_bytes() -> None:
    vehicle = vehicle_codec()
    gcs = MavlinkCodec()
    raw = vehicle.encode(global_position(473_977_420, 85_455_940), now_us=NOW_US)

    gcs.receive_data(raw, now_us=NOW_US)

    [event] = gcs.events_received()
    assert isinstance(event, MessageReceived)
    assert event.raw == raw
    assert event.signed is False and event.link_id is None
    msg = event.msg
    assert msg.get_type() == "GLOBAL_POSITION_INT"
    assert (msg.lat, msg.lon, msg.alt) == (473_977_420, 85_455_940, 100_000)
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 1)
    assert gcs.events_received() == []


def test_encode_is_mavlink2_from_configured_ids_with_advancing_sequence() -> None:
    codec = MavlinkCodec(system_id=42, component_id=7)
    frames = [codec.encode(heartbeat(), now_us=NOW_US) for _ in range(258)]

    assert all(f[0] == 0xFD for f in frames)
    assert {(f[5], f[6]) for f in frames} == {(42, 7)}
    assert [f[4] for f in frames[:3]] == [0, 1, 2]
    assert [f[4] for f in frames[255:]] == [255, 0, 1]  # wraps modulo 256
    assert codec.stats.packets_sent == 258
    assert codec.stats.bytes_sent == sum(len(f) for f in frames)


def test_default_identity_is_a_ground_station() -> None:
    frame = MavlinkCodec().encode(heartbeat(), now_us=NOW_US)
    assert (frame[5], frame[6]) == (DEFAULT_SYSTEM_ID, DEFAULT_COMPONENT_ID) == (255, 190)


def test_pymavlink_parser_reads_what_we_encode() -> None:
    raw = vehicle_codec().encode(heartbeat(custom_mode=10), now_us=NOW_US)
    parser = dialect.MAVLink(None)
    [msg] = parser.parse_buffer(raw)
    assert msg.get_type() == "HEARTBEAT"
    assert msg.custom_mode == 10


def test_frames_split_at_every_byte_boundary_are_reassembled() -> None:
    vehicle = vehicle_codec()
    stream = b"".join(
        vehicle.encode(global_position(i, -i, time_boot_ms=i), now_us=NOW_US) for i in range(5)
    )
    gcs = MavlinkCodec()
    for i in range(len(stream)):
        gcs.receive_data(stream[i : i + 1], now_us=NOW_US)

    events = gcs.events_received()
    assert [m.time_boot_ms for m in messages(events)] == [0, 1, 2, 3, 4]
    assert rejections(events) == []


def test_junk_between_frames_is_one_rejection_per_run() -> None:
    vehicle = vehicle_codec()
    a = vehicle.encode(heartbeat(1), now_us=NOW_US)
    b = vehicle.encode(heartbeat(2), now_us=NOW_US)
    gcs = MavlinkCodec()

    gcs.receive_data(b"hello" + a + b"\x00\x01\x02" + b, now_us=NOW_US)

    events = gcs.events_received()
    assert [type(e) for e in events] == [PacketRejected, MessageReceived] * 2
    assert [r.raw for r in rejections(events)] == [b"hello", b"\x00\x01\x02"]
    assert {r.reason for r in rejections(events)} == {RejectReason.UNPARSABLE}
    assert [m.custom_mode for m in messages(events)] == [1, 2]


def test_bit_flip_is_bad_crc_and_the_next_frame_survives() -> None:
    vehicle = vehicle_codec()
    damaged = bytearray(vehicle.encode(heartbeat(1), now_us=NOW_US))
    damaged[12] ^= 0x10  # inside the payload
    good = vehicle.encode(heartbeat(2), now_us=NOW_US)
    gcs = MavlinkCodec()

    gcs.receive_data(bytes(damaged) + good, now_us=NOW_US)

    events = gcs.events_received()
    [rejected] = rejections(events)
    assert rejected.reason is RejectReason.BAD_CRC
    assert rejected.raw == bytes(damaged)
    assert "HEARTBEAT" in rejected.detail
    assert [m.custom_mode for m in messages(events)] == [2]
    assert gcs.stats.rejected == {RejectReason.BAD_CRC: 1}


def test_unknown_message_id_is_rejected_whole() -> None:
    unknown = bytes([0xFD, 2, 0, 0, 0, 1, 1, 0x00, 0xFF, 0xFF, 0xAA, 0xBB, 0x12, 0x34])
    assert 0xFFFF00 not in dialect.mavlink_map
    good = vehicle_codec().encode(heartbeat(), now_us=NOW_US)
    gcs = MavlinkCodec()

    gcs.receive_data(unknown + good, now_us=NOW_US)

    events = gcs.events_received()
    assert rejections(events) == [
        PacketRejected(RejectReason.UNKNOWN_MESSAGE, unknown, "message id 16776960 from 1/1")
    ]
    assert len(messages(events)) == 1


def test_unsupported_incompat_flags_drop_only_the_stx() -> None:
    vehicle = vehicle_codec()
    odd = bytearray(vehicle.encode(heartbeat(1), now_us=NOW_US))
    odd[2] = 0x02  # no such incompat flag: MAVLink 2 says drop it
    good = vehicle.encode(heartbeat(2), now_us=NOW_US)
    gcs = MavlinkCodec()

    gcs.receive_data(bytes(odd) + good, now_us=NOW_US)

    events = gcs.events_received()
    first = rejections(events)[0]
    assert first.reason is RejectReason.UNPARSABLE
    assert first.raw == b"\xfd"
    assert "incompat_flags 0x02" in first.detail
    assert [m.custom_mode for m in messages(events)] == [2]
    assert b"".join(r.raw for r in rejections(events)) == bytes(odd)


def test_eof_rejects_a_partial_frame_as_truncated_and_codec_recovers() -> None:
    vehicle = vehicle_codec()
    frame = vehicle.encode(heartbeat(1), now_us=NOW_US)
    gcs = MavlinkCodec()

    gcs.receive_data(frame[:7], now_us=NOW_US)
    assert gcs.events_received() == []
    gcs.receive_eof()
    assert gcs.events_received() == [
        PacketRejected(RejectReason.TRUNCATED, frame[:7], "stream ended inside a frame")
    ]

    gcs.receive_data(frame, now_us=NOW_US)
    assert [m.custom_mode for m in messages(gcs.events_received())] == [1]


def test_interleaved_streams_are_framed_separately() -> None:
    vehicle = vehicle_codec()
    a = vehicle.encode(heartbeat(1), now_us=NOW_US)
    b = vehicle.encode(heartbeat(2), now_us=NOW_US)
    gcs = MavlinkCodec()

    gcs.receive_data(a[:9], now_us=NOW_US, stream="client A")
    gcs.receive_data(b[:4], now_us=NOW_US, stream="client B")
    gcs.receive_eof(stream="client B")
    gcs.receive_data(a[9:], now_us=NOW_US, stream="client A")

    events = gcs.events_received()
    assert [(r.reason, r.raw) for r in rejections(events)] == [(RejectReason.TRUNCATED, b[:4])]
    assert [m.custom_mode for m in messages(events)] == [1]


def test_datagram_does_not_wait_for_the_rest_of_a_frame() -> None:
    vehicle = vehicle_codec()
    a = vehicle.encode(heartbeat(1), now_us=NOW_US)
    b = vehicle.encode(heartbeat(2), now_us=NOW_US)
    gcs = MavlinkCodec()

    gcs.receive_datagram(a + b[:10], now_us=NOW_US)
    gcs.receive_datagram(b, now_us=NOW_US)

    events = gcs.events_received()
    assert [m.custom_mode for m in messages(events)] == [1, 2]
    assert [(r.reason, r.raw) for r in rejections(events)] == [(RejectReason.TRUNCATED, b[:10])]


def test_mavlink1_frames_are_decoded_without_a_key() -> None:
    sender = dialect.MAVLink(None, srcSystem=3, srcComponent=1)
    v1 = heartbeat(custom_mode=5).pack(sender, force_mavlink1=True)
    assert v1[0] == 0xFE
    gcs = MavlinkCodec()

    gcs.receive_data(v1, now_us=NOW_US)

    [msg] = messages(gcs.events_received())
    assert (msg.get_type(), msg.custom_mode, msg.get_srcSystem()) == ("HEARTBEAT", 5, 3)


def test_stats_count_every_outcome() -> None:
    vehicle = vehicle_codec()
    good = vehicle.encode(heartbeat(), now_us=NOW_US)
    bad = bytearray(vehicle.encode(heartbeat(), now_us=NOW_US))
    bad[-1] ^= 0xFF
    gcs = MavlinkCodec()
    data = b"xx" + good + bytes(bad) + good[:4]

    gcs.receive_data(data, now_us=NOW_US)
    gcs.receive_eof()

    stats = gcs.stats
    assert stats.messages_received == 1
    assert stats.bytes_received == len(data)
    assert stats.rejected == {
        RejectReason.UNPARSABLE: 1,
        RejectReason.BAD_CRC: 1,
        RejectReason.TRUNCATED: 1,
    }
    assert stats.rejected_total == 3


def test_encode_error_names_the_message_and_keeps_the_sequence() -> None:
    codec = MavlinkCodec()
    bad = dialect.MAVLink_heartbeat_message(300, 8, 0, 0, 4, 3)  # type is a uint8_t

    with pytest.raises(EncodeError, match="HEARTBEAT") as caught:
        codec.encode(bad, now_us=NOW_US)

    assert isinstance(caught.value, ValueError)
    assert codec.encode(heartbeat(), now_us=NOW_US)[4] == 0
    assert codec.stats.packets_sent == 1


def test_encode_rejects_what_is_not_a_message() -> None:
    with pytest.raises(EncodeError, match="str"):
        MavlinkCodec().encode("HEARTBEAT", now_us=NOW_US)


@pytest.mark.parametrize(("system_id", "component_id"), [(0, 1), (256, 1), (1, -1), (1, 256)])
def test_identity_out_of_range_is_refused(system_id: int, component_id: int) -> None:
    with pytest.raises(ValueError, match="_id must be"):
        MavlinkCodec(system_id=system_id, component_id=component_id)
