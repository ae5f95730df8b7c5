"""Telemetry logs: interop with pymavlink's reader, truncation, rotation, flushing, redaction."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.mavlink.codec import MavlinkCodec
from gcs.mavlink.events import Direction, MessageReceived
from gcs.mavlink.signing import SigningConfig, key_from_passphrase
from gcs.mavlink.tlog import TlogWriter, read_tlog, segment_path, tlog_segments

from .helpers import NOW_US, global_position, heartbeat, vehicle_codec

KEY = key_from_passphrase("tlog")


def read_with_mavutil(path: Path) -> list[tuple[int, str, int, Any]]:
    """(t_us, type, source system, message) of every message pymavlink's reader finds."""
    log = mavutil.mavlink_connection(str(path))
    found = []
    try:
        while (msg := log.recv_match()) is not None:
            if msg.get_type() != "BAD_DATA":
                t_us = round(msg._timestamp * 1e6)
                found.append((t_us, msg.get_type(), msg.get_srcSystem(), msg))
    finally:
        log.close()
    return found


def conversation(n: int, *, signed: bool = False) -> list[tuple[int, bytes]]:
    """(t_us, frame) of a vehicle reporting positions and a GCS answering with heartbeats."""
    signing = SigningConfig(KEY) if signed else None
    vehicle = vehicle_codec(signing=signing)
    gcs = MavlinkCodec(signing=signing)
    records = []
    for i in range(n):
        t = NOW_US + i * 100_000
        records.append((t, vehicle.encode(global_position(i, -i, time_boot_ms=i), now_us=t)))
        records.append((t + 7, gcs.encode(heartbeat(i), now_us=t + 7)))
    return records


def write_log(path: Path, records: list[tuple[int, bytes]], **options: Any) -> None:
    with TlogWriter(path, **options) as log:
        for t, frame in records:
            log.write(frame, t_us=t)


def test_both_directions_read_back_by_mavutil_and_by_read_tlog(tmp_path: Path) -> None:
    path = tmp_path / "run.tlog"
    records = conversation(5, signed=True)
    write_log(path, records)

    theirs = read_with_mavutil(path)
    ours = list(read_tlog(path))

    kinds = ["GLOBAL_POSITION_INT", "HEARTBEAT"] * 5
    sources = [1, 255] * 5
    times = [t for t, _ in records]
    assert [(t, kind, src) for t, kind, src, _ in theirs] == list(
        zip(times, kinds, sources, strict=True)
    )
    assert [r.t_us for r in ours] == [t for t, _ in records]
    assert [r.message.get_srcSystem() for r in ours] == [1, 255] * 5
    assert [r.message.lat for r in ours[::2]] == [0, 1, 2, 3, 4]
    assert [r.message.custom_mode for r in ours[1::2]] == [0, 1, 2, 3, 4]
    t, message = ours[0]  # a record unpacks as (t_us, message)
    assert (t, message.get_type()) == (records[0][0], "GLOBAL_POSITION_INT")


@pytest.mark.parametrize("cut_into_last", [1, 5, 8, 9, 12, 20, -1])
def test_truncated_tail_reads_everything_before_the_cut(tmp_path: Path, cut_into_last: int) -> None:
    """Cut inside the last record's timestamp (1, 5), header (8, 9, 12) or payload."""
    path = tmp_path / "cut.tlog"
    records = conversation(4)
    write_log(path, records)
    data = path.read_bytes()
    last_record_len = 8 + len(records[-1][1])
    cut = len(data) - last_record_len + cut_into_last if cut_into_last > 0 else len(data) - 1
    path.write_bytes(data[:cut])

    expected = [t for t, _ in records[:-1]]
    assert [r.t_us for r in read_tlog(path)] == expected
    assert [t for t, *_ in read_with_mavutil(path)] == expected


def test_zero_filled_tail_stops_the_reader_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "crash.tlog"
    records = conversation(2)
    write_log(path, records)
    with path.open("ab") as file:
        file.write(bytes(4096))  # what a filesystem can leave after a power cut

    with caplog.at_level(logging.WARNING, logger="gcs.mavlink.tlog"):
        assert [r.t_us for r in read_tlog(path)] == [t for t, _ in records]
    assert "no MAVLink frame at offset" in caplog.text


def test_corrupted_record_is_skipped_and_reading_goes_on(tmp_path: Path) -> None:
    path = tmp_path / "flip.tlog"
    records = conversation(3)
    write_log(path, records)
    data = bytearray(path.read_bytes())
    first_len = 8 + len(records[0][1])
    data[first_len - 3] ^= 0xFF  # inside the first frame's payload: its CRC now fails
    path.write_bytes(bytes(data))

    assert [r.t_us for r in read_tlog(path)] == [t for t, _ in records[1:]]


def test_segments_rotate_by_size_without_splitting_records(tmp_path: Path) -> None:
    path = tmp_path / "flight.tlog"
    records = conversation(20)
    record_sizes = {8 + len(frame) for _, frame in records}
    max_bytes = 200

    with TlogWriter(path, max_bytes=max_bytes) as log:
        for t, frame in records:
            log.write(frame, t_us=t)
        written = log.segments

    assert written == tlog_segments(path)
    assert [p.name for p in written[:3]] == ["flight.tlog", "flight.1.tlog", "flight.2.tlog"]
    assert all(0 < p.stat().st_size <= max_bytes for p in written)
    assert all(p.stat().st_size > max_bytes - max(record_sizes) for p in written[:-1])
    times = [r.t_us for p in written for r in read_tlog(p)]
    assert times == [t for t, _ in records]
    assert sum(len(read_with_mavutil(p)) for p in written) == len(records)


def test_a_record_larger_than_the_limit_gets_a_segment_of_its_own(tmp_path: Path) -> None:
    path = tmp_path / "big.tlog"
    records = conversation(2)
    write_log(path, records, max_bytes=10)
    segments = tlog_segments(path)
    assert len(segments) == len(records)
    assert [len(list(read_tlog(p))) for p in segments] == [1] * len(records)


def test_flush_follows_the_timestamps_written(tmp_path: Path) -> None:
    path = tmp_path / "flush.tlog"
    (t0, a), (_, b), (_, c) = conversation(2)[:3]
    with TlogWriter(path, flush_interval_us=1_000_000) as log:
        log.write(a, t_us=t0)
        assert path.stat().st_size == 8 + len(a)  # the first record is flushed at once
        assert log.flush_if_due(t0 + 999_999) is False
        log.write(b, t_us=t0 + 1_000_000)
        assert path.stat().st_size == 16 + len(a) + len(b)
        assert log.flush_if_due(t0 + 1_500_000) is False
        log.write(c, t_us=t0)  # the wall clock stepped back: flush rather than wait
        assert path.stat().st_size == 24 + len(a) + len(b) + len(c)


def test_quiet_link_is_flushed_by_flush_if_due(tmp_path: Path) -> None:
    path = tmp_path / "quiet.tlog"
    (t0, a), (_, b) = conversation(1)
    with TlogWriter(path) as log:
        log.write(a, t_us=t0)
        log.write(b, t_us=t0 + 10)
        assert log.flush_if_due(t0 + 1_000_000) is True
        assert path.stat().st_size == 16 + len(a) + len(b)


def test_signatures_are_stripped_and_crc_stays_valid(tmp_path: Path) -> None:
    path = tmp_path / "signed.tlog"
    records = conversation(2, signed=True)
    assert all(frame[2] & 0x01 for _, frame in records)
    write_log(path, records)

    logged = [r.message for r in read_tlog(path)]
    assert len(logged) == len(records)
    assert all(m.get_msgbuf()[2] & 0x01 == 0 for m in logged)
    assert [len(m.get_msgbuf()) for m in logged] == [len(f) - 13 for _, f in records]
    assert len(read_with_mavutil(path)) == len(records)  # pymavlink agrees the CRCs are good


def test_keep_signatures_logs_frames_verbatim(tmp_path: Path) -> None:
    path = tmp_path / "verbatim.tlog"
    records = conversation(2, signed=True)
    write_log(path, records, keep_signatures=True)
    expected = b"".join(t.to_bytes(8, "big") + frame for t, frame in records)
    assert path.read_bytes() == expected


def test_setup_signing_key_never_reaches_the_log(tmp_path: Path) -> None:
    path = tmp_path / "setup.tlog"
    secret = key_from_passphrase("the real key")
    setup = dialect.MAVLink_setup_signing_message(1, 1, list(secret), 123_456)
    frame = MavlinkCodec().encode(setup, now_us=NOW_US)
    write_log(path, [(NOW_US, frame)])

    assert secret not in path.read_bytes()
    [(_, message)] = read_tlog(path)
    assert message.get_type() == "SETUP_SIGNING"
    assert bytes(message.secret_key) == b"\xff" * 32
    assert (message.target_system, message.initial_timestamp) == (1, 123_456)


def test_on_packet_hook_logs_both_directions(tmp_path: Path) -> None:
    path = tmp_path / "hook.tlog"
    vehicle = vehicle_codec()
    gcs = MavlinkCodec()
    up = gcs.encode(heartbeat(1), now_us=NOW_US)
    down = vehicle.encode(heartbeat(2), now_us=NOW_US)
    gcs.receive_data(down, now_us=NOW_US + 5)
    [received] = gcs.events_received()
    assert isinstance(received, MessageReceived)

    with TlogWriter(path) as log:
        log.on_packet(Direction.TX, up, NOW_US)
        log.on_packet(Direction.RX, received.raw, NOW_US + 5)

    assert [(r.t_us, r.message.get_srcSystem()) for r in read_tlog(path)] == [
        (NOW_US, 255),
        (NOW_US + 5, 1),
    ]


def test_a_run_never_overwrites_another(tmp_path: Path) -> None:
    path = tmp_path / "run.tlog"
    segment_path(path, 2).write_bytes(b"")
    with pytest.raises(FileExistsError):
        TlogWriter(path)


def test_a_unique_run_takes_the_next_free_name_and_keeps_the_old_run(tmp_path: Path) -> None:
    path = tmp_path / "gcs.tlog"
    records = conversation(4)
    write_log(path, records[:2])
    before = path.read_bytes()
    # A restart with the same name: a new run, the old one untouched.
    with TlogWriter(path, unique=True) as second:
        assert second.base == tmp_path / "gcs-1.tlog"
        for t_us, raw in records[2:]:
            second.write(raw, t_us=t_us)
    assert path.read_bytes() == before
    assert [r.t_us for r in read_tlog(tmp_path / "gcs-1.tlog")] == [t for t, _ in records[2:]]
    # A name is taken by any segment of a run, and two writers open at once never share one.
    segment_path(tmp_path / "gcs-2.tlog", 1).write_bytes(b"")
    with TlogWriter(path, unique=True) as a, TlogWriter(path, unique=True, max_bytes=40) as b:
        assert (a.base.name, b.base.name) == ("gcs-3.tlog", "gcs-4.tlog")
        for t_us, raw in records:
            b.write(raw, t_us=t_us)
        assert b.segments[1] == tmp_path / "gcs-4.1.tlog"  # its segments follow its name
    assert tlog_segments(path) == [path]


def test_close_is_idempotent_and_writes_after_close_fail(tmp_path: Path) -> None:
    log = TlogWriter(tmp_path / "closed.tlog")
    log.close()
    log.close()
    assert log.closed
    with pytest.raises(ValueError, match="closed"):
        log.write(b"\xfd", t_us=NOW_US)


def test_negative_timestamp_is_refused(tmp_path: Path) -> None:
    with TlogWriter(tmp_path / "neg.tlog") as log, pytest.raises(ValueError, match=">= 0"):
        log.write(b"", t_us=-1)


def test_a_full_disk_keeps_the_newest_records_and_writing_resumes(small_tmpfs: Path) -> None:
    from tests.conftest import fill_disk

    filler = fill_disk(small_tmpfs, leave=4096)  # one page left
    path = small_tmpfs / "flight.tlog"
    records = conversation(400)
    bound = 2000
    log = TlogWriter(path, flush_interval_us=0, max_pending_bytes=bound)
    for t, frame in records:
        log.write(frame, t_us=t)  # never raises, though the disk is full
    assert log.write_errors > 0 and log.error is not None and "No space left" in log.error
    assert path.stat().st_size == 4096  # the page, ending inside a record
    assert log.records_dropped > 0 and 0 < log.pending_bytes <= bound + 100
    filler.unlink()  # space returns: the next flush writes what waits
    assert log.flush_if_due(records[-1][0] + 1)
    assert log.error is None and log.pending_bytes == 0
    log.close()
    kept = [r.t_us for r in read_tlog(path)]
    sent = [t for t, _ in records]
    # Whole records only; the first ones up to the full page (the one it cut completed),
    # then, after the dropped ones, the newest, to the last.
    assert len(kept) + log.records_dropped == len(records)
    head = next(i for i, t in enumerate(kept) if t != sent[i])
    assert kept[:head] == sent[:head] and kept[head:] == sent[-(len(kept) - head):]
    newest = sum(8 + len(frame) for _, frame in records[-(len(kept) - head):])
    assert bound - 100 <= newest <= bound + 100  # the memory held the newest `bound` bytes
    assert sum(len(read_with_mavutil(p)) for p in log.segments) == len(kept)
