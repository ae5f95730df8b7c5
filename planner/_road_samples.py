"""Road-graph tables for propagating prediction samples along segments (paper Alg. 3).

A sample on the road is ``(seg, fwd, s)``: the segment it drives on, whether it drives from
the segment's start to its end (``fwd``) or back, and the distance ``s`` (m) it has driven
from the node it left. Its lateral place across the road is a fraction ``u`` in
[-1/2, 1/2] of the segment's width, measured along the segment's left normal (start -> end
rotated +90°), so a U-turn leaves the sample where it is.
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
    """Per-map arrays the propagation indexes into (M nodes, S segments).

    Attributes:
        node_xy: (M, 2) m. seg_nodes: (S, 2) start and end node rows.
        seg_length: (S,) m. seg_width: (S,) m. seg_oneway: (S,) drivable start -> end only.
        seg_unit: (S, 2) unit vector start -> end. seg_normal: (S, 2) seg_unit rotated +90°.
        exit_segment, exit_node, allowed: (M, 4) as :class:`RoadNetwork` ([N, E, S, W]).
        arrive_card: (S, 2) cardinal heading (0 N .. 3 W) of a sample as it reaches the far
            node: column 0 driving start -> end, column 1 driving end -> start. It is the
            opposite of the cardinal in which the segment leaves that node, so a U-turn at
            the node (heading + 2) takes the sample back along the same segment.
    """

    node_xy: Float
    seg_nodes: Int
    seg_length: Float
    seg_width: Float
    seg_oneway: Bool
    seg_unit: Float
    seg_normal: Float
    exit_segment: Int
    exit_node: Int
    allowed: Bool
    arrive_card: Int

    @staticmethod
    def of(roads: RoadNetwork) -> RoadTables:
        """Build the tables of ``roads``."""
        seg_nodes = roads.seg_nodes.reshape(-1, 2)
        xy = roads.node_xy
        length = roads.seg_length
        if seg_nodes.shape[0]:
            unit = (xy[seg_nodes[:, 1]] - xy[seg_nodes[:, 0]]) / length[:, None]
        else:
            unit = np.zeros((0, 2))
        normal = np.stack([-unit[:, 1], unit[:, 0]], axis=1)
        exit_segment = roads.exit_segment
        arrive = np.full((seg_nodes.shape[0], 2), -1, dtype=np.int64)
        node, card = np.nonzero(exit_segment >= 0)
        seg = exit_segment[node, card]
        back = (card + 2) % 4
        at_end = seg_nodes[seg, 1] == node  # the segment leaves its end node here
        arrive[seg[at_end], 0] = back[at_end]
        arrive[seg[~at_end], 1] = back[~at_end]
        tables = RoadTables(
            node_xy=xy,
            seg_nodes=seg_nodes,
            seg_length=length,
            seg_width=roads.seg_width,
            seg_oneway=roads.seg_oneway,
            seg_unit=unit,
            seg_normal=normal,
            exit_segment=exit_segment,
            exit_node=roads.exit_node,
            allowed=roads.allowed,
            arrive_card=arrive,
        )
        for arr in (unit, normal, arrive):
            arr.setflags(write=False)
        return tables

    @cached_property
    def seg_start_xy(self) -> Float:
        """(S, 2) each segment's start node, m."""
        start = self.node_xy[self.seg_nodes[:, 0]]
        start.setflags(write=False)
        return start

    def from_node(self, seg: Int, fwd: Bool) -> Int:
        """(N,) node each sample left: the start when driving forward, else the end."""
        return self.seg_nodes[seg, np.where(fwd, 0, 1)]

    def to_node(self, seg: Int, fwd: Bool) -> Int:
        """(N,) node each sample drives to."""
        return self.seg_nodes[seg, np.where(fwd, 1, 0)]

    def heading_on_arrival(self, seg: Int, fwd: Bool) -> Int:
        """(N,) cardinal heading (0 N .. 3 W) with which each sample reaches its to-node."""
        return self.arrive_card[seg, np.where(fwd, 0, 1)]

    def legal(self, seg: Int, fwd: Bool) -> Bool:
        """(N,) whether traffic rules allow driving ``seg`` in the direction ``fwd``."""
        return np.asarray(fwd | ~self.seg_oneway[seg])

    def positions(self, seg: Int, fwd: Bool, s: Float, lateral: Float) -> Float:
        """(N, 2) map-frame positions, m, of samples ``(seg, fwd, s)`` at lateral fraction
        ``lateral`` (N,) of the road width."""
        along = np.where(fwd, s, self.seg_length[seg] - s)  # m from the segment's start
        offset = lateral * self.seg_width[seg]
        # start + along·unit + offset·normal, coordinate by coordinate (1-D look-ups).
        sx, sy, ux, uy, nx, ny = self._components
        out = np.empty((seg.shape[0], 2))
        out[:, 0] = sx[seg] + along * ux[seg] + offset * nx[seg]
        out[:, 1] = sy[seg] + along * uy[seg] + offset * ny[seg]
        return out

    @cached_property
    def _components(self) -> tuple[Float, ...]:
        """(S,) x and y of each segment's start node, unit vector and normal."""
        parts = (self.seg_start_xy, self.seg_unit, self.seg_normal)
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
    segment is the only candidate. The travel direction is the sign of the velocity's
    projection on the segment; a projected speed below ``stopped_speed`` (m/s) leaves it
    unknown.

    Args:
        position: (2,) m, map frame. velocity: (2,) m/s.
    """
    dist = roads.distances_from(float(position[0]), float(position[1]))  # (S,) m
    candidate = (dist <= dist.min() + radius).nonzero()[0]  # ascending, never empty
    speed = float(np.hypot(velocity[0], velocity[1]))
    # The best aligned; among equals the nearer, then the first (a lexsort by (-score, dist)).
    if speed > 0.0:
        align = (np.abs(tables.seg_unit @ velocity) / speed)[candidate]
        best = candidate[align == align.max()]
    else:  # nothing to align with: every candidate ties
        best = candidate
    seg = int(best[np.argmin(dist[best])])
    a = tables.node_xy[tables.seg_nodes[seg, 0]]
    length = float(tables.seg_length[seg])
    # np.clip(., 0, length) on one float, written out (the same comparisons, so the same
    # value, without the array call).
    along = float((position - a) @ tables.seg_unit[seg])
    along = along if along > 0.0 else 0.0
    s_start = along if along < length else length
    projected = float(velocity @ tables.seg_unit[seg])  # m/s along start -> end
    direction = 0 if abs(projected) < stopped_speed else (1 if projected > 0 else -1)
    return RoadSnap(seg, s_start, direction)
