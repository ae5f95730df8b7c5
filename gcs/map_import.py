"""``persense map import``: OpenStreetMap (XML, PBF) and GeoJSON to the persense map format,
version 2 (docs/map-import.md, docs/map-format.md).

OpenStreetMap files are read with pyosmium (libosmium): it reads ``.osm``, ``.osm.bz2`` and
``.osm.pbf``, keeps the node locations ways need and assembles multipolygon buildings with
their inner rings. The geometry (clipping, overlaps, courtyards, road corridors) is
shapely's. Everything happens in memory: the caller writes the map only once it is whole.

Frame: x east, y north, metres, on the plane tangent to the origin
(:class:`planner.geodesy.GeodeticOrigin`, exact through ECEF).
"""

from __future__ import annotations

import itertools
import json
import math
import textwrap
from collections import Counter, defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from shapely.geometry import LineString, MultiPolygon, Polygon, box, shape
from shapely.geometry.polygon import orient
from shapely.strtree import STRtree

from gcs.osm_tags import (
    DEFAULT_HIGHWAYS,
    HIGHWAY_WIDTHS,
    building_height,
    is_building,
    is_drivable,
    oneway_direction,
    road_width,
)
from planner.citymap import MAX_CELLS
from planner.errors import ConfigError, MapError, PlannerError
from planner.geodesy import GeodeticOrigin
from planner.mapformat import (
    FORMAT_NAME,
    MAX_EXTENT,
    MAX_FOOTPRINT_VERTICES,
    attribution_of,
)

__all__ = [
    "MAP_VERSION",
    "OSM_ATTRIBUTION",
    "ImportOptions",
    "ImportResult",
    "ImportSummary",
    "MapImportError",
    "import_map",
]

MAP_VERSION = 2
#: The credit the ODbL asks for wherever an OpenStreetMap-derived map is shown.
OSM_ATTRIBUTION = "© OpenStreetMap contributors, ODbL 1.0 (openstreetmap.org/copyright)"
# Coordinates are written to the centimetre: far below the 10 m cells, and short JSON.
_GRID = 0.01
# Clearance kept between a road's corridor and a building it was narrowed or cut for, m:
# more than the centimetre rounding and the topology-preserving simplification can move
# a boundary.
_MARGIN = 0.2


class MapImportError(PlannerError, ValueError):
    """The input cannot be made into a map: ``source`` names the file, option or element."""

    def __init__(self, source: str, reason: str) -> None:
        super().__init__(source, reason)
        self.source = source
        self.reason = reason

    def __str__(self) -> str:
        return f"{self.source}: {self.reason}"


@dataclass(frozen=True)
class ImportOptions:
    """What ``persense map import`` keeps and how (docs/map-import.md).

    Attributes:
        bbox: (south, west, north, east), degrees; None: the file's bounds, else its data's.
        origin: (lat, lon), degrees, of the map frame; None: the box's centre.
        highways: the drivable ``highway`` classes imported (keys of HIGHWAY_WIDTHS).
        storey_height: m per ``building:levels``.
        default_height: m, a building with neither ``height`` nor ``building:levels``.
        merge_distance: m; road junctions joined by a road this short become one junction.
        cell_size: m, the map's cell size (paper Eq. 6).
        min_road_width: m; a road is never narrowed below it to clear a building (the
            building is cut back instead).
        min_building_area: m²; smaller footprint pieces (slivers) are dropped.
        attribution: the map's credit line (docs/map-format.md); None: OpenStreetMap's
            (:data:`OSM_ATTRIBUTION`) for OSM input, none for GeoJSON, whose source the
            importer cannot know.
    """

    bbox: tuple[float, float, float, float] | None = None
    origin: tuple[float, float] | None = None
    highways: frozenset[str] = frozenset(DEFAULT_HIGHWAYS)
    storey_height: float = 3.0
    default_height: float = 9.0
    merge_distance: float = 10.0
    cell_size: float = 10.0
    min_road_width: float = 3.0
    min_building_area: float = 2.0
    attribution: str | None = None

    def __post_init__(self) -> None:
        for name, least in (("storey_height", None), ("default_height", None),
                            ("cell_size", None), ("min_road_width", None),
                            ("merge_distance", 0.0), ("min_building_area", 0.0)):
            v = getattr(self, name)
            if not math.isfinite(v) or (v <= 0.0 if least is None else v < least):
                raise ConfigError(f"--{name.replace('_', '-')}",
                                  f"must be a finite number {'> 0' if least is None else '>= 0'}"
                                  f", not {v!r}")
        if self.attribution is not None:
            try:
                attribution_of(self.attribution)
            except MapError as exc:
                raise ConfigError("--attribution", exc.reason) from None
        unknown = sorted(self.highways - HIGHWAY_WIDTHS.keys())
        if unknown or not self.highways:
            raise ConfigError("--highways", f"unknown class(es) {unknown}; known: "
                                            f"{', '.join(HIGHWAY_WIDTHS)}"
                              if unknown else "needs at least one class")
        if self.bbox is not None:
            s, w, n, e = self.bbox
            if not all(math.isfinite(v) for v in self.bbox) or not (
                    -90.0 <= s < n <= 90.0 and -180.0 <= w < e <= 180.0):
                raise ConfigError("--bbox", f"{self.bbox} is not S,W,N,E with -90 <= S < N "
                                            "<= 90 and -180 <= W < E <= 180")
        if self.origin is not None:
            lat, lon = self.origin
            if not (math.isfinite(lat) and math.isfinite(lon) and -90.0 <= lat <= 90.0
                    and -180.0 <= lon <= 180.0):
                raise ConfigError("--origin", f"{self.origin} is not LAT,LON in range")


@dataclass
class ImportSummary:
    """What the import read, kept and dropped; :meth:`lines` is the one-screen summary."""

    source: str = ""
    box: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    origin: tuple[float, float] = (0.0, 0.0)
    building_features: int = 0
    building_parts: int = 0
    buildings_outside: int = 0
    height_sources: Counter[str] = field(default_factory=Counter)
    bad_heights: int = 0
    footprints: int = 0
    tallest: float = 0.0
    courtyard_splits: int = 0
    buildings_cut_by_roads: int = 0
    slivers_dropped: int = 0
    ways_drivable: int = 0
    ways_dropped: Counter[str] = field(default_factory=Counter)
    ways_outside: int = 0
    missing_nodes: int = 0
    bad_widths: int = 0
    cut_at_box: int = 0
    merged_nodes: int = 0
    dropped_segments: int = 0
    dropped_intersections: int = 0
    dropped_length: float = 0.0
    narrowed: int = 0
    loops_dropped: int = 0
    segments_by_class: Counter[str] = field(default_factory=Counter)
    length_by_class: defaultdict[str, float] = field(
        default_factory=lambda: defaultdict(float))
    oneway_segments: int = 0
    degrees: Counter[int] = field(default_factory=Counter)
    extent: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    cells: tuple[int, int] = (0, 0)
    cell_size: float = 0.0

    def lines(self) -> list[str]:
        s, w, n, e = self.box
        x0, y0, x1, y1 = self.extent
        hs = self.height_sources
        dropped = ", ".join(f"{k} {v}" for k, v in sorted(self.ways_dropped.items())) or "none"
        classes = ", ".join(f"{c} {self.segments_by_class[c]} ({self.length_by_class[c] / 1e3:.2f}"
                            " km)" for c in sorted(self.segments_by_class,
                                                   key=lambda c: -self.length_by_class[c]))
        degrees = ", ".join(f"{d}: {k}" for d, k in sorted(self.degrees.items()))
        kept = sum(self.length_by_class.values())
        lines = [
            f"source      {self.source}",
            f"box         S {s:.6f} W {w:.6f} N {n:.6f} E {e:.6f}; origin "
            f"{self.origin[0]:.6f}, {self.origin[1]:.6f}",
            f"extent      {x1 - x0:.0f} m x {y1 - y0:.0f} m: {self.cells[0]} x {self.cells[1]} "
            f"= {self.cells[0] * self.cells[1]} cells of {self.cell_size:g} m",
            f"buildings   {self.building_features} read ({self.building_parts} building:part), "
            f"{self.buildings_outside} outside the box",
            f"  heights   {hs['height']} from height, {hs['levels']} from building:levels, "
            f"{hs['default']} default, tallest {self.tallest:.1f} m; {self.bad_heights} "
            "unreadable value(s) skipped",
            f"  written   {self.footprints} footprints; {self.courtyard_splits} courtyard "
            f"building(s) split, {self.buildings_cut_by_roads} cut back from a road, "
            f"{self.slivers_dropped} too small",
            f"roads       {self.ways_drivable} drivable ways ({self.bad_widths} unreadable "
            f"width(s)); not kept: {dropped}",
            f"  box       {self.ways_outside} way(s) outside the box, {self.cut_at_box} cut at "
            "its edge",
            f"  junctions {sum(self.degrees.values())}, by degree {degrees}; "
            f"{self.merged_nodes} node(s) merged into complex junctions",
            f"  segments  {sum(self.segments_by_class.values())} ({self.oneway_segments} "
            f"one-way), {kept / 1e3:.2f} km; {self.narrowed} narrowed to clear a building",
            *textwrap.wrap(classes, 100, initial_indent="  classes   ",
                           subsequent_indent=" " * 12),
            f"  dropped   {self.dropped_segments} segment(s) ({self.dropped_length / 1e3:.2f} km)"
            f", {self.dropped_intersections} junction(s): not in the largest strongly connected"
            " component",
            f"            {self.loops_dropped} degenerate loop(s); {self.missing_nodes} node "
            "reference(s) missing from the file",
        ]
        if self.dropped_length > 0.25 * (kept + self.dropped_length):
            lines += textwrap.wrap(
                f"{self.dropped_length / (kept + self.dropped_length):.0%} of the road length is"
                " not strongly connected to the rest (one-way streets cut at the box edge have "
                "no way back): a larger --bbox keeps more", 100, initial_indent="note        ",
                subsequent_indent=" " * 12)
        return lines


@dataclass(frozen=True)
class ImportResult:
    """The map (a dict in the persense map format, version 2) and its summary."""

    map: dict[str, Any]
    summary: ImportSummary


# --- reading ------------------------------------------------------------------------------

@dataclass
class _RawBuilding:
    shape: Any  # shapely Polygon or MultiPolygon, lon/lat degrees
    tags: dict[str, str]
    element: str


@dataclass
class _RawWay:
    refs: list[int]
    lonlat: list[tuple[float, float] | None]  # None: the node is not in the file
    tags: dict[str, str]
    element: str


@dataclass
class _Source:
    buildings: list[_RawBuilding]
    ways: list[_RawWay]
    box: tuple[float, float, float, float] | None


def _input_kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith((".geojson", ".json")):
        return "geojson"
    if name.endswith((".osm", ".osm.bz2", ".osm.gz", ".osm.pbf", ".pbf", ".xml")):
        return "osm"
    raise MapImportError(str(path), "unknown input type: give a .osm, .osm.bz2, .osm.pbf or "
                                    ".geojson file")


def _read_osm(path: Path) -> _Source:
    import osmium

    keys = ("building", "building:part")
    buildings: list[_RawBuilding] = []
    ways: list[_RawWay] = []
    try:
        reader = osmium.io.Reader(str(path), osmium.osm.osm_entity_bits.NOTHING)
        try:
            b = reader.header().box()
        finally:
            reader.close()
        header = ((b.bottom_left.lat, b.bottom_left.lon, b.top_right.lat, b.top_right.lon)
                  if b.valid() else None)
        processor = (osmium.FileProcessor(str(path)).with_locations()
                     .with_areas(osmium.filter.KeyFilter(*keys))
                     .with_filter(osmium.filter.KeyFilter(*keys, "highway")))
        for obj in processor:
            if isinstance(obj, osmium.osm.Area):
                tags = {t.k: t.v for t in obj.tags}
                if not is_building(tags):
                    continue
                polygons = [
                    Polygon([(n.lon, n.lat) for n in outer],
                            [[(n.lon, n.lat) for n in inner] for inner in obj.inner_rings(outer)])
                    for outer in obj.outer_rings()]
                kind = "way" if obj.from_way() else "relation"
                buildings.append(_RawBuilding(MultiPolygon(polygons) if len(polygons) > 1
                                              else polygons[0], tags,
                                              f"{kind} {obj.orig_id()}"))
            elif isinstance(obj, osmium.osm.Way) and "highway" in obj.tags:
                refs: list[int] = []
                lonlat: list[tuple[float, float] | None] = []
                for node in obj.nodes:
                    refs.append(node.ref)
                    loc = node.location
                    lonlat.append((loc.lon, loc.lat) if loc.valid() else None)
                ways.append(_RawWay(refs, lonlat, {t.k: t.v for t in obj.tags},
                                    f"way {obj.id}"))
    except RuntimeError as exc:  # libosmium: unexpected EOF, XML syntax, bzip2, open failed
        raise MapImportError(str(path), f"cannot read it as OpenStreetMap data: {exc}") from None
    return _Source(buildings, ways, header)


def _tag_text(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


def _check_positions(coords: Any, element: str, depth: int) -> None:
    """GeoJSON positions nested ``depth`` lists deep: [lon, lat(, alt)] finite, in range."""
    if depth == 0:
        if (not isinstance(coords, list) or len(coords) < 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool)
                           and math.isfinite(v) for v in coords[:2])):
            raise MapImportError(element, f"{str(coords)[:40]} is not a position [lon, lat]")
        if not (-180.0 <= coords[0] <= 180.0 and -90.0 <= coords[1] <= 90.0):
            raise MapImportError(element, f"position {coords[:2]} is outside lon/lat range")
        return
    if not isinstance(coords, list):
        raise MapImportError(element, "coordinates must be nested lists of positions")
    for c in coords:
        _check_positions(c, element, depth - 1)


def _read_geojson(path: Path) -> _Source:
    try:
        data = json.loads(path.read_text(encoding="utf-8"),
                          parse_constant=lambda c: float(c))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise MapImportError(str(path), f"cannot read it as GeoJSON: {exc}") from None
    if isinstance(data, dict) and data.get("type") == "FeatureCollection":
        features = data.get("features")
    elif isinstance(data, dict) and data.get("type") == "Feature":
        features = [data]
    else:
        raise MapImportError(str(path), "GeoJSON must be a FeatureCollection or a Feature")
    if not isinstance(features, list):
        raise MapImportError(f"{path}: features", "must be a list")
    buildings: list[_RawBuilding] = []
    ways: list[_RawWay] = []
    node_ids: dict[tuple[float, float], int] = {}
    depth = {"Polygon": 2, "MultiPolygon": 3, "LineString": 1, "MultiLineString": 2}
    for i, f in enumerate(features):
        element = f"features[{i}]"
        if not isinstance(f, dict) or not isinstance(f.get("geometry"), dict):
            raise MapImportError(element, "is not a Feature with a geometry")
        props = f.get("properties") or {}
        if not isinstance(props, dict):
            raise MapImportError(f"{element}.properties", "must be an object")
        tags = {str(k): _tag_text(v) for k, v in props.items() if v is not None}
        geometry = f["geometry"]
        kind = geometry.get("type")
        if kind not in depth:
            continue
        _check_positions(geometry.get("coordinates"), f"{element}.geometry", depth[kind])
        if kind in ("Polygon", "MultiPolygon"):
            if tags.get("building") == "no" or "highway" in tags:
                continue
            tags.setdefault("building", "yes")
            try:
                geom = shape(geometry)
            except (ValueError, TypeError, shapely.errors.ShapelyError) as exc:
                raise MapImportError(f"{element}.geometry", str(exc)) from None
            buildings.append(_RawBuilding(geom, tags, element))
        else:
            tags.setdefault("highway", "road")
            lines = ([geometry["coordinates"]] if kind == "LineString"
                     else geometry["coordinates"])
            for line in lines:
                refs = [node_ids.setdefault((round(p[0], 7), round(p[1], 7)), len(node_ids) + 1)
                        for p in line]
                ways.append(_RawWay(refs, [(float(p[0]), float(p[1])) for p in line], tags,
                                    element))
    return _Source(buildings, ways, None)


# --- roads --------------------------------------------------------------------------------

@dataclass
class _Edge:
    """A road between two junctions: ``pts`` (K >= 2, 2) map frame, m, from ``u`` to ``v``."""

    u: int
    v: int
    pts: list[tuple[float, float]]
    oneway: bool
    width: float
    cls: str
    bridge: bool

    @property
    def length(self) -> float:
        p = np.asarray(self.pts)
        return float(np.hypot(*np.diff(p, axis=0).T).sum())


def _clip_run(refs: list[int], lonlat: list[tuple[float, float] | None],
              bounds: tuple[float, float, float, float],
              new_id: Iterable[int]) -> tuple[list[list[tuple[int, float, float]]], int]:
    """The pieces of one way inside ``bounds`` (west, south, east, north), each a list of
    (node id, lon, lat); a piece cut at the box edge ends on a new node there (Liang-Barsky
    on each edge). Missing nodes break the way. Returns (pieces, cuts at the edge)."""
    w, s, e, n = bounds
    ids = iter(new_id)
    pieces: list[list[tuple[int, float, float]]] = []
    run: list[tuple[int, float, float]] = []
    cuts = 0

    def inside(p: tuple[float, float]) -> bool:
        return w <= p[0] <= e and s <= p[1] <= n

    def close() -> None:
        nonlocal run
        if len(run) >= 2:
            pieces.append(run)
        run = []

    for k, (ref, p) in enumerate(zip(refs, lonlat, strict=True)):
        if p is None:
            close()
            continue
        q = lonlat[k - 1] if k else None
        if q is None:
            if inside(p):
                run = [(ref, p[0], p[1])]
            continue
        if inside(q) and inside(p):
            run.append((ref, p[0], p[1]))
            continue
        t0, t1 = 0.0, 1.0
        dx, dy = p[0] - q[0], p[1] - q[1]
        ok = True
        for den, num in ((-dx, q[0] - w), (dx, e - q[0]), (-dy, q[1] - s), (dy, n - q[1])):
            if den == 0.0:
                ok = ok and num >= 0.0
            elif den < 0.0:
                t0 = max(t0, num / den)
            else:
                t1 = min(t1, num / den)
        if not ok or t0 > t1:
            continue
        if not inside(q):  # entering the box
            close()
            cuts += 1
            run = [(next(ids), q[0] + t0 * dx, q[1] + t0 * dy)]
        if inside(p):
            run.append((ref, p[0], p[1]))
        else:  # leaving the box
            cuts += 1
            run.append((next(ids), q[0] + t1 * dx, q[1] + t1 * dy))
            close()
    close()
    return pieces, cuts


class _Nodes:
    """Junction positions (map frame, m) by node id, and fresh ids for new nodes."""

    def __init__(self, xy: dict[int, tuple[float, float]]) -> None:
        self.xy = xy
        self._next = min(xy, default=0) - 1 if xy and min(xy) < 0 else -1

    def new(self, p: tuple[float, float]) -> int:
        while self._next in self.xy:
            self._next -= 1
        k = self._next
        self.xy[k] = p
        self._next -= 1
        return k


def _split_into_edges(pieces: list[tuple[list[int], list[tuple[float, float]], dict[str, str],
                                         str]]) -> list[_Edge]:
    """Junction-to-junction edges: each piece is split at every node that ends a piece or
    appears more than once among all pieces (a node shared by two ways, or a way's loop)."""
    uses = Counter(ref for refs, _, _, _ in pieces for ref in refs)
    ends = {ref for refs, _, _, _ in pieces for ref in (refs[0], refs[-1])}
    edges: list[_Edge] = []
    for refs, xy, tags, element in pieces:
        direction = oneway_direction(tags, element)
        width = road_width(tags)[0]
        bridge = tags.get("bridge", "no") != "no"
        cut = [k for k, ref in enumerate(refs) if uses[ref] > 1 or ref in ends or k == 0
               or k == len(refs) - 1]
        for a, b in itertools.pairwise(cut):
            u, v, pts = refs[a], refs[b], xy[a:b + 1]
            if direction < 0:
                u, v, pts = v, u, pts[::-1]
            edges.append(_Edge(u, v, list(pts), direction != 0, width, tags["highway"], bridge))
    return edges


def _merge_junctions(edges: list[_Edge], nodes: _Nodes, distance: float) -> tuple[list[_Edge],
                                                                                  int]:
    """Join the nodes of one complex junction: the two ends of a road no longer than
    ``distance`` become one junction at their centroid, as long as every node of the merged
    junction stays within ``distance`` of it (chains of short roads do not merge a whole
    street). Roads inside a merged junction go. Returns (edges, nodes merged away)."""
    parent: dict[int, int] = {}
    members: dict[int, list[int]] = {}

    def find(a: int) -> int:
        while parent.get(a, a) != a:
            a = parent[a]
        return a

    for e in sorted((e for e in edges if e.u != e.v and e.length <= distance),
                    key=lambda e: e.length):
        ra, rb = find(e.u), find(e.v)
        if ra == rb:
            continue
        group = members.get(ra, [ra]) + members.get(rb, [rb])
        pts = np.array([nodes.xy[m] for m in group])
        centre = pts.mean(axis=0)
        if np.hypot(*(pts - centre).T).max() > distance:
            continue
        parent[rb] = ra
        members[ra] = group
        members.pop(rb, None)
    merged = 0
    for root, group in members.items():
        nodes.xy[root] = tuple(np.array([nodes.xy[m] for m in group]).mean(axis=0).tolist())
        merged += len(group) - 1
    out = []
    for e in edges:
        u, v = find(e.u), find(e.v)
        if u == v and e.length <= distance:
            continue  # inside one junction
        out.append(_Edge(u, v, [nodes.xy[u], *e.pts[1:-1], nodes.xy[v]], e.oneway, e.width,
                         e.cls, e.bridge))
    return out, merged


def _largest_strong_component(edges: list[_Edge]) -> tuple[list[_Edge], list[_Edge], int]:
    """The edges of the largest strongly connected component of the directed road graph
    (one-way edges one arc, others two); returns (kept, dropped, junctions dropped)."""
    ids = sorted({n for e in edges for n in (e.u, e.v)})
    index = {n: i for i, n in enumerate(ids)}
    rows, cols = [], []
    for e in edges:
        rows.append(index[e.u])
        cols.append(index[e.v])
        if not e.oneway:
            rows.append(index[e.v])
            cols.append(index[e.u])
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(ids), len(ids)))
    _, labels = connected_components(graph, directed=True, connection="strong")
    big = int(np.argmax(np.bincount(labels)))
    kept = [e for e in edges if labels[index[e.u]] == big and labels[index[e.v]] == big]
    dropped = [e for e in edges if not (labels[index[e.u]] == big and labels[index[e.v]] == big)]
    return kept, dropped, int(np.count_nonzero(labels != big))


def _dissolve_through_nodes(edges: list[_Edge]) -> list[_Edge]:
    """Join the two roads at a node of degree 2 into one polyline when they are alike
    (class, width, bridge, and direction: both two-way, or one-way through the node)."""
    alive: list[_Edge | None] = list(edges)
    at: dict[int, set[int]] = defaultdict(set)
    for i, e in enumerate(edges):
        at[e.u].add(i)
        at[e.v].add(i)
    work = list(at)
    while work:
        n = work.pop()
        if len(at[n]) != 2:
            continue
        i, j = sorted(at[n])
        a, b = alive[i], alive[j]
        assert a is not None and b is not None
        if a.u == a.v or b.u == b.v or (a.cls, a.width, a.bridge, a.oneway) != (
                b.cls, b.width, b.bridge, b.oneway):
            continue
        if a.oneway:
            if a.v == n and b.u == n:
                first, second = a, b
            elif b.v == n and a.u == n:
                first, second = b, a
            else:
                continue  # both enter or both leave: a one-way dead end, kept as it is
            start, end, pts = first.u, second.v, first.pts + second.pts[1:]
        else:
            pa = a.pts if a.v == n else a.pts[::-1]
            pb = b.pts if b.u == n else b.pts[::-1]
            start, end, pts = (a.u if a.v == n else a.v), (b.v if b.u == n else b.u), pa + pb[1:]
        if start == end:
            continue  # it would close a loop
        joined = _Edge(start, end, pts, a.oneway, a.width, a.cls, a.bridge)
        alive[i], alive[j] = joined, None
        at[n].clear()
        for m in (start, end):
            at[m].discard(j)
            at[m].add(i)
            work.append(m)
    return [e for e in alive if e is not None]


def _split_edge(e: _Edge, cuts: list[int], nodes: _Nodes) -> list[_Edge]:
    """``e`` split at the vertices ``cuts`` (ascending interior indices of ``e.pts``)."""
    out = []
    prev, prev_node = 0, e.u
    for k in [*cuts, len(e.pts) - 1]:
        node = e.v if k == len(e.pts) - 1 else nodes.new(e.pts[k])
        out.append(_Edge(prev_node, node, e.pts[prev:k + 1], e.oneway, e.width, e.cls, e.bridge))
        prev, prev_node = k, node
    return out


def _simple_graph(edges: list[_Edge], nodes: _Nodes) -> tuple[list[_Edge], int]:
    """No road from a junction back to itself and no two roads between one pair of
    junctions: a loop is split at two of its vertices (a triangle of roads), one of two
    parallel curved roads at its middle vertex, and two straight roads between the same
    ends become one (two-way unless both are one-way the same way). Returns (edges, loops
    dropped: too short to split)."""
    out: list[_Edge] = []
    loops = 0
    for e in edges:
        if e.u != e.v:
            out.append(e)
        elif len(e.pts) >= 4:
            k = len(e.pts) - 1
            out.extend(_split_edge(e, sorted({max(1, k // 3), min(k - 1, max(2, 2 * k // 3))}),
                                   nodes))
        else:
            loops += 1
    groups: dict[frozenset[int], list[_Edge]] = defaultdict(list)
    for e in out:
        groups[frozenset((e.u, e.v))].append(e)
    result: list[_Edge] = []
    for group in groups.values():
        group.sort(key=lambda e: len(e.pts))
        first = group[0]
        for e in group[1:]:
            if len(e.pts) > 2:
                result.extend(_split_edge(e, [(len(e.pts) - 1) // 2], nodes))
            else:  # both straight between the same ends: one road
                same_way = first.oneway and e.oneway and first.u == e.u
                first = _Edge(first.u, first.v, first.pts, same_way, max(first.width, e.width),
                              first.cls, first.bridge or e.bridge)
        result.append(first)
    return result, loops


# --- buildings ----------------------------------------------------------------------------

def _polygons(geom: Any) -> list[Polygon]:
    """The polygons of any geometry (collections exploded, lines and points dropped)."""
    if geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    if hasattr(geom, "geoms"):
        return [p for g in geom.geoms for p in _polygons(g)]
    return []


def _height_field(shapes: list[Any], heights: list[float]) -> list[tuple[Any, float]]:
    """Disjoint pieces whose prisms have the same union as those of ``shapes``: each shape
    keeps what no taller one (or, at equal height, no earlier one) covers; touching pieces
    of one height are then merged. Returns (geometry, height) pairs."""
    order = sorted(range(len(shapes)), key=lambda i: (-heights[i], i))
    rank = {i: r for r, i in enumerate(order)}
    tree = STRtree(shapes)
    by_height: dict[float, list[Any]] = defaultdict(list)
    for i in order:
        above = [int(j) for j in tree.query(shapes[i], predicate="intersects")
                 if rank[int(j)] < rank[i]]
        g = (shapes[i] if not above
             else shapes[i].difference(shapely.union_all([shapes[j] for j in above])))
        if not g.is_empty:
            by_height[heights[i]].append(g)
    return [(p, h) for h, gs in by_height.items() for p in _polygons(shapely.union_all(gs))]


def _without_holes(poly: Polygon) -> list[Polygon]:
    """Hole-free pieces of ``poly`` with the same union: cut along the vertical line
    through the middle of its first hole, which opens that hole into both halves; the
    halves are cut again until no hole is left. The pieces touch along the cuts only."""
    if not poly.interiors:
        return [poly]
    hx0, _, hx1, _ = poly.interiors[0].bounds
    x = (hx0 + hx1) / 2.0
    x0, y0, x1, y1 = poly.bounds
    out: list[Polygon] = []
    for half in (box(x0 - 1.0, y0 - 1.0, x, y1 + 1.0), box(x, y0 - 1.0, x1 + 1.0, y1 + 1.0)):
        for piece in _polygons(poly.intersection(half)):
            out.extend(_without_holes(piece))
    return out


def _footprints(geom: Any, min_area: float) -> tuple[list[Polygon], bool, int]:
    """What the map format accepts: hole-free simple polygons of at most
    MAX_FOOTPRINT_VERTICES vertices, on the centimetre grid, of at least ``min_area`` m².
    Returns (polygons, whether a courtyard was split, slivers dropped)."""
    out: list[Polygon] = []
    split = False
    slivers = 0
    work = _polygons(geom)
    while work:
        p = work.pop()
        if p.interiors:
            split = True
            work.extend(_without_holes(p))
            continue
        tolerance = 0.05
        while len(p.exterior.coords) - 1 > MAX_FOOTPRINT_VERTICES:
            p = p.simplify(tolerance, preserve_topology=True)
            tolerance *= 2.0
        snapped = _polygons(shapely.set_precision(p, _GRID))
        if len(snapped) == 1 and not snapped[0].interiors:
            q = snapped[0]
            if q.area < min_area:
                slivers += 1
            else:
                out.append(orient(q))
        else:
            work.extend(snapped)
    return out, split, slivers


def _clear_roads(pieces: list[tuple[Any, float]], edges: list[_Edge], min_width: float
                 ) -> tuple[list[tuple[Any, float]], int, int]:
    """Make every road's corridor (its centreline widened to its width) miss every building,
    as the map loader demands. A road that passes closer to a building than half its width
    is narrowed to the clearance it has; where that would leave less than ``min_width``,
    and on bridges (which pass over what is below them), the building is cut back along the
    road instead. Returns (pieces, buildings cut, roads narrowed)."""
    if not pieces:
        return pieces, 0, 0
    tree = STRtree([g for g, _ in pieces])
    corridors: dict[int, list[Any]] = defaultdict(list)
    narrowed = 0
    for e in edges:
        line = LineString(e.pts)
        near = [int(k) for k in tree.query(line, predicate="dwithin",
                                            distance=e.width / 2.0 + _MARGIN)]
        if not near:
            continue
        clearance = min(line.distance(pieces[k][0]) for k in near)
        fits = math.floor(20.0 * (clearance - _MARGIN)) / 10.0  # 2 (d - margin), to 0.1 m
        if not e.bridge and fits >= min_width:
            narrowed += 1
            e.width = min(e.width, fits)
            continue
        if not e.bridge:
            narrowed += e.width > min_width
            e.width = min(e.width, min_width)
        corridor = line.buffer(e.width / 2.0 + _MARGIN)
        for k in near:
            if pieces[k][0].distance(line) < e.width / 2.0 + _MARGIN:
                corridors[k].append(corridor)
    out = [(g.difference(shapely.union_all(corridors[k])) if k in corridors else g, h)
           for k, (g, h) in enumerate(pieces)]
    return out, len(corridors), narrowed


# --- the import ---------------------------------------------------------------------------

def _data_box(src: _Source) -> tuple[float, float, float, float]:
    pts = [p for w in src.ways for p in w.lonlat if p is not None]
    for b in src.buildings:
        x0, y0, x1, y1 = b.shape.bounds
        pts += [(x0, y0), (x1, y1)]
    if not pts:
        raise MapImportError("input", "holds no buildings and no roads")
    a = np.array(pts)
    (w, s), (e, n) = a.min(axis=0), a.max(axis=0)
    return float(s), float(w), float(n), float(e)


def _rounded(p: Iterable[float]) -> tuple[float, float]:
    x, y = p
    return round(float(x), 2), round(float(y), 2)


def import_map(path: str | Path, options: ImportOptions | None = None) -> ImportResult:
    """Read an OpenStreetMap or GeoJSON file and make a persense map (format version 2).

    Args:
        path: ``.osm``, ``.osm.bz2``, ``.osm.pbf`` or ``.geojson``.
        options: what to keep and how; defaults as documented in :class:`ImportOptions`.

    Returns:
        The map as a dict and the import's summary.

    Raises:
        MapImportError: the file cannot be read, or holds no building or no drivable road
            in the box, or the map would exceed the loader's limits.
        TagError: a tag value that cannot be read (``oneway=maybe``).
    """
    opts = options or ImportOptions()
    path = Path(path)
    kind = _input_kind(path)
    if not path.is_file():
        raise MapImportError(str(path), "no such file" if not path.exists()
                             else "not a regular file")
    src = _read_osm(path) if kind == "osm" else _read_geojson(path)
    summary = ImportSummary(source=f"{path} ({'GeoJSON' if kind == 'geojson' else 'OSM'})",
                            cell_size=opts.cell_size)
    s, w, n, e = opts.bbox or src.box or _data_box(src)
    summary.box = (s, w, n, e)
    lat0, lon0 = opts.origin or ((s + n) / 2.0, (w + e) / 2.0)
    summary.origin = (lat0, lon0)
    origin = GeodeticOrigin(lat0, lon0, 0.0)
    clip = box(w, s, e, n)

    def project(lonlat: np.ndarray) -> np.ndarray:
        x, y, _ = origin.to_enu(lonlat[:, 1], lonlat[:, 0])
        return np.column_stack([x, y])

    # Buildings: clipped to the box, in the map frame, with their heights.
    shapes: list[Any] = []
    heights: list[float] = []
    is_part: list[bool] = []
    for b in src.buildings:
        summary.building_features += 1
        part = b.tags.get("building:part", "no") != "no"
        summary.building_parts += part
        g = b.shape if b.shape.is_valid else shapely.make_valid(b.shape)
        if not clip.contains(g):
            g = g.intersection(clip)
        polygons = _polygons(g)
        if not polygons:
            summary.buildings_outside += 1
            continue
        h, source, bad = building_height(b.tags, storey_height=opts.storey_height,
                                         default_height=opts.default_height)
        summary.height_sources[source] += 1
        summary.bad_heights += bad
        g = shapely.transform(MultiPolygon(polygons), project)
        if g.area < opts.min_building_area:
            # Before the overlaps are resolved: a spire dropped later would leave a hole in
            # the roof below it.
            summary.slivers_dropped += 1
            continue
        shapes.append(g)
        heights.append(h)
        is_part.append(part)
    # Simple 3D Buildings: where an outline has building:part pieces, the parts give the
    # shape; the outline keeps only what no part covers.
    part_shapes = [g for g, p in zip(shapes, is_part, strict=True) if p]
    if part_shapes:
        parts_tree = STRtree(part_shapes)
        for i, (g, p) in enumerate(zip(shapes, is_part, strict=True)):
            hits = [part_shapes[int(j)] for j in parts_tree.query(g, predicate="intersects")]
            if not p and hits:
                shapes[i] = g.difference(shapely.union_all(hits))
    pieces = _height_field(shapes, heights) if shapes else []

    # Roads: drivable ways, clipped to the box, split into junction-to-junction edges.
    cut_ids = itertools.count(-1, -1)
    road_pieces: list[tuple[list[int], list[tuple[float, float]], dict[str, str], str]] = []
    xy_of: dict[int, tuple[float, float]] = {}
    for way in src.ways:
        tags = way.tags
        if tags.get("highway") not in opts.highways:
            continue
        if not is_drivable(tags, opts.highways):
            summary.ways_dropped["areas or closed to cars"] += 1
            continue
        if tags.get("tunnel", "no") != "no":
            summary.ways_dropped["tunnels"] += 1
            continue
        oneway_direction(tags, way.element)  # an unknown value is refused here
        summary.ways_drivable += 1
        summary.bad_widths += road_width(tags)[1]
        summary.missing_nodes += sum(p is None for p in way.lonlat)
        runs, cuts = _clip_run(way.refs, way.lonlat, (w, s, e, n), cut_ids)
        summary.cut_at_box += cuts
        if not runs:
            summary.ways_outside += 1
        for run in runs:
            xy = project(np.array([(lon, lat) for _, lon, lat in run]))
            refs = [ref for ref, _, _ in run]
            pts = [(float(x), float(y)) for x, y in xy]
            xy_of.update(zip(refs, pts, strict=True))
            road_pieces.append((refs, pts, tags, way.element))
    if not shapes and not road_pieces:
        raise MapImportError(str(path), f"the box S,W,N,E {s:g},{w:g},{n:g},{e:g} holds no "
                                        "buildings and no drivable roads")
    if not shapes:
        raise MapImportError(str(path), "no buildings in the box")
    if not road_pieces:
        raise MapImportError(str(path), "no drivable roads in the box (highway classes "
                                        f"{', '.join(sorted(opts.highways))})")
    nodes = _Nodes(xy_of)
    edges = [ed for ed in _split_into_edges(road_pieces) if ed.u != ed.v or ed.length > 1e-6]
    edges, summary.merged_nodes = _merge_junctions(edges, nodes, opts.merge_distance)
    if not edges:
        raise MapImportError(str(path), "no drivable roads left once the junctions closer "
                                        f"than --merge-distance {opts.merge_distance:g} m merge")
    edges, dropped, summary.dropped_intersections = _largest_strong_component(edges)
    summary.dropped_segments = len(dropped)
    summary.dropped_length = sum(ed.length for ed in dropped)
    edges = _dissolve_through_nodes(edges)
    edges, summary.loops_dropped = _simple_graph(edges, nodes)
    if not edges:
        raise MapImportError(str(path), "no road network left: every road is a loop too "
                                        "short to keep")

    # The map frame to the centimetre; then roads and buildings kept apart.
    for ed in edges:
        pts = [_rounded(nodes.xy[ed.u]), *(_rounded(p) for p in ed.pts[1:-1]),
               _rounded(nodes.xy[ed.v])]
        ed.pts = [p for k, p in enumerate(pts) if k == 0 or p != pts[k - 1]]
        if len(ed.pts) == 1:
            raise MapImportError(str(path), "two junctions less than 1 cm apart: raise "
                                            "--merge-distance")
    pieces, summary.buildings_cut_by_roads, summary.narrowed = _clear_roads(
        pieces, edges, opts.min_road_width)
    footprints: list[tuple[Polygon, float]] = []
    for g, h in pieces:
        polys, split, slivers = _footprints(g, opts.min_building_area)
        summary.courtyard_splits += split
        summary.slivers_dropped += slivers
        footprints.extend((p, h) for p in polys)
    footprints = _final_clearance(footprints, edges, summary)
    if not footprints:
        raise MapImportError(str(path), "no building footprint left in the box")
    summary.footprints = len(footprints)
    summary.tallest = max(h for _, h in footprints)
    attribution = (opts.attribution if opts.attribution is not None
                   else OSM_ATTRIBUTION if kind == "osm" else "")
    doc = _map_dict(origin, opts.cell_size, footprints, edges, nodes, summary)
    if attribution:
        doc["attribution"] = attribution
    return ImportResult(doc, summary)


def _final_clearance(footprints: list[tuple[Polygon, float]], edges: list[_Edge],
                     summary: ImportSummary) -> list[tuple[Polygon, float]]:
    """The loader's test on the final, rounded geometry: a road still closer to a footprint
    than half its width (the rounding moved one) is narrowed to the clearance; a footprint
    a road runs over is dropped."""
    if not footprints:
        return footprints
    tree = STRtree([p for p, _ in footprints])
    drop: set[int] = set()
    for ed in edges:
        line = LineString(ed.pts)
        near = [int(k) for k in tree.query(line, predicate="dwithin", distance=ed.width / 2.0)]
        for k in near:
            d = footprints[k][0].distance(line)
            if d >= ed.width / 2.0:
                continue
            if d > 0.25:
                ed.width = math.floor(20.0 * d - 0.1) / 10.0
                summary.narrowed += 1
            else:
                drop.add(k)
    summary.slivers_dropped += len(drop)
    return [f for k, f in enumerate(footprints) if k not in drop]


def _map_dict(origin: GeodeticOrigin, cell_size: float,
              footprints: list[tuple[Polygon, float]], edges: list[_Edge], nodes: _Nodes,
              summary: ImportSummary) -> dict[str, Any]:
    ids: dict[int, int] = {}
    for ed in edges:
        for m in (ed.u, ed.v):
            ids.setdefault(m, len(ids))
    degree = Counter(m for ed in edges for m in (ed.u, ed.v))
    summary.degrees = Counter(degree.values())
    for ed in edges:
        summary.segments_by_class[ed.cls] += 1
        summary.length_by_class[ed.cls] += ed.length
        summary.oneway_segments += ed.oneway
    intersections = [{"id": i, "x": _rounded(nodes.xy[m])[0], "y": _rounded(nodes.xy[m])[1]}
                     for m, i in ids.items()]
    segments: list[dict[str, Any]] = []
    for k, ed in enumerate(edges):
        seg: dict[str, Any] = {"id": k, "from": ids[ed.u], "to": ids[ed.v],
                               "width": round(ed.width, 2), "oneway": ed.oneway}
        if len(ed.pts) > 2:
            seg["points"] = [list(p) for p in ed.pts[1:-1]]
        segments.append(seg)
    buildings = [{"footprint": [list(_rounded(c)) for c in p.exterior.coords[:-1]],
                  "height": round(h, 2)} for p, h in footprints]
    # The cell grid as the loader derives it: every building and road, grown by half the
    # widest road, on multiples of the cell size.
    pts = np.concatenate([np.array([p for ed in edges for p in ed.pts])]
                         + [np.asarray(p.exterior.coords) for p, _ in footprints])
    pad = max(ed.width for ed in edges) / 2.0
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    x0, y0 = (math.floor(v / cell_size) * cell_size for v in lo)
    nx = max(1, math.ceil((hi[0] - x0) / cell_size - 1e-9))
    ny = max(1, math.ceil((hi[1] - y0) / cell_size - 1e-9))
    summary.extent = (x0, y0, x0 + nx * cell_size, y0 + ny * cell_size)
    summary.cells = (nx, ny)
    if nx * ny > MAX_CELLS or max(nx, ny) * cell_size > MAX_EXTENT:
        raise MapImportError("--cell-size", f"{nx} x {ny} cells of {cell_size:g} m: more than "
                             f"the map loader takes ({MAX_CELLS} cells, {MAX_EXTENT:g} m a "
                             "side); give a smaller --bbox or larger cells")
    return {
        "format": FORMAT_NAME,
        "version": MAP_VERSION,
        "origin": {"lat": origin.lat_deg, "lon": origin.lon_deg, "alt": origin.alt_m},
        "cell_size": cell_size,
        "buildings": buildings,
        "roads": {"intersections": intersections, "segments": segments},
    }


