"""MQTT: detections in, operator commands in, retained status out, with a real mosquitto."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import aiomqtt
import jsonschema
import pytest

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


def test_operator_pause_resume_level_and_retained_status(
        tmp_path: Path, mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    config = tmp_path / "rt.yaml"
    config.write_text("gcs:\n  wait_for_camera: false\n", encoding="utf-8")
    spec = ClosedLoopSpec(seed=2, duration=200.0, config=str(config), lockstep=False,
                          speed=4.0)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    ready = tmp_path / "ready.json"

    async def main() -> None:
        procs: list[asyncio.subprocess.Process] = []
        logs = contextlib.ExitStack()
        gcs_log = logs.enter_context((tmp_path / "gcs.log").open("wb"))
        sim_log = logs.enter_context((tmp_path / "sim.log").open("wb"))
        try:
            gcs = await asyncio.create_subprocess_exec(
                *gcs_command(spec, mavlink="udpin:127.0.0.1:0", tlog=tmp_path / "g.tlog",
                             ready=ready), "--mqtt", f"{host}:{port}",
                stderr=gcs_log, env=env)
            procs.append(gcs)
            async with asyncio.timeout(WAIT_S):
                while not ready.exists():
                    await asyncio.sleep(0.05)
            udp = json.loads(ready.read_text())["mavlink"][0][1]
            sim = await asyncio.create_subprocess_exec(
                *sim_command(spec, mavlink=f"udpout:127.0.0.1:{udp}",
                             truth_log=tmp_path / "truth.csv"),
                stderr=sim_log, env=env)
            procs.append(sim)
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
            logs.close()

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
