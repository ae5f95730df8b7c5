"""Validation of what arrives over MQTT: detections and operator commands. Pure.

Every payload on ``{prefix}/detections/{target}`` and ``{prefix}/cmd`` comes from outside the
daemon and is treated as hostile until it has passed, in order:

1. a size limit (``too_large``), before it is parsed at all;
2. UTF-8 JSON (``not_json``) with every key once per object (``duplicate_key``: Python's JSON
   reader keeps the last of two, so ``{"lat": 1, "lat": 2}`` would mean what the last says
   while a schema validator or another reader may take the first);
3. the JSON Schema of its topic, docs/schemas/detection.schema.json or cmd.schema.json
   (``schema``): required fields, types, integer ranges, no unknown fields;
4. finite numbers (``not_finite``: NaN, ±Infinity and numbers too large for a float, which
   Python's JSON reader accepts although JSON has none) and physical ranges (``out_of_range``):
   WGS-84 latitude and longitude, a detection's ``h_acc`` (at least :data:`MIN_H_ACC`, at
   most :data:`MAX_CUE_SIGMA`) and
   velocity (each axis at most :data:`MAX_CUE_SPEED`), and a cue's ``sigma`` (at most
   ``max_sigma``) and speed (``hypot(vn, ve)`` at most ``max_speed``). Unbounded, a σ² of
   1e200 overflows the track estimator's covariance; for a cue the daemon passes bounds from
   the map and the target model.

What needs the daemon's state -- the tracked target, the operating area, the vehicles' clock
-- is judged by ``gcs.daemon.detection_from_json``: ``other_target`` (a ``target_id`` the
daemon does not track), ``outside_area``, ``future``, ``stale`` and ``no_clock`` (no
SYSTEM_TIME heard yet, so Unix time cannot be put on the vehicles' clock). Every failure is an
:class:`InputRejected` whose ``reason`` is one of :data:`REJECT_REASONS`: the key it is
counted under in the status.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any, Literal

from planner.errors import PlannerError
from planner.strict_json import DuplicateKeyError, unique_keys

__all__ = [
    "COMMAND_ID",
    "MAX_CUE_SIGMA",
    "MAX_CUE_SPEED",
    "MIN_H_ACC",
    "REJECT_REASONS",
    "DetectionDoc",
    "InputRejected",
    "OperatorCommand",
    "operator_command_id",
    "parse_detection",
    "parse_operator_command",
]

REJECT_REASONS = ("too_large", "not_json", "duplicate_key", "schema", "not_finite",
                  "out_of_range", "other_target", "outside_area", "future", "stale", "no_clock")
"""Why an MQTT payload was refused (the keys of the status's ``mqtt_rejected``)."""

LEVELS = ("none", "dynamics", "road", "all")

_DETECTION_FIELDS = frozenset({"target_id", "time_unix_us", "time_boot_ms", "lat", "lon", "alt",
                               "velocity", "h_acc", "vel_acc", "source"})
_VELOCITY_FIELDS = frozenset({"north", "east", "down"})
_SOURCE_FIELDS = frozenset({"sysid", "compid"})
_COMMAND_FIELDS: dict[str, frozenset[str]] = {
    "pause": frozenset({"cmd", "id", "vehicle"}),
    "resume": frozenset({"cmd", "id", "vehicle"}),
    "level": frozenset({"cmd", "id", "level"}),
    "planner": frozenset({"cmd", "id", "planner"}),
    "cue": frozenset({"cmd", "id", "lat", "lon", "vn", "ve", "sigma"}),
}
COMMAND_ID = re.compile(r"[A-Za-z0-9._:-]{1,64}")
"""A command's ``id`` (also the schema's pattern): chosen by the client, echoed in the status's
``last_commands``; letters, digits and ``. _ : -`` only, as it goes into logs."""
_MAX_UINT64 = 2**64 - 1
MAX_CUE_SIGMA = 100_000.0
"""The largest cue ``sigma`` or detection ``h_acc`` any map admits, m (also the schemas')."""
MIN_H_ACC = 0.1
"""The smallest detection ``h_acc`` accepted, m (also the schema's). No camera geolocates a
ground vehicle from the air to better than 10 cm; an ``h_acc`` of 1e-300 would make one
detection outweigh every other (the track estimator also floors σ at this value)."""
MAX_CUE_SPEED = 100.0
"""The largest cue ``vn``/``ve`` or detection velocity axis any target admits, m/s (also the
schemas')."""


class InputRejected(PlannerError, ValueError):
    """An MQTT payload that was refused; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(reason, detail)
        self.reason = reason
        self.detail = detail

    def __str__(self) -> str:
        return f"{self.reason}: {self.detail}"


@dataclass(frozen=True, slots=True)
class DetectionDoc:
    """A detection that passed the schema, finite and range checks (wire units).

    Attributes:
        target_id: which target. time_unix_us: the camera frame, Unix µs (vehicles' clock).
        lat, lon: WGS-84, degrees. velocity: (north, east), m/s, or None.
        h_acc: 1σ per axis, m, or None. sysid: the source UAV.
    """

    target_id: int
    time_unix_us: int
    lat: float
    lon: float
    velocity: tuple[float, float] | None
    h_acc: float | None
    sysid: int


@dataclass(frozen=True, slots=True)
class OperatorCommand:
    """An operator command that passed its schema (docs/schemas/cmd.schema.json).

    ``value`` is the ``level`` or ``planner`` name; ``vehicle`` the MAVLink system id a
    ``pause`` or ``resume`` is for (None: every vehicle); ``lat``/``lon`` (degrees),
    ``vn``/``ve`` (m/s) and ``sigma`` (m) belong to ``cue``; ``id`` is the client's name
    for the command (:data:`COMMAND_ID`), or None.
    """

    cmd: Literal["pause", "resume", "level", "planner", "cue"]
    id: str | None = None
    value: str | None = None
    vehicle: int | None = None
    lat: float = 0.0
    lon: float = 0.0
    vn: float = 0.0
    ve: float = 0.0
    sigma: float = 10.0


def _load(payload: bytes | str, max_bytes: int) -> Any:
    raw = payload.encode("utf-8", "surrogatepass") if isinstance(payload, str) else payload
    if len(raw) > max_bytes:
        raise InputRejected("too_large", f"{len(raw)} bytes > {max_bytes}")
    try:
        return json.loads(raw.decode("utf-8"), object_pairs_hook=unique_keys)
    except DuplicateKeyError as exc:
        raise InputRejected("duplicate_key", f"key {exc.key[:40]!r} given twice in one "
                                             "object") from None
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise InputRejected("not_json", str(exc)[:120]) from None


def _fields(doc: Any, allowed: frozenset[str], where: str) -> dict[str, Any]:
    if not isinstance(doc, dict):
        raise InputRejected("schema", f"{where} must be an object, not {type(doc).__name__}")
    unknown = sorted(set(doc) - allowed)
    if unknown:
        raise InputRejected("schema", f"{where}: unknown field {unknown[0]!r}")
    return doc


def _integer(doc: dict[str, Any], key: str, lo: int, hi: int, *, required: bool = True,
             ) -> int | None:
    if key not in doc:
        if required:
            raise InputRejected("schema", f"{key} is required")
        return None
    value = doc[key]
    # JSON Schema's "integer" also admits 1.0; bool is never one.
    if isinstance(value, float) and math.isfinite(value) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputRejected("schema", f"{key} must be an integer")
    if not lo <= value <= hi:
        raise InputRejected("schema", f"{key} {value} outside [{lo}, {hi}]")
    return value


def _number(doc: dict[str, Any], key: str, *, required: bool = False) -> float | None:
    if key not in doc:
        if required:
            raise InputRejected("schema", f"{key} is required")
        return None
    value = doc[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputRejected("schema", f"{key} must be a number")
    try:
        x = float(value)
    except OverflowError:
        raise InputRejected("not_finite", f"{key} does not fit a float") from None
    if not math.isfinite(x):
        raise InputRejected("not_finite", f"{key} is {value}")
    return x


def _lat_lon(doc: dict[str, Any]) -> tuple[float, float]:
    lat = _number(doc, "lat", required=True)
    lon = _number(doc, "lon", required=True)
    assert lat is not None and lon is not None
    if not -90.0 <= lat <= 90.0:
        raise InputRejected("out_of_range", f"lat {lat} outside [-90, 90]")
    if not -180.0 <= lon <= 180.0:
        raise InputRejected("out_of_range", f"lon {lon} outside [-180, 180]")
    return lat, lon


def parse_detection(payload: bytes | str, *, max_bytes: int = 4096) -> DetectionDoc:
    """Check one detection payload (docs/schemas/detection.schema.json).

    Raises:
        InputRejected: too large, not JSON, not the schema, not finite, or out of range.
    """
    doc = _fields(_load(payload, max_bytes), _DETECTION_FIELDS, "a detection")
    target_id = _integer(doc, "target_id", 0, _MAX_UINT64)
    time_unix_us = _integer(doc, "time_unix_us", 0, _MAX_UINT64)
    _integer(doc, "time_boot_ms", 0, _MAX_UINT64, required=False)
    lat, lon = _lat_lon(doc)
    _number(doc, "alt")
    for key in ("h_acc", "vel_acc"):
        value = _number(doc, key)
        if value is not None and value < 0:
            raise InputRejected("schema", f"{key} {value} < 0")
    h_acc = _number(doc, "h_acc")
    if h_acc is not None and h_acc > MAX_CUE_SIGMA:
        raise InputRejected("out_of_range", f"h_acc {h_acc:g} m > {MAX_CUE_SIGMA:g} m")
    if h_acc is not None and h_acc < MIN_H_ACC:
        raise InputRejected("out_of_range", f"h_acc {h_acc:g} m < {MIN_H_ACC:g} m, the "
                                            "finest accuracy a camera geolocates to")
    velocity = None
    if "velocity" in doc:
        vel = _fields(doc["velocity"], _VELOCITY_FIELDS, "velocity")
        north = _number(vel, "north", required=True)
        east = _number(vel, "east", required=True)
        _number(vel, "down")
        assert north is not None and east is not None
        if max(abs(north), abs(east)) > MAX_CUE_SPEED:
            raise InputRejected("out_of_range", f"velocity ({north:g}, {east:g}) m/s outside "
                                                f"±{MAX_CUE_SPEED:g}")
        velocity = (north, east)
    if "source" not in doc:
        raise InputRejected("schema", "source is required")
    source = _fields(doc["source"], _SOURCE_FIELDS, "source")
    sysid = _integer(source, "sysid", 1, 255)
    _integer(source, "compid", 0, 255, required=False)
    assert target_id is not None and time_unix_us is not None and sysid is not None
    return DetectionDoc(target_id=target_id, time_unix_us=time_unix_us, lat=lat, lon=lon,
                        velocity=velocity, h_acc=h_acc, sysid=sysid)


def parse_operator_command(payload: bytes | str, *, max_bytes: int = 4096,
                           max_sigma: float = MAX_CUE_SIGMA,
                           max_speed: float = math.inf) -> OperatorCommand:
    """Check one operator command (docs/schemas/cmd.schema.json).

    Args:
        max_sigma: the largest cue ``sigma`` accepted, m.
        max_speed: the largest cue speed ``hypot(vn, ve)`` accepted, m/s (each of ``vn``
            and ``ve`` is at most :data:`MAX_CUE_SPEED` regardless, as in the schema).

    Raises:
        InputRejected: too large, not JSON, not the schema, not finite, or out of range.
    """
    doc = _load(payload, max_bytes)
    if not isinstance(doc, dict) or not isinstance(doc.get("cmd"), str):
        raise InputRejected("schema", 'an operator command is {"cmd": ...}')
    cmd = doc["cmd"]
    if cmd not in _COMMAND_FIELDS:
        raise InputRejected("schema", f"unknown cmd {cmd[:40]!r}")
    _fields(doc, _COMMAND_FIELDS[cmd], f"cmd {cmd}")
    command_id = _command_id(doc)
    if "id" in doc and command_id is None:
        raise InputRejected("schema", "id must be 1 to 64 letters, digits or . _ : -")
    match cmd:
        case "pause" | "resume":
            vehicle = doc.get("vehicle")
            if vehicle is not None and (isinstance(vehicle, bool) or not isinstance(vehicle, int)
                                        or not 1 <= vehicle <= 255):
                raise InputRejected("schema", "vehicle must be a MAVLink system id, 1 to 255")
            return OperatorCommand(cmd, id=command_id, vehicle=vehicle)
        case "level":
            level = doc.get("level")
            if level not in LEVELS:
                raise InputRejected("schema", f"level must be one of {list(LEVELS)}")
            return OperatorCommand("level", id=command_id, value=str(level))
        case "planner":
            name = doc.get("planner")
            if not isinstance(name, str) or not name or len(name) > 64:
                raise InputRejected("schema", "planner must be a name")
            return OperatorCommand("planner", id=command_id, value=name)
        case _:
            lat, lon = _lat_lon(doc)
            sigma = _number(doc, "sigma")
            if sigma is not None and sigma <= 0:
                raise InputRejected("schema", f"sigma {sigma} must be > 0")
            if sigma is not None and sigma > min(max_sigma, MAX_CUE_SIGMA):
                raise InputRejected("out_of_range", f"sigma {sigma:g} m > "
                                                    f"{min(max_sigma, MAX_CUE_SIGMA):g} m")
            vn, ve = _number(doc, "vn") or 0.0, _number(doc, "ve") or 0.0
            for key, v in (("vn", vn), ("ve", ve)):
                if abs(v) > MAX_CUE_SPEED:
                    raise InputRejected("out_of_range", f"{key} {v:g} m/s outside "
                                                        f"±{MAX_CUE_SPEED:g}")
            if math.hypot(vn, ve) > max_speed:
                raise InputRejected("out_of_range", f"speed {math.hypot(vn, ve):g} m/s > "
                                                    f"{max_speed:g} m/s")
            return OperatorCommand("cue", id=command_id, lat=lat, lon=lon, vn=vn, ve=ve,
                                   sigma=sigma if sigma is not None else 10.0)


def _command_id(doc: dict[str, Any]) -> str | None:
    value = doc.get("id")
    return value if isinstance(value, str) and COMMAND_ID.fullmatch(value) else None


def operator_command_id(payload: bytes | str, *, max_bytes: int = 4096) -> str | None:
    """The ``id`` of an operator command, when it has a valid one, whatever else is wrong
    with it: a refusal is reported under the id the client chose. None when the payload is
    not a JSON object or its id is missing or invalid."""
    try:
        doc = _load(payload, max_bytes)
    except InputRejected:
        return None
    return _command_id(doc) if isinstance(doc, dict) else None
