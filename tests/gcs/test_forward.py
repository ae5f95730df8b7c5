"""Forwarding to other ground stations (``gcs.forward``): the routing core with bytes alone,
and the daemon (in this process) between stand-in vehicles and a peer ground station over
real loopback UDP: frames pass byte for byte, signed ones included; a peer's frames go where
MAVLink routing sends them; what a peer may not send is refused and counted; a dead or
flooding peer does not stop guidance."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import socket
import time
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from gcs.daemon import GcsDaemon
from gcs.forwarding import ForwardRefusal, ForwardRouter, Refused, Routed
from gcs.gcs_config import GcsSettings, SigningSettings, gcs_settings
from gcs.mavlink import (
    MavlinkCodec,
    MessageReceived,
    SigningConfig,
    dialect,
    key_from_passphrase,
    read_tlog,
    wall_clock_us,
)
from gcs.settings import load_map, load_settings
from planner.errors import ConfigError
from tests.gcs.plane import LoopbackPlane
from tests.gcs.waiting import until

M = dialect
PASSPHRASE = "forward test passphrase"
SCHEMA = Path(__file__).parents[2] / "docs" / "schemas" / "status.schema.json"
FORCE_DISARM = (M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0)  # never the daemon's own


def _decoded(msg: Any, *, sysid: int = 254) -> Any:
    """``msg`` as a link delivers it: encoded by system ``sysid``, decoded from the bytes."""
    frame = MavlinkCodec(system_id=sysid, component_id=190).encode(msg, now_us=1)
    rx = MavlinkCodec()
    rx.receive_datagram(frame, now_us=1)
    (event,) = rx.events_received()
    assert isinstance(event, MessageReceived)
    return event.msg


def _command(target: int, command: int = M.MAV_CMD_DO_SET_MODE, *params: float) -> Any:
    p = [*params, *[0.0] * (7 - len(params))]
    return M.MAVLink_command_long_message(target, 1, command, 0, *p)


GCS_HEARTBEAT = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                            M.MAV_STATE_ACTIVE, 3)


# -- the routing core --------------------------------------------------------------------


def test_a_peer_s_frame_goes_to_the_link_its_target_was_heard_on_a_broadcast_to_all() -> None:
    router = ForwardRouter(peers=1, vehicle_links=2, rate=100.0)
    router.vehicle_heard(1, 0)
    router.vehicle_heard(2, 1)
    assert router.from_peer(0, _decoded(_command(2)), now=0.0) == Routed((1,), 2)
    assert router.from_peer(0, _decoded(_command(1)), now=0.0) == Routed((0,), 1)
    assert router.from_peer(0, _decoded(GCS_HEARTBEAT), now=0.0) == Routed((0, 1), 0)
    # Heard again on the other link: routed where it was heard last.
    router.vehicle_heard(2, 0)
    assert router.from_peer(0, _decoded(_command(2)), now=0.0) == Routed((0,), 2)
    unknown = router.from_peer(0, _decoded(_command(7)), now=0.0)
    assert isinstance(unknown, Refused) and unknown.reason is ForwardRefusal.UNKNOWN_TARGET
    assert router.packets_in == 4 and router.refused == {"unknown_target": 1}


def test_a_peer_with_the_daemon_s_id_or_a_vehicle_s_is_refused() -> None:
    router = ForwardRouter(peers=1, vehicle_links=1, rate=100.0)
    router.vehicle_heard(1, 0)
    own = router.from_peer(0, _decoded(GCS_HEARTBEAT, sysid=255), now=0.0)
    vehicle = router.from_peer(0, _decoded(_command(1), sysid=1), now=0.0)
    assert isinstance(own, Refused) and own.reason is ForwardRefusal.OWN_SYSTEM_ID
    assert isinstance(vehicle, Refused) and vehicle.reason is ForwardRefusal.VEHICLE_SYSTEM_ID
    assert router.refused == {"own_system_id": 1, "vehicle_system_id": 1}
    assert router.packets_in == 0


def test_each_forward_link_sends_on_at_most_its_rate() -> None:
    router = ForwardRouter(peers=2, vehicle_links=1, rate=10.0)
    hb = _decoded(GCS_HEARTBEAT)
    # A burst of one second's worth, then one frame per 1/rate s; the other peer is not
    # charged for the first one's flood.
    first = [router.from_peer(0, hb, now=5.0) for _ in range(30)]
    assert sum(isinstance(r, Routed) for r in first) == 10
    assert isinstance(router.from_peer(1, hb, now=5.0), Routed)
    later = [router.from_peer(0, hb, now=5.5) for _ in range(30)]
    assert sum(isinstance(r, Routed) for r in later) == 5
    assert router.refused == {"rate_limited": 45}


# -- configuration -------------------------------------------------------------------------


@pytest.mark.parametrize(("forward", "field", "reason"), [
    (("tcpx:127.0.0.1:1",), "gcs.forward[0]", "unknown scheme"),
    (("udpout:127.0.0.1",), "gcs.forward[0]", "expected HOST:PORT"),
    (("udp:127.0.0.1:14551",), "gcs.forward[0]", "vehicle link's address"),
    (("udpout:127.0.0.1:14551",), "gcs.forward[0]", "vehicle link's address"),
    (("udpout:127.0.0.1:14550", "udpin:127.0.0.1:14550"), "gcs.forward[1]", "given twice"),
])
def test_a_bad_forward_url_is_one_error_naming_the_field(
        forward: tuple[str, ...], field: str, reason: str) -> None:
    with pytest.raises(ConfigError) as info:
        GcsSettings(mavlink=("udpin:127.0.0.1:14551",), forward=forward)
    assert info.value.field == field and reason in info.value.reason


def test_forward_rate_must_be_positive() -> None:
    with pytest.raises(ConfigError) as info:
        GcsSettings(forward_rate=0.0)
    assert info.value.field == "gcs.forward_rate"


# -- the daemon between vehicles and a peer, over loopback UDP --------------------------


class _Endpoint:
    """A UDP socket with a MAVLink codec: a stand-in vehicle or a peer ground station. Every
    datagram received is kept as it came; a vehicle (sysid < 200) acknowledges the
    daemon's commands (MAV_RESULT_ACCEPTED), so that none waits for its retries."""

    def __init__(self, sysid: int, *, key: bytes | None = None, link_id: int = 0) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = int(self.sock.getsockname()[1])
        signing = SigningConfig(key, link_id=link_id) if key is not None else None
        self.codec = MavlinkCodec(system_id=sysid, component_id=1 if sysid < 200 else 190,
                                  signing=signing)
        self.datagrams: list[bytes] = []
        self.messages: list[Any] = []
        self.to: tuple[str, int] | None = None

    def send(self, msg: Any, to: tuple[str, int] | None = None) -> bytes:
        frame = self.codec.encode(msg, now_us=wall_clock_us())
        self.send_raw(frame, to)
        return frame

    def send_raw(self, frame: bytes, to: tuple[str, int] | None = None) -> None:
        address = to or self.to
        assert address is not None
        self.sock.sendto(frame, address)

    async def serve(self) -> None:
        loop = asyncio.get_running_loop()
        parser = M.MAVLink(None)
        while True:
            data = await loop.sock_recv(self.sock, 65536)
            self.datagrams.append(data)
            for msg in parser.parse_buffer(data) or []:
                self.messages.append(msg)
                if (self.codec.system_id < 200 and msg.get_srcSystem() == 255
                        and msg.get_type() in ("COMMAND_LONG", "COMMAND_INT")):
                    self.send(M.MAVLink_command_ack_message(msg.command,
                                                           M.MAV_RESULT_ACCEPTED))

    def got(self, pred: Any) -> list[Any]:
        return [m for m in self.messages if pred(m)]


def _vehicle_heartbeat(mode: int = 15) -> Any:
    return M.MAVLink_heartbeat_message(
        M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
        M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED, mode,
        M.MAV_STATE_ACTIVE, 3)


def _daemon(tmp_path: Path, *, links: int, forward: str, vehicles: tuple[int, ...],
            **changes: Any) -> GcsDaemon:
    settings = load_settings(None)
    gcs = dataclasses.replace(gcs_settings(settings), mavlink=("udpin:127.0.0.1:0",) * links,
                              forward=(forward,), vehicles=vehicles, wait_for_camera=False,
                              **changes)
    return GcsDaemon(load_map(settings.map), settings.planner, gcs,
                     tlog_path=tmp_path / "gcs.tlog")


def _address(link_address: Any) -> tuple[str, int]:
    host, port = tuple(link_address)[:2]
    return str(host), int(port)


def test_signed_frames_pass_both_ways_byte_for_byte_and_the_peer_is_not_a_vehicle(
        tmp_path: Path) -> None:
    key = key_from_passphrase(PASSPHRASE)
    key_file = tmp_path / "signing.key"
    key_file.write_text(PASSPHRASE + "\n", encoding="utf-8")
    vehicle, peer = _Endpoint(1, key=key), _Endpoint(254, key=key, link_id=1)
    unsigned_peer = MavlinkCodec(system_id=254, component_id=190)

    async def run() -> dict[str, Any]:
        async with _daemon(tmp_path, links=1, forward=f"udpout:127.0.0.1:{peer.port}",
                           vehicles=(1,),
                           signing=SigningSettings(key_file=str(key_file))) as daemon:
            vehicle.to = _address(daemon.local_addresses[0])
            peer.to = _address(daemon._forwards[0].local_address)
            tasks = [asyncio.create_task(e.serve()) for e in (vehicle, peer)]
            try:
                sent = [vehicle.send(_vehicle_heartbeat()) for _ in range(3)]
                await until(lambda: len(set(sent) & set(peer.datagrams)) == 3,
                            "the vehicle's signed frames at the peer")
                # The peer's signed command reaches the vehicle unchanged; an unsigned one
                # (no key) is refused by the daemon as on its vehicle links.
                peer.send_raw(unsigned_peer.encode(_command(1, *FORCE_DISARM[:1], 0.0,
                                                            FORCE_DISARM[2]), now_us=1))
                heartbeat = peer.send(GCS_HEARTBEAT)
                command = peer.send(_command(1, M.MAV_CMD_DO_SET_MODE, 1.0, 5.0))
                await until(lambda: command in vehicle.datagrams, "the command at the vehicle")
                assert heartbeat in vehicle.datagrams
                assert not vehicle.got(lambda m: m.get_type() == "COMMAND_LONG"
                                       and m.command == FORCE_DISARM[0])
                assert set(daemon.station.fleet.vehicles) == {1}  # 254 is no vehicle
                return daemon.status()["counters"]
            finally:
                for task in tasks:
                    task.cancel()

    with vehicle.sock, peer.sock:
        counters = asyncio.run(run())
    assert counters["forward_refused_by_reason"] == {"unsigned": 1}
    assert counters["forward_packets_in"] == 2 and counters["forward_packets_out"] >= 3
    assert counters["packets_rejected"] == 0  # the peer's refusals are not the vehicles'
    logged = [(r.message.get_srcSystem(), r.message.get_type())
              for r in read_tlog(tmp_path / "gcs.tlog")]
    assert (254, "HEARTBEAT") in logged and (254, "COMMAND_LONG") in logged


def test_a_peer_s_frames_are_routed_by_target_and_what_it_may_not_send_is_counted(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="persense.gcs")
    v1, v2, peer = _Endpoint(1), _Endpoint(2), _Endpoint(254)
    as_daemon, as_vehicle = MavlinkCodec(system_id=255), MavlinkCodec(system_id=1)

    async def run() -> tuple[dict[str, Any], list[bytes]]:
        async with _daemon(tmp_path, links=2, forward=f"udpout:127.0.0.1:{peer.port}",
                           vehicles=(1, 2)) as daemon:
            v1.to, v2.to = (_address(a) for a in daemon.local_addresses)
            peer.to = _address(daemon._forwards[0].local_address)
            tasks = [asyncio.create_task(e.serve()) for e in (v1, v2, peer)]
            try:
                for v in (v1, v2):
                    v.send(_vehicle_heartbeat())
                await until(lambda: {m.get_srcSystem() for m in peer.messages} == {1, 2},
                            "both vehicles at the peer")
                to_2 = peer.send(_command(2, M.MAV_CMD_DO_SET_MODE, 1.0, 5.0))
                broadcast = peer.send(GCS_HEARTBEAT)
                disarm = _command(1, FORCE_DISARM[0], FORCE_DISARM[1], FORCE_DISARM[2])
                for _ in range(2):
                    peer.send_raw(as_daemon.encode(disarm, now_us=1))  # the daemon's id
                peer.send_raw(as_vehicle.encode(_command(2, FORCE_DISARM[0], 0.0,
                                                         FORCE_DISARM[2]), now_us=1))
                peer.send(_command(7))  # a system heard on no vehicle link
                marks = [peer.send(M.MAVLink_param_request_list_message(s, 1)) for s in (1, 2)]
                await until(lambda: marks[0] in v1.datagrams and marks[1] in v2.datagrams,
                            "the last frames at their vehicles")
                assert set(daemon.station.fleet.vehicles) == {1, 2}
                return daemon.status()["counters"], [to_2, broadcast, *marks]
            finally:
                for task in tasks:
                    task.cancel()

    with v1.sock, v2.sock, peer.sock:
        counters, (to_2, broadcast, mark_1, mark_2) = asyncio.run(run())
    routed = {to_2, broadcast, mark_1, mark_2}
    assert [d for d in v1.datagrams if d in routed] == [broadcast, mark_1]
    assert [d for d in v2.datagrams if d in routed] == [to_2, broadcast, mark_2]
    for v in (v1, v2):
        assert not v.got(lambda m: m.get_type() == "COMMAND_LONG"
                         and m.command == FORCE_DISARM[0])
    assert counters["forward_refused_by_reason"] == {
        "own_system_id": 2, "vehicle_system_id": 1, "unknown_target": 1}
    assert counters["forward_packets_in"] == 4
    advice = [r.getMessage() for r in caplog.records if "system id 255" in r.getMessage()]
    assert len(advice) == 1 and "254" in advice[0]


async def _guide(daemon: GcsDaemon, plane: LoopbackPlane, steps: int) -> None:
    """The daemon cued at the fence's centre, and ``plane`` flying there in GUIDED for
    ``steps`` planning steps of 1 s of its clock."""
    cx, cy = daemon.station.fence.centroid
    lat, lon, _ = daemon.station.city.origin.to_geodetic(cx, cy, 0.0)
    daemon.operator(json.dumps({"cmd": "cue", "lat": float(lat), "lon": float(lon)}))
    c = daemon.station.counters
    for k in range(1, steps + 1):
        plane.state(float(k), cx, cy, 100.0)
        await until(lambda: c.steps == k, f"planned step {k}")  # noqa: B023


def test_a_dead_peer_does_not_stop_guidance(tmp_path: Path,
                                            caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="persense.gcs")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        dead = int(s.getsockname()[1])  # closed again: nobody listens there

    async def run() -> tuple[set[int], dict[str, Any]]:
        async with _daemon(tmp_path, links=1, forward=f"udpout:127.0.0.1:{dead}",
                           vehicles=(1,)) as daemon:
            plane = LoopbackPlane(daemon, 1)
            serving = asyncio.create_task(plane.serve())
            try:
                await _guide(daemon, plane, 5)
                await until(lambda: 5000 in plane.times("SET_ATTITUDE_TARGET"),
                            "the last step's setpoint")
                await asyncio.sleep(0.2)  # a watchdog period: the send errors noticed
                return plane.times("SET_ATTITUDE_TARGET"), daemon.status()
            finally:
                serving.cancel()
                plane.sock.close()

    times, status = asyncio.run(run())
    jsonschema.validate(status, json.loads(SCHEMA.read_text(encoding="utf-8")))
    counters = status["counters"]
    assert {1000, 2000, 3000, 4000, 5000} <= times
    assert counters["forward_send_errors"] > 0
    warned = [r for r in caplog.records if "cannot reach the peer" in r.getMessage()]
    assert len(warned) == 1


def test_a_flooding_peer_is_held_to_its_rate_and_the_vehicle_is_guided_on(
        tmp_path: Path) -> None:
    peer = _Endpoint(254)
    rate = 20.0

    async def run() -> tuple[set[int], int, float, dict[str, Any]]:
        async with _daemon(tmp_path, links=1, forward=f"udpout:127.0.0.1:{peer.port}",
                           vehicles=(1,), forward_rate=rate) as daemon:
            peer.to = _address(daemon._forwards[0].local_address)
            plane = LoopbackPlane(daemon, 1)
            serving = asyncio.create_task(plane.serve())
            frame = peer.codec.encode(GCS_HEARTBEAT, now_us=1)
            sent = 0

            async def flood() -> None:
                nonlocal sent
                while True:
                    for _ in range(200):
                        with contextlib.suppress(BlockingIOError):  # a full buffer
                            peer.send_raw(frame)
                            sent += 1
                    await asyncio.sleep(0)

            flooding = asyncio.create_task(flood())
            started = time.monotonic()
            try:
                await _guide(daemon, plane, 4)
                await until(lambda: 4000 in plane.times("SET_ATTITUDE_TARGET"),
                            "the last step's setpoint")
            finally:
                flooding.cancel()
            elapsed = time.monotonic() - started
            await asyncio.sleep(0.2)
            try:
                got = len([m for m in plane.received if m.get_srcSystem() == 254])
                return plane.times("SET_ATTITUDE_TARGET"), got, elapsed, {
                    **daemon.status()["counters"], "sent": sent}
            finally:
                serving.cancel()
                plane.sock.close()

    with peer.sock:
        times, got, elapsed, counters = asyncio.run(run())
    assert {1000, 2000, 3000, 4000} <= times
    # At most a second's burst and the rate over the flood: the rest dropped and counted.
    assert 0 < got <= rate * (elapsed + 1.0) + rate
    refused = counters["forward_refused_by_reason"]
    assert refused.get("rate_limited", 0) + refused.get("overflow", 0) > 0
    assert counters["sent"] > 10 * got
