"""An information level the map can never plan with is refused at start-up (``persense
gcs``, ``demo``, ``campaign``).

The map without a road cell is a real one the loader accepts: a 2 m road on 10 m cells
(no cell centre lies on it).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from gcs.cli import main
from gcs.settings import read_map_file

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
