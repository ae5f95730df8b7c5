"""The persense map format (JSON), documented in docs/map-format.md and docs/map.schema.json.

Only text and dicts cross this module's boundary: reading and writing files is the shell's
job. :func:`map_from_dict` validates everything and names the offending element.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
from scipy.sparse.csgraph import connected_components

from .citymap import (
    Building,
    CityMap,
    Intersection,
    RoadNetwork,
    Segment,
    cardinal_of,
    check_road_ids,
    turn_angle,
)
from .config import brief_repr, number_or_reason
from .errors import MapError
from .geodesy import GeodeticOrigin
from .strict_json import DuplicateKeyError, unique_keys

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MAX_EXTENT",
    "MAX_FOOTPRINT_VERTICES",
    "SUPPORTED_VERSIONS",
    "attribution_of",
    "cardinal_flags",
    "map_from_dict",
    "map_from_json",
    "map_to_dict",
    "map_to_json",
    "point_in_polygon",
    "validate_map",
]

FORMAT_NAME = "persense-map"
FORMAT_VERSION = 2
"""The version the writer writes. Version 1 (straight segments only, no ``points``) still
loads unchanged."""
SUPPORTED_VERSIONS = (1, 2)
# The longest side of a map's cell grid, m. The free-space test (planner._free_space) buckets
# the whole extent in 20 m squares; 20 km (a 14 km square of 10 m cells is the cell cap,
# citymap.MAX_CELLS) keeps that to a million buckets, where a map of 1e9 m cells, whose grid
# is aligned on multiples of the cell size, asked for 10^16 and never started.
MAX_EXTENT = 20_000.0
# Vertices of one footprint: the simple-polygon test is quadratic in them (a 64 MB file could
# hold one footprint of three million, days of work). OpenStreetMap caps a way, and so a
# simple building outline, at 2000 nodes.
MAX_FOOTPRINT_VERTICES = 2000


def _keys(
    obj: Any, path: str, required: set[str], optional: frozenset[str] | set[str] = frozenset()
) -> None:
    if not isinstance(obj, dict):
        raise MapError(path, f"must be an object, not {type(obj).__name__}")
    missing = required - obj.keys()
    if missing:
        raise MapError(path, f"missing key(s) {sorted(missing)}")
    unknown = obj.keys() - required - optional
    if unknown:
        raise MapError(path, f"unknown key(s) {sorted(unknown)}")


def _num(value: Any, path: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MapError(path, f"must be a number, not {type(value).__name__}")
    v = number_or_reason(value)
    if isinstance(v, str):
        raise MapError(path, v)
    if positive and v <= 0.0:
        raise MapError(path, f"must be > 0, not {value!r}")
    return v


def _int(value: Any, path: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise MapError(path, f"must be an integer, not {brief_repr(value)}")
    return value


def _list(value: Any, path: str) -> list[Any]:
    if not isinstance(value, list):
        raise MapError(path, f"must be a list, not {type(value).__name__}")
    return value


#: The longest ``attribution`` a map may carry, characters.
MAX_ATTRIBUTION = 500


def attribution_of(value: Any) -> str:
    """A map's ``attribution``, checked: one line of printable text, at most
    :data:`MAX_ATTRIBUTION` characters.

    Raises:
        MapError: naming ``attribution``.
    """
    if not isinstance(value, str):
        raise MapError("attribution", f"must be a string, not {brief_repr(value)}")
    if len(value) > MAX_ATTRIBUTION:
        raise MapError("attribution", f"{len(value)} characters, more than {MAX_ATTRIBUTION}")
    if not value.isprintable():
        raise MapError("attribution", "must be one line of printable text")
    return value


def map_from_dict(data: Any) -> CityMap:
    """Parse and validate a map in the persense map format.

    Raises:
        MapError: naming the offending element, for any schema or consistency violation.
    """
    _keys(data, "map", {"origin", "cell_size", "buildings", "roads"},
          {"format", "version", "attribution"})
    if data.get("format", FORMAT_NAME) != FORMAT_NAME:
        raise MapError("format", f"must be {FORMAT_NAME!r}, not {brief_repr(data['format'])}")
    version = data.get("version", 1)
    if isinstance(version, bool) or version not in SUPPORTED_VERSIONS:  # true == 1 in Python
        raise MapError("version", f"unsupported version {brief_repr(version)}")
    o = data["origin"]
    _keys(o, "origin", {"lat", "lon"}, {"alt"})
    lat = _num(o["lat"], "origin.lat")
    lon = _num(o["lon"], "origin.lon")
    if not -90 <= lat <= 90:
        raise MapError("origin.lat", f"{lat} is outside [-90, 90]")
    if not -180 <= lon <= 180:
        raise MapError("origin.lon", f"{lon} is outside [-180, 180]")
    origin = GeodeticOrigin(lat, lon, _num(o.get("alt", 0.0), "origin.alt"))
    cell_size = _num(data["cell_size"], "cell_size", positive=True)

    buildings = []
    for i, b in enumerate(_list(data["buildings"], "buildings")):
        p = f"buildings[{i}]"
        _keys(b, p, {"footprint", "height"})
        pts = _list(b["footprint"], f"{p}.footprint")
        if len(pts) < 3:
            raise MapError(f"{p}.footprint", f"needs at least 3 vertices, has {len(pts)}")
        if len(pts) > MAX_FOOTPRINT_VERTICES:
            raise MapError(f"{p}.footprint", f"has {len(pts)} vertices, more than "
                                             f"{MAX_FOOTPRINT_VERTICES}")
        fp = []
        for j, xy in enumerate(pts):
            q = f"{p}.footprint[{j}]"
            if not isinstance(xy, list) or len(xy) != 2:
                raise MapError(q, "must be a pair [x, y]")
            fp.append((_num(xy[0], f"{q}[0]"), _num(xy[1], f"{q}[1]")))
        crossing = _crossing_edges(np.array(fp))
        if crossing is not None:
            i, j = crossing
            raise MapError(f"{p}.footprint", f"is not a simple polygon: edge {i} (vertices "
                           f"{i}-{(i + 1) % len(fp)}) meets edge {j} (vertices "
                           f"{j}-{(j + 1) % len(fp)})")
        building = Building(np.array(fp), _num(b["height"], f"{p}.height", positive=True))
        if building.area <= 1e-9:
            raise MapError(f"{p}.footprint", "has zero area")
        buildings.append(building)

    roads = data["roads"]
    _keys(roads, "roads", {"intersections", "segments"})
    intersections = []
    given_d: dict[int, list[int]] = {}
    for i, n in enumerate(_list(roads["intersections"], "roads.intersections")):
        p = f"roads.intersections[{i}]"
        _keys(n, p, {"id", "x", "y"}, {"d"})
        intersections.append(Intersection(_int(n["id"], f"{p}.id"), _num(n["x"], f"{p}.x"),
                                          _num(n["y"], f"{p}.y")))
        if "d" in n:
            d = _list(n["d"], f"{p}.d")
            if len(d) != 4 or any(v not in (0, 1) or isinstance(v, bool) for v in d):
                raise MapError(f"{p}.d", "must be four 0/1 flags for [N, E, S, W]")
            given_d[i] = d
    segments = []
    for i, s in enumerate(_list(roads["segments"], "roads.segments")):
        p = f"roads.segments[{i}]"
        _keys(s, p, {"id", "from", "to", "width"}, {"oneway", "points"})
        oneway = s.get("oneway", False)
        if not isinstance(oneway, bool):
            raise MapError(f"{p}.oneway", f"must be true or false, not {oneway!r}")
        points = _polyline(s["points"], f"{p}.points", version) if "points" in s else ()
        segments.append(Segment(_int(s["id"], f"{p}.id"), _int(s["from"], f"{p}.from"),
                                _int(s["to"], f"{p}.to"),
                                _num(s["width"], f"{p}.width", positive=True), oneway, points))
    city = CityMap.build(tuple(buildings), tuple(intersections), tuple(segments),
                         cell_size=cell_size, origin=origin,
                         attribution=attribution_of(data.get("attribution", "")))
    x0, y0, x1, y1 = city.extent
    if max(x1 - x0, y1 - y0) > MAX_EXTENT:
        raise MapError("cell_size", f"the cell grid of {cell_size:g} m cells spans "
                                    f"{x1 - x0:.6g} m x {y1 - y0:.6g} m, more than "
                                    f"{MAX_EXTENT:g} m; use smaller cells, or check for a "
                                    "building or intersection far from the others")
    validate_map(city)
    for i, d in given_d.items():
        derived = cardinal_flags(city.roads, i)
        if derived is None:
            raise MapError(f"roads.intersections[{i}].d",
                           "is defined only where every road leaves towards a different one of "
                           "N, E, S, W (bearing rounded to the nearest); leave it out here")
        if d != derived:
            raise MapError(f"roads.intersections[{i}].d",
                           f"says {d} but the segments allow {derived} ([N, E, S, W])")
    return city


def _polyline(value: Any, path: str, version: Any) -> tuple[tuple[float, float], ...]:
    """A segment's ``points``: interior vertices [x, y] of its polyline (version 2)."""
    if version == 1:
        raise MapError(path, "needs version 2 (version 1 segments are straight)")
    pts = _list(value, path)
    if len(pts) > MAX_FOOTPRINT_VERTICES:
        raise MapError(path, f"has {len(pts)} vertices, more than {MAX_FOOTPRINT_VERTICES}")
    out = []
    for j, xy in enumerate(pts):
        q = f"{path}[{j}]"
        if not isinstance(xy, list) or len(xy) != 2:
            raise MapError(q, "must be a pair [x, y]")
        out.append((_num(xy[0], f"{q}[0]"), _num(xy[1], f"{q}[1]")))
    return tuple(out)


def cardinal_flags(roads: RoadNetwork, node: int, *, within: float = 180.0) -> list[int] | None:
    """The paper's d_M of intersection row ``node`` as four 0/1 flags [N, E, S, W], or None
    where it has no meaning: two roads leave towards the same cardinal (bearing rounded to
    the nearest), or a road leaves more than ``within`` degrees off its cardinal."""
    flags = [0, 0, 0, 0]
    seen: set[int] = set()
    for slot, bearing in enumerate(roads.exit_bearing[node].tolist()):
        if roads.exit_segment[node, slot] < 0:
            continue
        rad = math.radians(bearing)
        c = cardinal_of(math.sin(rad), math.cos(rad))
        if c in seen or abs(turn_angle(90.0 * c, bearing)) > within:
            return None
        seen.add(c)
        flags[c] = int(roads.allowed[node, slot])
    return flags


def _segments_cross(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Whether segment p1-p2 (2,) properly or improperly meets each q1-q2 (E, 2)."""
    def orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
        return np.asarray(np.sign((b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1])
                                  - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])))
    o1 = orient(p1, p2, q1)
    o2 = orient(p1, p2, q2)
    o3 = orient(q1, q2, p1)
    o4 = orient(q1, q2, p2)
    return np.asarray((o1 != o2) & (o3 != o4))


def _crossing_edges(fp: np.ndarray) -> tuple[int, int] | None:
    """The first two edges of the closed polygon (K, 2) that are not neighbours and meet
    (cross or touch), or None for a simple polygon (docs/map-format.md: the footprint of
    Eq. 2 is a simple polygon; the visibility kernel's even-odd test assumes it)."""
    k = len(fp)
    nxt = np.roll(fp, -1, axis=0)
    for i in range(k - 2):
        # Edges i + 2 .. k - 1, without k - 1 when i = 0 (it shares vertex 0 with edge 0).
        j = np.arange(i + 2, k - 1 if i == 0 else k)
        if j.size == 0:
            continue
        meets = _segments_cross(fp[i], nxt[i], fp[j], nxt[j])
        if meets.any():
            return i, int(j[np.argmax(meets)])
    return None


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12),
                0.0, 1.0)
    return np.asarray(np.linalg.norm(p - (a + t[..., None] * ab), axis=-1))


def point_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd rule: (P,) bool, whether each point (P, 2) lies inside ``polygon`` (K, 2)."""
    x, y = points[:, 0:1], points[:, 1:2]
    a = polygon[None, :, :]
    b = np.roll(polygon, -1, axis=0)[None, :, :]
    crosses = (a[..., 1] > y) != (b[..., 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xint = a[..., 0] + (y - a[..., 1]) * (b[..., 0] - a[..., 0]) / (b[..., 1] - a[..., 1])
    return np.asarray(np.sum(crosses & (x < xint), axis=1) % 2 == 1)


def validate_map(city: CityMap) -> None:
    """Check what the parts alone cannot: ids, geometry and the road graph.

    Raises:
        MapError: a duplicate id, a dangling or zero-length segment (or two consecutive
            vertices of a polyline at one place), two segments leaving one intersection
            less than MIN_EXIT_SEPARATION degrees apart, a road running through a building,
            or a road graph that legal driving cannot traverse (not strongly connected).
    """
    roads = city.roads
    check_road_ids(roads.intersections, roads.segments)
    short = roads.piece_length <= 1e-6
    if np.any(short):
        q = int(np.argmax(short))
        k = int(roads.piece_seg[q])
        if not roads.segments[k].points:
            raise MapError(f"roads.segments[{k}]", "has zero length")
        j = q - int(roads.seg_first_piece[k])
        raise MapError(f"roads.segments[{k}].points",
                       f"vertices {j} and {j + 1} of its polyline (from, points..., to) are "
                       "at the same place")
    try:
        _ = roads.allowed
    except MapError as exc:
        raise MapError("roads." + exc.element, exc.reason) from None
    # Every straight piece of every polyline, widened to its road's width, clear of every
    # footprint (a grid's segments are one piece each).
    starts, ends_b, piece_seg = roads.piece_a, roads.piece_b, roads.piece_seg
    half_w = roads.seg_width[piece_seg] / 2.0
    seg_lo = np.minimum(starts, ends_b) - half_w[:, None]
    seg_hi = np.maximum(starts, ends_b) + half_w[:, None]
    for bi, b in enumerate(city.buildings):
        fp = b.footprint
        q1, q2 = fp, np.roll(fp, -1, axis=0)
        lo, hi = fp.min(axis=0), fp.max(axis=0)
        near = np.flatnonzero(np.all(seg_lo <= hi, axis=1) & np.all(seg_hi >= lo, axis=1))
        for q in near.tolist():
            half = half_w[q]
            a, c = starts[q], ends_b[q]
            hit = bool(_segments_cross(a, c, q1, q2).any())
            if not hit:
                dmin = min(
                    float(_point_segment_distance(a[None], q1, q2).min()),
                    float(_point_segment_distance(c[None], q1, q2).min()),
                    float(_point_segment_distance(q1, a[None], c[None]).min()),
                )
                mid = (a + c)[None] / 2.0
                hit = dmin < half - 1e-6 or bool(point_in_polygon(mid, fp)[0])
            if hit:
                raise MapError(f"roads.segments[{int(piece_seg[q])}]",
                               f"runs through buildings[{bi}] (road width {2 * half:g} m)")
    if not roads.is_strongly_connected():
        _, labels = connected_components(roads.directed_graph(), directed=True,
                                         connection="strong")
        stuck = int(np.argmax(labels != labels[0]))
        raise MapError(
            "roads",
            "the one-way road graph is not strongly connected: intersection "
            f"{roads.intersections[stuck].id} and {roads.intersections[0].id} are not mutually "
            "reachable by legal driving",
        )


def map_to_dict(city: CityMap) -> dict[str, Any]:
    """The map in the persense map format (the inverse of :func:`map_from_dict`)."""
    roads = city.roads
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "origin": {"lat": city.origin.lat_deg, "lon": city.origin.lon_deg,
                   "alt": city.origin.alt_m},
        **({"attribution": city.attribution} if city.attribution else {}),
        "cell_size": city.cells.size,
        "buildings": [
            {"footprint": [[float(x), float(y)] for x, y in b.footprint],
             "height": float(b.height)}
            for b in city.buildings
        ],
        "roads": {
            "intersections": [_intersection_dict(roads, i)
                              for i in range(len(roads.intersections))],
            "segments": [
                {"id": s.id, "from": s.start, "to": s.end, "width": float(s.width),
                 "oneway": s.oneway,
                 **({"points": [[float(x), float(y)] for x, y in s.points]} if s.points else {})}
                for s in roads.segments
            ],
        },
    }


def _intersection_dict(roads: RoadNetwork, i: int) -> dict[str, Any]:
    """One intersection as the writer writes it: ``d`` where every road leaves within 1° of
    a different cardinal direction (a grid junction), where the paper's d_M means what it
    says; elsewhere the exits' legality is the segments' alone."""
    n = roads.intersections[i]
    out: dict[str, Any] = {"id": n.id, "x": float(n.x), "y": float(n.y)}
    flags = cardinal_flags(roads, i, within=1.0)
    if flags is not None:
        out["d"] = flags
    return out


def map_to_json(city: CityMap, *, indent: int | None = None) -> str:
    """Canonical JSON text of the map (stable key order; the map hash is taken over it)."""
    return json.dumps(map_to_dict(city), indent=indent, sort_keys=True, allow_nan=False)


def map_from_json(text: str) -> CityMap:
    """Parse JSON text; invalid JSON is a :class:`MapError` too."""
    try:
        data = json.loads(text, parse_constant=lambda c: float(c),
                          object_pairs_hook=unique_keys)
    except DuplicateKeyError as exc:
        raise MapError("map", f"not valid JSON: duplicate key {brief_repr(exc.key)} in an "
                              f"object of keys {brief_repr(exc.keys)}") from None
    except json.JSONDecodeError as exc:
        raise MapError("map", f"not valid JSON: {exc}") from None
    except RecursionError:
        raise MapError("map", "not valid JSON: nested too deeply") from None
    except ValueError as exc:  # an integer beyond Python's 4300-digit conversion limit
        raise MapError("map", f"not valid JSON: {str(exc).split(';')[0]}") from None
    return map_from_dict(data)

