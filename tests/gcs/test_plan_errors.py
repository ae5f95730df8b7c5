"""An information level the map can never plan with is refused: at start-up (``persense
gcs``, ``demo``, ``campaign``) and when an operator asks for it over MQTT.

The map without a road cell is a real one the loader accepts: a 2 m road on 10 m cells
(no cell centre lies on it).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import aiomqtt
import pytest

from gcs.cli import main
from gcs.daemon import GcsDaemon
from gcs.gcs_config import gcs_settings
from gcs.settings import load_settings, read_map_file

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
    # Level none plans on it.
    assert main([*common, "--levels", "none", "--out", str(tmp_path / "c")]) == 0
    assert (tmp_path / "c" / "summary.json").exists()


async def _until(pred: Callable[[], bool], what: str) -> None:
    try:
        async with asyncio.timeout(WAIT_S):
            while not pred():
                await asyncio.sleep(0.02)
    except TimeoutError:
        raise AssertionError(f"timed out waiting for {what}") from None


def test_an_operator_road_level_on_a_map_without_roads_is_rejected(
        tmp_path: Path, mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto
    settings = load_settings(None)
    base = gcs_settings(settings)
    gcs = dataclasses.replace(base, mavlink=("udpin:127.0.0.1:0",),
                              mqtt=dataclasses.replace(base.mqtt, host=host, port=port))
    city = read_map_file(_thin_map(tmp_path))
    planner = settings.planner.with_level("none")

    async def run() -> None:
        async with GcsDaemon(city, planner, gcs, tlog_path=tmp_path / "g.tlog") as daemon:
            c = daemon.counters
            await _until(lambda: c.mqtt_connects == 1, "the MQTT connection")
            async with aiomqtt.Client(hostname=host, port=port) as client:
                for level in ("road", "all", "none"):
                    await client.publish("persense/cmd", json.dumps(
                        {"cmd": "level", "level": level}), qos=1)
                # Each is counted as it is parsed (operator_commands), then applied or
                # rejected in the same call.
                await _until(lambda: c.operator_commands == 3, "three commands handled")
            assert (c.operator_rejected, c.mqtt_errors) == (2, 0)
            assert daemon.session.config.prediction.level == "none"
            assert daemon.status()["level"] == "none"

    asyncio.run(run())
