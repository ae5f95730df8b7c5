"""Directed legs of a road network and the speeds they can safely be entered at.

A *leg* is a segment driven in one direction: it leaves intersection ``node`` towards cardinal
``d`` (0 N, 1 E, 2 S, 3 W, the order of the paper's d_M) and is indexed ``node * 4 + d``.
The tables are flat Python sequences because the target simulator steps one scalar state at
a time, where indexing a list is several times faster than indexing a numpy array.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from planner.behaviour import manoeuvre_of
from planner.citymap import CityMap

__all__ = ["LegTable", "safe_speeds"]


@dataclass(frozen=True, eq=False)
class LegTable:
    """Per-leg geometry of a road network, indexed ``node * 4 + d``.

    Attributes:
        n_nodes: number of intersections M.
        seg: segment index, or -1 when node has no exit towards d.
        to: intersection at the far end (-1 when there is no leg).
        length: m.
        x0, y0: start of the leg (the node), map frame, m.
        ux, uy: unit vector along the leg, map frame.
        arrive: cardinal the target drives towards on reaching ``to`` (the segment's own exit
            at ``to`` reversed), so that ``manoeuvre_of(arrive[leg], e)`` is the
            manoeuvre (Eq. 22) of taking exit e there.
        legal: the paper's d_M: traffic rules allow driving the leg.
    """

    n_nodes: int
    seg: Sequence[int]
    to: Sequence[int]
    length: Sequence[float]
    x0: Sequence[float]
    y0: Sequence[float]
    ux: Sequence[float]
    uy: Sequence[float]
    arrive: Sequence[int]
    legal: Sequence[bool]

    @staticmethod
    def of(city: CityMap) -> LegTable:
        """Build the table from the road network's exit arrays."""
        roads = city.roads
        xy = roads.node_xy
        ex_seg = roads.exit_segment.tolist()
        ex_node = roads.exit_node.tolist()
        allowed = roads.allowed.tolist()
        m = len(ex_seg)
        seg, to, arrive = [-1] * (4 * m), [-1] * (4 * m), [-1] * (4 * m)
        length, x0, y0 = [0.0] * (4 * m), [0.0] * (4 * m), [0.0] * (4 * m)
        ux, uy, legal = [0.0] * (4 * m), [0.0] * (4 * m), [False] * (4 * m)
        for node in range(m):
            for d in range(4):
                k = ex_seg[node][d]
                if k < 0:
                    continue
                far = ex_node[node][d]
                i = node * 4 + d
                seg[i], to[i], legal[i] = k, far, bool(allowed[node][d])
                dx = float(xy[far, 0] - xy[node, 0])
                dy = float(xy[far, 1] - xy[node, 1])
                length[i] = math.hypot(dx, dy)
                x0[i], y0[i] = float(xy[node, 0]), float(xy[node, 1])
                ux[i], uy[i] = dx / length[i], dy / length[i]
                back = [e for e in range(4) if ex_seg[far][e] == k and (far != node or e != d)]
                arrive[i] = (back[0] + 2) % 4
        return LegTable(m, seg, to, length, x0, y0, ux, uy, arrive, legal)

    def exits(self, node: int) -> tuple[int, ...]:
        """Cardinals in which ``node`` has an exit, ascending."""
        return tuple(d for d in range(4) if self.seg[node * 4 + d] >= 0)

    def permitted(self, *, obey_oneway: bool) -> list[tuple[int, ...]]:
        """Per node, the exits a target may take.

        With ``obey_oneway`` only the legal exits (d_M); a node with no legal exit at all (a
        one-way dead end, possible only on hand-made maps) keeps its physical exits so that a
        target is never trapped.
        """
        out = []
        for node in range(self.n_nodes):
            existing = self.exits(node)
            legal = tuple(d for d in existing if self.legal[node * 4 + d])
            out.append(legal if obey_oneway and legal else existing)
        return out

    def direction_to(self, node: int, far: int) -> int:
        """The legal exit of ``node`` that leads to ``far`` (the shortest if several)."""
        best, best_len = -1, math.inf
        for d in range(4):
            i = node * 4 + d
            if self.to[i] == far and self.legal[i] and self.length[i] < best_len:
                best, best_len = d, self.length[i]
        if best < 0:
            raise ValueError(f"no legal leg from intersection {node} to {far}")
        return best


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
    ``decel`` reaches the best exit at its far end at no more than that exit's cap, recursively
    (the fixed point of ``safe_entry = min(v_max, sqrt(best² + 2·decel·length))`` with
    ``best = max over exits e of min(caps[manoeuvre], safe_entry[e])``). On a grid of 100-m
    blocks every value is ``v_max``; the recursion matters on maps with short segments or
    dead ends, where a target must already be slow a block or two ahead.

    Args:
        legs: the network's legs.
        permitted: per node, the exits the behaviour may take.
        caps: (4,) highest speed at the node for each manoeuvre of Eq. 22, m/s.
        decel: braking deceleration, m/s², > 0.
        v_max: top speed, m/s.

    Returns:
        ``(safe_entry, best)``: per leg, m/s (0 where there is no leg); and per
        ``node * 4 + arrive`` the best reachable cap on arriving at node driving ``arrive``.
    """
    n = 4 * legs.n_nodes
    safe = [v_max if legs.seg[i] >= 0 else 0.0 for i in range(n)]
    best = [0.0] * n

    def refresh_best() -> None:
        for node in range(legs.n_nodes):
            for arrive in range(4):
                best[node * 4 + arrive] = max(
                    (
                        min(caps[manoeuvre_of(arrive, e)], safe[node * 4 + e])
                        for e in permitted[node]
                    ),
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
            b = best[legs.to[i] * 4 + legs.arrive[i]]
            new = min(v_max, math.sqrt(b * b + 2.0 * decel * legs.length[i]))
            if new < safe[i] - 1e-12:
                safe[i] = new
                changed = True
        if not changed:
            break
    return safe, best
