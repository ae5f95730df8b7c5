"""PX4 OFFBOARD profile, fault schedule, signing and MQTT detections, over real sockets."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from pathlib import Path

import jsonschema
import pytest

from gcs.mavlink import SigningConfig, key_from_passphrase
from gcs.mavlink import dialect as M
from planner.errors import ConfigError
from sim_bridge.faults import Fault, FaultKind, FaultSchedule, parse_fault_schedule
from sim_bridge.mavlink_vehicle import PX4_HOLD, PX4_OFFBOARD, Autopilot
from sim_bridge.simulator import SimConfig

from .conftest import SimHarness

Make = Callable[..., SimHarness]
SCHEMA = Path(__file__).parents[2] / "docs" / "schemas" / "detection.schema.json"


def _px4_setpoint(h: SimHarness) -> None:
    h.send(M.MAVLink_set_position_target_global_int_message(
        0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, 0, 0, 100.0,
        0, 0, 0, 0, 0, 0, 0, 0))


def test_px4_offboard_needs_a_stream_and_is_left_when_it_stops(harness: Make) -> None:
    h = harness(SimConfig(n_uavs=1, autopilot=Autopilot.PX4), speed=2.0)
    hb = h.wait_for(h.of("HEARTBEAT"))
    assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.custom_mode == PX4_HOLD
    offboard = (M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
    assert h.command_long(*offboard) == M.MAV_RESULT_TEMPORARILY_REJECTED
    for _ in range(12):  # ~1.2 s of simulated time at 5 Hz simulated
        _px4_setpoint(h)
        h.collect(lambda m: False, 0.1)
    assert h.command_long(*offboard) == M.MAV_RESULT_ACCEPTED
    in_offboard = []
    for _ in range(20):  # keep streaming until a HEARTBEAT reports OFFBOARD
        _px4_setpoint(h)
        in_offboard += h.collect(lambda m: h.of("HEARTBEAT")(m)
                                 and m.custom_mode == PX4_OFFBOARD, 0.1)
    assert in_offboard
    # Setpoints stop: the vehicle falls back to Hold.
    h.wait_mode(PX4_HOLD)


def test_fault_schedule_camera_off_and_unresponsive(harness: Make) -> None:
    faults = FaultSchedule((
        Fault(start=0.0, duration=1e6, fault=FaultKind.CAMERA_OFF, uav=0),
        Fault(start=0.0, duration=1e6, fault=FaultKind.UNRESPONSIVE, uav=1),
    ))
    h = harness(SimConfig(n_uavs=2, lockstep=False), faults=faults, speed=20.0)
    got = h.collect(lambda m: m.get_type() == "CAMERA_TRACKING_GEO_STATUS", 1.5)
    assert got and {m.get_srcSystem() for m in got} == {2}
    assert h.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, sysid=1) == M.MAV_RESULT_ACCEPTED
    with pytest.raises(AssertionError, match="timed out"):
        h.send(M.MAVLink_command_long_message(2, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                              1, 0, 0, 0, 0, 0, 0))
        h.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == 2, 1.0)
    assert h.wait_for(h.of("HEARTBEAT", 2))  # its telemetry still flows


def test_fault_schedule_parsing_names_the_bad_field() -> None:
    ok = parse_fault_schedule({"faults": [
        {"start": 1, "duration": 2, "uav": 0, "fault": "link_down", "direction": "uplink"},
        {"start": 5, "duration": 1, "fault": "pause"}]}, n_uavs=1)
    assert ok.link_down(0, ok.faults[0].direction, 2.0) and ok.pause_starting(5, 6)
    with pytest.raises(ConfigError, match=r"faults\[0\]\.uav"):
        parse_fault_schedule({"faults": [{"start": 0, "duration": 1, "uav": 3,
                                          "fault": "camera_off"}]}, n_uavs=2)


def test_signing_acts_only_on_messages_signed_with_the_key(harness: Make) -> None:
    key = key_from_passphrase("persense test")
    h = harness(SimConfig(n_uavs=1), signing=SigningConfig(key=key),
                client_signing=SigningConfig(key=key))
    assert h.wait_for(h.of("HEARTBEAT"))  # the client accepts only signed packets
    assert h.rejected == 0
    assert h.set_mode(15) == M.MAV_RESULT_ACCEPTED
    before = h.output.rejected
    wrong = SigningConfig(key=key_from_passphrase("not the key"))
    from gcs.mavlink import MavlinkCodec
    for codec in (MavlinkCodec(system_id=255, component_id=190),
                  MavlinkCodec(system_id=255, component_id=190, signing=wrong)):
        frame = codec.encode(M.MAVLink_command_long_message(
            1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 12, 0, 0, 0, 0, 0), now_us=h.now_us())
        h.sock.sendto(frame, h.peer)
    h.collect(lambda m: False, 0.5)
    assert h.output.rejected == before + 2
    assert h.wait_for(h.of("HEARTBEAT")).custom_mode == 15  # unchanged


def test_mqtt_detections_follow_the_schema(harness: Make,
                                           mosquitto: tuple[str, int]) -> None:
    import aiomqtt

    schema = json.loads(SCHEMA.read_text())
    docs: list[dict[str, object]] = []

    async def subscribe(ready: asyncio.Event) -> None:
        async with aiomqtt.Client(hostname=mosquitto[0], port=mosquitto[1]) as client:
            await client.subscribe("persense/detections/1")  # the default topic
            ready.set()
            async with asyncio.timeout(10):
                async for message in client.messages:
                    docs.append(json.loads(bytes(message.payload)))
                    if len(docs) >= 3:
                        return

    async def main() -> None:
        ready = asyncio.Event()
        task = asyncio.create_task(subscribe(ready))
        await ready.wait()
        harness(SimConfig(n_uavs=2), speed=20.0, mqtt=mosquitto)
        await task

    asyncio.run(main())
    for doc in docs:
        jsonschema.validate(doc, schema)
        assert doc["source"]["sysid"] in (1, 2)  # type: ignore[index]
