"""Road-graph tables for propagating prediction samples along segments (paper Alg. 3).

A sample on the road is ``(seg, fwd, s)``: the segment it drives on, whether it drives from
the segment's start to its end (``fwd``) or back, and the distance ``s`` (m) it has driven
from the node it left, along the segment's polyline. Its lateral place across the road is a
fraction ``u`` in [-1/2, 1/2] of the segment's width, measured along the left normal of the
polyline's piece it is on (start -> end rotated +90°), so a U-turn leaves the sample where it
is.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from .citymap import RoadNetwork

__all__ = ["RoadSnap", "RoadTables", "snap_to_road"]

Float = NDArray[np.float64]
Int = NDArray[np.int64]
Bool = NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class RoadTables:
    """Per-map arrays the propagation indexes into (M nodes, S segments, Q pieces).

    Attributes:
        node_xy: (M, 2) m. seg_nodes: (S, 2) start and end node rows.
        seg_length: (S,) m along the polyline. seg_width: (S,) m.
        seg_oneway: (S,) drivable start -> end only.
        piece_a: (Q, 2) start of each straight piece, m. piece_unit: (Q, 2) its unit vector
            (towards the segment's end). piece_normal: (Q, 2) piece_unit rotated +90°.
        piece_s0: (Q,) m from the segment's start to the piece's start. piece_length: (Q,) m.
        seg_first_piece: (S,) row of each segment's first piece.
        straight: every segment is one piece (then piece k is segment k).
        exit_segment, exit_node, allowed, exit_directed: (M, K) as :class:`RoadNetwork`.
        turn_exit, turn_class: (2S, K) as :class:`RoadNetwork`.
    """

    node_xy: Float
    seg_nodes: Int
    seg_length: Float
    seg_width: Float
    seg_oneway: Bool
    piece_a: Float
    piece_unit: Float
    piece_normal: Float
    piece_s0: Float
    piece_length: Float
    seg_first_piece: Int
    straight: bool
    exit_segment: Int
    exit_node: Int
    allowed: Bool
    exit_directed: Int
    turn_exit: Int
    turn_class: Int

    @staticmethod
    def of(roads: RoadNetwork) -> RoadTables:
        """Build the tables of ``roads``."""
        length = roads.piece_length
        if length.shape[0]:
            unit = (roads.piece_b - roads.piece_a) / length[:, None]
        else:
            unit = np.zeros((0, 2))
        normal = np.stack([-unit[:, 1], unit[:, 0]], axis=1)
        tables = RoadTables(
            node_xy=roads.node_xy,
            seg_nodes=roads.seg_nodes.reshape(-1, 2),
            seg_length=roads.seg_length,
            seg_width=roads.seg_width,
            seg_oneway=roads.seg_oneway,
            piece_a=roads.piece_a,
            piece_unit=unit,
            piece_normal=normal,
            piece_s0=roads.piece_s0,
            piece_length=length,
            seg_first_piece=roads.seg_first_piece,
            straight=roads.is_straight,
            exit_segment=roads.exit_segment,
            exit_node=roads.exit_node,
            allowed=roads.allowed,
            exit_directed=roads.exit_directed,
            turn_exit=roads.turn_exit,
            turn_class=roads.turn_class,
        )
        for arr in (unit, normal):
            arr.setflags(write=False)
        return tables

    @property
    def seg_unit(self) -> Float:
        """(S, 2) unit vector start -> end of a straight map's segments (its pieces)."""
        return self.piece_unit

    def from_node(self, seg: Int, fwd: Bool) -> Int:
        """(N,) node each sample left: the start when driving forward, else the end."""
        return self.seg_nodes[seg, np.where(fwd, 0, 1)]

    def to_node(self, seg: Int, fwd: Bool) -> Int:
        """(N,) node each sample drives to."""
        return self.seg_nodes[seg, np.where(fwd, 1, 0)]

    def legal(self, seg: Int, fwd: Bool) -> Bool:
        """(N,) whether traffic rules allow driving ``seg`` in the direction ``fwd``."""
        return np.asarray(fwd | ~self.seg_oneway[seg])

    def piece_of(self, seg: Int, along: Float) -> Int:
        """(N,) the piece of ``seg`` (N,) that holds the place ``along`` (N,) m from the
        segment's start (its last piece past the end, its first before the start)."""
        if self.straight:
            return seg
        q = np.searchsorted(self._piece_key, self._seg_offset[seg] + along, side="right") - 1
        first = self.seg_first_piece[seg]
        last = np.append(self.seg_first_piece[1:], self.piece_s0.shape[0])[seg] - 1
        return np.asarray(np.minimum(np.maximum(q, first), last), dtype=np.int64)

    @cached_property
    def _seg_offset(self) -> Float:
        """(S,) a key offset per segment that keeps every segment's pieces apart."""
        return np.concatenate([[0.0], np.cumsum(self.seg_length + 1.0)[:-1]])

    @cached_property
    def _piece_key(self) -> Float:
        """(Q,) ascending: the segment's offset plus the piece's start along it."""
        counts = np.diff(np.append(self.seg_first_piece, self.piece_s0.shape[0])).astype(np.int64)
        seg = np.repeat(np.arange(self.seg_length.shape[0]), counts)
        return np.asarray(self._seg_offset[seg] + self.piece_s0)

    def positions(self, seg: Int, fwd: Bool, s: Float, lateral: Float) -> Float:
        """(N, 2) map-frame positions, m, of samples ``(seg, fwd, s)`` at lateral fraction
        ``lateral`` (N,) of the road width."""
        along = np.where(fwd, s, self.seg_length[seg] - s)  # m from the segment's start
        offset = lateral * self.seg_width[seg]
        # start + along·unit + offset·normal, coordinate by coordinate (1-D look-ups).
        sx, sy, ux, uy, nx, ny = self._components
        if self.straight:
            q = seg
        else:
            q = self.piece_of(seg, along)
            along = along - self.piece_s0[q]
        out = np.empty((seg.shape[0], 2))
        out[:, 0] = sx[q] + along * ux[q] + offset * nx[q]
        out[:, 1] = sy[q] + along * uy[q] + offset * ny[q]
        return out

    @cached_property
    def _components(self) -> tuple[Float, ...]:
        """(Q,) x and y of each piece's start, unit vector and normal."""
        parts = (self.piece_a, self.piece_unit, self.piece_normal)
        return tuple(np.ascontiguousarray(a[:, j]) for a in parts for j in (0, 1))


@dataclass(frozen=True)
class RoadSnap:
    """Where an estimate sits on the road graph.

    Attributes:
        seg: segment row.
        s_start: distance along the segment from its start node, m, in [0, length].
        direction: +1 driving start -> end, -1 driving end -> start, 0 unknown (stopped, or
            moving across the road).
    """

    seg: int
    s_start: float
    direction: int


def snap_to_road(
    tables: RoadTables,
    roads: RoadNetwork,
    position: Float,
    velocity: Float,
    *,
    radius: float,
    stopped_speed: float,
) -> RoadSnap:
    """Snap an estimate to the segment it is most likely driving on.

    Among the segments whose centreline passes within ``radius`` (m) of the nearest one, the
    one best aligned with ``velocity`` wins (ties: the nearer). Near an intersection the
    position alone cannot tell the arms apart, the velocity can; mid-block the nearest
    segment is the only candidate. Alignment and the travel direction are measured on each
    segment's piece nearest the estimate (its tangent there). The travel direction is the
    sign of the velocity's projection on that piece; a projected speed below
    ``stopped_speed`` (m/s) leaves it unknown.

    Args:
        position: (2,) m, map frame. velocity: (2,) m/s.
    """
    x, y = float(position[0]), float(position[1])
    piece_dist = roads.piece_distances_from(x, y)  # (Q,) m
    if tables.straight:
        dist = piece_dist
    else:
        dist = np.asarray(np.minimum.reduceat(piece_dist, tables.seg_first_piece))
    candidate = (dist <= dist.min() + radius).nonzero()[0]  # ascending, never empty
    if tables.straight:
        near = candidate
    else:
        ends = np.append(tables.seg_first_piece[1:], piece_dist.shape[0])
        near = np.array([int(tables.seg_first_piece[k])
                         + int(np.argmin(piece_dist[tables.seg_first_piece[k]:ends[k]]))
                         for k in candidate.tolist()], dtype=np.int64)
    speed = float(np.hypot(velocity[0], velocity[1]))
    # The best aligned; among equals the nearer, then the first (a lexsort by (-score, dist)).
    if speed > 0.0:
        align = np.abs(tables.piece_unit[near] @ velocity) / speed
        best = np.flatnonzero(align == align.max())
    else:  # nothing to align with: every candidate ties
        best = np.arange(candidate.size)
    j = int(best[np.argmin(dist[candidate[best]])])
    seg, q = int(candidate[j]), int(near[j])
    a = tables.piece_a[q]
    length = float(tables.piece_length[q])
    # np.clip(., 0, length) on one float, written out (the same comparisons, so the same
    # value, without the array call).
    along = float((position - a) @ tables.piece_unit[q])
    along = along if along > 0.0 else 0.0
    s_start = along if along < length else length
    if not tables.straight:
        s_start += float(tables.piece_s0[q])
    projected = float(velocity @ tables.piece_unit[q])  # m/s along start -> end
    direction = 0 if abs(projected) < stopped_speed else (1 if projected > 0 else -1)
    return RoadSnap(seg, s_start, direction)
