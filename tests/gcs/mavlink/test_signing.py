"""MAVLink 2 signing: key derivation, acceptance rules, replay protection, timestamps."""

from __future__ import annotations

from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.mavlink.codec import MavlinkCodec
from gcs.mavlink.errors import SigningKeyError
from gcs.mavlink.events import MessageReceived, PacketRejected, RejectReason
from gcs.mavlink.signing import (
    SIGNING_EPOCH_US,
    SigningConfig,
    key_from_passphrase,
    read_key_file,
    signing_timestamp,
)

from .helpers import NOW_US, heartbeat, messages, rejections, vehicle_codec

KEY = key_from_passphrase("persense")
OTHER_KEY = key_from_passphrase("not persense")
MINUTE_US = 60_000_000


def signed_pair(**gcs_options: object) -> tuple[MavlinkCodec, MavlinkCodec]:
    vehicle = vehicle_codec(signing=SigningConfig(KEY, link_id=3))
    gcs = MavlinkCodec(signing=SigningConfig(KEY, **gcs_options))  # type: ignore[arg-type]
    return vehicle, gcs


def signature_timestamp(frame: bytes) -> int:
    return int.from_bytes(frame[-12:-6], "little")


# -- keys ---------------------------------------------------------------------------------


def test_key_is_sha256_of_the_passphrase() -> None:
    # FIPS 180-2 appendix B.1: SHA-256("abc").
    expected = "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    assert key_from_passphrase("abc").hex() == expected


def test_empty_passphrase_is_refused() -> None:
    with pytest.raises(SigningKeyError):
        key_from_passphrase("")


@pytest.mark.parametrize("content", ["abc\n", "abc", "abc\r\n", "abc\nsecond line\n"])
def test_key_file_uses_its_first_line_without_the_newline(tmp_path: Path, content: str) -> None:
    path = tmp_path / "signing.key"
    path.write_bytes(content.encode())
    assert read_key_file(path) == key_from_passphrase("abc")


def test_key_file_keeps_spaces_that_belong_to_the_passphrase(tmp_path: Path) -> None:
    path = tmp_path / "signing.key"
    path.write_text(" two words \n")
    assert read_key_file(path) == key_from_passphrase(" two words ")


def test_key_file_with_empty_first_line_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "signing.key"
    path.write_text("\npassphrase on line two\n")
    with pytest.raises(SigningKeyError, match="empty first line"):
        read_key_file(path)


def test_config_validates_key_length_and_link_id_and_hides_the_key() -> None:
    with pytest.raises(SigningKeyError, match="32 bytes"):
        SigningConfig(b"short")
    with pytest.raises(SigningKeyError, match="link_id"):
        SigningConfig(KEY, link_id=256)
    assert KEY.hex() not in repr(SigningConfig(KEY))
    assert repr(KEY) not in repr(SigningConfig(KEY))


def test_signing_timestamp_counts_10us_units_since_2015() -> None:
    assert signing_timestamp(SIGNING_EPOCH_US) == 0
    assert signing_timestamp(SIGNING_EPOCH_US + 1_000_000) == 100_000
    assert signing_timestamp(0) == 0  # a clock before 2015 does not go negative
    # 2023-11-14T22:13:20Z is 279_929_600 s after 2015-01-01.
    assert signing_timestamp(NOW_US) == 279_929_600 * 100_000


# -- acceptance ---------------------------------------------------------------------------


def test_signed_packet_is_accepted_with_the_same_key() -> None:
    vehicle, gcs = signed_pair()
    raw = vehicle.encode(heartbeat(7), now_us=NOW_US)
    assert raw[2] & 0x01  # MAVLINK_IFLAG_SIGNED

    gcs.receive_data(raw, now_us=NOW_US)

    [event] = gcs.events_received()
    assert isinstance(event, MessageReceived)
    assert (event.signed, event.link_id, event.msg.custom_mode) == (True, 3, 7)


def test_wrong_key_is_rejected_and_counted() -> None:
    vehicle = vehicle_codec(signing=SigningConfig(OTHER_KEY))
    gcs = MavlinkCodec(signing=SigningConfig(KEY))

    for _ in range(3):
        gcs.receive_data(vehicle.encode(heartbeat(), now_us=NOW_US), now_us=NOW_US)

    events = gcs.events_received()
    assert messages(events) == []
    assert {r.reason for r in rejections(events)} == {RejectReason.BAD_SIGNATURE}
    assert gcs.stats.rejected == {RejectReason.BAD_SIGNATURE: 3}


def test_unsigned_packet_is_rejected_when_a_key_is_set() -> None:
    gcs = MavlinkCodec(signing=SigningConfig(KEY))
    raw = vehicle_codec().encode(heartbeat(), now_us=NOW_US)

    gcs.receive_data(raw, now_us=NOW_US)

    assert gcs.events_received() == [
        PacketRejected(RejectReason.UNSIGNED, raw, "HEARTBEAT from 1/1")
    ]


def test_mavlink1_packet_counts_as_unsigned() -> None:
    gcs = MavlinkCodec(signing=SigningConfig(KEY))
    v1 = heartbeat().pack(dialect.MAVLink(None, 1, 1), force_mavlink1=True)

    gcs.receive_data(v1, now_us=NOW_US)

    [rejected] = rejections(gcs.events_received())
    assert rejected.reason is RejectReason.UNSIGNED
    assert "MAVLink 1" in rejected.detail


def test_accept_unsigned_delivers_unsigned_but_still_rejects_bad_signatures() -> None:
    gcs = MavlinkCodec(signing=SigningConfig(KEY, accept_unsigned=True))
    unsigned = vehicle_codec().encode(heartbeat(1), now_us=NOW_US)
    forged = vehicle_codec(signing=SigningConfig(OTHER_KEY)).encode(heartbeat(2), now_us=NOW_US)

    gcs.receive_data(unsigned + forged, now_us=NOW_US)

    events = gcs.events_received()
    [delivered] = [e for e in events if isinstance(e, MessageReceived)]
    assert (delivered.msg.custom_mode, delivered.signed) == (1, False)
    assert [r.reason for r in rejections(events)] == [RejectReason.BAD_SIGNATURE]


def test_listed_message_ids_pass_unsigned_others_do_not() -> None:
    radio_status = dialect.MAVLink_radio_status_message(200, 180, 90, 40, 30, 0, 0)
    gcs = MavlinkCodec(
        signing=SigningConfig(KEY, unsigned_message_ids=frozenset({radio_status.id}))
    )
    radio = vehicle_codec()

    gcs.receive_data(radio.encode(radio_status, now_us=NOW_US), now_us=NOW_US)
    gcs.receive_data(radio.encode(heartbeat(), now_us=NOW_US), now_us=NOW_US)

    events = gcs.events_received()
    assert [m.get_type() for m in messages(events)] == ["RADIO_STATUS"]
    assert [r.reason for r in rejections(events)] == [RejectReason.UNSIGNED]


def test_signed_packet_is_delivered_unverified_without_a_key() -> None:
    vehicle, _ = signed_pair()
    gcs = MavlinkCodec()
    gcs.receive_data(vehicle.encode(heartbeat(), now_us=NOW_US), now_us=NOW_US)
    [event] = gcs.events_received()
    assert isinstance(event, MessageReceived)
    assert event.signed is False


# -- replay protection --------------------------------------------------------------------


def test_replayed_packet_is_rejected() -> None:
    vehicle, gcs = signed_pair()
    first = vehicle.encode(heartbeat(1), now_us=NOW_US)
    second = vehicle.encode(heartbeat(2), now_us=NOW_US)

    gcs.receive_data(first + second + first, now_us=NOW_US)

    events = gcs.events_received()
    assert [m.custom_mode for m in messages(events)] == [1, 2]
    [replay] = rejections(events)
    assert (replay.reason, replay.raw) == (RejectReason.REPLAYED, first)
    assert gcs.stats.rejected == {RejectReason.REPLAYED: 1}


def test_streams_are_separate_per_system_component_and_link() -> None:
    gcs = MavlinkCodec(signing=SigningConfig(KEY))
    # Both senders' clocks agree, so their first timestamps are equal: still both new streams.
    a = MavlinkCodec(system_id=1, component_id=1, signing=SigningConfig(KEY, link_id=0))
    b = MavlinkCodec(system_id=1, component_id=1, signing=SigningConfig(KEY, link_id=1))
    c = MavlinkCodec(system_id=2, component_id=1, signing=SigningConfig(KEY, link_id=0))
    frames = [x.encode(heartbeat(i), now_us=NOW_US) for i, x in enumerate((a, b, c))]
    assert len({signature_timestamp(f) for f in frames}) == 1

    gcs.receive_data(b"".join(frames), now_us=NOW_US)

    assert [m.custom_mode for m in messages(gcs.events_received())] == [0, 1, 2]


def test_new_stream_more_than_a_minute_old_is_rejected() -> None:
    gcs = MavlinkCodec(signing=SigningConfig(KEY))
    stale = vehicle_codec(signing=SigningConfig(KEY)).encode(
        heartbeat(), now_us=NOW_US - 2 * MINUTE_US
    )
    recent = MavlinkCodec(system_id=2, component_id=1, signing=SigningConfig(KEY)).encode(
        heartbeat(), now_us=NOW_US - MINUTE_US // 2
    )

    gcs.receive_data(stale + recent, now_us=NOW_US)

    events = gcs.events_received()
    assert [m.get_srcSystem() for m in messages(events)] == [2]
    [rejected] = rejections(events)
    assert rejected.reason is RejectReason.REPLAYED
    assert "over 60 s behind" in rejected.detail


def test_forged_far_future_timestamp_does_not_lock_out_the_real_sender() -> None:
    # The forger knows no key, so its signature fails; the stream must not be touched.
    vehicle, gcs = signed_pair()
    forger = vehicle_codec(signing=SigningConfig(OTHER_KEY, link_id=3))
    forged = forger.encode(heartbeat(666), now_us=NOW_US + 365 * 24 * 3600 * 10**6)

    gcs.receive_data(forged, now_us=NOW_US)
    gcs.receive_data(vehicle.encode(heartbeat(1), now_us=NOW_US), now_us=NOW_US)

    events = gcs.events_received()
    assert [r.reason for r in rejections(events)] == [RejectReason.BAD_SIGNATURE]
    assert [m.custom_mode for m in messages(events)] == [1]


# -- outgoing timestamps ------------------------------------------------------------------


def test_outgoing_timestamps_follow_the_wall_clock_and_never_repeat() -> None:
    codec = MavlinkCodec(signing=SigningConfig(KEY))
    base = signing_timestamp(NOW_US)

    same_instant = [signature_timestamp(codec.encode(heartbeat(), now_us=NOW_US)) for _ in range(3)]
    later = signature_timestamp(codec.encode(heartbeat(), now_us=NOW_US + 1_000_000))
    clock_stepped_back = signature_timestamp(codec.encode(heartbeat(), now_us=NOW_US))

    assert same_instant == [base, base + 1, base + 2]
    assert later == base + 100_000
    assert clock_stepped_back == later + 1


def test_outgoing_timestamp_catches_up_with_a_verified_peer_ahead_of_us() -> None:
    # Devguide: a correctly signed packet's newer timestamp replaces ours.
    vehicle, gcs = signed_pair()
    ahead = vehicle.encode(heartbeat(), now_us=NOW_US + 10 * MINUTE_US)
    gcs.receive_data(ahead, now_us=NOW_US)
    assert messages(gcs.events_received())

    reply = gcs.encode(heartbeat(), now_us=NOW_US)

    assert signature_timestamp(reply) >= signature_timestamp(ahead)


def test_forged_timestamp_does_not_move_our_clock() -> None:
    gcs = MavlinkCodec(signing=SigningConfig(KEY))
    forger = vehicle_codec(signing=SigningConfig(OTHER_KEY))
    gcs.receive_data(forger.encode(heartbeat(), now_us=NOW_US + 10 * MINUTE_US), now_us=NOW_US)

    reply = gcs.encode(heartbeat(), now_us=NOW_US)

    assert signature_timestamp(reply) == signing_timestamp(NOW_US)


def test_sign_outgoing_false_verifies_but_does_not_sign() -> None:
    codec = MavlinkCodec(signing=SigningConfig(KEY, sign_outgoing=False))
    raw = codec.encode(heartbeat(), now_us=NOW_US)
    assert raw[2] & 0x01 == 0


# -- interoperability with pymavlink's own signing ----------------------------------------


def test_pymavlink_accepts_our_signature() -> None:
    vehicle, _ = signed_pair()
    peer = dialect.MAVLink(None)
    peer.signing.secret_key = KEY

    [msg] = peer.parse_buffer(vehicle.encode(heartbeat(9), now_us=NOW_US))

    assert msg.get_signed() is True
    assert msg.custom_mode == 9


def test_we_accept_pymavlink_signature() -> None:
    peer = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    peer.signing.secret_key = KEY
    peer.signing.sign_outgoing = True
    peer.signing.link_id = 5
    peer.signing.timestamp = signing_timestamp(NOW_US)
    gcs = MavlinkCodec(signing=SigningConfig(KEY))

    gcs.receive_data(heartbeat(4).pack(peer), now_us=NOW_US)

    [event] = gcs.events_received()
    assert isinstance(event, MessageReceived)
    assert (event.signed, event.link_id, event.msg.custom_mode) == (True, 5, 4)
