"""MQTT: detections in, operator commands in, retained status out, with a real mosquitto."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import socket
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import aiomqtt
import jsonschema
import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from gcs.daemon import GcsDaemon
from gcs.settings import load_map, load_settings
from sim_bridge.closed_loop_run import (
    ClosedLoopSpec,
    gcs_command,
    read_truth_log,
    run_closed_loop,
    sim_command,
    write_scenario_record,
)
from tests.gcs.waiting import broker_settings, stop_processes, until

ROOT = Path(__file__).resolve().parents[2]
SCHEMAS = ROOT / "docs" / "schemas"
WAIT_S = 20.0


def _schema(name: str) -> dict[str, Any]:
    return dict(json.loads((SCHEMAS / name).read_text(encoding="utf-8")))


def test_detections_over_mqtt_drive_the_track(tmp_path: Path,
                                              mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    config = tmp_path / "mqtt.yaml"
    # The simulator's default topic is the daemon's default subscription.
    config.write_text("gcs:\n  detection_sources: [mqtt]\n", encoding="utf-8")
    broker = f"{host}:{port}"
    spec = ClosedLoopSpec(seed=2, duration=40.0, config=str(config),
                          extra_gcs=("--mqtt", broker), extra_sim=("--mqtt", broker))
    result = asyncio.run(run_closed_loop(spec, tmp_path / "out", timeout_s=120.0))
    counters = result.final_status["counters"]
    assert counters["detections_mqtt"] > 10
    # CAMERA_TRACKING_GEO_STATUS still arrives, but only MQTT feeds the estimator.
    assert counters["detections_mavlink"] > 0
    assert counters["detections_accepted"] <= counters["detections_mqtt"]
    assert counters["detections_accepted"] > 10
    assert result.visibility > 0.0


async def _status_until(client: aiomqtt.Client, pred: Callable[[dict[str, Any]], bool],
                        ) -> dict[str, Any]:
    async with asyncio.timeout(WAIT_S):
        async for message in client.messages:
            assert isinstance(message.payload, bytes | bytearray)
            doc: dict[str, Any] = json.loads(message.payload)
            if pred(doc):
                return doc
    raise AssertionError("unreachable")


def _modes(doc: dict[str, Any]) -> set[int]:
    return {u["mode"] for u in doc["uavs"]}


@contextlib.asynccontextmanager
async def _daemon_and_simulator(tmp_path: Path, spec: ClosedLoopSpec, broker: str,
                                *, sim_links: tuple[str, ...] = ()) -> AsyncIterator[None]:
    """``persense gcs`` (udpin, MQTT at ``broker``) and ``persense sim`` sending to it, as
    two processes, stopped (SIGTERM, then SIGKILL) on the way out. ``sim_links``: more
    ``--mavlink`` links of the simulator's."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    ready = tmp_path / "ready.json"
    procs: list[asyncio.subprocess.Process] = []
    with contextlib.ExitStack() as logs:
        gcs_log = logs.enter_context((tmp_path / "gcs.log").open("wb"))
        sim_log = logs.enter_context((tmp_path / "sim.log").open("wb"))
        try:
            gcs = await asyncio.create_subprocess_exec(
                *gcs_command(spec, mavlink="udpin:127.0.0.1:0", tlog=tmp_path / "g.tlog",
                             ready=ready,
                             record=write_scenario_record(spec, tmp_path / "record.json")),
                "--mqtt", broker,
                stderr=gcs_log, env=env)
            procs.append(gcs)
            async with asyncio.timeout(WAIT_S):
                while not ready.exists():
                    await asyncio.sleep(0.05)
            udp = json.loads(ready.read_text())["mavlink"][0][1]
            extra = [arg for link in sim_links for arg in ("--mavlink", link)]
            sim = await asyncio.create_subprocess_exec(
                *sim_command(spec, mavlink=f"udpout:127.0.0.1:{udp}",
                             truth_log=tmp_path / "truth.csv"), *extra,
                stderr=sim_log, env=env)
            procs.append(sim)
            yield
        finally:
            await stop_processes(*procs)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_operator_pause_resume_level_and_retained_status(
        tmp_path: Path, mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    config = tmp_path / "rt.yaml"
    config.write_text("gcs:\n  wait_for_camera: false\n", encoding="utf-8")
    spec = ClosedLoopSpec(seed=2, duration=200.0, config=str(config), lockstep=False,
                          speed=4.0)

    async def main() -> None:
        async with _daemon_and_simulator(tmp_path, spec, f"{host}:{port}"):
            async with aiomqtt.Client(hostname=host, port=port) as client:
                await client.subscribe("persense/status")
                doc = await _status_until(client, lambda d: len(d["uavs"]) == 2
                                          and _modes(d) == {15} and d["track"] is not None)
                jsonschema.validate(doc, _schema("status.schema.json"))
                await client.publish("persense/cmd", json.dumps({"cmd": "pause"}))
                doc = await _status_until(client, lambda d: d["paused"] and _modes(d) == {12})
                await client.publish("persense/cmd", json.dumps({"cmd": "resume"}))
                await _status_until(client, lambda d: not d["paused"] and _modes(d) == {15})
                await client.publish("persense/cmd", json.dumps({"cmd": "level",
                                                                 "level": "road"}))
                await _status_until(client, lambda d: d["level"] == "road")
            # A client that connects later gets the retained status at once.
            async with aiomqtt.Client(hostname=host, port=port) as late:
                await late.subscribe("persense/status")
                doc = await _status_until(late, lambda d: True)
                assert doc["level"] == "road"

    asyncio.run(main())


def _mode_of(doc: dict[str, Any]) -> dict[int, tuple[int, str | None]]:
    return {u["sysid"]: (u["mode"], u["held"]) for u in doc["uavs"]}


def test_a_vehicle_a_pilot_takes_is_left_to_them_until_handed_back_alone(
        tmp_path: Path, mosquitto: tuple[str, int]) -> None:
    """A second ground station switches UAV 1 to RTL; the daemon leaves it there and guides
    UAV 2 on, and a pause of every UAV loiters UAV 2 alone; `resume` for vehicle 1 alone
    hands it back, UAV 2 never leaving GUIDED but for the pause. A pause of UAV 2 alone then
    leaves UAV 1 guided, and another controller's GUIDED does not end that pause."""
    host, port = mosquitto
    config = tmp_path / "rt.yaml"
    config.write_text("gcs:\n  wait_for_camera: false\n", encoding="utf-8")
    spec = ClosedLoopSpec(seed=2, duration=200.0, config=str(config), lockstep=False,
                          speed=4.0)
    pilot_port = _free_udp_port()
    seen: list[dict[int, tuple[int, str | None]]] = []

    async def status(client: aiomqtt.Client, pred: Callable[[dict[str, Any]], bool]
                     ) -> dict[str, Any]:
        def record(doc: dict[str, Any]) -> bool:
            seen.append(_mode_of(doc))
            return pred(doc)
        return await _status_until(client, record)

    def pilot_sets(sysid: int, mode: int) -> None:
        pilot = mavutil.mavlink_connection(f"udpout:127.0.0.1:{pilot_port}",
                                           source_system=200, source_component=190)
        try:
            pilot.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                     M.MAV_STATE_ACTIVE)
            pilot.mav.command_long_send(sysid, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                        M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode,
                                        0, 0, 0, 0, 0)
        finally:
            pilot.close()

    async def main() -> None:
        async with (_daemon_and_simulator(tmp_path, spec, f"{host}:{port}",
                                          sim_links=(f"udpin:127.0.0.1:{pilot_port}",)),
                    aiomqtt.Client(hostname=host, port=port) as client):
            await client.subscribe("persense/status")
            await status(client, lambda d: _mode_of(d) == {1: (15, None), 2: (15, None)})
            seen.clear()  # from here on, UAV 2 stays guided but for the pause
            pilot_sets(1, 11)  # RTL
            doc = await status(client, lambda d: _mode_of(d)[1] == (11, "pilot"))
            steps = doc["counters"]["steps"]
            assert doc["counters"]["vehicles_taken"] == 1
            # Left alone: ten more planning steps, and UAV 1 is still the pilot's.
            doc = await status(client, lambda d: d["counters"]["steps"] >= steps + 10)
            assert _mode_of(doc) == {1: (11, "pilot"), 2: (15, None)}
            # A pause of every UAV loiters the daemon's own, not the pilot's.
            await client.publish("persense/cmd", json.dumps({"cmd": "pause"}))
            doc = await status(client, lambda d: d["paused"] and _mode_of(d)[2][0] == 12)
            assert _mode_of(doc)[1] == (11, "pilot")
            # Until the operator's resume, UAV 1 stayed the pilot's (the status published
            # at once after the resume may show it handed back and not yet in GUIDED).
            assert all(modes[1] == (11, "pilot") for modes in seen[1:])
            await client.publish("persense/cmd", json.dumps({"cmd": "resume"}))
            await status(client, lambda d: _mode_of(d) == {1: (15, None), 2: (15, None)})
            seen.clear()
            pilot_sets(1, 11)
            await status(client, lambda d: _mode_of(d)[1] == (11, "pilot"))
            await client.publish("persense/cmd", json.dumps({"cmd": "resume",
                                                             "vehicle": 1}))
            await status(client, lambda d: _mode_of(d) == {1: (15, None), 2: (15, None)})
            assert all(modes[2] == (15, None) for modes in seen)
            await client.publish("persense/cmd", json.dumps({"cmd": "pause",
                                                             "vehicle": 2}))
            doc = await status(client, lambda d: _mode_of(d)[2] == (12, "operator"))
            assert _mode_of(doc)[1] == (15, None) and not doc["paused"]
            pilot_sets(2, 15)  # someone else's GUIDED does not end the operator's pause
            doc = await status(client, lambda d: _mode_of(d)[2][0] == 15)
            assert _mode_of(doc)[2] == (15, "operator")
            await client.publish("persense/cmd", json.dumps({"cmd": "resume"}))
            await status(client, lambda d: _mode_of(d) == {1: (15, None), 2: (15, None)})

    asyncio.run(main())


async def _until(pred: Callable[[], bool]) -> None:
    await until(pred, timeout=WAIT_S)


def test_no_payload_stops_the_daemon_and_retained_commands_are_ignored(
        tmp_path: Path, mosquitto: tuple[str, int], caplog: pytest.LogCaptureFixture) -> None:
    host, port = mosquitto
    settings, gcs = broker_settings(host, port)
    city = load_map(settings.map)
    x0, y0, x1, y1 = city.extent
    lat, lon, _ = city.origin.to_geodetic((x0 + x1) / 2, (y0 + y1) / 2, 0.0)
    caplog.set_level(logging.INFO, logger="persense.gcs")

    async def main() -> None:
        async with aiomqtt.Client(hostname=host, port=port) as client:
            # An old pause the broker keeps and hands to every (re)connecting subscriber.
            await client.publish("persense/cmd", json.dumps({"cmd": "pause"}), qos=1,
                                 retain=True)
        async with GcsDaemon(city, settings.planner, gcs, tlog_path=tmp_path / "g.tlog"
                             ) as daemon:
            await _until(lambda: daemon.station.counters.operator_retained == 1)
            assert not daemon.station.paused
            async with aiomqtt.Client(hostname=host, port=port) as client:
                for hostile in ({"sigma": 1e200}, {"sigma": 1e308}, {"vn": 1e200},
                                {"ve": 60.0, "vn": 0.0}):
                    await client.publish("persense/cmd", json.dumps(
                        {"cmd": "cue", "lat": lat, "lon": lon, **hostile}), qos=1)
                await client.publish("persense/cmd", json.dumps(
                    {"cmd": "cue", "lat": lat, "lon": lon, "vn": 3.0, "sigma": 20.0}), qos=1)
                c = daemon.station.counters
                await _until(lambda: c.operator_commands + c.operator_rejected == 5)
            assert (c.operator_rejected, c.operator_commands, c.mqtt_errors) == (4, 1, 0)
            tracker = daemon.station.session.tracker
            assert tracker.initialised and tracker.velocity[1] == 3.0
            # The accepted cue is logged, like every other accepted command.
            assert sum("operator cue at" in r.getMessage() for r in caplog.records) == 1
            assert daemon.status()["counters"]["operator_retained"] == 1
            assert not daemon.station.paused

    asyncio.run(main())


def _phantom_doc(lat: float, lon: float, sysid: int, target_id: int = 1) -> str:
    """A detection stamped 0.3 s ago on the wall clock, which a real-time (speed 1)
    simulator's vehicles' Unix clock follows."""
    return json.dumps({"target_id": target_id, "time_unix_us": time.time_ns() // 1000 - 300_000,
                       "lat": lat, "lon": lon, "h_acc": 3.0, "source": {"sysid": sysid}})


def test_a_phantom_at_5_hz_far_from_the_target_does_not_move_the_track(
        tmp_path: Path, mosquitto: tuple[str, int]) -> None:
    # A compromised vision pipeline: detections at 5 Hz, 900 m from the target, claiming
    # UAV 1 and UAV 2 in turn, beside the UAVs' own CAMERA_TRACKING_GEO_STATUS; and some of
    # another target. The track must stay on the real target.
    host, port = mosquitto
    config = tmp_path / "phantom.yaml"
    config.write_text("gcs:\n  detection_sources: [mavlink, mqtt]\n  wait_for_camera: false\n",
                      encoding="utf-8")
    spec = ClosedLoopSpec(seed=2, duration=45.0, config=str(config), lockstep=False,
                          speed=1.0, extra_gcs=("--mqtt", f"{host}:{port}"))
    city = load_map(load_settings(None).map)
    phantom_xy = (0.0, 900.0)
    lat, lon, _ = city.origin.to_geodetic(*phantom_xy, 0.0)
    sent = {"phantom": 0, "other": 0}

    async def phantom(_udp_port: int) -> None:
        async with aiomqtt.Client(hostname=host, port=port) as client:
            for k in range(40 * 5):  # 40 s at 5 Hz
                await client.publish("persense/detections/1", _phantom_doc(lat, lon, 1 + k % 2))
                sent["phantom"] += 1
                if k % 5 == 0:
                    await client.publish("persense/detections/2",
                                         _phantom_doc(lat, lon, 1, target_id=2))
                    await client.publish("persense/detections/1",
                                         _phantom_doc(lat, lon, 1, target_id=2))
                    sent["other"] += 2
                await asyncio.sleep(0.2)

    result = asyncio.run(run_closed_loop(spec, tmp_path / "out", timeout_s=180.0,
                                         during=phantom))
    status = result.final_status
    counters = status["counters"]
    truth = read_truth_log(result.truth_log)
    target = np.column_stack([truth["target_x"], truth["target_y"]])
    assert np.hypot(*(target - phantom_xy).T).min() > 600.0  # the phantom is far from it
    # The track is on the target, far from the phantom, and the UAVs kept seeing it.
    track = status["track"]
    k = int(np.argmin(np.abs(truth["t"] - track["t"])))
    assert math.hypot(track["x"] - target[k, 0], track["y"] - target[k, 1]) < 50.0
    assert math.hypot(track["x"] - phantom_xy[0], track["y"] - phantom_xy[1]) > 600.0
    assert result.visibility > 0.5
    # The phantom's detections passed validation and reached the track estimator, which
    # refused every one (outside the gate, or older than the track); every detection
    # accepted was a camera's own report, and the track was never re-initialised.
    assert counters["detections_mqtt"] > 100
    rejected = counters["detections_rejected"]
    # (A phantom whose time falls on a camera frame's millisecond, claiming that camera, is
    # the same sighting: the camera's report is fused and the phantom counted a duplicate.)
    tracked = rejected["gated"] + rejected["stale"]
    assert tracked <= counters["detections_mqtt"]
    assert tracked + counters["detections_duplicate"] >= counters["detections_mqtt"]
    assert rejected["gated"] > 100
    assert counters["detections_accepted"] == counters["detections_mavlink"]
    assert counters["track_resets"] == 0
    assert counters["mqtt_rejected"]["other_target"] == sent["other"]


def test_a_sighting_that_comes_both_ways_is_fused_once(
        tmp_path: Path, mosquitto: tuple[str, int]) -> None:
    # persense sim --mqtt sends each sighting as CAMERA_TRACKING_GEO_STATUS and over MQTT.
    host, port = mosquitto
    broker = f"{host}:{port}"
    runs = {}
    for name, sources in (("shipped", None), ("both", "[mavlink, mqtt]")):
        config = ROOT / "configs" / "gcs.yaml"
        if sources is not None:
            config = tmp_path / f"{name}.yaml"
            config.write_text(f"gcs:\n  detection_sources: {sources}\n", encoding="utf-8")
        spec = ClosedLoopSpec(seed=2, duration=30.0, config=str(config),
                              extra_gcs=("--mqtt", broker), extra_sim=("--mqtt", broker))
        runs[name] = asyncio.run(run_closed_loop(spec, tmp_path / name, timeout_s=120.0))
    for name, result in runs.items():
        c = result.final_status["counters"]
        assert c["detections_mavlink"] > 10, name
        # Each sighting fused once: no more accepted than the cameras reported.
        assert c["detections_accepted"] <= c["detections_mavlink"], (name, c)
    # The shipped configuration fuses the cameras' MAVLink reports only.
    assert runs["shipped"].final_status["counters"]["detections_mqtt"] == 0
    both = runs["both"].final_status["counters"]
    assert both["detections_mqtt"] > 10
    assert both["detections_duplicate"] > 10
    assert both["detections_duplicate"] == min(both["detections_mqtt"],
                                               both["detections_mavlink"])
    log = (tmp_path / "both" / "gcs.log").read_text()
    assert log.count("came by mavlink and by mqtt") == 1
    assert runs["shipped"].final_status["counters"]["detections_duplicate"] == 0


def test_an_empty_message_clearing_a_retained_command_is_ignored(
        tmp_path: Path, mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    settings, gcs = broker_settings(host, port)
    city = load_map(settings.map)

    async def main() -> None:
        async with GcsDaemon(city, settings.planner, gcs, tlog_path=tmp_path / "g.tlog"
                             ) as daemon:
            c = daemon.station.counters
            await _until(lambda: c.mqtt_connects == 1)
            async with aiomqtt.Client(hostname=host, port=port) as client:
                # The docs' advice for a command published with retain: clear it with an
                # empty retained message (MQTT 3.1.1 section 3.3.1.3).
                await client.publish("persense/cmd", json.dumps({"cmd": "level",
                                                                 "level": "road"}),
                                     qos=1, retain=True)
                await client.publish("persense/cmd", b"", qos=1, retain=True)
                await client.publish("persense/detections/1", b"", qos=1)
                await client.publish("persense/cmd", json.dumps({"cmd": "resume"}), qos=1)
            await _until(lambda: c.operator_commands == 2)
            assert c.mqtt_cleared == 2
            assert (c.operator_rejected, c.mqtt_rejected, c.mqtt_errors) == (0, {}, 0)
            assert daemon.station.session.config.prediction.level == "road"

    asyncio.run(main())
