"""Configuration files: the embedded defaults equal configs/paper.yaml; errors name the field."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from gcs.settings import MAX_CONFIG_BYTES, load_map, load_settings, read_map_file
from planner.config import PlannerConfig
from planner.errors import ConfigError, MapError
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.mapformat import map_to_json
from sim_bridge.closed_loop import ScenarioSpec
from sim_bridge.vehicle import VehicleParams

ROOT = Path(__file__).parents[2]


def test_paper_yaml_equals_embedded_defaults() -> None:
    s = load_settings(ROOT / "configs/paper.yaml")
    assert s.planner == PlannerConfig()
    assert s.vehicle == VehicleParams()
    assert s.scenario == ScenarioSpec()
    d = load_settings(None)
    assert d.planner == s.planner
    a, b = load_map(s.map), load_map(d.map)
    assert a.content_hash == b.content_hash
    generated = generate_manhattan(ManhattanSpec(), np.random.default_rng(0))
    assert a.content_hash == generated.content_hash


def _refused(tmp_path: Path, text: str) -> tuple[Path, str]:
    """Write ``text`` as a configuration file; the file and load_settings' error."""
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_settings(f)
    return f, str(err.value)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("planner: {uav: {speed: -1}}", "uav.speed"),
        ("planner: {prediction: {level: psychic}}", "planner.prediction.level"),
        # An option removed after it measured as no gain (docs/research/removed-options.md).
        ("planner: {prediction: {cooperative: {road_hedge: 0.2}}}",
         "planner.prediction.cooperative.road_hedge: unknown field"),
        ("vehicle: {roll_tau: fast}", "vehicle.roll_tau"),
        ("scenario: {n_uavs: 2.5}", "scenario.n_uavs"),
        ("map: {manhattan: {blocks_x: ten}}", "map.manhattan.blocks_x"),
        ("mapp: {}", "mapp"),
        ("planner: [1, 2]", "planner"),
        ("planner: {uav: {speed: 29", "not valid YAML"),
    ],
)
def test_errors_name_file_and_field(tmp_path: Path, text: str, field: str) -> None:
    f, message = _refused(tmp_path, text)
    assert str(f) in message
    assert field in message


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_settings(tmp_path / "absent.yaml")


def test_map_file_relative_to_config(tmp_path: Path) -> None:
    city = generate_manhattan(ManhattanSpec(blocks_x=2, blocks_y=3), np.random.default_rng(4))
    (tmp_path / "city.json").write_text(map_to_json(city))
    (tmp_path / "c.yaml").write_text("map: {file: city.json}\n")
    s = load_settings(tmp_path / "c.yaml")
    assert load_map(s.map).content_hash == city.content_hash


def test_bad_map_file_names_file_and_element(tmp_path: Path) -> None:
    f = tmp_path / "broken.json"
    f.write_text('{"origin": {"lat": 0, "lon": 0}, "cell_size": 10, "buildings": [], '
                 '"roads": {"intersections": [{"id": 0, "x": 0, "y": 0}], '
                 '"segments": [{"id": 0, "from": 0, "to": 7, "width": 20}]}}')
    with pytest.raises(MapError) as err:
        read_map_file(f)
    assert str(f) in str(err.value) and "segments[0].to" in str(err.value)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        # PyYAML keeps the last of two equal keys: the first section would vanish silently.
        ("planner: {dt: 1.0}\nplanner: {dt: 2.0}\n", "duplicate key 'planner' at line 2"),
        ("planner:\n  dt: 1\n  dt: 2\n", "duplicate key 'dt' at line 3"),
        # An integer beyond Python's 4300-digit conversion limit (PyYAML: a bare ValueError).
        ("planner: {dt: " + "9" * 5000 + "}", "integer out of range"),
        # An alias bomb: nine aliases of the previous anchor, nine levels (9^9 values).
        ("planner:\n  dt:\n    - &a0 [l, l, l, l, l, l, l, l, l]\n"
         + "".join(f"    - &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]\n"
                   for i in range(1, 9)), "more than 100000 values"),
        ("planner: {dt: &a [*a]}", "nested deeper than 64 levels"),
        ("planner: " + "[" * 20000 + "]" * 20000, "nested deeper than 64 levels"),
        # PyYAML's message spans four lines with a snippet; ours is one.
        ("planner:\n\tdt: 1\n", "found character '\\t' that cannot start any token at line 2"),
        ("planner: {dt: " + "1" + "0" * 400 + "}", "planner.dt: must be a finite number"),
        ("map: {file: \"a\\0b.json\"}", "map.file: must not contain a NUL character"),
        # The generator laid out 10^12 blocks before any bound applied.
        ("map: {manhattan: {blocks_x: 1000000000000}}",
         "map.manhattan.blocks_x: 1000000000000 blocks of 100 m span 1e+14 m, more than "
         "20000 m"),
        ("map: {manhattan: {blocks_y: 21, pitch: 1000}}", "map.manhattan.blocks_y"),
    ],
)
def test_yaml_bounds_and_one_line_errors(tmp_path: Path, text: str, reason: str) -> None:
    _, message = _refused(tmp_path, text)
    assert reason in message
    assert "\n" not in message and len(message) < 400


def test_yaml_merge_keys_may_be_overridden(tmp_path: Path) -> None:
    f = tmp_path / "merge.yaml"
    f.write_text("planner:\n  uav: &u {speed: 25.0, r_min: 90.0}\n  target:\n"
                 "    <<: {v_max: 27.0}\n    v_max: 26.0\n")
    s = load_settings(f)
    assert s.planner.uav.speed == 25.0 and s.planner.target.v_max == 26.0


def test_non_regular_and_oversized_inputs(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)  # reading it without a writer would block for ever
    with pytest.raises(ConfigError, match="not a regular file"):
        load_settings(fifo)
    with pytest.raises(MapError, match="not a regular file"):
        read_map_file("/dev/zero")
    with pytest.raises(ConfigError, match="Is a directory"):
        load_settings(tmp_path)
    big = tmp_path / "big.yaml"
    big.write_text("#" * (MAX_CONFIG_BYTES + 1))
    with pytest.raises(ConfigError, match="larger than the 1 MB"):
        load_settings(big)
    with pytest.raises(MapError, match="NUL byte"):
        read_map_file("a\0b.json")


def test_an_initial_record_file_is_read_and_a_bad_one_names_passage_and_field(
        tmp_path: Path) -> None:
    from gcs.settings import read_initial_record
    from planner.behaviour import Passage, passages_to_json

    record = (Passage(t=-9.0, node=3, entry_heading=90.0, exit_heading=90.0, manoeuvre=0,
                      approach_speed=20.0, speed_at_node=19.0, decelerated=False, legal=True),)
    good = tmp_path / "record.json"
    good.write_text(json.dumps(passages_to_json(record)), encoding="utf-8")
    assert read_initial_record(good) == record
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps([{**passages_to_json(record)[0], "exit_heading": 400.0}]),
                   encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        read_initial_record(bad)
    assert info.value.field == f"--initial-record: {bad}: passages[0].exit_heading"
    twice = tmp_path / "twice.json"
    twice.write_text('[{"t": 1, "t": 2}]', encoding="utf-8")
    with pytest.raises(ConfigError, match="duplicate key 't'"):
        read_initial_record(twice)


def test_the_simulated_target_has_its_own_section(tmp_path: Path) -> None:
    f = tmp_path / "target.yaml"
    f.write_text("scenario:\n  target:\n    cruise_speed_range: [8.0, 20.0]\n"
                 "    decision_distance: 30.0\n")
    s = load_settings(f)
    assert s.scenario.target.cruise_speed_range == (8.0, 20.0)
    assert s.scenario.target.decision_distance == 30.0
    assert s.planner.target == PlannerConfig().target  # the planner's model is apart


@pytest.mark.parametrize(("text", "field", "reason"), [
    ("scenario:\n  target:\n    cruise_speed_range: [5.0, 30.0]\n",
     "scenario.target.cruise_speed_range", "must not exceed v_max 25"),
    ("scenario:\n  target:\n    cruise_speed_range: [5.0]\n",
     "scenario.target.cruise_speed_range", "must be [lo, hi]"),
    ("scenario:\n  target:\n    top_speed: 20\n", "scenario.target.top_speed", "unknown field"),
    ("scenario:\n  target:\n    stop_probability: 2\n",
     "scenario.target.stop_probability", "must be in [0, 1]"),
])
def test_a_bad_simulated_target_names_the_field(tmp_path: Path, text: str, field: str,
                                                reason: str) -> None:
    f, message = _refused(tmp_path, text)
    assert f"{f}: {field}: " in message and reason in message


@pytest.mark.parametrize(("text", "field"), [
    # The planner's model slower than the simulated target (whose v_max is 25 by default).
    ("planner:\n  target:\n    v_max: 20.0\n    v1: 18.0\n    v2: 14.0\n",
     "scenario.target.v_max"),
    ("planner:\n  target:\n    accel_max: 2.0\n", "scenario.target.accel_max"),
    ("planner:\n  target:\n    v1: 20.0\n    v2: 16.0\n", "scenario.target.v1"),
])
def test_a_planner_model_the_simulated_target_contradicts_is_refused(
        tmp_path: Path, text: str, field: str) -> None:
    f, message = _refused(tmp_path, text)
    assert f"{f}: {field}: " in message and "exceeds planner.target." in message


def test_a_planner_model_looser_than_the_target_is_allowed(tmp_path: Path) -> None:
    f = tmp_path / "loose.yaml"
    f.write_text("planner:\n  target:\n    v_max: 30.0\n"
                 "scenario:\n  target:\n    v_max: 23.0\n    cruise_speed_range: [5.0, 20.0]\n"
                 "    fast_cruise_speed_range: [22.5, 23.0]\n")
    assert load_settings(f).scenario.target.v_max == 23.0
