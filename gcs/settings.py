"""Configuration files: YAML in, validated frozen dataclasses out (the I/O side).

A configuration file has optional top-level sections; every program reads the ones it needs:

- ``map``: ``file`` (a persense map JSON) or ``manhattan`` (generator parameters) and ``seed``;
- ``planner``: :class:`planner.config.PlannerConfig`;
- ``vehicle``: :class:`sim_bridge.vehicle.VehicleParams`;
- ``scenario``: :class:`sim_bridge.closed_loop.ScenarioSpec` fields.

Omitted sections and fields take the embedded defaults, which are the values in
``configs/paper.yaml``. Errors name the file and the dotted field.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from planner.citymap import CityMap
from planner.config import PlannerConfig, dataclass_from_mapping
from planner.errors import ConfigError, MapError
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.mapformat import map_from_json
from sim_bridge.closed_loop import ScenarioSpec
from sim_bridge.vehicle import VehicleParams

__all__ = ["MapSettings", "Settings", "load_map", "load_settings", "read_map_file"]

SECTIONS = ("map", "planner", "vehicle", "scenario", "campaign", "gcs", "sim")


@dataclass(frozen=True, kw_only=True)
class MapSettings:
    """Where the map comes from: a file, else the Manhattan generator with ``seed``."""

    file: str | None = None
    seed: int = 0
    manhattan: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class Settings:
    """A parsed configuration file. ``raw`` keeps the sections other programs own."""

    path: str | None
    map: MapSettings
    planner: PlannerConfig
    vehicle: VehicleParams
    scenario: ScenarioSpec
    raw: dict[str, Any]

    def section(self, name: str) -> dict[str, Any]:
        value = self.raw.get(name) or {}
        if not isinstance(value, dict):
            raise ConfigError(name, f"must be a mapping, not {type(value).__name__}")
        return value


def load_settings(path: str | Path | None) -> Settings:
    """Read and validate a configuration file (``None``: the embedded defaults).

    Raises:
        ConfigError: the file is unreadable, not YAML, or a field is invalid; the message
            names the file and the field.
    """
    raw: Any = {}
    where = str(path) if path is not None else "<defaults>"
    if path is not None:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(where, f"cannot read: {exc.strerror or exc}") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(where, f"not UTF-8 text: {exc.reason} at byte {exc.start}"
                              ) from None
        try:
            raw = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(where, f"not valid YAML: {exc}") from None
    if not isinstance(raw, dict):
        raise ConfigError(where, "must hold a mapping of sections")
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{where}: {unknown[0]}", f"unknown section; known: {list(SECTIONS)}")
    try:
        map_settings = dataclass_from_mapping(MapSettings, raw.get("map") or {}, "map")
        if map_settings.manhattan:
            dataclass_from_mapping(ManhattanSpec, map_settings.manhattan, "map.manhattan")
        planner = dataclass_from_mapping(PlannerConfig, raw.get("planner") or {}, "planner")
        vehicle = dataclass_from_mapping(VehicleParams, raw.get("vehicle") or {}, "vehicle")
        scenario = dataclass_from_mapping(ScenarioSpec, raw.get("scenario") or {}, "scenario")
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc.field}", exc.reason) from None
    if map_settings.file is not None and path is not None:
        file = Path(map_settings.file)
        if not file.is_absolute():
            file = Path(path).parent / file
        map_settings = dataclasses.replace(map_settings, file=str(file))
    return Settings(path=str(path) if path else None, map=map_settings, planner=planner,
                    vehicle=vehicle, scenario=scenario, raw=raw)


def read_map_file(path: str | Path) -> CityMap:
    """Load a persense map JSON file; errors name the file and the element."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise MapError(str(path), f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise MapError(str(path), f"not UTF-8 text: {exc.reason} at byte {exc.start}") from None
    try:
        return map_from_json(text)
    except MapError as exc:
        raise MapError(f"{path}: {exc.element}", exc.reason) from None


def load_map(settings: MapSettings, *, seed: int | None = None) -> CityMap:
    """The map the settings name: the file, else a generated Manhattan city."""
    if settings.file is not None:
        return read_map_file(settings.file)
    spec = dataclass_from_mapping(ManhattanSpec, settings.manhattan, "map.manhattan")
    s = settings.seed if seed is None else seed
    return generate_manhattan(spec, np.random.default_rng(s))
