"""The city model of paper section 3.2: building prisms, a one-way road network and cells.

Frame: x east, y north, metres (see :mod:`planner.geodesy`); bearings in degrees from north,
clockwise (Eq. 9's ψ).

The road network is general: an intersection may have any number of roads, and a road
(segment) is a polyline. The paper's manoeuvres (straight, U-turn, right, left; Eq. 21-22)
come from a grid; here they are classes of the turn angle between the heading on arrival
and the bearing of the exit's first piece (:func:`manoeuvre_class`), which on a grid are
exactly the paper's. Cardinal directions (0 = N, 1 = E, 2 = S, 3 = W, the order of the
paper's d_M vector) remain only for the map format's optional ``d``.
"""

from __future__ import annotations

import hashlib
import itertools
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
    "LEFT",
    "MANOEUVRES",
    "MAX_CELLS",
    "MIN_EXIT_SEPARATION",
    "RIGHT",
    "STRAIGHT",
    "STRAIGHT_BAND",
    "UTURN",
    "UTURN_BAND",
    "Building",
    "CellGrid",
    "CityMap",
    "Intersection",
    "RoadNetwork",
    "Segment",
    "bearing_of",
    "cardinal_of",
    "check_road_ids",
    "manoeuvre_class",
    "manoeuvre_classes",
    "turn_angle",
    "turn_angles",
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
    """A road between two intersections: a polyline from ``start`` to ``end``.

    Attributes:
        id: unique id.
        start, end: intersection ids.
        width: road width, m.
        oneway: when true, traffic may only drive from ``start`` to ``end``.
        points: the polyline's interior vertices ((x, y), m, map frame), in order from
            ``start`` to ``end``, the two intersections excluded; empty for a straight road.
    """

    id: int
    start: int
    end: int
    width: float
    oneway: bool = False
    points: tuple[tuple[float, float], ...] = ()


# Manoeuvres, the random variable X of Eq. 22, as classes of the turn angle.
STRAIGHT, UTURN, RIGHT, LEFT = 0, 1, 2, 3
MANOEUVRES = ("straight", "U-turn", "right", "left")
STRAIGHT_BAND = 45.0
"""|turn| < this is straight, degrees."""
UTURN_BAND = 135.0
"""|turn| > this is a U-turn, degrees; from one band to the other (both edges included) a
right turn (turn > 0, clockwise) or a left one."""
MIN_EXIT_SEPARATION = 1.0
"""Two roads leaving one intersection less than this apart in bearing (degrees) overlap
there: the map is refused (docs/map-format.md)."""


def bearing_of(dx: float, dy: float) -> float:
    """Bearing of the vector (dx, dy), degrees in [0, 360), from north clockwise (Eq. 9's ψ)."""
    return math.degrees(math.atan2(dx, dy)) % 360.0


def _bearings(vectors: Float) -> Float:
    """(N,) :func:`bearing_of` of each vector (N, 2)."""
    return np.asarray(np.degrees(np.arctan2(vectors[:, 0], vectors[:, 1])) % 360.0)


def turn_angle(heading: float, bearing: float) -> float:
    """The turn from travelling at ``heading`` to leaving at ``bearing``, degrees in
    [-180, 180): positive clockwise (to the right), ±180 back the way it came."""
    return float(turn_angles(np.array([heading]), np.array([bearing]))[0])


def turn_angles(heading: Float, bearing: Float) -> Float:
    """:func:`turn_angle` elementwise (broadcasting), degrees."""
    return np.asarray(np.remainder(bearing - heading + 180.0, 360.0) - 180.0)


def manoeuvre_class(turn: float) -> int:
    """Eq. 22's manoeuvre of a turn of ``turn`` degrees (:func:`turn_angle`).

    The paper's manoeuvres come from a grid, where every turn is 0, ±90 or 180°. On any road
    network a turn belongs to the manoeuvre nearest in angle: straight for |turn| < 45°,
    U-turn for |turn| > 135°, else right (turn > 0, clockwise) or left, edges included.
    These are the bands of the nearest grid manoeuvre, so a grid drawn slightly askew keeps
    its classes. At an edge (a 45° fork, a 135° sharp turn) the turn is a turn: a driver
    "bears" or "turns sharp" left or right there, and must slow down as for a turn.
    """
    return int(manoeuvre_classes(np.array([turn]))[0])


def manoeuvre_classes(turn: Float) -> Int:
    """:func:`manoeuvre_class` elementwise: the one definition the tables, the simulated
    target and the recognition share."""
    a = np.round(np.abs(turn), 6)  # a band's edge holds against rounding in the bearings
    side = np.where(np.asarray(turn) > 0.0, RIGHT, LEFT)
    return np.asarray(np.where(a < STRAIGHT_BAND, STRAIGHT,
                               np.where(a > UTURN_BAND, UTURN, side)), dtype=np.int64)


@dataclass(frozen=True, eq=False)
class RoadNetwork:
    """Intersections and segments, with the arrays that routing and prediction index into.

    A segment's polyline is cut into straight *pieces* (one per pair of consecutive
    vertices; a straight segment is one piece). A *directed segment* d = 2·k + 0 drives
    segment k from its start to its end, d = 2·k + 1 back. An intersection's *exits* are the
    directed segments that leave it, in ascending bearing of their first piece (on a grid:
    N, E, S, W, the order of the paper's d_M).

    Arrays (built once, read-only), with M intersections, S segments, Q pieces and K the
    largest number of exits of an intersection:
        node_xy: (M, 2) intersection positions, m.
        exit_segment: (M, K) segment of each exit, or -1.
        exit_node: (M, K) node at the far end of that exit, or -1.
        exit_bearing: (M, K) bearing of the exit's first piece, degrees, NaN where none.
        exit_directed: (M, K) directed segment of the exit, or -1.
        allowed: (M, K) the paper's d_M: an exit exists and traffic rules allow it.
        turn_exit: (2S, K) the exits (slots of the to-node) a target arriving by directed
            segment d may leave by, in manoeuvre order (straight, U-turn, right, left), by
            turn angle within a manoeuvre; -1 pads.
        turn_class: (2S, K) the manoeuvre of each (Eq. 22, :func:`manoeuvre_class`), -1 pads.
        seg_length: (S,) m along the polyline. seg_width: (S,) m.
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
        return np.array([[idx[s.start], idx[s.end]] for s in self.segments],
                        dtype=np.int64).reshape(-1, 2)

    @cached_property
    def is_straight(self) -> bool:
        """Every segment is one straight piece (as on a grid)."""
        return not any(s.points for s in self.segments)

    def seg_polyline(self, k: int) -> Float:
        """(P, 2) vertices of segment k from its start to its end, both included, m."""
        a, b = self.seg_nodes[k]
        inner = np.asarray(self.segments[k].points, dtype=float).reshape(-1, 2)
        return np.concatenate([self.node_xy[a][None], inner, self.node_xy[b][None]])

    @cached_property
    def _pieces(self) -> tuple[Float, Float, Int, Int, Float, Float]:
        """Piece start (Q, 2) and end (Q, 2), m; segment of each piece (Q,); each segment's
        first piece (S,); length of each piece (Q,) and its distance from its segment's
        start (Q,), m."""
        if self.is_straight:
            ends = self.node_xy[self.seg_nodes] if self.segments else np.zeros((0, 2, 2))
            a, b = ends[:, 0], ends[:, 1]
            seg = np.arange(len(self.segments), dtype=np.int64)
            first = seg.copy()
        else:
            lines = [self.seg_polyline(k) for k in range(len(self.segments))]
            a = np.concatenate([p[:-1] for p in lines])
            b = np.concatenate([p[1:] for p in lines])
            counts = np.array([len(p) - 1 for p in lines], dtype=np.int64)
            seg = np.repeat(np.arange(len(lines), dtype=np.int64), counts)
            first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        length = np.asarray(np.linalg.norm(b - a, axis=1), dtype=float)
        if self.is_straight:
            s0 = np.zeros(len(seg))
        else:
            start = np.cumsum(length) - length  # from the first segment's start
            s0 = start - start[first][seg]
        out = (a, b, seg, first, length, s0)
        for arr in out:
            arr.setflags(write=False)
        return out

    @property
    def piece_a(self) -> Float:
        return self._pieces[0]

    @property
    def piece_b(self) -> Float:
        return self._pieces[1]

    @property
    def piece_seg(self) -> Int:
        return self._pieces[2]

    @property
    def seg_first_piece(self) -> Int:
        return self._pieces[3]

    @property
    def piece_length(self) -> Float:
        return self._pieces[4]

    @property
    def piece_s0(self) -> Float:
        """(Q,) distance along its segment from the segment's start to the piece's start, m."""
        return self._pieces[5]

    @cached_property
    def seg_length(self) -> Float:
        length = self.piece_length
        if self.is_straight:
            return length
        out = np.add.reduceat(length, self.seg_first_piece) if len(length) else length
        out.setflags(write=False)
        return np.asarray(out, dtype=float)

    @cached_property
    def seg_width(self) -> Float:
        return np.array([s.width for s in self.segments], dtype=float)

    @cached_property
    def seg_oneway(self) -> Bool:
        return np.array([s.oneway for s in self.segments], dtype=bool)

    @cached_property
    def directed_bearings(self) -> tuple[Float, Float]:
        """(2S,) bearing of each directed segment where it leaves its from-node (its first
        piece) and where it reaches its to-node (its last piece), degrees."""
        a, b, first = self.piece_a, self.piece_b, self.seg_first_piece
        last = np.append(first[1:], len(a)) - 1
        n = len(self.segments)
        v_first = (b - a)[first].reshape(-1, 2)
        v_last = (b - a)[last].reshape(-1, 2)
        depart = np.empty(2 * n)
        arrive = np.empty(2 * n)
        depart[0::2] = _bearings(v_first)
        arrive[0::2] = _bearings(v_last)
        depart[1::2] = _bearings(-v_last)
        arrive[1::2] = _bearings(-v_first)
        for arr in (depart, arrive):
            arr.setflags(write=False)
        return depart, arrive

    @cached_property
    def _exits(self) -> tuple[Int, Int, Bool, Float, Int]:
        m = len(self.intersections)
        n_dir = 2 * len(self.segments)
        depart, _ = self.directed_bearings
        d_all = np.arange(n_dir, dtype=np.int64)
        from_node = self.seg_nodes.reshape(-1)  # directed 2k leaves the start, 2k + 1 the end
        order = np.lexsort((depart, from_node))  # by node, then ascending bearing
        node_sorted = from_node[order]
        counts = np.bincount(from_node, minlength=m)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        slot = np.arange(n_dir) - starts[node_sorted]
        width = max(int(counts.max(initial=0)), 1)
        exit_segment = np.full((m, width), -1, dtype=np.int64)
        exit_node = np.full((m, width), -1, dtype=np.int64)
        allowed = np.zeros((m, width), dtype=bool)
        bearing = np.full((m, width), np.nan)
        directed = np.full((m, width), -1, dtype=np.int64)
        d = d_all[order]
        k = d >> 1
        backward = (d & 1) == 1
        exit_segment[node_sorted, slot] = k
        exit_node[node_sorted, slot] = self.seg_nodes[k, np.where(backward, 0, 1)]
        allowed[node_sorted, slot] = ~backward | ~self.seg_oneway[k]
        bearing[node_sorted, slot] = depart[d]
        directed[node_sorted, slot] = d
        # Neighbours in bearing, the last and the first included, closer than the minimum.
        nxt = np.roll(bearing, -1, axis=1)
        last_slot = counts - 1
        rows = np.arange(m)
        nxt[rows, np.maximum(last_slot, 0)] = bearing[rows, 0] + 360.0
        gap = np.where((slot_ok := exit_segment >= 0) & (counts >= 2)[:, None],
                       nxt - bearing, np.inf)
        gap[~slot_ok] = np.inf
        if np.any(gap < MIN_EXIT_SEPARATION):
            self._separation_error(int(np.flatnonzero((gap < MIN_EXIT_SEPARATION).any(1))[0]),
                                   bearing, directed)
        out = (exit_segment, exit_node, allowed, bearing, directed)
        for arr in out:
            arr.setflags(write=False)
        return out

    def _separation_error(self, here: int, bearing: Float, directed: Int) -> None:
        """Raise the MapError of two roads leaving node ``here`` less than the minimum apart."""
        items = [(float(b), int(d)) for b, d in zip(bearing[here], directed[here], strict=True)
                 if d >= 0]
        for (b1, d1), (b2, d2) in itertools.combinations(items, 2):
            gap = abs(turn_angle(b1, b2))
            if gap < MIN_EXIT_SEPARATION:
                raise MapError(
                    f"segments[{d2 >> 1}]",
                    f"leaves intersection {self.intersections[here].id} at bearing "
                    f"{b2:.6g}°, {gap:.3g}° from segments[{d1 >> 1}] (at {b1:.6g}°): "
                    f"roads leaving one intersection must be at least "
                    f"{MIN_EXIT_SEPARATION:g}° apart",
                )

    @property
    def exit_segment(self) -> Int:
        return self._exits[0]

    @property
    def exit_node(self) -> Int:
        return self._exits[1]

    @property
    def allowed(self) -> Bool:
        return self._exits[2]

    @property
    def exit_bearing(self) -> Float:
        return self._exits[3]

    @property
    def exit_directed(self) -> Int:
        return self._exits[4]

    def exit_slot(self, node: int, bearing: float) -> int:
        """The slot of ``node``'s exit nearest in bearing to ``bearing`` (degrees)."""
        gaps = [abs(turn_angle(bearing, float(b))) if b == b else math.inf
                for b in self.exit_bearing[node]]
        return int(np.argmin(gaps))

    def directed_slot(self, d: int) -> int:
        """The exit slot, at its from-node, of directed segment ``d``."""
        node = int(self.seg_nodes[d >> 1, d & 1])
        return int(np.flatnonzero(self.exit_directed[node] == d)[0])

    @cached_property
    def _turns(self) -> tuple[Int, Int, Float]:
        n_dir = 2 * len(self.segments)
        width = self.exit_segment.shape[1]
        _, arrive = self.directed_bearings
        d_all = np.arange(n_dir, dtype=np.int64)
        to_node = self.seg_nodes[:, ::-1].reshape(-1)  # directed 2k drives to the end
        exists = self.exit_segment[to_node] >= 0  # (2S, K)
        turn = turn_angles(arrive[:, None], self.exit_bearing[to_node])
        # Back the way it came, whatever the rounding: the road arrived by.
        turn = np.where(self.exit_directed[to_node] == (d_all ^ 1)[:, None], -180.0, turn)
        cls = np.where(exists, manoeuvre_classes(np.where(exists, turn, 0.0)), 99)
        slots = np.broadcast_to(np.arange(width), (n_dir, width))
        # Per arrival: by manoeuvre, then by |turn|, then clockwise first, then slot.
        order = np.lexsort((slots, turn, np.abs(turn), cls), axis=-1)
        exit_slot = np.where(np.take_along_axis(exists, order, 1), order, -1)
        classes = np.take_along_axis(cls, order, 1)
        angle = np.take_along_axis(np.where(exists, turn, np.nan), order, 1)
        classes = np.where(exit_slot >= 0, classes, -1)
        out = (np.ascontiguousarray(exit_slot, dtype=np.int64),
               np.ascontiguousarray(classes, dtype=np.int64), np.ascontiguousarray(angle))
        for arr in out:
            arr.setflags(write=False)
        return out

    @property
    def turn_exit(self) -> Int:
        return self._turns[0]

    @property
    def turn_class(self) -> Int:
        return self._turns[1]

    @property
    def turn_angle_deg(self) -> Float:
        """(2S, K) the turn angle of each entry of :attr:`turn_exit`, degrees."""
        return self._turns[2]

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
        """(Q,) piece start x and y, start -> end vector x and y, and its squared length
        (at least 1e-12), m: the constant part of point_to_segment_distance."""
        a = self.piece_a
        ab = self.piece_b - self.piece_a
        denom = np.maximum(np.sum(ab * ab, axis=-1), 1e-12)
        out = (a[:, 0].copy(), a[:, 1].copy(), ab[:, 0].copy(), ab[:, 1].copy(), denom)
        for arr in out:
            arr.setflags(write=False)
        return out

    def point_to_piece_distance(self, points: Float) -> Float:
        """(P, Q) distance from each point (P, 2) to each straight piece, m."""
        ax, ay, abx, aby, denom = self._centrelines
        px, py = points[:, 0:1], points[:, 1:2]  # (P, 1)
        # The nearest point a + t·ab, t = clip((p − a)·ab / |ab|², 0, 1), coordinate by
        # coordinate (a sum of two products, as np.sum over the pair).
        t = ((px - ax) * abx + (py - ay) * aby) / denom
        t = np.minimum(np.maximum(t, 0.0), 1.0)
        dx = px - (ax + t * abx)
        dy = py - (ay + t * aby)
        return np.asarray(np.sqrt(dx * dx + dy * dy), dtype=float)

    def point_to_segment_distance(self, points: Float) -> Float:
        """(P, S) distance from each point (P, 2) to each segment's centreline, m."""
        dist = self.point_to_piece_distance(points)
        if self.is_straight:
            return dist
        return np.asarray(np.minimum.reduceat(dist, self.seg_first_piece, axis=1))

    def piece_distances_from(self, x: float, y: float) -> Float:
        """(Q,) distance from the point (x, y), m, to each piece."""
        ax, ay, abx, aby, denom = self._centrelines
        t = ((x - ax) * abx + (y - ay) * aby) / denom
        t = np.minimum(np.maximum(t, 0.0), 1.0)
        dx = x - (ax + t * abx)
        dy = y - (ay + t * aby)
        return np.asarray(np.sqrt(dx * dx + dy * dy), dtype=float)

    def distances_from(self, x: float, y: float) -> Float:
        """(S,) distance from the point (x, y), m, to each segment's centreline: row 0 of
        :meth:`point_to_segment_distance` for that point (the same operations on (S,)
        arrays)."""
        dist = self.piece_distances_from(x, y)
        if self.is_straight:
            return dist
        return np.asarray(np.minimum.reduceat(dist, self.seg_first_piece))

    def nearest_piece(self, seg: int, x: float, y: float) -> int:
        """The piece of segment ``seg`` nearest to (x, y) (the first of equals)."""
        first = int(self.seg_first_piece[seg])
        if self.is_straight:
            return first
        end = first + len(self.segments[seg].points) + 1
        return first + int(np.argmin(self.piece_distances_from(x, y)[first:end]))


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
    """Buildings, roads and cells in one local frame tied to a geodetic origin.

    ``attribution`` is the credit its data's licence asks for wherever the map is shown
    (an OpenStreetMap import: "© OpenStreetMap contributors", ODbL); empty for none.
    """

    buildings: tuple[Building, ...]
    roads: RoadNetwork
    cells: CellGrid
    origin: GeodeticOrigin
    attribution: str = ""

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
        attribution: str = "",
    ) -> CityMap:
        """Assemble a map and derive its cell grid: the grid covers every building and road.

        A cell is a road cell when its centre lies on a road (within half a segment's width
        of its polyline). Validation of the parts is :func:`planner.mapformat.validate_map`'s.
        """
        check_road_ids(intersections, segments)
        roads = RoadNetwork(intersections, segments)
        pts = [roads.node_xy, roads.piece_a] + [b.footprint for b in buildings]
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
        # Per piece of each segment's polyline, test only the cells inside its bounding box
        # grown by half the segment's width (a grid's segments are one piece each).
        starts, ends_b, piece_seg = roads.piece_a, roads.piece_b, roads.piece_seg
        for q in range(len(piece_seg)):
            half = roads.seg_width[piece_seg[q]] / 2.0
            a, b = starts[q], ends_b[q]
            lo_k = np.minimum(a, b) - half
            hi_k = np.maximum(a, b) + half
            ix0, iy0 = np.floor((lo_k - (x0, y0)) / cell_size).astype(int)
            ix1, iy1 = np.ceil((hi_k - (x0, y0)) / cell_size).astype(int)
            ix = np.arange(max(ix0, 0), min(ix1, nx))
            iy = np.arange(max(iy0, 0), min(iy1, ny))
            idx = (iy[:, None] * nx + ix[None, :]).ravel()
            ab = b - a
            pts = centres[idx]
            t = np.clip(((pts - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
            dist = np.linalg.norm(pts - (a + t[:, None] * ab), axis=1)
            is_road[idx[dist <= half + 1e-9]] = True
        is_road.setflags(write=False)
        grid = CellGrid(x0, y0, cell_size, nx, ny, is_road)
        return CityMap(tuple(buildings), roads, grid, origin, attribution)
