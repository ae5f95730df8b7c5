"""What persense reads from OpenStreetMap tags (docs/map-import.md): lengths with units,
building heights, one-way rules, drivable highway classes and their default widths.

Pure functions of tag dictionaries; the importer (:mod:`gcs.map_import`) applies them.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping

from planner.errors import PlannerError

__all__ = [
    "DEFAULT_HIGHWAYS",
    "HIGHWAY_WIDTHS",
    "TagError",
    "building_height",
    "is_building",
    "is_drivable",
    "oneway_direction",
    "parse_length",
    "parse_levels",
    "road_width",
]

# Default carriageway width per drivable highway class, m: the paved width a car uses,
# from typical lane counts (3.0-3.5 m a lane). A motorway or trunk carriageway is one
# direction of a dual road, which OpenStreetMap maps as two one-way ways.
HIGHWAY_WIDTHS: dict[str, float] = {
    "motorway": 11.0, "motorway_link": 5.0,
    "trunk": 10.0, "trunk_link": 5.0,
    "primary": 10.0, "primary_link": 5.0,
    "secondary": 9.0, "secondary_link": 5.0,
    "tertiary": 8.0, "tertiary_link": 5.0,
    "unclassified": 6.0,
    "residential": 6.0,
    "road": 6.0,
    "living_street": 5.0,
    "service": 4.0,
}
# Imported unless --highways says otherwise: every public road a car may drive through.
# service (driveways, parking aisles, yards) is left out: it multiplies dead ends and tiny
# junctions; --highways adds it.
DEFAULT_HIGHWAYS: tuple[str, ...] = tuple(c for c in HIGHWAY_WIDTHS if c != "service")

_FEET = 0.3048
_INCH = 0.0254
_LENGTH = re.compile(r"(\d+(?:\.\d*)?|\.\d+)\s*(m|metres?|meters?|ft|feet|foot|')?")
_FEET_INCHES = re.compile(r"(\d+)\s*'\s*(\d+(?:\.\d*)?)\s*\"")
_ONEWAY_FORWARD = frozenset({"yes", "true", "1"})
_ONEWAY_BACKWARD = frozenset({"-1", "reverse"})
# A reversible or alternating road carries traffic both ways, at different times.
_ONEWAY_BOTH = frozenset({"no", "false", "0", "reversible", "alternating"})
_NOT_FOR_CARS = frozenset({"no"})


class TagError(PlannerError, ValueError):
    """A tag value the importer does not know how to read (``way 123: oneway='maybe'``)."""

    def __init__(self, element: str, key: str, value: str, expected: str) -> None:
        super().__init__(element, key, value, expected)
        self.element = element
        self.key = key
        self.value = value
        self.expected = expected

    def __str__(self) -> str:
        return f"{self.element}: {self.key}={self.value!r} is not {self.expected}"


def parse_length(text: str) -> float | None:
    """A length tag in metres (OpenStreetMap's ``height``, ``width``): ``12``, ``12 m``,
    ``12.5m``, ``40 ft``, ``40'``, ``12'6"``. None when it is none of these or not > 0."""
    s = text.strip().lower()
    m = _FEET_INCHES.fullmatch(s)
    if m:
        value = int(m[1]) * _FEET + float(m[2]) * _INCH
    else:
        m = _LENGTH.fullmatch(s)
        if m is None:
            return None
        value = float(m[1]) * (_FEET if m[2] in ("ft", "feet", "foot", "'") else 1.0)
    return value if math.isfinite(value) and value > 0.0 else None


def parse_levels(text: str) -> float | None:
    """``building:levels``: a number of storeys above ground (fractions allowed), > 0."""
    try:
        value = float(text.strip())
    except ValueError:
        return None
    return value if math.isfinite(value) and value > 0.0 else None


def is_building(tags: Mapping[str, str]) -> bool:
    """A building outline or a part of one (Simple 3D Buildings' ``building:part``)."""
    return tags.get("building", "no") != "no" or tags.get("building:part", "no") != "no"


def building_height(tags: Mapping[str, str], *, storey_height: float,
                    default_height: float, max_height: float = 1000.0) -> tuple[float, str, bool]:
    """The height of a building or part, m, and where it came from.

    ``height`` (units parsed) first, else ``building:levels`` x ``storey_height``, else
    ``default_height``. A value that cannot be read, or above ``max_height``, is skipped.

    Returns:
        (height m, source: "height" | "levels" | "default", whether a value was skipped).
    """
    bad = False
    if "height" in tags:
        h = parse_length(tags["height"])
        if h is not None and h <= max_height:
            return h, "height", False
        bad = True
    if "building:levels" in tags:
        n = parse_levels(tags["building:levels"])
        if n is not None and n * storey_height <= max_height:
            return n * storey_height, "levels", bad
        bad = True
    return default_height, "default", bad


def is_drivable(tags: Mapping[str, str], classes: frozenset[str]) -> bool:
    """A way a car may drive on: its ``highway`` class is one of ``classes``, it is no area
    (a pedestrian square), and neither ``motorcar``, ``motor_vehicle``, ``vehicle`` nor
    ``access`` (the most specific one given) says ``no``."""
    if tags.get("highway") not in classes or tags.get("area") == "yes":
        return False
    for key in ("motorcar", "motor_vehicle", "vehicle", "access"):
        if key in tags:
            return tags[key] not in _NOT_FOR_CARS
    return True


def oneway_direction(tags: Mapping[str, str], element: str) -> int:
    """+1: one-way in the way's direction, -1: against it, 0: both ways.

    ``oneway=yes|true|1`` and ``-1|reverse``; ``junction=roundabout`` or ``circular`` is
    one-way unless ``oneway`` says otherwise (OpenStreetMap: a roundabout implies oneway=yes).

    Raises:
        TagError: naming ``element``: an ``oneway`` value outside those and
            ``no|false|0|reversible|alternating``.
    """
    value = tags.get("oneway")
    if value is None:
        return 1 if tags.get("junction") in ("roundabout", "circular") else 0
    v = value.strip().lower()
    if v in _ONEWAY_FORWARD:
        return 1
    if v in _ONEWAY_BACKWARD:
        return -1
    if v in _ONEWAY_BOTH:
        return 0
    raise TagError(element, "oneway", value,
                   "one of yes, true, 1, -1, reverse, no, false, 0, reversible, alternating")


def road_width(tags: Mapping[str, str], *, max_width: float = 100.0) -> tuple[float, bool]:
    """The carriageway width, m: ``width`` (units parsed), else the class's default
    (:data:`HIGHWAY_WIDTHS`).

    Returns:
        (width m, whether a ``width`` value was unreadable and skipped).
    """
    if "width" in tags:
        w = parse_length(tags["width"])
        if w is not None and w <= max_width:
            return w, False
        return HIGHWAY_WIDTHS[tags["highway"]], True
    return HIGHWAY_WIDTHS[tags["highway"]], False
