"""persense map import and map show (docs/map-import.md) on real OpenStreetMap data:
central Helsinki (tests/data/osm, © OpenStreetMap contributors, ODbL) and small hand-made
GeoJSON towns. What the importer should find is computed here from the raw data, never
taken from the importer's output."""

from __future__ import annotations

import bz2
import itertools
import json
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import osmium
import pytest
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from gcs.cli import main
from gcs.map_import import OSM_ATTRIBUTION, ImportOptions, import_map
from gcs.osm_tags import (
    DEFAULT_HIGHWAYS,
    TagError,
    building_height,
    oneway_direction,
    parse_length,
)
from planner.errors import ConfigError, MapError
from planner.geodesy import GeodeticOrigin
from planner.mapformat import MAX_FOOTPRINT_VERTICES, map_from_dict, map_to_dict

HELSINKI = Path(__file__).resolve().parents[1] / "data" / "osm" / "helsinki.osm.pbf"


# --- the v2 contract, checked here (main's loader reads version 1 only) --------------------

def _orient(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return np.sign((b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1])
                   - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0]))


def _meet(p1: np.ndarray, p2: np.ndarray, q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Whether segments p1-p2 (..., 2) and q1-q2 (..., 2) cross or touch."""
    return ((_orient(p1, p2, q1) != _orient(p1, p2, q2))
            & (_orient(q1, q2, p1) != _orient(q1, q2, p2)))


def _point_to_segments(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, axis=-1) / np.maximum(np.sum(ab * ab, axis=-1), 1e-12),
                0.0, 1.0)
    return np.asarray(np.linalg.norm(p - (a + t[..., None] * ab), axis=-1))


def _inside(p: np.ndarray, poly: np.ndarray) -> bool:
    a, b = poly, np.roll(poly, -1, axis=0)
    crosses = (a[:, 1] > p[1]) != (b[:, 1] > p[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x = a[:, 0] + (p[1] - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return bool(np.sum(crosses & (p[0] < x)) % 2)


def _simple(fp: np.ndarray) -> bool:
    k = len(fp)
    nxt = np.roll(fp, -1, axis=0)
    for i in range(k - 2):
        j = np.arange(i + 2, k - 1 if i == 0 else k)
        if j.size and _meet(fp[i], nxt[i], fp[j], nxt[j]).any():
            return False
    return True


def _polylines(m: dict[str, Any]) -> list[np.ndarray]:
    xy = {n["id"]: (n["x"], n["y"]) for n in m["roads"]["intersections"]}
    return [np.array([xy[s["from"]], *s.get("points", []), xy[s["to"]]], dtype=float)
            for s in m["roads"]["segments"]]


def check_v2_contract(m: dict[str, Any]) -> None:
    """Every rule of the version 2 map format that an imported map must keep."""
    assert set(m) - {"attribution"} == {"format", "version", "origin", "cell_size",
                                         "buildings", "roads"}
    assert (m["format"], m["version"]) == ("persense-map", 2)
    assert set(m["origin"]) == {"lat", "lon", "alt"} and m["cell_size"] > 0
    nodes, segs = m["roads"]["intersections"], m["roads"]["segments"]
    ids = [n["id"] for n in nodes]
    assert len(set(ids)) == len(ids) and segs
    assert len({s["id"] for s in segs}) == len(segs)
    index = {n: i for i, n in enumerate(ids)}
    for s in segs:
        assert set(s) <= {"id", "from", "to", "width", "oneway", "points"}
        assert s["from"] in index and s["to"] in index and s["from"] != s["to"]
        assert s["width"] > 0 and isinstance(s["oneway"], bool)
        assert all(len(p) == 2 for p in s.get("points", [])) and s.get("points", [1]) != []
    lines = _polylines(m)
    for line in lines:  # continuous, from `from` to `to`, no zero-length piece
        assert np.all(np.hypot(*np.diff(line, axis=0).T) > 0)
    # Strongly connected, respecting the one-ways (scipy on the directed graph).
    rows = [index[s["from"]] for s in segs] + [index[s["to"]] for s in segs if not s["oneway"]]
    cols = [index[s["to"]] for s in segs] + [index[s["from"]] for s in segs if not s["oneway"]]
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(ids), len(ids)))
    assert connected_components(graph, directed=True, connection="strong")[0] == 1
    assert set(index) == {s[e] for s in segs for e in ("from", "to")}  # no lone junction
    # Footprints: simple polygons with positive area, within the vertex limit.
    feet = []
    for b in m["buildings"]:
        fp = np.array(b["footprint"], dtype=float)
        assert 3 <= len(fp) <= MAX_FOOTPRINT_VERTICES and b["height"] > 0
        x, y = fp[:, 0], fp[:, 1]
        assert abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2 > 1e-9
        assert _simple(fp), b
        feet.append(fp)
    # No road's centreline, widened to its width, meets a footprint.
    fmin = np.array([fp.min(axis=0) for fp in feet]).reshape(-1, 2)
    fmax = np.array([fp.max(axis=0) for fp in feet]).reshape(-1, 2)
    for line, s in zip(lines, segs, strict=True):
        half = s["width"] / 2.0
        for a, c in itertools.pairwise(line):
            lo, hi = np.minimum(a, c) - half, np.maximum(a, c) + half
            near = np.flatnonzero(np.all(fmax >= lo, axis=1) & np.all(fmin <= hi, axis=1))
            for fp in (feet[k] for k in near):
                q1, q2 = fp, np.roll(fp, -1, axis=0)
                d = min(_point_to_segments(a, q1, q2).min(), _point_to_segments(c, q1, q2).min(),
                        _point_to_segments(q1, a, c).min())
                assert not _meet(a, c, q1, q2).any() and d >= half - 1e-6, (s, fp[:3])
                assert not _inside((a + c) / 2.0, fp)


# --- the raw Helsinki data, read here without the importer ---------------------------------

def _tags(obj: Any) -> dict[str, str]:
    return {t.k: t.v for t in obj.tags}


@pytest.fixture(scope="module")
def raw() -> dict[str, Any]:
    """Building features (closed ways and multipolygons whose nodes are all in the file) by
    height source, and the drivable ways (default classes, no tunnels) with their nodes."""
    complete: dict[int, bool] = {}
    sources: Counter[str] = Counter()
    heights: list[tuple[float, list[tuple[float, float]]]] = []
    ways: list[tuple[list[int], list[tuple[float, float]], int]] = []
    counts: Counter[str] = Counter()

    def source(t: dict[str, str]) -> str:
        if "height" in t and parse_length(t["height"]):
            return "height"
        if "building:levels" in t and float(t["building:levels"]) > 0:
            return "levels"
        return "default"

    for o in osmium.FileProcessor(str(HELSINKI)).with_locations():
        if isinstance(o, osmium.osm.Way):
            t = _tags(o)
            ok = all(n.location.valid() for n in o.nodes)
            complete[o.id] = ok
            counts["building ways"] += "building" in t
            counts["with levels"] += "building" in t and "building:levels" in t
            counts["with height"] += "building" in t and "height" in t
            counts["oneway=yes"] += "highway" in t and t.get("oneway") == "yes"
            lonlat = [(n.lon, n.lat) for n in o.nodes] if ok else []
            building = t.get("building", "no") != "no" or t.get("building:part", "no") != "no"
            if building and ok and o.nodes[0].ref == o.nodes[-1].ref:
                sources[source(t)] += 1
                if source(t) == "height":
                    heights.append((float(parse_length(t["height"]) or 0.0), lonlat))
            if (t.get("highway") in DEFAULT_HIGHWAYS and t.get("tunnel", "no") == "no"
                    and t.get("area") != "yes" and ok):
                one = {"yes": 1, "-1": -1}.get(t.get("oneway", ""),
                                              1 if t.get("junction") == "roundabout" else 0)
                ways.append(([n.ref for n in o.nodes], lonlat, one))
        elif isinstance(o, osmium.osm.Relation):
            t = _tags(o)
            building = t.get("building", "no") != "no" or t.get("building:part", "no") != "no"
            if (t.get("type") == "multipolygon" and building
                    and all(complete.get(m.ref, False) for m in o.members if m.type == "w")):
                sources[source(t)] += 1
    return {"sources": sources, "heights": heights, "ways": ways, "counts": counts}


@pytest.fixture(scope="module")
def helsinki() -> Any:
    return import_map(HELSINKI)


def test_the_helsinki_extract_is_the_one_the_issue_describes(raw: dict[str, Any]) -> None:
    c = raw["counts"]
    assert (c["building ways"], c["with levels"], c["with height"]) == (433, 144, 17)
    assert 470 <= c["oneway=yes"] <= 490


def test_helsinki_import_keeps_the_v2_contract(helsinki: Any) -> None:
    check_v2_contract(helsinki.map)
    degrees = helsinki.summary.degrees
    assert degrees[3] > 30 and degrees[4] > 10  # a real city: T and X junctions
    assert any(len(s.get("points", [])) > 3 for s in helsinki.map["roads"]["segments"])


def test_the_contract_check_finds_what_the_loader_refuses(helsinki: Any) -> None:
    def broken(change: Any) -> dict[str, Any]:
        m = json.loads(json.dumps(helsinki.map))
        change(m)
        return m

    def wide(m: dict[str, Any]) -> None:
        m["roads"]["segments"][0]["width"] = 80.0

    def one_way_everywhere(m: dict[str, Any]) -> None:
        for seg in m["roads"]["segments"]:
            seg["oneway"] = True

    def bow_tie(m: dict[str, Any]) -> None:
        m["buildings"][0]["footprint"] = [[0, 0], [10, 10], [10, 0], [0, 10]]

    for change in (wide, one_way_everywhere, bow_tie):
        with pytest.raises(AssertionError):
            check_v2_contract(broken(change))


def test_helsinki_heights_come_from_height_then_levels_then_the_default(
        helsinki: Any, raw: dict[str, Any]) -> None:
    assert dict(helsinki.summary.height_sources) == dict(raw["sources"])
    heights = Counter(b["height"] for b in helsinki.map["buildings"])
    assert heights[9.0] > 0 and heights[3.0 * 6] > 0  # the default; six storeys
    # Where a building or part has a height tag, the map stands at least that high (the
    # prisms' union: a taller overlapping one may cover it), and mostly exactly that high.
    o = helsinki.map["origin"]
    origin = GeodeticOrigin(o["lat"], o["lon"], o["alt"])
    feet = [(shapely.Polygon(b["footprint"]), b["height"]) for b in helsinki.map["buildings"]]
    exact = 0
    for h, lonlat in raw["heights"]:
        ll = np.array(lonlat)
        x, y, _ = origin.to_enu(ll[:, 1], ll[:, 0])
        outline = shapely.Polygon(np.column_stack([x, y]))
        if outline.area < ImportOptions().min_building_area:
            continue  # a spire: dropped, documented
        inside = outline.representative_point()
        there = [fh for fp, fh in feet if fp.distance(inside) < 0.02]  # cuts on the cm grid
        assert there and max(there) >= round(h, 2), (h, there)
        exact += max(there) == round(h, 2)
    assert exact >= 0.8 * len(raw["heights"]) and exact > 10


def _raw_network(raw: dict[str, Any], origin: GeodeticOrigin) -> tuple[list[Any], float]:
    """The drivable arcs of the raw data on OSM node ids and the length of its largest
    strongly connected component, m."""
    arcs = []
    for refs, lonlat, one in raw["ways"]:
        ll = np.array(lonlat)
        x, y, _ = origin.to_enu(ll[:, 1], ll[:, 0])
        xy = np.column_stack([x, y])
        for k in range(len(refs) - 1):
            arcs.append((refs[k], refs[k + 1], xy[k], xy[k + 1], one))
    ids = {n: i for i, n in enumerate({a[0] for a in arcs} | {a[1] for a in arcs})}
    rows, cols = [], []
    for u, v, _, _, one in arcs:
        if one >= 0:
            rows.append(ids[u])
            cols.append(ids[v])
        if one <= 0:
            rows.append(ids[v])
            cols.append(ids[u])
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(ids), len(ids)))
    _, labels = connected_components(graph, directed=True, connection="strong")
    big = np.argmax(np.bincount(labels))
    length = sum(float(np.hypot(*(b - a))) for u, v, a, b, _ in arcs
                 if labels[ids[u]] == big and labels[ids[v]] == big)
    return arcs, length


def test_helsinki_roads_keep_the_one_ways_and_the_connected_network(
        helsinki: Any, raw: dict[str, Any]) -> None:
    m = helsinki.map
    o = m["origin"]
    arcs, raw_length = _raw_network(raw, GeodeticOrigin(o["lat"], o["lon"], o["alt"]))
    lines = _polylines(m)
    length = sum(float(np.hypot(*np.diff(line, axis=0).T).sum()) for line in lines)
    # Junction merging moves ends by a few metres; the network is the same.
    assert abs(length - raw_length) < 0.04 * raw_length, (length, raw_length)
    pieces = np.array([(a, b, k) for k, line in enumerate(lines)
                       for a, b in itertools.pairwise(line)], dtype=object)
    a = np.array([p[0] for p in pieces])
    b = np.array([p[1] for p in pieces])
    owner = np.array([p[2] for p in pieces])
    segs = m["roads"]["segments"]
    checked = Counter()
    for _, _, p, q, one in arcs:
        if np.hypot(*(q - p)) < 15.0:
            continue  # short arcs lie inside merged junctions
        mid = (p + q) / 2.0
        d = _point_to_segments(mid, a, b)
        k = int(np.argmin(d))
        if d[k] > 0.5:
            continue  # not in the kept network (dropped component, merged junction)
        seg = segs[owner[k]]
        along = float(np.dot(b[k] - a[k], q - p))
        if one == 0:
            assert not seg["oneway"], seg
        else:
            assert seg["oneway"] and along * one > 0, (seg, one)
        checked[one != 0] += 1
    assert checked[True] > 150 and checked[False] > 100, checked


def test_helsinki_from_osm_xml_bz2_is_the_same_map(helsinki: Any, tmp_path: Path) -> None:
    xml = tmp_path / "helsinki.osm.bz2"
    with osmium.SimpleWriter(str(xml)) as writer:
        for o in osmium.FileProcessor(str(HELSINKI)):
            writer.add(o)
    s, w, n, e = helsinki.summary.box
    again = import_map(xml, ImportOptions(bbox=(s, w, n, e)))
    assert again.map == helsinki.map


def test_a_box_inside_the_extract_cuts_roads_at_its_edge(tmp_path: Path) -> None:
    box = (60.1680, 24.9400, 60.1740, 24.9500)
    result = import_map(HELSINKI, ImportOptions(bbox=box))
    m = result.map
    check_v2_contract(m)
    assert result.summary.cut_at_box > 10
    o = m["origin"]
    assert (o["lat"], o["lon"]) == pytest.approx(((box[0] + box[2]) / 2, (box[1] + box[3]) / 2))
    centre = GeodeticOrigin(o["lat"], o["lon"])
    x0, y0, _ = centre.to_enu(box[0], box[1])
    x1, y1, _ = centre.to_enu(box[2], box[3])
    pts = np.concatenate([*_polylines(m), *(np.array(b["footprint"]) for b in m["buildings"])])
    # The box's edges are nearly straight in the map frame (metres of curvature over 1 km).
    assert np.all(pts.min(axis=0) >= (x0 - 1.0, y0 - 1.0))
    assert np.all(pts.max(axis=0) <= (x1 + 1.0, y1 + 1.0))
    # Roads cut at the box edge end there, at a junction on the edge.
    on_edge = [n for n in m["roads"]["intersections"]
               if min(abs(n["x"] - x0), abs(n["x"] - x1), abs(n["y"] - y0),
                      abs(n["y"] - y1)) < 3.0]
    assert on_edge


# --- small hand-made towns in GeoJSON --------------------------------------------------------

LAT, LON = 60.0, 25.0


def _lonlat(x: float, y: float) -> list[float]:
    """Approximately x east, y north metres from (LAT, LON), as GeoJSON [lon, lat]."""
    return [LON + x / (111_320.0 * math.cos(math.radians(LAT))), LAT + y / 110_540.0]


def _square(x0: float, y0: float, x1: float, y1: float) -> list[list[float]]:
    return [_lonlat(x0, y0), _lonlat(x1, y0), _lonlat(x1, y1), _lonlat(x0, y1), _lonlat(x0, y0)]


def _town(extra: list[dict[str, Any]] | None = None, *, roads: bool = True,
          buildings: bool = True) -> dict[str, Any]:
    """A 200 m square of roads round one block (x, y in [0, 200]), a street through it."""
    features: list[dict[str, Any]] = []

    def road(pts: list[tuple[float, float]], **props: Any) -> None:
        features.append({"type": "Feature", "properties": {"highway": "residential", **props},
                         "geometry": {"type": "LineString",
                                      "coordinates": [_lonlat(*p) for p in pts]}})

    if roads:
        road([(0, 0), (100, 0), (200, 0)])
        road([(200, 0), (200, 200)], oneway="yes")
        # Drawn west to east, driven east to west.
        road([(0, 200), (100, 200), (200, 200)], oneway="-1")
        road([(0, 200), (0, 150), (0, 0)], oneway=True)
        road([(100, 0), (100, 100), (100, 150), (100, 200)], width="12 m")
    if buildings:
        for props, sq in (({"height": "12 m"}, (10, 10, 90, 40)),
                          ({"height": "40 ft"}, (10, 50, 90, 90)),
                          ({"building:levels": 4}, (110, 10, 190, 40)),
                          ({"height": "tall"}, (110, 50, 190, 90))):
            features.append({"type": "Feature", "properties": {"building": "yes", **props},
                             "geometry": {"type": "Polygon", "coordinates": [_square(*sq)]}})
    return {"type": "FeatureCollection", "features": features + (extra or [])}


def _write(tmp_path: Path, data: Any, name: str = "town.geojson") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(data) if not isinstance(data, str) else data)
    return p


def test_geojson_heights_units_and_one_way_directions(tmp_path: Path) -> None:
    result = import_map(_write(tmp_path, _town()))
    m = result.map
    check_v2_contract(m)
    assert sorted(b["height"] for b in m["buildings"]) == [9.0, 12.0, 12.0, 12.19]
    assert dict(result.summary.height_sources) == {"height": 2, "levels": 1, "default": 1}
    assert result.summary.bad_heights == 1
    # Each one-way piece of road by its direction of travel (unit vector, rounded).
    directions = {(round(float(d[0] / np.hypot(*d))), round(float(d[1] / np.hypot(*d))))
                  for line, seg in zip(_polylines(m), m["roads"]["segments"], strict=True)
                  if seg["oneway"] for d in np.diff(line, axis=0)}
    # east side north, north side west (oneway=-1 reverses), west side south.
    assert directions == {(0, 1), (-1, 0), (0, -1)}
    assert sum(not s["oneway"] for s in m["roads"]["segments"]) >= 2
    widths = sorted({s["width"] for s in m["roads"]["segments"]})
    assert widths == [6.0, 12.0]  # the residential default, and width="12 m"


def test_geojson_courtyards_are_split_and_overlaps_keep_the_taller(tmp_path: Path) -> None:
    courtyard = {"type": "Feature", "properties": {"building": "yes", "height": 20},
                 "geometry": {"type": "Polygon", "coordinates": [
                     _square(210, 10, 290, 90), _square(230, 30, 270, 70)[::-1]]}}
    tower = {"type": "Feature", "properties": {"building:part": "yes", "height": 30},
             "geometry": {"type": "Polygon", "coordinates": [_square(280, 40, 295, 60)]}}
    m = import_map(_write(tmp_path, _town([courtyard, tower]))).map
    check_v2_contract(m)

    def area(fp: list[list[float]]) -> float:
        x, y = np.array(fp).T
        return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2)

    by_height: Counter[float] = Counter()
    for b in m["buildings"]:
        by_height[b["height"]] += area(b["footprint"])
    pieces20 = [b for b in m["buildings"] if b["height"] == 20.0]
    assert len(pieces20) >= 2  # the ring is cut open into hole-free pieces
    # The ring less the courtyard less the tower's overlap; the tower whole (the same
    # lon/lat projected here).
    o = m["origin"]
    origin = GeodeticOrigin(o["lat"], o["lon"])

    def projected(ring: list[list[float]]) -> shapely.Polygon:
        ll = np.array(ring)
        x, y, _ = origin.to_enu(ll[:, 1], ll[:, 0])
        return shapely.Polygon(np.column_stack([x, y]))

    ring = projected(_square(210, 10, 290, 90)).difference(projected(_square(230, 30, 270, 70)))
    tall = projected(_square(280, 40, 295, 60))
    assert by_height[20.0] == pytest.approx(ring.difference(tall).area, abs=1.0)  # cm grid
    assert by_height[30.0] == pytest.approx(tall.area, abs=1.0)
    # The courtyard's centre is in no footprint.
    x, y, _ = origin.to_enu(*reversed(_lonlat(250, 50)))
    assert not any(_inside(np.array([x, y]), np.array(b["footprint"])) for b in m["buildings"])


def test_roads_are_cleared_of_buildings(tmp_path: Path) -> None:
    # A bridge across the middle of a hall, and a shed 4 m from the 12 m wide street.
    def building(sq: tuple[float, float, float, float], height: float) -> dict[str, Any]:
        return {"type": "Feature", "properties": {"building": "yes", "height": height},
                "geometry": {"type": "Polygon", "coordinates": [_square(*sq)]}}

    bridge = {"type": "Feature", "properties": {"highway": "residential", "bridge": "yes"},
              "geometry": {"type": "LineString",
                           "coordinates": [_lonlat(0, 150), _lonlat(100, 150)]}}
    result = import_map(_write(tmp_path, _town([building((20, 120, 80, 180), 8.0), bridge,
                                                 building((104, 110, 130, 130), 5.0)])))
    m = result.map
    check_v2_contract(m)
    assert result.summary.buildings_cut_by_roads == 1
    assert sum(1 for b in m["buildings"] if b["height"] == 8.0) == 2  # cut in two
    assert result.summary.narrowed == 1
    widths = Counter(s["width"] for s in m["roads"]["segments"])
    assert widths[6.0] > 0 and 7.0 < min(w for w in widths if w != 6.0) < 8.0


def _line(pts: list[tuple[float, float]], **props: Any) -> dict[str, Any]:
    return {"type": "Feature", "properties": {"highway": "residential", **props},
            "geometry": {"type": "LineString", "coordinates": [_lonlat(*p) for p in pts]}}


def test_a_roundabout_is_one_way_and_a_tunnel_is_dropped(tmp_path: Path) -> None:
    # A roundabout (radius 15 m, drawn counter-clockwise) on the middle street's north end,
    # and a tunnel under the block.
    ring = [(100 + 15 * math.sin(a), 215 - 15 * math.cos(a))
            for a in np.linspace(0, 2 * math.pi, 13)]
    ring[-1] = ring[0]
    roundabout = _line(ring, junction="roundabout")
    tunnel = _line([(0, 100), (100, 100)], tunnel="yes")
    result = import_map(_write(tmp_path, _town([roundabout, tunnel])))
    m = result.map
    check_v2_contract(m)
    assert result.summary.ways_dropped["tunnels"] == 1
    o = m["origin"]
    x, y, _ = GeodeticOrigin(o["lat"], o["lon"]).to_enu(*reversed(_lonlat(50, 100)))
    lines = _polylines(m)
    assert min(_point_to_segments(np.array([x, y]), line[:-1], line[1:]).min()
               for line in lines) > 20.0  # nothing where the tunnel ran
    cx, cy, _ = GeodeticOrigin(o["lat"], o["lon"]).to_enu(*reversed(_lonlat(100, 215)))
    on_ring = [(line, seg) for line, seg in zip(lines, m["roads"]["segments"], strict=True)
               if np.all(np.abs(np.hypot(line[:, 0] - cx, line[:, 1] - cy) - 15.0) < 1.0)]
    assert len(on_ring) >= 3
    for line, seg in on_ring:  # one way, counter-clockwise as drawn
        r = line[:-1] - (cx, cy)
        d = np.diff(line, axis=0)
        assert seg["oneway"] and np.all(r[:, 0] * d[:, 1] - r[:, 1] * d[:, 0] > 0)


def test_nodes_of_a_complex_junction_merge_within_the_distance(tmp_path: Path) -> None:
    # A dual carriageway (two one-way roads 8 m apart) crossing the middle street at y = 100.
    dual = [_line([(0, 96), (100, 96), (200, 96)], oneway="yes", highway="primary"),
            _line([(200, 104), (100, 104), (0, 104)], oneway="yes", highway="primary")]
    data = _town(dual)
    # The middle street and both sides cross the two carriageways (x = 100, 0, 200).
    crossing = {(100, 0): (0, 96, 104, 150, 200), (0, 200): (200, 150, 104, 96, 0),
                (200, 0): (0, 96, 104, 200)}
    for f in data["features"]:
        coords = f["geometry"]["coordinates"]
        for (x, y0), ys in crossing.items():
            if coords[0] == _lonlat(x, y0) and coords[-1][0] == _lonlat(x, 0)[0]:
                f["geometry"]["coordinates"] = [_lonlat(x, y) for y in ys]
    src = _write(tmp_path, data)
    apart = import_map(src, ImportOptions(merge_distance=0.0))
    merged = import_map(src, ImportOptions(merge_distance=10.0))
    for r in (apart, merged):
        check_v2_contract(r.map)
    assert apart.summary.merged_nodes == 0
    # Each of the three crossings' two nodes, 8 m apart, become one junction.
    assert merged.summary.merged_nodes == 3
    assert (len(merged.map["roads"]["intersections"])
            == len(apart.map["roads"]["intersections"]) - 3)
    # Apart, the carriageways are four one-way roads; merged, the two between the same
    # junctions become one two-way road, and the middle street crosses it at one junction.
    def carriageways(r: Any) -> list[bool]:
        return sorted(seg["oneway"] for seg in r.map["roads"]["segments"]
                      if seg["width"] == 10.0)

    assert carriageways(apart) == [True] * 4 and apart.summary.degrees[4] == 2
    assert carriageways(merged) == [False] * 2 and merged.summary.degrees[4] == 1


# --- tags ------------------------------------------------------------------------------------

@pytest.mark.parametrize(("text", "metres"), [
    ("12", 12.0), ("12 m", 12.0), ("12.5m", 12.5), ("40 ft", 12.192), ("40'", 12.192),
    ("12'6\"", 3.81), (" 7 metres", 7.0), ("x", None), ("-3", None), ("0", None),
    ("12,5", None), ("1e400", None)])
def test_lengths_are_read_with_their_units(text: str, metres: float | None) -> None:
    got = parse_length(text)
    assert got == (None if metres is None else pytest.approx(metres))


def test_height_falls_back_from_height_to_levels_to_default() -> None:
    kw = {"storey_height": 3.0, "default_height": 9.0}
    assert building_height({"height": "20", "building:levels": "3"}, **kw) == (20.0, "height",
                                                                               False)
    assert building_height({"height": "?", "building:levels": "3"}, **kw) == (9.0, "levels",
                                                                              True)
    assert building_height({"building:levels": "many"}, **kw) == (9.0, "default", True)
    assert building_height({}, **kw) == (9.0, "default", False)


def test_oneway_values() -> None:
    for value, want in (("yes", 1), ("true", 1), ("1", 1), ("-1", -1), ("no", 0),
                        ("reversible", 0)):
        assert oneway_direction({"oneway": value}, "way 1") == want
    assert oneway_direction({"junction": "roundabout"}, "way 1") == 1
    assert oneway_direction({"junction": "roundabout", "oneway": "-1"}, "way 1") == -1
    with pytest.raises(TagError, match=r"way 7: oneway='maybe' is not one of"):
        oneway_direction({"oneway": "maybe"}, "way 7")


# --- the command line: summary, atomic output, bad input ---------------------------------------

def test_import_command_prints_the_summary_and_writes_the_map(
        helsinki: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "city.json"
    assert main(["map", "import", str(HELSINKI), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert json.loads(out.read_text()) == helsinki.map
    assert "34 from height, 232 from building:levels, 306 default" in text
    tallest = max(b["height"] for b in helsinki.map["buildings"])
    assert f"tallest {tallest:.1f} m" in text
    assert f"credit: {OSM_ATTRIBUTION}" in text
    assert len(text.splitlines()) <= 24
    assert [p.name for p in tmp_path.iterdir()] == ["city.json"]


def test_the_map_carries_its_credit_and_the_loader_keeps_it(
        helsinki: Any, tmp_path: Path) -> None:
    assert helsinki.map["attribution"] == OSM_ATTRIBUTION
    city = map_from_dict(helsinki.map)
    assert city.attribution == OSM_ATTRIBUTION
    assert map_to_dict(city)["attribution"] == OSM_ATTRIBUTION
    # GeoJSON says nothing of its source: no credit unless one is given.
    src = _write(tmp_path, _town())
    assert "attribution" not in import_map(src).map
    given = import_map(src, ImportOptions(attribution="© the town's survey office"))
    assert map_from_dict(given.map).attribution == "© the town's survey office"
    for bad, words in ((7, "must be a string"), ("a\nb", "one line of printable text"),
                       ("x" * 501, "more than 500")):
        with pytest.raises(MapError, match=f"attribution: .*{words}"):
            map_from_dict({**helsinki.map, "attribution": bad})
    with pytest.raises(ConfigError, match="--attribution: must be one line"):
        ImportOptions(attribution="a\tb")


BAD = {
    "truncated.osm.pbf": (lambda: HELSINKI.read_bytes()[:300_000], "PBF error"),
    "malformed.osm": (lambda: b'<?xml version="1.0"?><osm version="0.6"><node id="1" '
                              b'lat="60" lon="25"></way></osm>', "XML parsing error"),
    "corrupt.osm.bz2": (lambda: bz2.compress(b"<osm>")[:20], "bzip2"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_a_truncated_or_corrupt_file_is_one_line_and_exit_2(
        name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data, words = BAD[name]
    src = tmp_path / name
    src.write_bytes(data())
    out = tmp_path / "city.json"
    out.write_text("the previous map")
    assert main(["map", "import", str(src), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err and name in err, err
    assert out.read_text() == "the previous map"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([name, "city.json"])


@pytest.mark.parametrize(("case", "words"), [
    ("empty box", "holds no buildings and no drivable roads"),
    ("no buildings", "no buildings in the box"),
    ("no roads", "no drivable roads in the box"),
    ("unknown oneway", "features[1]: oneway='maybe' is not one of"),
    ("unknown class", "--highways: unknown class(es) ['runway']"),
    ("not geojson", "cannot read it as GeoJSON"),
    ("bad cell size", "--cell-size: must be a finite number > 0, not 0.0"),
    ("bad box", "--bbox: '1,2,3' is not 4 comma-separated numbers"),
])
def test_bad_input_is_one_line_and_exit_2(case: str, words: str, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    args: list[str] = []
    data: Any = _town()
    if case == "empty box":
        args = ["--bbox", "10,10,10.001,10.001"]
    elif case == "no buildings":
        data = _town(buildings=False)
    elif case == "no roads":
        data = _town(roads=False)
    elif case == "unknown oneway":
        data["features"][1]["properties"]["oneway"] = "maybe"
    elif case == "unknown class":
        args = ["--highways", "primary,runway"]
    elif case == "bad cell size":
        args = ["--cell-size", "0"]
    elif case == "bad box":
        args = ["--bbox", "1,2,3"]
    else:
        data = '{"type": "FeatureCollection", "features": ['
    src = _write(tmp_path, data)
    out = tmp_path / "city.json"
    assert main(["map", "import", str(src), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and words in err, err
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == ["town.geojson"]


def test_map_show_draws_a_png(helsinki: Any, tmp_path: Path,
                              capsys: pytest.CaptureFixture[str]) -> None:
    city = tmp_path / "city.json"
    city.write_text(json.dumps(helsinki.map))
    png = tmp_path / "city.png"
    assert main(["map", "show", str(city), "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from matplotlib.image import imread

    pixels = imread(png)
    assert pixels.shape[0] > pixels.shape[1] > 500  # the extract is taller than wide
    assert f"{len(helsinki.map['buildings'])} buildings" in capsys.readouterr().out
    city.write_text(json.dumps({**helsinki.map, "roads": {"intersections": [],
                                                          "segments": [{"from": 3}]}}))
    assert main(["map", "show", str(city), "--out", str(tmp_path / "bad.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert "roads.segments[0].from: no intersection has id 3" in err
    assert not (tmp_path / "bad.png").exists()


def test_every_map_option_has_a_help_text() -> None:
    import argparse

    from gcs.cli import build_parser

    def subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
        action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        return dict(action.choices)

    for name, parser in subparsers(subparsers(build_parser("map"))["map"]).items():
        bare = [a.option_strings or a.dest for a in parser._actions if not a.help]
        assert bare == [], f"persense map {name}: without help: {bare}"
