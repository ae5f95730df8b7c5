"""Every command on a real city: central Helsinki (tests/data/osm, © OpenStreetMap
contributors, ODbL), imported with ``persense map import`` as a user would, then flown by
``persense campaign``, ``persense demo`` and ``persense sim`` + ``persense gcs`` with
``--map`` (docs/map-import.md, "Fly the town")."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import osmium
import pytest
from matplotlib.collections import LineCollection, PolyCollection

from gcs.cli import main
from gcs.gcs_config import gcs_settings
from gcs.mavlink import read_tlog
from gcs.settings import load_settings, read_map_file
from planner.citymap import CityMap
from planner.mapformat import map_from_dict
from sim_bridge.closed_loop import scenario_record, trace_columns
from sim_bridge.closed_loop_run import ClosedLoopResult, ClosedLoopSpec, run_closed_loop
from sim_bridge.closed_loop_run import read_truth_log as read_truth
from sim_bridge.figures import plot_trajectory
from sim_bridge.memory_loop import run_in_memory

DATA = Path(__file__).resolve().parents[1] / "data"
HELSINKI = DATA / "osm" / "helsinki.osm.pbf"
SEED = 4
DURATION = 20.0
# WGS-84: the radii of curvature at a latitude, for an independent local-metre check.
_A, _E2 = 6378137.0, 6.69437999014e-3


def _extract_box() -> tuple[float, float, float, float]:
    """(S, W, N, E) of the extract, from the PBF's own header."""
    box = osmium.io.Reader(str(HELSINKI), osmium.osm.osm_entity_bits.NOTHING).header().box()
    return box.bottom_left.lat, box.bottom_left.lon, box.top_right.lat, box.top_right.lon


def _metres_per_degree(lat: float) -> tuple[float, float]:
    """(north, east) metres per degree of latitude / longitude at ``lat`` (WGS-84)."""
    s = math.sin(math.radians(lat))
    w = math.sqrt(1.0 - _E2 * s * s)
    meridian, normal = _A * (1.0 - _E2) / w**3, _A / w
    return math.radians(meridian), math.radians(normal * math.cos(math.radians(lat)))


@pytest.fixture(scope="module")
def helsinki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("helsinki") / "helsinki.json"
    assert main(["map", "import", str(HELSINKI), "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def city(helsinki: Path) -> CityMap:
    return read_map_file(helsinki)


@pytest.mark.parametrize("name", ["helsinki", "curved.json", "diagonal.json",
                                  "irregular.json"])
def test_the_loaders_accept_the_imported_town_and_the_hand_made_maps(
        name: str, helsinki: Path) -> None:
    path = helsinki if name == "helsinki" else DATA / "maps" / name
    doc = json.loads(path.read_text(encoding="utf-8"))
    parsed, read = map_from_dict(doc), read_map_file(path)
    assert len(parsed.buildings) == len(doc["buildings"]) == len(read.buildings) > 0
    assert len(parsed.roads.segments) == len(doc["roads"]["segments"]) > 0
    assert parsed.extent == read.extent


def test_the_imported_town_is_where_the_extract_is(city: CityMap) -> None:
    s, w, n, e = _extract_box()
    assert city.origin.lat_deg == pytest.approx((s + n) / 2, abs=1e-6)
    assert city.origin.lon_deg == pytest.approx((w + e) / 2, abs=1e-6)
    north, east = _metres_per_degree(city.origin.lat_deg)
    box = np.array([(w - city.origin.lon_deg) * east, (s - city.origin.lat_deg) * north,
                    (e - city.origin.lon_deg) * east, (n - city.origin.lat_deg) * north])
    # The cell grid is the box, its edges on whole cells.
    assert np.abs(np.array(city.extent) - box).max() < 2 * city.cells.size


@pytest.fixture(scope="module")
def flown(helsinki: Path, tmp_path_factory: pytest.TempPathFactory) -> ClosedLoopResult:
    spec = ClosedLoopSpec(seed=SEED, duration=DURATION, map=str(helsinki))
    return asyncio.run(run_closed_loop(spec, tmp_path_factory.mktemp("loop"), timeout_s=120.0))


def test_the_two_programs_fly_helsinki_in_wgs84(flown: ClosedLoopResult, city: CityMap) -> None:
    steps = round(DURATION)
    assert flown.steps == steps and (flown.sim_rc, flown.gcs_rc) == (0, 0)
    counters = flown.final_status["counters"]
    assert counters["steps"] == steps and counters["plan_errors"] == 0
    assert flown.final_status["latency_ms"]["samples"] == steps
    truth = read_truth(flown.truth_log)
    north, east = _metres_per_degree(city.origin.lat_deg)
    reports: dict[int, list[tuple[float, float]]] = {1: [], 2: []}
    for r in read_tlog(flown.tlog):
        if r.message.get_type() == "GLOBAL_POSITION_INT":
            reports[r.message.get_srcSystem()].append((r.message.lat * 1e-7,
                                                       r.message.lon * 1e-7))
    s, w, n, e = _extract_box()
    for sysid, latlon in reports.items():
        assert len(latlon) == steps
        lat, lon = np.array(latlon).T
        # Over Helsinki: each report, put into metres from the origin on the WGS-84
        # ellipsoid, is where the simulator's truth has the UAV (a tangent plane over 2 km:
        # well under 2 m apart), and the UAVs fly over the extract.
        x = (lon - city.origin.lon_deg) * east
        y = (lat - city.origin.lat_deg) * north
        tx, ty = truth[f"uav{sysid - 1}_x"], truth[f"uav{sysid - 1}_y"]
        gap = np.hypot(x[:, None] - tx[None, :], y[:, None] - ty[None, :]).min(axis=1)
        assert gap.max() < 2.0
        inside = (lat > s) & (lat < n) & (lon > w) & (lon < e)
        assert inside.any()
    # The target drives on the town's roads, inside the box.
    tx, ty = truth["target_x"], truth["target_y"]
    x0, y0, x1, y1 = city.extent
    assert ((tx > x0) & (tx < x1) & (ty > y0) & (ty < y1)).all()


def test_the_daemon_s_operating_area_is_the_town_s_box_and_margin(
        flown: ClosedLoopResult, city: CityMap) -> None:
    log = (flown.tlog.parent / "gcs.log").read_text(encoding="utf-8")
    found = re.search(r"operating area: the map's extent grown by gcs.geofence.margin "
                      r"(\S+) m, 4 vertices, .*lat (\S+)\.\.(\S+), lon (\S+)\.\.(\S+)$", log,
                      re.MULTILINE)
    assert found is not None, log
    margin, lat0, lat1, lon0, lon1 = map(float, found.groups())
    assert margin == gcs_settings(load_settings(None)).geofence.margin
    # The map's extent (the box, to a cell: the test above) grown by the margin, in WGS-84
    # (to a metre: a tangent plane over 4 km).
    north, east = _metres_per_degree(city.origin.lat_deg)
    x0, y0, x1, y1 = city.extent
    o = city.origin
    assert lat0 == pytest.approx(o.lat_deg + (y0 - margin) / north, abs=1.0 / north)
    assert lat1 == pytest.approx(o.lat_deg + (y1 + margin) / north, abs=1.0 / north)
    assert lon0 == pytest.approx(o.lon_deg + (x0 - margin) / east, abs=1.0 / east)
    assert lon1 == pytest.approx(o.lon_deg + (x1 + margin) / east, abs=1.0 / east)
    for r in read_tlog(flown.tlog):
        if r.message.get_type() == "GLOBAL_POSITION_INT":
            assert lat0 < r.message.lat * 1e-7 < lat1 and lon0 < r.message.lon * 1e-7 < lon1


def test_the_two_process_loop_on_helsinki_equals_the_in_memory_loop(
        flown: ClosedLoopResult, city: CityMap) -> None:
    s = load_settings(None)
    spec = dataclasses.replace(s.scenario, duration=DURATION)
    memory = run_in_memory(city, s.planner, gcs_settings(s), spec, SEED, vehicle=s.vehicle,
                           initial_record=scenario_record(city, spec, SEED))
    truth = read_truth(flown.truth_log)
    assert memory.steps == flown.steps and memory.lockstep_timeouts == 0
    for column in trace_columns(2):
        np.testing.assert_array_equal(truth[column], memory.truth[column], err_msg=column)
    for name in ("steps", "detections_mavlink", "replacements", "setpoints_moved",
                 "detections_accepted", "track_resets", "plan_errors"):
        assert memory.status["counters"][name] == flown.final_status["counters"][name], name


def test_the_trajectory_figure_draws_the_town(flown: ClosedLoopResult, city: CityMap,
                                              tmp_path: Path) -> None:
    fig = plot_trajectory(city, read_truth(flown.truth_log), 2, tmp_path / "t.png", title="t")
    ax = fig.axes[0]
    # (the one-way arrows are a Quiver, a PolyCollection of its own kind)
    (roads,) = [c for c in ax.collections if type(c) is LineCollection]
    (buildings,) = [c for c in ax.collections if type(c) is PolyCollection]
    # Every road as its polyline (curved streets keep their vertices), every footprint.
    lines = roads.get_segments()
    assert len(lines) == len(city.roads.segments)
    assert sum(len(p) for p in lines) == sum(len(city.roads.seg_polyline(k))
                                             for k in range(len(city.roads.segments)))
    assert sum(len(p) for p in lines) > 2 * len(lines)
    assert len(buildings.get_paths()) == len(city.buildings)


def test_a_campaign_on_helsinki_writes_its_figures(
        helsinki: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "campaign"
    assert main(["campaign", "--map", str(helsinki), "--scenarios", "1", "--duration", "30",
                 "--levels", "all", "--workers", "1", "--out", str(out)]) == 0
    assert f"on the map {helsinki}" in capsys.readouterr().out
    for name in ("fig5_probability_map.png", "fig6_trajectory.png", "fig7_visibility.png"):
        assert (out / name).read_bytes().startswith(b"\x89PNG\r\n\x1a\n"), name
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    assert summary["runs"] == 5


@pytest.mark.parametrize("mode", [[], ["--in-process"]], ids=["mavlink", "in-process"])
def test_the_demo_flies_helsinki(mode: list[str], helsinki: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--map", str(helsinki), "--duration", "20", "--seed", str(SEED),
                 "--out", str(out), "--json", *mode]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 20 and 0.0 <= summary["visibility"] <= 1.0
    truth = read_truth(out / "truth.csv")
    assert summary["visibility"] == float(truth["visible"].mean())
    assert (out / "trajectory.png").read_bytes().startswith(b"\x89PNG\r\n\x1a\n")
