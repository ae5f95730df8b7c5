"""MQTT: detections in, operator commands in, retained status out, with a real mosquitto."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
import socket
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import aiomqtt
import jsonschema
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from gcs.closed_loop_run import ClosedLoopSpec, gcs_command, run_closed_loop, sim_command
from gcs.daemon import GcsDaemon
from gcs.settings import load_map
from tests.gcs.waiting import broker_settings, until

SCHEMAS = Path(__file__).resolve().parents[2] / "docs" / "schemas"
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
                             ready=ready), "--mqtt", broker,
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
            for proc in procs:
                if proc.returncode is None:
                    with contextlib.suppress(ProcessLookupError):
                        proc.send_signal(signal.SIGTERM)
            for proc in procs:
                try:
                    async with asyncio.timeout(10.0):
                        await proc.wait()
                except TimeoutError:
                    proc.kill()
                    await proc.wait()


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
    """A second ground station switches UAV 1 to LOITER; the daemon leaves it there and
    guides UAV 2 on; `resume` for vehicle 1 alone hands it back, UAV 2 never leaving GUIDED.
    A pause of UAV 2 alone then leaves UAV 1 guided."""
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

    async def main() -> None:
        async with (_daemon_and_simulator(tmp_path, spec, f"{host}:{port}",
                                          sim_links=(f"udpin:127.0.0.1:{pilot_port}",)),
                    aiomqtt.Client(hostname=host, port=port) as client):
            await client.subscribe("persense/status")
            await status(client, lambda d: _mode_of(d) == {1: (15, None), 2: (15, None)})
            seen.clear()  # from here on, UAV 2 must stay guided until its own pause
            pilot = mavutil.mavlink_connection(f"udpout:127.0.0.1:{pilot_port}",
                                               source_system=200, source_component=190)
            try:
                pilot.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                         M.MAV_STATE_ACTIVE)
                pilot.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 12,
                                            0, 0, 0, 0, 0)
            finally:
                pilot.close()
            doc = await status(client, lambda d: _mode_of(d)[1] == (12, "pilot"))
            steps = doc["counters"]["steps"]
            assert doc["counters"]["vehicles_taken"] == 1
            # Left alone: ten more planning steps, and UAV 1 is still the pilot's.
            doc = await status(client, lambda d: d["counters"]["steps"] >= steps + 10)
            assert _mode_of(doc) == {1: (12, "pilot"), 2: (15, None)}
            await client.publish("persense/cmd", json.dumps({"cmd": "resume",
                                                             "vehicle": 1}))
            await status(client, lambda d: _mode_of(d) == {1: (15, None), 2: (15, None)})
            assert all(modes[2] == (15, None) for modes in seen)
            await client.publish("persense/cmd", json.dumps({"cmd": "pause",
                                                             "vehicle": 2}))
            doc = await status(client, lambda d: _mode_of(d)[2] == (12, "operator"))
            assert _mode_of(doc)[1] == (15, None) and not doc["paused"]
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
            await _until(lambda: daemon.counters.operator_retained == 1)
            assert not daemon.paused
            async with aiomqtt.Client(hostname=host, port=port) as client:
                for hostile in ({"sigma": 1e200}, {"sigma": 1e308}, {"vn": 1e200},
                                {"ve": 60.0, "vn": 0.0}):
                    await client.publish("persense/cmd", json.dumps(
                        {"cmd": "cue", "lat": lat, "lon": lon, **hostile}), qos=1)
                await client.publish("persense/cmd", json.dumps(
                    {"cmd": "cue", "lat": lat, "lon": lon, "vn": 3.0, "sigma": 20.0}), qos=1)
                c = daemon.counters
                await _until(lambda: c.operator_commands + c.operator_rejected == 5)
            assert (c.operator_rejected, c.operator_commands, c.mqtt_errors) == (4, 1, 0)
            tracker = daemon.session.tracker
            assert tracker.initialised and tracker.velocity[1] == 3.0
            # The accepted cue is logged, like every other accepted command.
            assert sum("operator cue at" in r.getMessage() for r in caplog.records) == 1
            assert daemon.status()["counters"]["operator_retained"] == 1
            assert not daemon.paused

    asyncio.run(main())
