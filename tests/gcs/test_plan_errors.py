"""Maps and vehicle states ``persense gcs`` can never plan with: an information level the map
has no road for is refused at start-up (``persense gcs``, ``demo``, ``campaign``) and when an
operator asks for it over MQTT; a map without a segment is refused by the loader (``gcs``,
``sim``, ``campaign``); a vehicle on the ground is held while the others are planned, and
the sightings that come while none can be planned wait for the next planned step.

The map without a road cell is a real one the loader accepts: a 2 m road on 10 m cells
(no cell centre lies on it). The grounded vehicle is a real vehicle state: an ArduPlane in
GUIDED reporting ``relative_alt`` 0 (on the runway), which the planner's visibility model
would refuse (every UAV altitude must be above the ground).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import subprocess
import sys
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import aiomqtt
import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from gcs.cli import main
from gcs.daemon import GcsDaemon
from gcs.gcs_config import gcs_settings
from gcs.resolution import position_to_wire
from gcs.settings import load_map, load_settings, read_map_file
from planner.citymap import CityMap
from tests.gcs.plane import LoopbackPlane as _Vehicle
from tests.gcs.waiting import broker_settings, until

WAIT_S = 20.0

THIN_ROADS = {
    "format": "persense-map", "version": 1, "origin": {"lat": 47.0, "lon": 8.0},
    "cell_size": 10,
    "buildings": [{"footprint": [[20, 20], [60, 20], [60, 60], [20, 60]], "height": 20}],
    "roads": {"intersections": [{"id": 1, "x": 0, "y": 0}, {"id": 2, "x": 100, "y": 0}],
              "segments": [{"id": 1, "from": 1, "to": 2, "width": 2}]},
}
REFUSED = "needs a map with roads; the map {map} has none (no cell centre lies on a road)"


def _thin_map(tmp_path: Path) -> Path:
    path = tmp_path / "thin-roads.json"
    path.write_text(json.dumps(THIN_ROADS), encoding="utf-8")
    assert read_map_file(path).cells.road_cells.size == 0  # loads, and has no road cell
    return path


def _one_line(text: str) -> str:
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    return lines[0]


def test_gcs_refuses_a_road_level_on_a_map_without_roads(tmp_path: Path) -> None:
    thin = _thin_map(tmp_path)
    # A subprocess with a timeout: a daemon that is not refused runs until stopped.
    proc = subprocess.run(
        [sys.executable, "-m", "gcs.cli", "gcs", "--map", str(thin), "--no-cache",
         "--mavlink", "udpin:127.0.0.1:0", "--tlog", str(tmp_path / "g.tlog")],
        capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert _one_line(proc.stderr) == (
        "persense gcs: invalid configuration: <defaults>: planner.prediction.level: 'all' "
        + REFUSED.format(map=thin))
    assert not (tmp_path / "g.tlog").exists()


def test_demo_refuses_a_road_level_on_a_map_without_roads(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    thin = _thin_map(tmp_path)
    config = tmp_path / "thin.yaml"
    config.write_text(f"map: {{file: {thin}}}\nplanner: {{prediction: {{level: road}}}}\n",
                      encoding="utf-8")
    assert main(["demo", "--config", str(config), "--in-process", "--duration", "2"]) == 2
    captured = capsys.readouterr()
    assert _one_line(captured.err) == (
        f"persense demo: invalid configuration: {config}: planner.prediction.level: 'road' "
        + REFUSED.format(map=thin))
    assert captured.out == ""  # refused before the run


def test_campaign_refuses_road_levels_on_a_map_without_roads_before_the_first_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    thin = _thin_map(tmp_path)
    common = ["campaign", "--map", str(thin), "--scenarios", "1", "--behaviours",
              "traffic_rules", "--duration", "3", "--workers", "1"]
    assert main([*common, "--out", str(tmp_path / "a")]) == 2
    captured = capsys.readouterr()
    assert _one_line(captured.err) == (
        "persense campaign: invalid configuration: <defaults>: campaign.levels: 'dynamics' "
        + REFUSED.format(map=thin))
    assert "campaign:" not in captured.out  # no run started
    assert main([*common, "--levels", "none,road", "--out", str(tmp_path / "b")]) == 2
    assert _one_line(capsys.readouterr().err) == (
        "persense campaign: argument --levels: 'road' " + REFUSED.format(map=thin))
    # A refused campaign leaves no output directory behind.
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    # Level none plans on it.
    assert main([*common, "--levels", "none", "--out", str(tmp_path / "c")]) == 0
    assert (tmp_path / "c" / "summary.json").exists()


def test_a_map_without_segments_is_refused_in_one_line_by_gcs_sim_and_campaign(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lone = tmp_path / "lone.json"
    lone.write_text(json.dumps({**THIN_ROADS, "roads": {
        "intersections": [{"id": 1, "x": 0, "y": 0}], "segments": []}}), encoding="utf-8")
    refused = (f"invalid map: {lone}: roads.segments: a map needs at least one segment (the "
               "target drives on the roads)")
    # Subprocesses with a timeout: a daemon or simulator that is not refused runs on.
    for command, args in (("gcs", ["--no-cache", "--mavlink", "udpin:127.0.0.1:0",
                                   "--tlog", str(tmp_path / "g.tlog")]),
                          ("sim", ["--mavlink", "udpout:127.0.0.1:9", "--duration", "2"])):
        proc = subprocess.run([sys.executable, "-m", "gcs.cli", command, "--map", str(lone),
                               *args], capture_output=True, text=True, timeout=60)
        assert (proc.returncode, _one_line(proc.stderr)) == (2, f"persense {command}: "
                                                                f"{refused}")
    assert not (tmp_path / "g.tlog").exists()
    assert main(["campaign", "--map", str(lone), "--scenarios", "1", "--levels", "none",
                 "--duration", "2", "--workers", "1", "--out", str(tmp_path / "c")]) == 2
    captured = capsys.readouterr()
    assert _one_line(captured.err) == f"persense campaign: argument --map: {refused}"
    assert "campaign:" not in captured.out


async def _until(pred: Callable[[], bool], what: str) -> None:
    await until(pred, what, timeout=WAIT_S)


def test_an_operator_road_level_on_a_map_without_roads_is_rejected(
        tmp_path: Path, mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    settings, gcs = broker_settings(host, port)
    city = read_map_file(_thin_map(tmp_path))
    planner = settings.planner.with_level("none")

    async def run() -> None:
        async with GcsDaemon(city, planner, gcs, tlog_path=tmp_path / "g.tlog") as daemon:
            c = daemon.station.counters
            await _until(lambda: c.mqtt_connects == 1, "the MQTT connection")
            async with aiomqtt.Client(hostname=host, port=port) as client:
                for level in ("road", "all", "none"):
                    await client.publish("persense/cmd", json.dumps(
                        {"cmd": "level", "level": level}), qos=1)
                # Each is counted as it is parsed (operator_commands), then applied or
                # rejected in the same call.
                await _until(lambda: c.operator_commands == 3, "three commands handled")
            assert (c.operator_rejected, c.mqtt_errors) == (2, 0)
            assert daemon.station.session.config.prediction.level == "none"
            assert daemon.status()["level"] == "none"

    asyncio.run(run())


def test_a_grounded_vehicle_is_held_and_the_airborne_one_is_planned(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    settings = load_settings(None)
    gcs = dataclasses.replace(gcs_settings(settings), mavlink=("udpin:127.0.0.1:0",),
                              vehicles=(1, 2), wait_for_camera=False)
    city = load_map(settings.map)
    x0, y0, x1, y1 = city.extent
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    lat, lon, _ = city.origin.to_geodetic(cx, cy, 0.0)
    caplog.set_level(logging.INFO, logger="persense.gcs")

    async def run() -> None:
        async with GcsDaemon(city, settings.planner, gcs, tlog_path=tmp_path / "g.tlog"
                             ) as daemon:
            c = daemon.station.counters
            flying, grounded = _Vehicle(daemon, 1), _Vehicle(daemon, 2)
            serving = [asyncio.create_task(v.serve()) for v in (flying, grounded)]
            try:
                daemon.operator(json.dumps({"cmd": "cue", "lat": lat, "lon": lon}))
                # Vehicle 2 on the runway (relative_alt 0), vehicle 1 at 100 m: planned
                # alone; vehicle 2 is held.
                for k in (1, 2, 3):
                    flying.state(float(k), cx, cy, 100.0)
                    grounded.state(float(k), cx + 300.0, cy, 0.0)
                    await _until(lambda: c.steps == k, f"planned step {k}")  # noqa: B023
                    assert daemon.station.last_plan is not None
                    assert len(daemon.station.last_plan.commands) == 1
                # Airborne: planned with vehicle 1 from the next step.
                for k in (4, 5):
                    flying.state(float(k), cx, cy, 100.0)
                    grounded.state(float(k), cx + 300.0, cy, 110.0)
                    await _until(lambda: c.steps == k, f"planned step {k}")  # noqa: B023
                    assert len(daemon.station.last_plan.commands) == 2
                await asyncio.sleep(0.2)
            finally:
                for task in serving:
                    task.cancel()
                for v in (flying, grounded):
                    v.sock.close()
            assert (c.plan_errors, c.vehicles_grounded) == (0, 1)
            assert daemon.status()["counters"]["vehicles_grounded"] == 1
            attitude = "SET_ATTITUDE_TARGET"
            assert {1000, 2000, 3000, 4000, 5000} <= flying.times(attitude)
            # The grounded vehicle got a hold for each step (ArduPlane before its first plan:
            # the altitude alone), and attitude setpoints only once airborne.
            assert {1000, 2000, 3000} <= grounded.times("SET_POSITION_TARGET_GLOBAL_INT")
            assert {4000, 5000} <= grounded.times(attitude)
            assert min(grounded.times(attitude)) == 4000

    asyncio.run(run())
    messages = [r.getMessage() for r in caplog.records]
    assert sum("vehicle 2 not above the ground" in m for m in messages) == 1
    assert sum("vehicle 2 airborne again" in m for m in messages) == 1
    assert not any("planning step failed" in m or "vehicle 1 not above the ground" in m
                   for m in messages)


def _sighting(plane: _Vehicle, city: CityMap, x: float, y: float) -> None:
    """An ACTIVE CAMERA_TRACKING_GEO_STATUS of the target at (x, y): a sighting at the
    vehicle's latest state's time."""
    w = position_to_wire(city.origin, x, y, 0.0)
    nan = float("nan")
    plane.send(M.MAVLink_camera_tracking_geo_status_message(
        M.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, w.lat_e7, w.lon_e7, 0.0, 3.0, *([nan] * 8), 0))


@contextlib.asynccontextmanager
async def _cued_plane(tmp_path: Path) -> AsyncIterator[tuple[GcsDaemon, _Vehicle, CityMap,
                                                              float, float]]:
    """A daemon flying one loopback ArduPlane (no camera wait, detection_max_age 1.5 s),
    the target cued at the map's centre (cx, cy)."""
    settings = load_settings(None)
    gcs = dataclasses.replace(gcs_settings(settings), mavlink=("udpin:127.0.0.1:0",),
                              vehicles=(1,), wait_for_camera=False, detection_max_age=1.5)
    city = load_map(settings.map)
    x0, y0, x1, y1 = city.extent
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    lat, lon, _ = city.origin.to_geodetic(cx, cy, 0.0)
    async with GcsDaemon(city, settings.planner, gcs, tlog_path=tmp_path / "g.tlog") as daemon:
        plane = _Vehicle(daemon, 1)
        serving = asyncio.create_task(plane.serve())
        try:
            daemon.operator(json.dumps({"cmd": "cue", "lat": lat, "lon": lon}))
            yield daemon, plane, city, cx, cy
        finally:
            serving.cancel()
            plane.sock.close()


def test_detections_while_no_vehicle_can_be_planned_wait_for_the_next_step(
        tmp_path: Path) -> None:
    # The only vehicle is on the runway at t = 1, 2 while its camera sees the target: no
    # step is planned, and the sightings are fused at t = 3, when it is airborne; the one
    # from before detection_max_age is dropped and counted.
    async def run() -> None:
        async with _cued_plane(tmp_path) as (daemon, plane, city, cx, cy):
            c = daemon.station.counters
            for k in (0, 1, 2):  # grounded
                plane.state(float(k), cx, cy, 0.0)
                _sighting(plane, city, cx + 5.0 * k, cy)
                await until(lambda: c.detections_mavlink == k + 1,  # noqa: B023
                            f"sighting {k}", timeout=WAIT_S)
            assert c.vehicles_grounded == 1
            assert c.steps == 0
            plane.state(3.0, cx, cy, 100.0)
            await until(lambda: c.steps == 1, "the first planned step", timeout=WAIT_S)
            plan = daemon.station.last_plan
            assert plan is not None
            # The sightings of t = 1 and 2, fused: the estimate is a fresh fix.
            assert [u.accepted for u in plan.detections] == [True, True]
            assert plan.estimate is not None and plan.estimate.lost_for == 0.0
            assert c.detections_expired == 1  # t = 0, over 1.5 s old at t = 2

    asyncio.run(run())


def test_detections_during_a_pause_wait_and_expire(tmp_path: Path) -> None:
    # Paused for 8 s with detection_max_age 1.5 s: the older sightings are dropped and
    # counted as they age, and the step after the resume fuses the last two.
    async def run() -> None:
        async with _cued_plane(tmp_path) as (daemon, plane, city, cx, cy):
            c = daemon.station.counters
            daemon.pause()
            for k in range(8):
                plane.state(float(k), cx, cy, 100.0)
                _sighting(plane, city, cx + 5.0 * k, cy)
                await until(lambda: c.detections_mavlink == k + 1,  # noqa: B023
                            f"sighting {k}", timeout=WAIT_S)
            # At the state of t = 7 those of t = 0..5 were over 1.5 s old.
            assert (c.steps, c.detections_expired) == (0, 6)
            daemon.resume()
            plane.state(8.0, cx, cy, 100.0)
            await until(lambda: daemon.station.last_plan is not None
                        and daemon.station.last_plan.t == 8.0, "the step of t = 8", timeout=WAIT_S)
            plan = daemon.station.last_plan
            # The kept sightings were fused (the first step after the resume may be
            # t = 7 or 8): the estimate is a fix of then, not the cue of t = 0.
            assert plan.estimate is not None and plan.estimate.t >= 7.0

    asyncio.run(run())
