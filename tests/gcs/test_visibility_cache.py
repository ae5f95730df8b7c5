"""The disk cache of shadow-table rows: hits, identical answers, corrupt files ignored."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from gcs.settings import load_map, load_settings
from gcs.visibility_cache import VisibilityCache, default_cache_dir
from planner.citymap import CityMap
from planner.config import PlannerConfig
from planner.visibility import ShadowRows, VisibilityModel
from sim_bridge.campaign import RunTask, execute_run
from tests.sim_bridge.test_campaign import _campaign

R_C = PlannerConfig().sensor.range
ALTITUDES = (100.0, 110.0)


@pytest.fixture(scope="module")
def city() -> CityMap:
    return load_map(load_settings(None).map)


def _pairs(city: CityMap, z: float, seed: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """UAVs at altitude z within 150 m of 400 road-cell centres, one each."""
    rng = np.random.default_rng(seed)
    cells = rng.choice(city.cells.road_cells, size=400, replace=False)
    target = city.cells.centres[cells]
    offset = rng.uniform(-150.0, 150.0, size=(len(cells), 2))
    uav = np.column_stack([target + offset, np.full(len(cells), z)])
    return uav, target


def _use(model: VisibilityModel) -> np.ndarray:
    return np.concatenate([model.visible_pairs(*_pairs(model.city, z)) for z in ALTITUDES])


def _rows(model: VisibilityModel) -> dict[float, int]:
    return {r.altitude: len(r.cells) for r in model.shadow_rows()}


def test_second_load_hits_the_cache_and_sees_the_same(city: CityMap, tmp_path: Path) -> None:
    exact = _use(VisibilityModel.for_map(city, sensor_range=R_C, shadow_bins=0))
    first = VisibilityModel.for_map(city, sensor_range=R_C)
    cache = VisibilityCache(tmp_path)
    assert cache.load(first, ALTITUDES) == 0
    seen_first = _use(first)
    assert cache.save(first) == 2
    assert cache.save(first) == 0  # nothing new to write
    first.visible_pairs(*_pairs(city, 100.0, seed=6))  # a few more rows at 100 m
    assert cache.save(first, min_growth=10.0) == 0  # not enough to rewrite the file
    assert cache.save(first) == 1
    assert sorted(p.suffix for p in tmp_path.iterdir()) == [".npz", ".npz"]  # no temp files

    second = VisibilityModel.for_map(city, sensor_range=R_C)
    loaded = VisibilityCache(tmp_path).load(second, ALTITUDES)
    assert loaded == sum(_rows(first).values()) > 0
    assert _rows(second) == _rows(first)  # every row the queries need is already there
    seen_second = _use(second)
    assert _rows(second) == _rows(first)  # and none had to be computed
    np.testing.assert_array_equal(seen_second, seen_first)
    np.testing.assert_array_equal(seen_second, exact)
    for a, b in zip(first.shadow_rows(), second.shadow_rows(), strict=True):
        np.testing.assert_array_equal(a.cells, b.cells)
        np.testing.assert_array_equal(a.lo, b.lo)
        np.testing.assert_array_equal(a.hi, b.hi)
        np.testing.assert_array_equal(a.exact_only, b.exact_only)


def test_save_merges_with_rows_another_process_wrote(city: CityMap, tmp_path: Path) -> None:
    a = VisibilityModel.for_map(city, sensor_range=R_C)
    b = VisibilityModel.for_map(city, sensor_range=R_C)
    a.visible_pairs(*_pairs(city, 100.0))
    b.visible_pairs(*_pairs(city, 100.0, seed=5))
    VisibilityCache(tmp_path).save(a)
    VisibilityCache(tmp_path).save(b)
    union = set(a.shadow_rows()[0].cells.tolist()) | set(b.shadow_rows()[0].cells.tolist())
    assert len(union) > len(a.shadow_rows()[0].cells)
    c = VisibilityModel.for_map(city, sensor_range=R_C)
    assert VisibilityCache(tmp_path).load(c, [100.0]) == len(union)


def test_the_key_separates_range_and_bins(city: CityMap, tmp_path: Path) -> None:
    cache = VisibilityCache(tmp_path)
    base = VisibilityModel.for_map(city, sensor_range=R_C)
    paths = {cache.path(base, 100.0), cache.path(base, 110.0),
             cache.path(VisibilityModel.for_map(city, sensor_range=R_C + 1.0), 100.0),
             cache.path(VisibilityModel.for_map(city, sensor_range=R_C, shadow_bins=128), 100.0)}
    assert len(paths) == 4


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "bad_rows"])
def test_a_corrupt_file_is_ignored_with_a_log_line(
    city: CityMap, tmp_path: Path, caplog: pytest.LogCaptureFixture, damage: str
) -> None:
    model = VisibilityModel.for_map(city, sensor_range=R_C)
    cache = VisibilityCache(tmp_path)
    expected = _use(model)
    cache.save(model)
    path = cache.path(model, 100.0)
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        path.write_bytes(data[:100] + bytes(len(data) - 200) + data[-100:])
    elif damage == "empty":
        path.write_bytes(b"")
    else:  # a well-formed file whose rows do not fit the map
        rows = model.shadow_rows()[0]
        bad = ShadowRows(rows.altitude, rows.cells + city.cells.n_cells, rows.lo, rows.hi,
                         rows.exact_only)
        cache._write(model, bad)
    fresh = VisibilityModel.for_map(city, sensor_range=R_C)
    with caplog.at_level(logging.WARNING, logger="gcs.visibility_cache"):
        loaded = VisibilityCache(tmp_path).load(fresh, ALTITUDES)
    assert loaded == len(model.shadow_rows()[1].cells)  # only the 110 m file is intact
    assert any(str(path) in r.getMessage() for r in caplog.records)
    np.testing.assert_array_equal(_use(fresh), expected)
    # The next save replaces the damaged file with a good one.
    VisibilityCache(tmp_path).save(fresh)
    again = VisibilityModel.for_map(city, sensor_range=R_C)
    assert VisibilityCache(tmp_path).load(again, ALTITUDES) == sum(_rows(fresh).values())


def test_an_unwritable_directory_is_logged_not_raised(
    city: CityMap, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    model = VisibilityModel.for_map(city, sensor_range=R_C)
    model.visible_pairs(*_pairs(city, 100.0))
    with caplog.at_level(logging.WARNING, logger="gcs.visibility_cache"):
        assert VisibilityCache(blocker / "cache").save(model) == 0
    assert any("cannot write" in r.getMessage() for r in caplog.records)


def test_default_dir_follows_the_environment(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("PERSENSE_CACHE", str(tmp_path / "p"))
    assert default_cache_dir() == tmp_path / "p"
    monkeypatch.delenv("PERSENSE_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert default_cache_dir() == tmp_path / "x" / "persense"


def test_a_campaign_run_with_the_cache_gives_the_same_outcome(tmp_path: Path) -> None:
    task = RunTask("paper", "traffic_rules", "all", 0)
    plain = execute_run(_campaign(levels=("all",)), task)
    cached = execute_run(_campaign(levels=("all",), cache_dir=str(tmp_path)), task)
    assert len(list(tmp_path.glob("shadow-*.npz"))) == 2  # one table per flight altitude
    assert cached.visibility_ratio == plain.visibility_ratio
    assert cached.uav_visibility == plain.uav_visibility
