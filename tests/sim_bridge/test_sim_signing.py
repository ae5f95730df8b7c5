"""``persense sim`` with MAVLink 2 signing, as a separate process with two outputs on
loopback UDP: one replay table for every output, and stream timestamps as ArduPilot keeps
them (libraries/GCS_MAVLink/GCS_Signing.cpp, the MAVLink C library's signature check).
"""

from __future__ import annotations

import contextlib
import re
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from gcs.mavlink import MavlinkCodec, MessageReceived, SigningConfig, key_from_passphrase
from gcs.mavlink import dialect as M
from gcs.mavlink._frame import signature_block
from gcs.mavlink.signing import signing_timestamp

from .conftest import WAIT_S

PASSPHRASE = "persense sim signing passphrase"
GUIDED, LOITER = 15, 12


def _now_us() -> int:
    return time.time_ns() // 1000


class Client:
    """A ground station on its own loopback socket, signing as 255/190 with ``key``."""

    def __init__(self, key: bytes, *, link_id: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = int(self.sock.getsockname()[1])
        self.codec = MavlinkCodec(system_id=255, component_id=190,
                                  signing=SigningConfig(key, link_id=link_id))
        self.peer: Any = None
        self.received: list[Any] = []
        self.stamps: dict[int, int] = {}  # id(message) -> its signing timestamp

    def pump(self) -> list[Any]:
        try:
            data, addr = self.sock.recvfrom(65536)
        except TimeoutError:
            return []
        self.peer = addr
        self.codec.receive_datagram(data, now_us=_now_us())
        got = []
        for ev in self.codec.events_received():
            if isinstance(ev, MessageReceived):
                got.append(ev.msg)
                self.stamps[id(ev.msg)] = signature_block(ev.raw)[1]
        self.received += got
        return got

    def wait_for(self, pred: Callable[[Any], bool], timeout: float = WAIT_S) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in self.pump():
                if pred(m):
                    return m
        raise AssertionError("timed out waiting for a message")

    def frame(self, msg: Any, *, now_us: int | None = None) -> bytes:
        return self.codec.encode(msg, now_us=_now_us() if now_us is None else now_us)

    def send_raw(self, frame: bytes) -> None:
        if self.peer is None:
            self.wait_for(lambda m: True)
        self.sock.sendto(frame, self.peer)

    def close(self) -> None:
        self.sock.close()


def _set_mode(mode: int) -> Any:
    return M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                          M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode,
                                          0, 0, 0, 0, 0)


def _is_ack(m: Any) -> bool:
    return m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_DO_SET_MODE


def _heartbeat_in(mode: int) -> Callable[[Any], bool]:
    return lambda m: (m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1
                      and m.custom_mode == mode)


@contextlib.contextmanager
def _two_outputs(tmp_path: Path, duration: float) -> Iterator[tuple[Client, Client,
                                                                    subprocess.Popen[str]]]:
    """A signed one-vehicle simulator at speed 4 with outputs to two clients."""
    key_file = tmp_path / "signing.key"
    key_file.write_text(PASSPHRASE + "\n", encoding="utf-8")
    key = key_from_passphrase(PASSPHRASE)
    a, b = Client(key), Client(key)
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs.cli", "sim", "--uavs", "1", "--speed", "4",
         "--duration", str(duration), "--signing-key", str(key_file),
         "--mavlink", f"udpout:127.0.0.1:{a.port}", "--mavlink", f"udpout:127.0.0.1:{b.port}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        yield a, b, proc
    finally:
        proc.terminate()
        proc.wait(10)
        a.close()
        b.close()


def _rejected(proc: subprocess.Popen[str], timeout: float) -> int:
    """The "N packets rejected" of the simulator's last log line, once it has ended."""
    _, err = proc.communicate(timeout=timeout)
    found = re.search(r"(\d+) packets rejected", err)
    assert found is not None, err[-2000:]
    return int(found.group(1))


def test_a_command_accepted_on_one_output_is_refused_when_replayed_on_the_other(
        tmp_path: Path) -> None:
    with _two_outputs(tmp_path, duration=40.0) as (a, b, proc):
        b.wait_for(_heartbeat_in(LOITER))  # b knows the simulator's second socket
        captured = a.frame(_set_mode(GUIDED))
        a.send_raw(captured)
        assert a.wait_for(_is_ack).result == M.MAV_RESULT_ACCEPTED
        a.wait_for(_heartbeat_in(GUIDED))
        a.send_raw(a.frame(_set_mode(LOITER)))
        assert a.wait_for(_is_ack).result == M.MAV_RESULT_ACCEPTED
        a.wait_for(_heartbeat_in(LOITER))
        b.wait_for(_heartbeat_in(GUIDED))  # b read up to the mode changes
        b.wait_for(_heartbeat_in(LOITER))
        # The GUIDED command, captured on the first output, injected into the second (from
        # b's address: the simulator's udpout socket hears only its peer).
        b.send_raw(captured)
        since = len(b.received)
        for _ in range(3):  # three more heartbeats: time for the replay to be read
            b.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        later = b.received[since:]
        assert not [m for m in later if _is_ack(m)]
        assert {m.custom_mode for m in later if m.get_type() == "HEARTBEAT"} == {LOITER}
        assert _rejected(proc, timeout=30.0) == 1


def test_a_future_stamp_moves_the_vehicles_clock_and_older_frames_of_its_stream_are_refused(
        tmp_path: Path) -> None:
    """ArduPilot (the MAVLink C library's signature check): a frame is accepted only if its
    timestamp is past the last one of its (sysid, compid, link id) stream, and the vehicle's
    own timestamp is raised to every accepted one, so its signed frames carry it."""
    day_us = 86_400_000_000
    with _two_outputs(tmp_path, duration=40.0) as (a, _b, proc):
        a.wait_for(_heartbeat_in(LOITER))  # the vehicle's stream, known before our clock jumps
        future = _now_us() + day_us
        a.send_raw(a.frame(_set_mode(GUIDED), now_us=future))
        ack = a.wait_for(_is_ack)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        assert a.stamps[id(ack)] > signing_timestamp(future)  # the vehicle signs from there
        # Another ground station with the same ids and link id, on the wall clock: its
        # frames are behind the stream's last timestamp, refused.
        behind = Client(key_from_passphrase(PASSPHRASE))
        try:
            a.sock.sendto(behind.frame(_set_mode(LOITER)), a.peer)
        finally:
            behind.close()
        since = len(a.received)
        for _ in range(3):
            a.wait_for(lambda m: m.get_type() == "HEARTBEAT")
        later = a.received[since:]
        assert not [m for m in later if _is_ack(m)]
        assert {m.custom_mode for m in later if m.get_type() == "HEARTBEAT"} == {GUIDED}
        # The first ground station, whose clock followed the vehicle's, is still obeyed.
        a.send_raw(a.frame(_set_mode(LOITER)))
        assert a.wait_for(_is_ack).result == M.MAV_RESULT_ACCEPTED
        assert _rejected(proc, timeout=30.0) == 1
