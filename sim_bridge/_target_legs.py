"""Directed legs of a road network and the speeds they can safely be entered at.

A *leg* is a segment driven in one direction: it leaves intersection ``node`` by its exit
``e`` (the slot of :attr:`planner.citymap.RoadNetwork.exit_segment`: the node's roads in
ascending bearing, on a grid N, E, S, W) and is indexed ``node * K + e``, K the most exits of
any node. A leg follows its segment's polyline; a bend inside it (an interior vertex) is a
*curve* with a speed limit from the lateral acceleration bound. The tables are flat Python
sequences because the target simulator steps one scalar state at a time, where indexing a
list is several times faster than indexing a numpy array.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from planner.citymap import CityMap

__all__ = ["LegTable", "curve_speed_cap", "safe_speeds"]


def curve_speed_cap(turn: float, piece_in: float, piece_out: float, *, lateral_accel: float
                    ) -> float:
    """Highest speed through a bend of a polyline, m/s: v²/R <= ``lateral_accel``.

    The bend turns by ``turn`` degrees between pieces of ``piece_in`` and ``piece_out`` m.
    A vehicle rounds it on the arc tangent to both pieces at half the shorter one's length
    from the vertex (ours: the tightest arc a road drawn with that vertex can mean), radius
    R = (min(piece_in, piece_out) / 2) / tan(|turn| / 2). A straight continuation has no
    limit (inf).
    """
    half = math.radians(min(abs(turn), 179.0)) / 2.0
    if half <= 0.0:
        return math.inf
    radius = 0.5 * min(piece_in, piece_out) / math.tan(half)
    return math.sqrt(lateral_accel * radius)


@dataclass(frozen=True, eq=False)
class LegTable:
    """Per-leg geometry of a road network, indexed ``node * width + e``.

    Attributes:
        n_nodes: number of intersections M.
        width: K, exit slots per node.
        seg: segment index, or -1 when node has no exit e.
        to: intersection at the far end (-1 when there is no leg).
        length: m along the polyline.
        x0, y0: start of the leg (the node), map frame, m.
        ux, uy: unit vector of the leg's first piece, map frame.
        pieces: None for a straight leg; else the pieces in driving order, each
            (s at its start, m; x, y of its start, m; unit vector x, y).
        curves: per leg, the bends inside it (s of the vertex, m; speed cap there, m/s,
            :func:`curve_speed_cap`), nearest first; empty for a straight leg.
        bearing: bearing of the leg's first piece, degrees (the node's exit bearing).
        arrive_bearing: heading on reaching ``to`` (its last piece), degrees.
        turn: per leg, the manoeuvre (Eq. 22, :attr:`RoadNetwork.turn_class`) of taking each
            exit slot of ``to`` after it, -1 where there is no exit.
        reverse: the leg that drives the same segment the other way.
        legal: the paper's d_M: traffic rules allow driving the leg.
    """

    n_nodes: int
    width: int
    seg: Sequence[int]
    to: Sequence[int]
    length: Sequence[float]
    x0: Sequence[float]
    y0: Sequence[float]
    ux: Sequence[float]
    uy: Sequence[float]
    pieces: Sequence[tuple[tuple[float, float, float, float, float], ...] | None]
    curves: Sequence[tuple[tuple[float, float], ...]]
    bearing: Sequence[float]
    arrive_bearing: Sequence[float]
    turn: Sequence[tuple[int, ...]]
    reverse: Sequence[int]
    legal: Sequence[bool]

    @staticmethod
    def of(city: CityMap, *, lateral_accel: float = math.inf) -> LegTable:
        """Build the table from the road network's exit arrays; ``lateral_accel`` (m/s²)
        sets the curves' speed caps."""
        roads = city.roads
        k_width = roads.exit_segment.shape[1]
        m = len(roads.intersections)
        n = m * k_width
        flat_dir = roads.exit_directed.reshape(-1)
        has = flat_dir >= 0
        seg = roads.exit_segment.reshape(-1).tolist()
        to = roads.exit_node.reshape(-1).tolist()
        legal = roads.allowed.reshape(-1).tolist()
        bearing = roads.exit_bearing.reshape(-1).tolist()
        _, arrive_b = roads.directed_bearings
        arrive = np.where(has, arrive_b[np.maximum(flat_dir, 0)], np.nan).tolist()
        node_xy = np.repeat(roads.node_xy, k_width, axis=0)
        x0, y0 = node_xy[:, 0].tolist(), node_xy[:, 1].tolist()
        leg_of = np.full(max(2 * len(roads.segments), 1), -1, dtype=np.int64)
        leg_of[flat_dir[has]] = np.flatnonzero(has)
        rev = np.where(has, leg_of[np.maximum(flat_dir, 0) ^ 1], -1).tolist()
        # The manoeuvre of each exit slot after each arrival, by directed segment.
        n_dir = roads.turn_exit.shape[0]
        by_slot = np.full((n_dir + 1, k_width), -1, dtype=np.int64)
        rows, cols = np.nonzero(roads.turn_exit >= 0)
        by_slot[rows, roads.turn_exit[rows, cols]] = roads.turn_class[rows, cols]
        turn_rows = [tuple(r) for r in by_slot.tolist()]
        turn = [turn_rows[d] if d >= 0 else () for d in flat_dir.tolist()]
        length, ux, uy = [0.0] * n, [0.0] * n, [0.0] * n
        pieces: list[tuple[tuple[float, float, float, float, float], ...] | None] = [None] * n
        curves: list[tuple[tuple[float, float], ...]] = [()] * n
        xy = roads.node_xy
        straight = roads.is_straight
        for i in np.flatnonzero(has).tolist():
            k, far, node = seg[i], to[i], i // k_width
            if straight or not roads.segments[k].points:
                dx = float(xy[far, 0] - xy[node, 0])
                dy = float(xy[far, 1] - xy[node, 1])
                length[i] = math.hypot(dx, dy)
                ux[i], uy[i] = dx / length[i], dy / length[i]
                continue
            line = roads.seg_polyline(k).tolist()
            if flat_dir[i] & 1:
                line = line[::-1]
            parts, s = [], 0.0
            for (ax, ay), (bx, by) in itertools.pairwise(line):
                piece = math.hypot(bx - ax, by - ay)
                parts.append((s, ax, ay, (bx - ax) / piece, (by - ay) / piece, piece))
                s += piece
            length[i] = s
            ux[i], uy[i] = parts[0][3], parts[0][4]
            pieces[i] = tuple(p[:5] for p in parts)
            bends = []
            for p, q in itertools.pairwise(parts):
                cross = p[3] * q[4] - p[4] * q[3]
                dot = p[3] * q[3] + p[4] * q[4]
                angle = math.degrees(math.atan2(cross, dot))
                cap = curve_speed_cap(angle, p[5], q[5], lateral_accel=lateral_accel)
                if math.isfinite(cap):
                    bends.append((q[0], cap))
            curves[i] = tuple(bends)
        return LegTable(m, k_width, seg, to, length, x0, y0, ux, uy, pieces, curves, bearing,
                        arrive, turn, rev, legal)

    def exits(self, node: int) -> tuple[int, ...]:
        """Exit slots ``node`` has, ascending."""
        w = self.width
        return tuple(e for e in range(w) if self.seg[node * w + e] >= 0)

    def permitted(self, *, obey_oneway: bool) -> list[tuple[int, ...]]:
        """Per node, the exits a target may take.

        With ``obey_oneway`` only the legal exits (d_M); a node with no legal exit at all (a
        one-way dead end, possible only on hand-made maps) keeps its physical exits so that a
        target is never trapped.
        """
        out = []
        w = self.width
        for node in range(self.n_nodes):
            existing = self.exits(node)
            legal = tuple(d for d in existing if self.legal[node * w + d])
            out.append(legal if obey_oneway and legal else existing)
        return out

    def direction_to(self, node: int, far: int) -> int:
        """The legal exit of ``node`` that leads to ``far`` (the shortest if several)."""
        best, best_len = -1, math.inf
        w = self.width
        for d in range(w):
            i = node * w + d
            if self.to[i] == far and self.legal[i] and self.length[i] < best_len:
                best, best_len = d, self.length[i]
        if best < 0:
            raise ValueError(f"no legal leg from intersection {node} to {far}")
        return best

    def at(self, leg: int, s: float) -> tuple[float, float, float, float]:
        """(x, y, ux, uy): the point ``s`` m along ``leg`` and the unit tangent there."""
        parts = self.pieces[leg]
        if parts is None:
            ux, uy = self.ux[leg], self.uy[leg]
            return self.x0[leg] + s * ux, self.y0[leg] + s * uy, ux, uy
        j = max(bisect.bisect_right(parts, (s, math.inf)) - 1, 0)
        s0, x, y, ux, uy = parts[j]
        return x + (s - s0) * ux, y + (s - s0) * uy, ux, uy

    def next_vertex(self, leg: int, s: float) -> float | None:
        """s of the first interior vertex of ``leg`` beyond ``s``, m, or None."""
        parts = self.pieces[leg]
        if parts is None:
            return None
        for p in parts[1:]:
            if p[0] > s + 1e-9:
                return p[0]
        return None


def safe_speeds(
    legs: LegTable,
    permitted: Sequence[tuple[int, ...]],
    caps: Sequence[float],
    *,
    decel: float,
    v_max: float,
) -> tuple[list[float], list[float]]:
    """The fastest a target may enter each leg and still take some permitted exit everywhere.

    ``safe_entry[leg]`` is the largest speed at the start of ``leg`` from which braking at
    ``decel`` meets every curve of the leg at its cap and reaches the best exit at its far
    end at no more than that exit's cap, recursively (the fixed point of ``safe_entry =
    min(v_max, sqrt(cap_j² + 2·decel·s_j) for each curve j, sqrt(best² + 2·decel·length))``
    with ``best = max over exits e of min(caps[manoeuvre], safe_entry[e])``). On a grid of
    100-m blocks every value is ``v_max``; the recursion matters on maps with short segments
    or dead ends, where a target must already be slow a block or two ahead.

    Args:
        legs: the network's legs.
        permitted: per node, the exits the behaviour may take.
        caps: (4,) highest speed at the node for each manoeuvre of Eq. 22, m/s.
        decel: braking deceleration, m/s², > 0.
        v_max: top speed, m/s.

    Returns:
        ``(safe_entry, best)``: per leg, m/s (0 where there is no leg); and per leg the best
        reachable cap on arriving at its far node by it.
    """
    w = legs.width
    n = w * legs.n_nodes
    safe = [v_max if legs.seg[i] >= 0 else 0.0 for i in range(n)]
    for i in range(n):
        for s_j, cap in legs.curves[i]:
            safe[i] = min(safe[i], math.sqrt(cap * cap + 2.0 * decel * s_j))
    best = [0.0] * n

    def refresh_best() -> None:
        for i in range(n):
            if legs.seg[i] < 0:
                continue
            node, turn = legs.to[i], legs.turn[i]
            best[i] = max(
                (min(caps[turn[e]], safe[node * w + e]) for e in permitted[node]),
                default=0.0,
            )

    # Values only decrease and each is set by a finite chain of legs ending at a cap, so the
    # iteration settles in at most one pass per leg; usually in one.
    for _ in range(n + 1):
        refresh_best()
        changed = False
        for i in range(n):
            if legs.seg[i] < 0:
                continue
            b = best[i]
            new = min(v_max, math.sqrt(b * b + 2.0 * decel * legs.length[i]))
            if new < safe[i] - 1e-12:
                safe[i] = new
                changed = True
        if not changed:
            break
    return safe, best
