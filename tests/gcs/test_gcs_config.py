"""The ``gcs:`` section: configs/gcs.yaml lists every field with its default; every field is
range-checked at start-up with an error that names it."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest
import yaml

from gcs.gcs_config import MAX_FENCE_VERTICES, GcsSettings, gcs_settings, geofence_for
from gcs.settings import load_map, load_settings
from planner.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
# configs/gcs.yaml's values that are not the defaults: an example deployment.
EXAMPLE = {"vehicles": [1, 2]}


def _defaults(cls: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        value = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(value):
            out[f.name] = _defaults(type(value))
        else:
            out[f.name] = list(value) if isinstance(value, tuple) else value
    return out


def test_configs_gcs_yaml_lists_every_field_with_its_default() -> None:
    doc = yaml.safe_load((ROOT / "configs" / "gcs.yaml").read_text(encoding="utf-8"))["gcs"]
    assert doc == {**_defaults(GcsSettings), **EXAMPLE}
    gcs = gcs_settings(load_settings(ROOT / "configs" / "gcs.yaml"))
    assert dataclasses.replace(gcs, vehicles=()) == GcsSettings()


@pytest.mark.parametrize(("text", "field"), [
    ("geofence: {margin: -5000}", "gcs.geofence.margin"),
    ("geofence: {margin: .inf}", "gcs.geofence.margin"),
    ("geofence: {min_altitude: -1}", "gcs.geofence.min_altitude"),
    ("geofence: {min_separation: -1}", "gcs.geofence.min_separation"),
    ("geofence: {building_clearance: -1}", "gcs.geofence.building_clearance"),
    ("geofence: {buffer: -1}", "gcs.geofence.buffer"),
    ("geofence: {polygon: [[0, 0], [100, 100], [100, 0], [0, 100]]}", "gcs.geofence.polygon"),
    ("geofence: {polygon: [[0, 0], [100, 0]]}", "gcs.geofence.polygon"),
    ("geofence: {polygon: [[0, 0], [.nan, 0], [0, 100]]}", "gcs.geofence.polygon"),
    ("tlog_max_bytes: 0", "gcs.tlog_max_bytes"),
    ("planner_seed: -1", "gcs.planner_seed"),
    ("mqtt: {prefix: 'a/#'}", "gcs.mqtt.prefix"),
    ("mqtt: {prefix: 'a/+/b'}", "gcs.mqtt.prefix"),
    ("mqtt: {prefix: ''}", "gcs.mqtt.prefix"),
    ("mqtt: {prefix: '$SYS'}", "gcs.mqtt.prefix"),
    ("mqtt: {target: 'a/b'}", "gcs.mqtt.target"),
    ("mqtt: {target: '#'}", "gcs.mqtt.target"),
    ("mqtt: {target: '1+'}", "gcs.mqtt.target"),
    ("mqtt: {target: ''}", "gcs.mqtt.target"),
    ("target_id: 2, mqtt: {target: '3'}", "gcs.mqtt.target"),
    ("target_id: -1", "gcs.target_id"),
    ("detection_sources: []", "gcs.detection_sources"),
    ("detection_sources: [mqtt, mqtt]", "gcs.detection_sources"),
    ("point_camera: 1", "gcs.point_camera"),
    ("point_camera: 'yes'", "gcs.point_camera"),
])
def test_each_out_of_range_field_is_named(tmp_path: Path, text: str, field: str) -> None:
    file = tmp_path / "bad.yaml"
    file.write_text(f"gcs: {{{text}}}\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        gcs_settings(load_settings(file))
    assert info.value.field == f"{file}: {field}", info.value


def test_valid_topics_and_fences_are_accepted(tmp_path: Path) -> None:
    file = tmp_path / "ok.yaml"
    file.write_text("gcs:\n  target_id: 7\n  mqtt: {prefix: site/a, target: '7'}\n"
                    "  geofence: {margin: 0, polygon: [[0, 0], [100, 0], [100, 100], [0, 100]]}\n",
                    encoding="utf-8")
    gcs = gcs_settings(load_settings(file))
    assert (gcs.mqtt.prefix, gcs.mqtt.target, gcs.geofence.margin) == ("site/a", "7", 0.0)


def _circle(n: int) -> list[list[float]]:
    return [[1000 * math.cos(2 * math.pi * i / n), 1000 * math.sin(2 * math.pi * i / n)]
            for i in range(n)]


def test_large_fences_are_checked_and_bounded(tmp_path: Path) -> None:
    file = tmp_path / "fence.yaml"
    file.write_text(f"gcs: {{geofence: {{polygon: {_circle(2000)}}}}}\n", encoding="utf-8")
    gcs = gcs_settings(load_settings(file))  # the pairwise test took 37 s for 3000
    assert gcs.geofence.polygon is not None and len(gcs.geofence.polygon) == 2000
    crossed = _circle(2000)
    crossed[10], crossed[1010] = crossed[1010], crossed[10]
    file.write_text(f"gcs: {{geofence: {{polygon: {crossed}}}}}\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="gcs.geofence.polygon: edges 9 and 1010 cross"):
        gcs_settings(load_settings(file))
    file.write_text(f"gcs: {{geofence: {{polygon: {_circle(MAX_FENCE_VERTICES + 1)}}}}}\n",
                    encoding="utf-8")
    with pytest.raises(ConfigError, match=f"has 10001 vertices, more than {MAX_FENCE_VERTICES}"):
        gcs_settings(load_settings(file))


def test_an_altitude_that_does_not_clear_the_tallest_building_is_refused() -> None:
    s = load_settings(None)
    city = load_map(s.map)
    gcs = gcs_settings(s)
    tallest = city.max_building_height
    low = dataclasses.replace(s.planner, uav=dataclasses.replace(
        s.planner.uav, altitudes=(tallest + 30.0, tallest + 15.0)))
    geofence_for(gcs, city, low)  # 15 m above it: more than the default 10 m
    strict = dataclasses.replace(gcs, geofence=dataclasses.replace(gcs.geofence,
                                                                   building_clearance=20.0))
    with pytest.raises(ConfigError, match=rf"planner.uav.altitudes\[1\]: {tallest + 15:g} m "
                                          rf"clears the map's tallest building \({tallest:g} "
                                          r"m\) by 15 m, less than gcs.geofence.building_"):
        geofence_for(strict, city, low)
