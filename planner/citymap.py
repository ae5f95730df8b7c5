"""The city model of paper section 3.2: building prisms, a one-way road network and cells.

Frame: x east, y north, metres (see :mod:`planner.geodesy`). Cardinal directions are indexed
as the paper's d_M vector is ordered: 0 = N, 1 = E, 2 = S, 3 = W.

Every segment joins two intersections and leaves each of them in one cardinal direction (its
bearing rounded to the nearest of N, E, S, W); an intersection has at most one segment per
cardinal direction. That is what gives the paper's manoeuvres (straight, U-turn, right, left;
Eq. 21) a meaning at every intersection of any map, not only of a Manhattan grid.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from .errors import MapError
from .geodesy import GeodeticOrigin

__all__ = [
    "CARDINALS",
    "DIRECTION_VECTORS",
    "MAX_CELLS",
    "Building",
    "CellGrid",
    "CityMap",
    "Intersection",
    "RoadNetwork",
    "Segment",
    "cardinal_of",
    "check_road_ids",
]

Float = NDArray[np.float64]
Int = NDArray[np.int64]
Bool = NDArray[np.bool_]

CARDINALS = ("N", "E", "S", "W")
MAX_CELLS = 2**21
"""The most cells a map's grid may have (a 14 km square of 10 m cells): every cell costs the
visibility and prediction tables memory, and a far-off building or a tiny cell size would
otherwise ask for gigabytes."""
# Unit vectors of N, E, S, W in the map frame (x east, y north): (4, 2).
DIRECTION_VECTORS: Float = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, -1.0], [-1.0, 0.0]])


def cardinal_of(dx: float, dy: float) -> int:
    """Index (0 N, 1 E, 2 S, 3 W) of the cardinal direction nearest to the vector (dx, dy)."""
    bearing = math.degrees(math.atan2(dx, dy)) % 360.0  # from north, clockwise
    return int(((bearing + 45.0) // 90.0) % 4)


@dataclass(frozen=True)
class Building:
    """A prism (paper Eq. 2): a simple polygon footprint extruded from z = 0 to ``height``.

    Attributes:
        footprint: (K, 2) float, map frame, m; K >= 3, not closed (first != last).
        height: m, > 0.
    """

    footprint: Float
    height: float

    def __post_init__(self) -> None:
        fp = np.asarray(self.footprint, dtype=float)
        object.__setattr__(self, "footprint", fp)
        fp.setflags(write=False)

    @property
    def area(self) -> float:
        """Footprint area, m² (shoelace; positive whatever the winding)."""
        x, y = self.footprint[:, 0], self.footprint[:, 1]
        return abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))) / 2.0


@dataclass(frozen=True)
class Intersection:
    """A road intersection (paper Eq. 4, 5). ``x``, ``y`` in the map frame, m."""

    id: int
    x: float
    y: float


@dataclass(frozen=True)
class Segment:
    """A straight road between two intersections.

    Attributes:
        id: unique id.
        start, end: intersection ids.
        width: road width, m.
        oneway: when true, traffic may only drive from ``start`` to ``end``.
    """

    id: int
    start: int
    end: int
    width: float
    oneway: bool = False


@dataclass(frozen=True, eq=False)
class RoadNetwork:
    """Intersections and segments, with the arrays that routing and prediction index into.

    Arrays (built once, read-only), with M intersections and S segments:
        node_xy: (M, 2) intersection positions, m.
        exit_segment: (M, 4) segment leaving node m towards N, E, S, W, or -1.
        exit_node: (M, 4) node at the far end of that segment, or -1.
        allowed: (M, 4) the paper's d_M: an exit exists and traffic rules allow it.
        seg_length: (S,) m. seg_width: (S,) m.
        road_distance: (M, M) shortest legal driving distance (Dijkstra on the directed graph).
    """

    intersections: tuple[Intersection, ...]
    segments: tuple[Segment, ...]

    @cached_property
    def index_of(self) -> dict[int, int]:
        """Intersection id -> row index into the node arrays."""
        return {n.id: i for i, n in enumerate(self.intersections)}

    @cached_property
    def node_xy(self) -> Float:
        return np.array([[n.x, n.y] for n in self.intersections], dtype=float).reshape(-1, 2)

    @cached_property
    def seg_nodes(self) -> Int:
        """(S, 2) row indices of each segment's start and end."""
        idx = self.index_of
        return np.array([[idx[s.start], idx[s.end]] for s in self.segments], dtype=np.int64)

    @cached_property
    def seg_length(self) -> Float:
        ends = self.node_xy[self.seg_nodes]
        return np.asarray(np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1), dtype=float)

    @cached_property
    def seg_width(self) -> Float:
        return np.array([s.width for s in self.segments], dtype=float)

    @cached_property
    def seg_oneway(self) -> Bool:
        return np.array([s.oneway for s in self.segments], dtype=bool)

    @cached_property
    def _exits(self) -> tuple[Int, Int, Bool]:
        m = len(self.intersections)
        exit_segment = np.full((m, 4), -1, dtype=np.int64)
        exit_node = np.full((m, 4), -1, dtype=np.int64)
        allowed = np.zeros((m, 4), dtype=bool)
        xy = self.node_xy
        for k, seg in enumerate(self.segments):
            a, b = self.seg_nodes[k]
            for here, there, legal in ((a, b, True), (b, a, not seg.oneway)):
                d = cardinal_of(*(xy[there] - xy[here]))
                if exit_segment[here, d] >= 0:
                    other = int(exit_segment[here, d])
                    raise MapError(
                        f"segments[{k}]",
                        f"leaves intersection {self.intersections[here].id} towards "
                        f"{CARDINALS[d]}, as segments[{other}] does already",
                    )
                exit_segment[here, d] = k
                exit_node[here, d] = there
                allowed[here, d] = legal
        for arr in (exit_segment, exit_node, allowed):
            arr.setflags(write=False)
        return exit_segment, exit_node, allowed

    @property
    def exit_segment(self) -> Int:
        return self._exits[0]

    @property
    def exit_node(self) -> Int:
        return self._exits[1]

    @property
    def allowed(self) -> Bool:
        return self._exits[2]

    def directed_graph(self, *, obey_oneway: bool = True) -> csr_matrix:
        """(M, M) sparse matrix of drivable moves weighted by segment length, m."""
        m = len(self.intersections)
        rows, cols, w = [], [], []
        for k, seg in enumerate(self.segments):
            a, b = self.seg_nodes[k]
            rows.append(a)
            cols.append(b)
            w.append(self.seg_length[k])
            if not (seg.oneway and obey_oneway):
                rows.append(b)
                cols.append(a)
                w.append(self.seg_length[k])
        return csr_matrix((w, (rows, cols)), shape=(m, m))

    @cached_property
    def road_distance(self) -> Float:
        """(M, M) legal driving distance from row node to column node, m (inf if none)."""
        d = np.asarray(dijkstra(self.directed_graph(), directed=True), dtype=float)
        d.setflags(write=False)
        return d

    def is_strongly_connected(self, *, obey_oneway: bool = True) -> bool:
        n, _ = connected_components(
            self.directed_graph(obey_oneway=obey_oneway), directed=True, connection="strong"
        )
        return bool(n == 1)

    def shortest_route(self, source: int, target: int) -> list[int]:
        """Node row indices of a shortest legal route from ``source`` to ``target``."""
        _, pred = dijkstra(
            self.directed_graph(), directed=True, indices=source, return_predecessors=True
        )
        if source != target and pred[target] < 0:
            raise MapError(f"intersections[{target}]", f"unreachable from {source}")
        route = [target]
        while route[-1] != source:
            route.append(int(pred[route[-1]]))
        return route[::-1]

    @cached_property
    def _centrelines(self) -> tuple[Float, Float, Float, Float, Float]:
        """(S,) segment start x and y, start -> end vector x and y, and its squared length
        (at least 1e-12), m: the constant part of point_to_segment_distance."""
        ends = self.node_xy[self.seg_nodes]  # (S, 2, 2)
        a = ends[:, 0]
        ab = ends[:, 1] - ends[:, 0]
        denom = np.maximum(np.sum(ab * ab, axis=-1), 1e-12)
        out = (a[:, 0].copy(), a[:, 1].copy(), ab[:, 0].copy(), ab[:, 1].copy(), denom)
        for arr in out:
            arr.setflags(write=False)
        return out

    def point_to_segment_distance(self, points: Float) -> Float:
        """(P, S) distance from each point (P, 2) to each segment's centreline, m."""
        ax, ay, abx, aby, denom = self._centrelines
        px, py = points[:, 0:1], points[:, 1:2]  # (P, 1)
        # The nearest point a + t·ab, t = clip((p − a)·ab / |ab|², 0, 1), coordinate by
        # coordinate (a sum of two products, as np.sum over the pair).
        t = ((px - ax) * abx + (py - ay) * aby) / denom
        t = np.minimum(np.maximum(t, 0.0), 1.0)
        dx = px - (ax + t * abx)
        dy = py - (ay + t * aby)
        return np.asarray(np.sqrt(dx * dx + dy * dy), dtype=float)

    def distances_from(self, x: float, y: float) -> Float:
        """(S,) distance from the point (x, y), m, to each segment's centreline: row 0 of
        :meth:`point_to_segment_distance` for that point (the same operations on (S,)
        arrays)."""
        ax, ay, abx, aby, denom = self._centrelines
        t = ((x - ax) * abx + (y - ay) * aby) / denom
        t = np.minimum(np.maximum(t, 0.0), 1.0)
        dx = x - (ax + t * abx)
        dy = y - (ay + t * aby)
        return np.asarray(np.sqrt(dx * dx + dy * dy), dtype=float)


def check_road_ids(
    intersections: tuple[Intersection, ...], segments: tuple[Segment, ...]
) -> None:
    """Raise :class:`MapError` for a map without an intersection or a segment, duplicate ids
    and dangling or looping segments."""
    if not intersections:
        raise MapError("roads.intersections", "a map needs at least one intersection")
    if not segments:
        # The target of paper section 3.2 drives on the road network: without a segment it
        # has nowhere to go (a lone intersection is the only such map that is strongly
        # connected; validate_map refuses the others for that).
        raise MapError("roads.segments", "a map needs at least one segment (the target "
                                         "drives on the roads)")
    ids: set[int] = set()
    for i, n in enumerate(intersections):
        if n.id in ids:
            raise MapError(f"roads.intersections[{i}].id", f"duplicate id {n.id}")
        ids.add(n.id)
    seen: set[int] = set()
    for i, s in enumerate(segments):
        p = f"roads.segments[{i}]"
        if s.id in seen:
            raise MapError(f"{p}.id", f"duplicate id {s.id}")
        seen.add(s.id)
        for key, node in (("from", s.start), ("to", s.end)):
            if node not in ids:
                raise MapError(f"{p}.{key}", f"dangling: no intersection has id {node}")
        if s.start == s.end:
            raise MapError(p, "starts and ends at the same intersection")


@dataclass(frozen=True, eq=False)
class CellGrid:
    """The cell decomposition (paper Eq. 6, 7): a regular grid of square cells.

    Attributes:
        x0, y0: lower-left corner of cell (0, 0), m.
        size: cell side, m.
        nx, ny: number of cells along x and y.
        is_road: (ny * nx,) bool; cell c = iy * nx + ix is a road cell.
    """

    x0: float
    y0: float
    size: float
    nx: int
    ny: int
    is_road: Bool = field(repr=False)

    @property
    def n_cells(self) -> int:
        return self.nx * self.ny

    @cached_property
    def centres(self) -> Float:
        """(N_C, 2) cell centres, m, row-major in y then x."""
        ix, iy = np.meshgrid(np.arange(self.nx), np.arange(self.ny))
        c = np.stack(
            [self.x0 + (ix.ravel() + 0.5) * self.size, self.y0 + (iy.ravel() + 0.5) * self.size],
            axis=1,
        )
        c.setflags(write=False)
        return c

    @cached_property
    def road_cells(self) -> Int:
        """Indices of the road cells, ascending."""
        return np.flatnonzero(self.is_road)

    def cell_of(self, points: Float) -> Int:
        """Index of the closest cell centre for each point (P, 2); points off the grid clip."""
        # np.minimum(np.maximum(.)) is np.clip without its dispatch overhead.
        ix = np.floor((points[..., 0] - self.x0) / self.size)
        iy = np.floor((points[..., 1] - self.y0) / self.size)
        ix = np.minimum(np.maximum(ix, 0), self.nx - 1)
        iy = np.minimum(np.maximum(iy, 0), self.ny - 1)
        return np.asarray(iy * self.nx + ix, dtype=np.int64)


@dataclass(frozen=True, eq=False)
class CityMap:
    """Buildings, roads and cells in one local frame tied to a geodetic origin."""

    buildings: tuple[Building, ...]
    roads: RoadNetwork
    cells: CellGrid
    origin: GeodeticOrigin

    @property
    def cell_size(self) -> float:
        return self.cells.size

    @cached_property
    def max_building_height(self) -> float:
        return max((b.height for b in self.buildings), default=0.0)

    @cached_property
    def content_hash(self) -> str:
        """SHA-256 of the canonical JSON form: the key for per-map caches."""
        from .mapformat import map_to_json

        return hashlib.sha256(map_to_json(self).encode()).hexdigest()

    @cached_property
    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the cell grid, m."""
        c = self.cells
        return (c.x0, c.y0, c.x0 + c.nx * c.size, c.y0 + c.ny * c.size)

    @staticmethod
    def build(
        buildings: tuple[Building, ...],
        intersections: tuple[Intersection, ...],
        segments: tuple[Segment, ...],
        *,
        cell_size: float,
        origin: GeodeticOrigin,
    ) -> CityMap:
        """Assemble a map and derive its cell grid: the grid covers every building and road.

        A cell is a road cell when its centre lies on a road (within half a segment's width
        of its centreline). Validation of the parts is :func:`planner.mapformat.validate_map`'s.
        """
        check_road_ids(intersections, segments)
        roads = RoadNetwork(intersections, segments)
        pts = [roads.node_xy] + [b.footprint for b in buildings]
        allpts = np.concatenate([p for p in pts if len(p)], axis=0)
        pad = float(roads.seg_width.max(initial=0.0)) / 2.0
        lo = allpts.min(axis=0) - pad
        hi = allpts.max(axis=0) + pad
        x0 = math.floor(lo[0] / cell_size) * cell_size
        y0 = math.floor(lo[1] / cell_size) * cell_size
        nx = max(1, math.ceil((hi[0] - x0) / cell_size - 1e-9))
        ny = max(1, math.ceil((hi[1] - y0) / cell_size - 1e-9))
        if nx * ny > MAX_CELLS:
            raise MapError("cell_size", f"the buildings and roads span {hi[0] - lo[0]:.0f} m x "
                           f"{hi[1] - lo[1]:.0f} m: {nx} x {ny} cells of {cell_size:g} m, more "
                           f"than {MAX_CELLS}; use larger cells, or check for a building or "
                           "intersection far from the others")
        centres = CellGrid(x0, y0, cell_size, nx, ny, np.zeros(nx * ny, dtype=bool)).centres
        is_road = np.zeros(nx * ny, dtype=bool)
        # Per segment, test only the cells inside its bounding box grown by half its width.
        ends = roads.node_xy[roads.seg_nodes] if segments else np.zeros((0, 2, 2))
        for k in range(len(segments)):
            half = roads.seg_width[k] / 2.0
            lo_k = np.minimum(ends[k, 0], ends[k, 1]) - half
            hi_k = np.maximum(ends[k, 0], ends[k, 1]) + half
            ix0, iy0 = np.floor((lo_k - (x0, y0)) / cell_size).astype(int)
            ix1, iy1 = np.ceil((hi_k - (x0, y0)) / cell_size).astype(int)
            ix = np.arange(max(ix0, 0), min(ix1, nx))
            iy = np.arange(max(iy0, 0), min(iy1, ny))
            idx = (iy[:, None] * nx + ix[None, :]).ravel()
            a, ab = ends[k, 0], ends[k, 1] - ends[k, 0]
            pts = centres[idx]
            t = np.clip(((pts - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
            dist = np.linalg.norm(pts - (a + t[:, None] * ab), axis=1)
            is_road[idx[dist <= half + 1e-9]] = True
        is_road.setflags(write=False)
        grid = CellGrid(x0, y0, cell_size, nx, ny, is_road)
        return CityMap(tuple(buildings), roads, grid, origin)
