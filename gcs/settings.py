"""Configuration files: YAML in, validated frozen dataclasses out (the I/O side).

A configuration file has optional top-level sections; every program reads the ones it needs:

- ``map``: ``file`` (a persense map JSON) or ``manhattan`` (generator parameters) and ``seed``;
- ``planner``: :class:`planner.config.PlannerConfig`;
- ``vehicle``: :class:`VehicleParams` (the airframe, flown by sim_bridge.vehicle);
- ``scenario``: :class:`ScenarioSpec` fields (one closed-loop run).

Omitted sections and fields take the embedded defaults, which are the values in
``configs/paper.yaml``. Errors name the file and the dotted field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from planner.behaviour import (
    BehaviourError,
    BehaviourHistory,
    Passage,
    passages_from_json,
)
from planner.citymap import CityMap
from planner.config import PlannerConfig, dataclass_from_mapping
from planner.errors import ConfigError, MapError
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.mapformat import MAX_EXTENT, map_from_json
from planner.patterns import BEHAVIOURS
from planner.strict_json import DuplicateKeyError, unique_keys

from .target_dynamics import TargetDynamics, check_target_models

__all__ = [
    "MAX_CONFIG_BYTES",
    "MAX_MAP_BYTES",
    "MapSettings",
    "ScenarioSpec",
    "Settings",
    "VehicleParams",
    "load_map",
    "load_settings",
    "parse_yaml",
    "read_initial_record",
    "read_map_file",
    "read_text_file",
    "settings_from_mapping",
]

SECTIONS = ("map", "planner", "vehicle", "scenario", "campaign", "gcs", "sim")

# Input files are read whole, so their size is bounded before they are (docs/security.md):
# configs/paper.yaml is 6 kB and the map of a 40x40-block city 0.5 MB; 1 MB and 64 MB leave
# room for any real configuration and city, and keep a wrong path (a log, a disk image)
# from being read into memory.
MAX_CONFIG_BYTES = 1 << 20
MAX_MAP_BYTES = 64 << 20
# A YAML document's values counted with every alias expanded, and its nesting depth: a
# configuration holds a few hundred values, and an alias bomb (each anchor a list of nine
# aliases of the previous one) would otherwise expand without bound in every later walk
# of the values (an error message's repr, a copy, a pickle).
MAX_YAML_VALUES = 100_000
MAX_YAML_DEPTH = 64


def read_text_file(path: str | Path, *, limit: int, error: Any, name: str) -> str:
    """The UTF-8 text of the regular file ``path``, at most ``limit`` bytes.

    A FIFO, a device or a directory is refused before it is opened (reading a FIFO without
    a writer blocks for ever, /dev/zero never ends), as is a path holding a NUL byte.

    Raises:
        ``error(name, reason)`` (ConfigError or MapError): the reason says what is wrong.
    """
    try:
        info = os.stat(path)
    except OSError as exc:
        raise error(name, f"cannot read: {exc.strerror or exc}") from None
    except ValueError:
        raise error(name, "cannot read: the path contains a NUL byte") from None
    if stat.S_ISDIR(info.st_mode):
        raise error(name, "cannot read: Is a directory")
    if not stat.S_ISREG(info.st_mode):
        raise error(name, "cannot read: not a regular file (a FIFO, socket or device)")
    try:
        with open(path, "rb") as f:
            data = f.read(limit + 1)
    except OSError as exc:
        raise error(name, f"cannot read: {exc.strerror or exc}") from None
    if len(data) > limit:
        raise error(name, f"larger than the {limit >> 20} MB an input file may hold")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(name, f"not UTF-8 text: {exc.reason} at byte {exc.start}") from None


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a key given twice in one mapping (PyYAML keeps the
    last silently: two ``planner:`` sections would drop the first without a word) and an
    integer too long for Python to convert (a plain ValueError in PyYAML)."""

    def construct_mapping(self, node: yaml.MappingNode,
                          deep: bool = False) -> dict[Any, Any]:
        if isinstance(node, yaml.MappingNode):
            seen: set[Any] = set()
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue  # ``<<: *base``: its keys may be overridden, as YAML says
                key = self.construct_object(key_node, deep=deep)
                try:
                    if key in seen:
                        raise yaml.constructor.ConstructorError(
                            None, None, f"duplicate key {key!r}", key_node.start_mark)
                    seen.add(key)
                except TypeError:
                    pass  # an unhashable key: SafeConstructor refuses it itself
        return super().construct_mapping(node, deep=deep)

    def construct_yaml_int(self, node: yaml.ScalarNode) -> int:
        try:
            return super().construct_yaml_int(node)
        except ValueError as exc:
            raise yaml.constructor.ConstructorError(
                None, None, f"integer out of range ({str(exc).split(';')[0]})",
                node.start_mark) from None


_StrictLoader.add_constructor("tag:yaml.org,2002:int", _StrictLoader.construct_yaml_int)


def _yaml_error(exc: yaml.YAMLError) -> str:
    """One line: the problem and where (PyYAML's message spans several, with a snippet)."""
    if isinstance(exc, yaml.MarkedYAMLError):
        mark = exc.problem_mark or exc.context_mark
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        what = " ".join(p for p in (exc.context, exc.problem) if p)
        return " ".join(f"{what}{where}".split())
    return " ".join(str(exc).split())


def _check_size(value: Any) -> None:
    """Walk ``value`` with every alias expanded; raise ValueError past the bounds."""
    count = 0
    stack: list[tuple[Any, int]] = [(value, 0)]
    while stack:
        item, depth = stack.pop()
        count += 1
        if count > MAX_YAML_VALUES:
            raise ValueError(f"more than {MAX_YAML_VALUES} values once its aliases are "
                             "expanded (an alias bomb or a recursive alias?)")
        if depth > MAX_YAML_DEPTH:
            raise ValueError(f"nested deeper than {MAX_YAML_DEPTH} levels")
        if isinstance(item, dict):
            stack.extend((v, depth + 1) for kv in item.items() for v in kv)
        elif isinstance(item, list):
            stack.extend((v, depth + 1) for v in item)


def parse_yaml(text: str) -> Any:
    """Parse YAML text with the bounds of :class:`_StrictLoader` and :func:`_check_size`.

    Raises:
        ValueError: the text is not valid YAML, repeats a key or exceeds the bounds; the
            message is one line.
    """
    try:
        value = yaml.load(text, Loader=_StrictLoader)  # a SafeLoader: no arbitrary objects
    except yaml.YAMLError as exc:
        raise ValueError(f"not valid YAML: {_yaml_error(exc)}") from None
    except RecursionError:
        raise ValueError(f"not valid YAML: nested deeper than {MAX_YAML_DEPTH} levels"
                         ) from None
    _check_size(value)
    return value


@dataclass(frozen=True, kw_only=True)
class MapSettings:
    """Where the map comes from: a file, else the Manhattan generator with ``seed``."""

    file: str | None = None
    seed: int = 0
    manhattan: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class VehicleParams:
    """Airframe and autopilot constants.

    Attributes:
        airspeed: constant airspeed, m/s (29, paper Table 1).
        roll_tau: first-order roll time constant τ, s.
        bank_limit_deg: |φ| limit, degrees (ArduPlane ROLL_LIMIT_DEG default 45).
        physics_hz: integration rate, Hz (≥ 50).
        climb_rate: maximum vertical speed, m/s.
        loiter_radius: LOITER circle radius, m (Plane's WP_LOITER_RAD; R_min by default).
    """

    airspeed: float = 29.0
    roll_tau: float = 0.5
    bank_limit_deg: float = 45.0
    physics_hz: float = 50.0
    climb_rate: float = 5.0
    loiter_radius: float = 100.0

    @property
    def bank_limit(self) -> float:
        return math.radians(self.bank_limit_deg)


# The initial behavioural record is driven before a run (about 0.5 ms a passage): a bound
# keeps a typing slip (10**18) from a set-up that never ends.
_MAX_RECORD = 10_000


@dataclass(frozen=True, kw_only=True)
class ScenarioSpec:
    """One closed-loop run.

    Attributes:
        behaviour: the target's behaviour set (sim_bridge.target.BEHAVIOURS).
        duration: simulated seconds (300 by default, as in section 6).
        n_uavs: number of UAVs (2, Table 1).
        start_distance: the UAVs start this far from the target's start, m (uniform).
        record_length: passages in the initial behavioural record (section 6).
        target: the simulated target's dynamics (:class:`gcs.target_dynamics.TargetDynamics`:
            cruise speeds, accelerations, stops, decision distance), the truth it drives;
            the planner's model of it is ``planner.target``, which must not rule out what
            this one does (:func:`gcs.target_dynamics.check_target_models`).
    """

    behaviour: str = "traffic_rules"
    duration: float = 300.0
    n_uavs: int = 2
    start_distance: tuple[float, float] = (150.0, 300.0)
    record_length: int = 10
    target: TargetDynamics = field(default_factory=TargetDynamics)

    def __post_init__(self) -> None:
        if self.behaviour not in BEHAVIOURS:
            raise ConfigError("scenario.behaviour",
                              f"one of {list(BEHAVIOURS)}, not {self.behaviour!r}")
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ConfigError("scenario.duration",
                              f"must be a finite number > 0, not {self.duration}")
        if self.n_uavs < 1:
            raise ConfigError("scenario.n_uavs", f"must be >= 1, not {self.n_uavs}")
        if len(self.start_distance) != 2:
            raise ConfigError("scenario.start_distance", "must be [low, high], m")
        low, high = self.start_distance
        if not (math.isfinite(low) and math.isfinite(high) and 0 <= low <= high):
            raise ConfigError("scenario.start_distance",
                              f"needs finite 0 <= low <= high, m, not [{low}, {high}]")
        # The record is driven before the run (about 0.5 ms a passage): a bound keeps a
        # typing slip (10**18) from a set-up that never ends.
        if not 1 <= self.record_length <= _MAX_RECORD:
            raise ConfigError("scenario.record_length",
                              f"must be in 1..{_MAX_RECORD} passages, not {self.record_length}")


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
        text = read_text_file(path, limit=MAX_CONFIG_BYTES, error=ConfigError, name=where)
        try:
            raw = parse_yaml(text) or {}
        except ValueError as exc:
            raise ConfigError(where, str(exc)) from None
    return settings_from_mapping(raw, path)


def settings_from_mapping(raw: Any, path: str | Path | None = None) -> Settings:
    """Validate a parsed configuration (the mapping of sections a file holds); ``path`` is
    the file it came from (errors name it; a relative ``map.file`` is resolved against it).

    Raises:
        ConfigError: a section or field is invalid; the message names the file and field.
    """
    where = str(path) if path is not None else "<defaults>"
    if not isinstance(raw, dict):
        raise ConfigError(where, "must hold a mapping of sections")
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{where}: {unknown[0]}", f"unknown section; known: {list(SECTIONS)}")
    try:
        map_settings = dataclass_from_mapping(MapSettings, raw.get("map") or {}, "map")
        if map_settings.manhattan:
            spec = dataclass_from_mapping(ManhattanSpec, map_settings.manhattan,
                                          "map.manhattan")
            # The generator lays out every block before the map's cell bound is applied:
            # blocks_x 10**12 never returned. The map loader's bound applies to it first.
            for name in ("blocks_x", "blocks_y"):
                side = getattr(spec, name) * spec.pitch
                if side > MAX_EXTENT:
                    raise ConfigError(f"map.manhattan.{name}",
                                      f"{getattr(spec, name)} blocks of {spec.pitch:g} m span "
                                      f"{side:.6g} m, more than {MAX_EXTENT:g} m")
        planner = dataclass_from_mapping(PlannerConfig, raw.get("planner") or {}, "planner")
        vehicle = dataclass_from_mapping(VehicleParams, raw.get("vehicle") or {}, "vehicle")
        scenario = dataclass_from_mapping(ScenarioSpec, raw.get("scenario") or {}, "scenario")
        check_target_models(planner.target, scenario.target)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc.field}", exc.reason) from None
    if map_settings.file is not None and path is not None:
        file = Path(map_settings.file)
        if not file.is_absolute():
            file = Path(path).parent / file
        map_settings = dataclasses.replace(map_settings, file=str(file))
    return Settings(path=str(path) if path else None, map=map_settings, planner=planner,
                    vehicle=vehicle, scenario=scenario, raw=raw)


MAX_RECORD_BYTES = 4 * 1024 * 1024  # 10,000 passages of about 200 bytes, with room to spare


def read_initial_record(path: str | Path, *, option: str = "--initial-record"
                        ) -> tuple[Passage, ...]:
    """An initial behavioural record (paper section 6) from a JSON file: a list of passages,
    each with :class:`planner.behaviour.Passage`'s fields, oldest first
    (:func:`planner.behaviour.passages_to_json` writes it).

    Raises:
        ConfigError: naming ``option`` (and the passage and field): unreadable, not JSON, a
            key given twice, or a passage that is not one.
    """
    text = read_text_file(path, limit=MAX_RECORD_BYTES, error=ConfigError, name=option)
    try:
        doc = json.loads(text, object_pairs_hook=unique_keys)
    except DuplicateKeyError as exc:
        raise ConfigError(option, f"{path}: not valid JSON: {exc}") from None
    except (ValueError, RecursionError) as exc:
        raise ConfigError(option, f"{path}: not valid JSON: {str(exc)[:120]}") from None
    try:
        return BehaviourHistory.seeded(passages_from_json(doc)).passages
    except BehaviourError as exc:
        raise ConfigError(f"{option}: {path}: {exc.what}", exc.reason) from None


def read_map_file(path: str | Path) -> CityMap:
    """Load a persense map JSON file; errors name the file and the element."""
    text = read_text_file(path, limit=MAX_MAP_BYTES, error=MapError, name=str(path))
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
