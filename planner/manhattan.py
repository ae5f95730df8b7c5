"""The Manhattan-type city of paper section 3.2 and Table 1, every number a parameter."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from .citymap import Building, CityMap, Intersection, Segment
from .errors import ConfigError
from .geodesy import GeodeticOrigin

__all__ = ["ManhattanSpec", "generate_manhattan"]


@dataclass(frozen=True, kw_only=True)
class ManhattanSpec:
    """Parameters of the generated city (defaults: paper Table 1, except where marked ours).

    Attributes:
        blocks_x, blocks_y: blocks along x and y (paper: 10 x 10).
        pitch: block pitch, m: lot plus road (paper: 100).
        road_width: m (paper: 20).
        building_density: fraction of lots with a building (paper: 0.6).
        building_height: m (paper: 50).
        occupancy: fraction of the lot's area the building covers, centred (paper: F_b =
            80 %, read as 80 % of the lot's side, so 0.8² = 0.64 of its area: a 64 m square
            on an 80 m lot; the area reading, 0.8, gives a 71.6 m square. The paper does not
            say which; the side reading is calibrated against Table 2, docs/defaults.md).
        cell_size: m (paper: 10).
        oneway_fraction: fraction of segments made one-way (ours: 0.3); the directed graph
            stays strongly connected.
        origin: geodetic origin of the map frame (ours).
    """

    blocks_x: int = 10
    blocks_y: int = 10
    pitch: float = 100.0
    road_width: float = 20.0
    building_density: float = 0.6
    building_height: float = 50.0
    occupancy: float = 0.64
    cell_size: float = 10.0
    oneway_fraction: float = 0.3
    origin: GeodeticOrigin = field(default_factory=lambda: GeodeticOrigin(40.7484, -73.9857))

    def __post_init__(self) -> None:
        for name in ("blocks_x", "blocks_y"):
            if getattr(self, name) < 1:
                raise ConfigError(f"map.{name}", "must be >= 1")
        for name in ("pitch", "road_width", "building_height", "cell_size"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"map.{name}", f"must be a finite number > 0, not {v!r}")
        if self.road_width >= self.pitch:
            raise ConfigError("map.road_width", "must be smaller than the pitch")
        for name in ("building_density", "occupancy", "oneway_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"map.{name}", f"must be in [0, 1], not {v!r}")


def _strongly_connected(n_nodes: int, ends: NDArray[np.int64], fwd: NDArray[np.bool_],
                        bwd: NDArray[np.bool_]) -> bool:
    """Whether the directed road graph (segment k drives start -> end where fwd[k], end ->
    start where bwd[k]) is strongly connected."""
    rows = np.concatenate([ends[fwd, 0], ends[bwd, 1]])
    cols = np.concatenate([ends[fwd, 1], ends[bwd, 0]])
    graph = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_nodes, n_nodes))
    n, _ = connected_components(graph, directed=True, connection="strong")
    return bool(n == 1)


def generate_manhattan(spec: ManhattanSpec, rng: np.random.Generator) -> CityMap:
    """Generate a Manhattan grid city.

    Road centrelines run along x = i·pitch and y = j·pitch (i, j = 0..blocks); intersection
    (i, j) has id j·(blocks_x+1)+i. Lot (i, j) spans the square between its four roads' edges;
    a building, when the lot has one, is the lot's square scaled by sqrt(occupancy) about the
    lot's centre. Exactly round(density · lots) lots are built on, chosen by ``rng``.

    One-way segments are chosen by visiting the segments in a random order and making each
    one-way (in a random direction, else the other) only while the directed road graph stays
    strongly connected, until ``oneway_fraction`` of the segments are one-way.
    """
    nx, ny, pitch = spec.blocks_x, spec.blocks_y, spec.pitch
    intersections = tuple(
        Intersection(j * (nx + 1) + i, i * pitch, j * pitch)
        for j in range(ny + 1)
        for i in range(nx + 1)
    )
    ends: list[tuple[int, int]] = []
    for j in range(ny + 1):
        for i in range(nx):
            ends.append((j * (nx + 1) + i, j * (nx + 1) + i + 1))
    for j in range(ny):
        for i in range(nx + 1):
            ends.append((j * (nx + 1) + i, (j + 1) * (nx + 1) + i))

    lots = nx * ny
    n_built = round(spec.building_density * lots)
    built = np.sort(rng.choice(lots, size=n_built, replace=False))
    half_lot = (pitch - spec.road_width) / 2.0
    half_side = half_lot * math.sqrt(spec.occupancy)
    buildings = []
    for lot in built:
        i, j = int(lot) % nx, int(lot) // nx
        cx, cy = (i + 0.5) * pitch, (j + 0.5) * pitch
        fp = np.array(
            [[cx - half_side, cy - half_side], [cx + half_side, cy - half_side],
             [cx + half_side, cy + half_side], [cx - half_side, cy + half_side]]
        )
        buildings.append(Building(fp, spec.building_height))

    # One-way assignment: start from all two-way and flip while strongly connected.
    n_nodes = len(intersections)
    ends_arr = np.array(ends, dtype=np.int64)
    fwd = np.ones(len(ends), dtype=bool)  # start -> end drivable
    bwd = np.ones(len(ends), dtype=bool)  # end -> start drivable
    if not _strongly_connected(n_nodes, ends_arr, fwd, bwd):
        raise ConfigError("map", "the two-way grid is not strongly connected")
    # Arcs leaving each node: (segment, node it leads to, True if it is start -> end).
    out: list[list[tuple[int, int, bool]]] = [[] for _ in range(n_nodes)]
    for k, (a, b) in enumerate(ends):
        out[a].append((k, b, True))
        out[b].append((k, a, False))

    def still_connected(k: int, forward: bool) -> bool:
        """Whether the graph, strongly connected, stays so once segment k drives only
        ``forward`` (start -> end) or only backward: removing the arc u -> v of a strongly
        connected graph keeps it so iff u still reaches v (every path through the arc then
        has a detour, and the converse is the definition). The same answers as a
        strong-components count of the whole graph, at a fraction of its cost."""
        a, b = ends[k]
        u, v = (b, a) if forward else (a, b)  # the arc that goes
        seen = [False] * n_nodes
        seen[u] = True
        stack = [u]
        while stack:
            node = stack.pop()
            for seg, nxt, along in out[node]:
                if seen[nxt] or not (fwd[seg] if along else bwd[seg]):
                    continue
                if seg == k and nxt == v:
                    continue  # the removed arc itself
                if nxt == v:
                    return True
                seen[nxt] = True
                stack.append(nxt)
        return False

    target = round(spec.oneway_fraction * len(ends))
    count = 0
    for k in rng.permutation(len(ends)):
        if count >= target:
            break
        forward_first = bool(rng.random() < 0.5)
        for forward in (forward_first, not forward_first):
            if still_connected(int(k), forward):
                fwd[k], bwd[k] = forward, not forward
                count += 1
                break
    oneway = ~(fwd & bwd)
    direction = [ends[k] if fwd[k] else ends[k][::-1] for k in range(len(ends))]
    segments = tuple(
        Segment(s, direction[s][0], direction[s][1], spec.road_width, bool(oneway[s]))
        for s in range(len(ends))
    )
    return CityMap.build(
        tuple(buildings), intersections, segments, cell_size=spec.cell_size, origin=spec.origin
    )
