"""The receive path survives any bytes: random, truncated, bit-flipped, arbitrarily chunked.

The fast variants run a few hundred examples; the ``slow`` ones run 10,000 and only when
PERSENSE_SLOW=1.
"""

from __future__ import annotations

import itertools
import os
from collections import Counter
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gcs.mavlink.codec import MavlinkCodec
from gcs.mavlink.events import Event, MessageReceived, PacketRejected
from gcs.mavlink.signing import SigningConfig, key_from_passphrase

from .helpers import NOW_US, global_position, heartbeat, vehicle_codec

KEY = key_from_passphrase("fuzz")
FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=10_000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
slow = pytest.mark.slow
needs_slow = pytest.mark.skipif(
    os.environ.get("PERSENSE_SLOW") != "1", reason="set PERSENSE_SLOW=1 for 10k-example fuzzing"
)


def _message(draw: st.DrawFn) -> Any:
    if draw(st.booleans()):
        return heartbeat(draw(st.integers(0, 2**32 - 1)))
    return global_position(
        draw(st.integers(-(2**31), 2**31 - 1)),
        draw(st.integers(-(2**31), 2**31 - 1)),
        time_boot_ms=draw(st.integers(0, 2**32 - 1)),
    )


@st.composite
def frame_streams(draw: st.DrawFn, *, signed: bool) -> list[bytes]:
    """Frames as a vehicle sends them (MAVLink 2, optionally signed)."""
    sender = vehicle_codec(signing=SigningConfig(KEY) if signed else None)
    count = draw(st.integers(0, 8))
    return [sender.encode(_message(draw), now_us=NOW_US) for _ in range(count)]


@st.composite
def chunkings(draw: st.DrawFn, data: bytes) -> list[bytes]:
    cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=6)))
    bounds = [0, *cuts, len(data)]
    return [data[a:b] for a, b in itertools.pairwise(bounds)]


def feed(codec: MavlinkCodec, chunks: list[bytes]) -> list[Event]:
    for chunk in chunks:
        codec.receive_data(chunk, now_us=NOW_US)
    codec.receive_eof()
    return codec.events_received()


def check_accounting(codec: MavlinkCodec, data: bytes, events: list[Event]) -> None:
    """Every byte is in exactly one event, in order, and the counters agree with the events."""
    assert b"".join(e.raw for e in events) == data
    stats = codec.stats
    assert stats.bytes_received == len(data)
    assert stats.messages_received == sum(isinstance(e, MessageReceived) for e in events)
    assert stats.rejected == Counter(e.reason for e in events if isinstance(e, PacketRejected))


def is_subsequence(items: list[bytes], of: list[bytes]) -> bool:
    remaining = iter(of)
    return all(any(item == candidate for candidate in remaining) for item in items)


# -- properties ---------------------------------------------------------------------------


def random_bytes_never_raise(data: bytes, chunks: list[bytes], signed: bool) -> None:
    codec = MavlinkCodec(signing=SigningConfig(KEY) if signed else None)
    events = feed(codec, chunks)
    check_accounting(codec, data, events)


def intact_streams_deliver_everything(frames: list[bytes], chunks: list[bytes]) -> None:
    codec = MavlinkCodec()
    events = feed(codec, chunks)
    assert [e.raw for e in events] == frames
    assert all(isinstance(e, MessageReceived) for e in events)


def truncated_streams_deliver_what_precedes_the_cut(frames: list[bytes], cut: int) -> None:
    data = b"".join(frames)
    cut = min(cut, len(data))
    complete: list[bytes] = []
    total = 0
    for frame in frames:
        if total + len(frame) > cut:
            break
        complete.append(frame)
        total += len(frame)
    codec = MavlinkCodec()
    events = feed(codec, [data[:cut]])
    check_accounting(codec, data[:cut], events)
    assert [e.raw for e in events if isinstance(e, MessageReceived)] == complete


def damaged_signed_streams_deliver_only_authentic_frames(
    frames: list[bytes], flips: list[tuple[int, int]], junk: bytes, junk_at: int
) -> None:
    data = bytearray(b"".join(frames))
    for index, bit in flips:
        if data:
            data[index % len(data)] ^= 1 << bit
    at = junk_at % (len(data) + 1)
    data[at:at] = junk
    codec = MavlinkCodec(signing=SigningConfig(KEY))
    events = feed(codec, [bytes(data)])
    check_accounting(codec, bytes(data), events)
    delivered = [e.raw for e in events if isinstance(e, MessageReceived)]
    # A signature cannot be forged by noise, and timestamps only advance: what gets through
    # is original frames, in their original order, each at most once.
    assert is_subsequence(delivered, frames)


# -- fast and slow runs of each -----------------------------------------------------------

_random_input = st.binary(max_size=1500).flatmap(
    lambda data: st.tuples(st.just(data), chunkings(data), st.booleans())
)
_intact = frame_streams(signed=False).flatmap(
    lambda frames: st.tuples(st.just(frames), chunkings(b"".join(frames)))
)
_truncated = st.tuples(frame_streams(signed=False), st.integers(0, 2000))
_damaged = st.tuples(
    frame_streams(signed=True),
    st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 7)), max_size=4),
    st.binary(max_size=40),
    st.integers(0, 10_000),
)
_Damaged = tuple[list[bytes], list[tuple[int, int]], bytes, int]


@FAST
@given(_random_input)
def test_random_bytes_never_raise(args: tuple[bytes, list[bytes], bool]) -> None:
    random_bytes_never_raise(*args)


@FAST
@given(_intact)
def test_intact_streams_deliver_everything(args: tuple[list[bytes], list[bytes]]) -> None:
    intact_streams_deliver_everything(*args)


@FAST
@given(_truncated)
def test_truncated_streams_deliver_what_precedes_the_cut(args: tuple[list[bytes], int]) -> None:
    truncated_streams_deliver_what_precedes_the_cut(*args)


@FAST
@given(_damaged)
def test_damaged_signed_streams_deliver_only_authentic_frames(args: _Damaged) -> None:
    damaged_signed_streams_deliver_only_authentic_frames(*args)


@slow
@needs_slow
@SLOW
@given(_random_input)
def test_random_bytes_never_raise_10k(args: tuple[bytes, list[bytes], bool]) -> None:
    random_bytes_never_raise(*args)


@slow
@needs_slow
@SLOW
@given(_intact)
def test_intact_streams_deliver_everything_10k(args: tuple[list[bytes], list[bytes]]) -> None:
    intact_streams_deliver_everything(*args)


@slow
@needs_slow
@SLOW
@given(_truncated)
def test_truncated_streams_deliver_what_precedes_the_cut_10k(
    args: tuple[list[bytes], int],
) -> None:
    truncated_streams_deliver_what_precedes_the_cut(*args)


@slow
@needs_slow
@SLOW
@given(_damaged)
def test_damaged_signed_streams_deliver_only_authentic_frames_10k(args: _Damaged) -> None:
    damaged_signed_streams_deliver_only_authentic_frames(*args)


@pytest.mark.parametrize(
    "data",
    [
        b"\xfd",
        b"\xfd\xff\x01" + b"\x00" * 300,  # signed header claiming a 255-byte payload
        b"\xfe\xff" + b"\xfe" * 300,
        b"\xfd\x00\x00\x00\x00\x01\x01\x00\x00\x00\x00\x00",  # HEARTBEAT with empty payload
        b"\xfd" * 600,
        bytes(range(256)) * 3,
    ],
)
def test_known_nasty_inputs(data: bytes) -> None:
    for signed in (False, True):
        random_bytes_never_raise(data, [data], signed)
        random_bytes_never_raise(data, [data[i : i + 1] for i in range(len(data))], signed)
