"""The feasible region of Eq. 16: inside the map, outside every building footprint."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .citymap import Building

__all__ = ["FreeSpace"]

Float = NDArray[np.float64]
Int = NDArray[np.int64]
Bool = NDArray[np.bool_]

# Side of the buckets that index the footprints, m: a point is tested against the buildings
# whose bounding box meets its bucket only.
_BUCKET = 20.0
# Side of the raster cells that classify the map, m, and the most raster cells per map (a
# larger map gets coarser cells): at 2 m, 3 % of a Table 1 city's cells lie on a footprint's edge.
_RASTER = 2.0
_RASTER_MAX_CELLS = 1 << 20
# Raster cell classes: no bounding box comes near (every point is free of buildings), the
# cell lies well inside an axis-aligned rectangular footprint (every point is in a building),
# the one box near is such a rectangle's (a box test answers), or anything else (each point
# gets the exact test). See _classify.
_FREE, _BUILT, _RECT, _MIXED = 0, 1, 2, 3


@dataclass(frozen=True, eq=False)
class FreeSpace:
    """Footprints grouped by vertex count so that one group is tested in one array pass.

    Attributes:
        extent: (xmin, ymin, xmax, ymax) of the map, m.
        groups: per vertex count K, ``(footprints (B, K, 2) m, bbox (B, 4) m)``.
        padded: (B, K_max, 2) every footprint, its last vertex repeated up to K_max (the
            repeated vertices add edges of zero length, which the even-odd rule ignores).
        bbox: (B, 4) bounding boxes of ``padded``'s footprints, m.
        bucket_nx, bucket_ny: buckets of _BUCKET m over the extent.
        bucket_members: (n_buckets, C) the buildings whose bounding box meets each bucket,
            padded with -1.
        raster_step: side of the raster cells, m.
        raster_nx, raster_ny: raster cells over the extent.
        raster: (raster_ny * raster_nx,) int8 class of each raster cell (_FREE, _BUILT,
            _RECT, _MIXED), row-major from (xmin, ymin).
        raster_owner: (raster_ny * raster_nx,) the building of each _RECT cell, else -1.
        raster_mixed: some raster cell is _MIXED.
    """

    extent: tuple[float, float, float, float]
    groups: tuple[tuple[Float, Float], ...]
    padded: Float
    bbox: Float
    bucket_nx: int
    bucket_ny: int
    bucket_members: Int
    raster_step: float
    raster_nx: int
    raster_ny: int
    raster: NDArray[np.int8]
    raster_owner: Int
    raster_mixed: bool

    @staticmethod
    def of(buildings: tuple[Building, ...], extent: tuple[float, float, float, float]) -> FreeSpace:
        by_k: dict[int, list[Float]] = {}
        for b in buildings:
            by_k.setdefault(b.footprint.shape[0], []).append(b.footprint)
        groups = []
        for k in sorted(by_k):
            fp = np.stack(by_k[k]).astype(float)  # (B, K, 2)
            bbox = np.concatenate([fp.min(axis=1), fp.max(axis=1)], axis=1)  # (B, 4)
            fp.setflags(write=False)
            bbox.setflags(write=False)
            groups.append((fp, bbox))
        k_max = max((b.footprint.shape[0] for b in buildings), default=3)
        padded = np.zeros((len(buildings), k_max, 2))
        for i, b in enumerate(buildings):
            fp = np.asarray(b.footprint, dtype=float)
            padded[i, : len(fp)] = fp
            padded[i, len(fp) :] = fp[-1]
        all_bbox = np.concatenate([padded.min(axis=1), padded.max(axis=1)], axis=1)
        x0, y0, x1, y1 = extent
        nx = max(1, math.ceil((x1 - x0) / _BUCKET))
        ny = max(1, math.ceil((y1 - y0) / _BUCKET))
        members: list[list[int]] = [[] for _ in range(nx * ny)]
        margin = 1e-9 * max(1.0, *(abs(v) for v in extent))
        for i, (bx0, by0, bx1, by1) in enumerate(all_bbox.tolist()):
            ix0 = max(0, math.floor((bx0 - margin - x0) / _BUCKET))
            ix1 = min(nx - 1, math.floor((bx1 + margin - x0) / _BUCKET))
            iy0 = max(0, math.floor((by0 - margin - y0) / _BUCKET))
            iy1 = min(ny - 1, math.floor((by1 + margin - y0) / _BUCKET))
            for iy in range(iy0, iy1 + 1):
                for ix in range(ix0, ix1 + 1):
                    members[iy * nx + ix].append(i)
        width = max((len(m) for m in members), default=0)
        table = np.full((nx * ny, max(width, 1)), -1, dtype=np.int64)
        for c, m in enumerate(members):
            table[c, : len(m)] = m
        step, rnx, rny, raster, owner = _classify(buildings, all_bbox, extent, margin)
        for a in (padded, all_bbox, table, raster, owner):
            a.setflags(write=False)
        return FreeSpace(extent, tuple(groups), padded, all_bbox, nx, ny, table,
                         step, rnx, rny, raster, owner, bool(np.any(raster == _MIXED)))

    def in_building(self, points: Float) -> Bool:
        """(P,) whether each point (P, 2), m, lies inside a footprint (even-odd rule)."""
        x0, y0, x1, y1 = self.extent
        x, y = points[:, 0], points[:, 1]
        on_grid = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        inside = self._in_building_raster(x, y, on_grid)
        off = np.flatnonzero(~on_grid)
        if off.size:
            inside[off] = self._in_building_all(points[off])
        return inside

    def _raster_cells(self, x: Float, y: Float) -> tuple[Int, NDArray[np.int8]]:
        """The raster cell (n,) of each point (x, y), (n,) m, and its class (n,)."""
        step = self.raster_step
        x0, y0 = self.extent[0], self.extent[1]
        # fmin/fmax keep points off the extent (even far or non-finite ones) on the raster;
        # the callers discard their answer.
        ix = np.fmax(np.fmin((x - x0) / step, self.raster_nx - 1), 0.0).astype(np.int64)
        iy = np.fmax(np.fmin((y - y0) / step, self.raster_ny - 1), 0.0).astype(np.int64)
        cell = iy * self.raster_nx + ix
        return cell, self.raster[cell]

    def _in_building_raster(self, x: Float, y: Float, on_grid: Bool) -> Bool:
        """:meth:`_in_building_on_grid` from the raster: the class of each point's raster
        cell answers it, and only points in mixed cells get the exact test."""
        cell, cls = self._raster_cells(x, y)
        inside: Bool = (cls == _BUILT) & on_grid
        edge = np.flatnonzero((cls == _RECT) & on_grid)
        if edge.size:
            box = self.bbox[self.raster_owner[cell[edge]]]
            xe, ye = x[edge], y[edge]
            inside[edge] = ((xe >= box[:, 0]) & (xe < box[:, 2])
                            & (ye >= box[:, 1]) & (ye < box[:, 3]))
        mixed = np.flatnonzero((cls == _MIXED) & on_grid)
        if mixed.size:
            inside[mixed] = self._in_building_exact(x[mixed], y[mixed])
        return inside

    def _in_building_on_grid(self, points: Float, on_grid: Bool) -> Bool:
        """:meth:`in_building` for the points inside the extent (False for the others), by
        the exact test alone (what the raster must reproduce)."""
        inside = np.zeros(points.shape[0], dtype=bool)
        on = np.flatnonzero(on_grid)
        if on.size:
            inside[on] = self._in_building_exact(points[on, 0], points[on, 1])
        return inside

    def _in_building_exact(self, x: Float, y: Float) -> Bool:
        """(n,) whether each point (x, y), (n,) m inside the extent, lies in a footprint:
        the bounding boxes (closed) of its bucket's buildings, then the even-odd rule."""
        x0, y0 = self.extent[0], self.extent[1]
        inside = np.zeros(x.shape[0], dtype=bool)
        if x.shape[0] == 0 or len(self.bbox) == 0:
            return inside
        ix = np.minimum(((x - x0) // _BUCKET).astype(np.int64), self.bucket_nx - 1)
        iy = np.minimum(((y - y0) // _BUCKET).astype(np.int64), self.bucket_ny - 1)
        cand = self.bucket_members[iy * self.bucket_nx + ix]  # (n, C)
        pi, ci = np.nonzero(cand >= 0)
        bi = cand[pi, ci]
        px, py_ = x[pi], y[pi]
        box = self.bbox[bi]
        near = (px >= box[:, 0]) & (px <= box[:, 2]) & (py_ >= box[:, 1]) & (py_ <= box[:, 3])
        pi, bi, px, py_ = pi[near], bi[near], px[near], py_[near]
        if pi.size == 0:
            return inside
        odd = _odd_crossings(self.padded[bi], px, py_)
        inside[pi[odd]] = True
        return inside

    def _in_building_all(self, points: Float) -> Bool:
        """:meth:`in_building` against every building (points off the bucket grid)."""
        inside = np.zeros(points.shape[0], dtype=bool)
        x, y = points[:, 0], points[:, 1]
        for fp, bbox in self.groups:
            near = (
                (x[:, None] >= bbox[None, :, 0]) & (x[:, None] <= bbox[None, :, 2])
                & (y[:, None] >= bbox[None, :, 1]) & (y[:, None] <= bbox[None, :, 3])
            )  # (P, B)
            pi, bi = np.nonzero(near)
            if pi.size == 0:
                continue
            odd = _odd_crossings(fp[bi], x[pi], y[pi])
            inside[pi[odd]] = True
        return inside

    def contains(self, points: Float) -> Bool:
        """(P,) whether each point (P, 2), m, is inside the map extent and in no building."""
        return self.contains_xy(points[:, 0], points[:, 1])

    def contains_xy(self, x: Float, y: Float) -> Bool:
        """:meth:`contains` for the points (x, y), (P,) each, m: :meth:`_in_building_raster`
        negated, written for the free points (the disk sampler's test, many times a step)."""
        x0, y0, x1, y1 = self.extent
        in_map = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        cell, cls = self._raster_cells(x, y)
        free: Bool = (cls == _FREE) & in_map
        edge = np.flatnonzero((cls == _RECT) & in_map)
        if edge.size:
            box = self.bbox[self.raster_owner[cell[edge]]]
            xe, ye = x[edge], y[edge]
            free[edge] = ((xe < box[:, 0]) | (xe >= box[:, 2])
                          | (ye < box[:, 1]) | (ye >= box[:, 3]))
        if self.raster_mixed:
            mixed = np.flatnonzero((cls == _MIXED) & in_map)
            if mixed.size:
                free[mixed] = ~self._in_building_exact(x[mixed], y[mixed])
        return free


def _classify(
    buildings: tuple[Building, ...], bbox: Float, extent: tuple[float, float, float, float],
    margin: float,
) -> tuple[float, int, int, NDArray[np.int8], Int]:
    """The raster of :class:`FreeSpace`: ``(step m, nx, ny, classes (ny * nx,) int8,
    owner (ny * nx,) int64)``.

    A point is assigned the raster cell ``floor((p − p0) / step)`` (clamped), which may be
    off by rounding only for a point within ``margin`` of the cell's sides; so each cell is
    classified by its square grown by ``margin``. For an axis-aligned rectangular footprint
    the exact test is exact arithmetic: the vertical edges' crossing abscissa is a vertex's x
    itself and the horizontal edges never cross, so with its closed bounding box it answers
    ``xmin <= x < xmax and ymin <= y < ymax``. Hence:

    - _FREE when the square meets no footprint's (closed) bounding box: the exact test finds
      no candidate building for any point in it and answers False;
    - _BUILT when it lies strictly inside an axis-aligned rectangular footprint: True;
    - _RECT when the only bounding box it meets is such a rectangle's (``owner``): the
      half-open box test above;
    - _MIXED otherwise (several boxes, or a non-rectangular footprint): the exact test.

    The raster therefore never changes an answer of the exact test.
    """
    x0, y0, x1, y1 = extent
    step = max(_RASTER, math.sqrt((x1 - x0) * (y1 - y0) / _RASTER_MAX_CELLS))
    nx = max(1, math.ceil((x1 - x0) / step))
    ny = max(1, math.ceil((y1 - y0) / step))
    # Sides of the grown squares: cell i spans [lo[i], hi[i]].
    ex = x0 + step * np.arange(nx + 1)
    ey = y0 + step * np.arange(ny + 1)
    lo_x, hi_x, lo_y, hi_y = ex[:-1] - margin, ex[1:] + margin, ey[:-1] - margin, ey[1:] + margin
    count = np.zeros((ny, nx), dtype=np.int64)
    owner = np.full((ny, nx), -1, dtype=np.int64)
    built = np.zeros((ny, nx), dtype=bool)
    rect = np.array([_is_axis_rectangle(np.asarray(b.footprint, dtype=float))
                     for b in buildings], dtype=bool)
    for i, (bx0, by0, bx1, by1) in enumerate(bbox.tolist()):
        cols = np.flatnonzero((lo_x <= bx1) & (hi_x >= bx0))
        rows = np.flatnonzero((lo_y <= by1) & (hi_y >= by0))
        if cols.size and rows.size:
            count[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] += 1
            owner[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = i
        if rect[i]:
            cols = np.flatnonzero((lo_x > bx0) & (hi_x < bx1))
            rows = np.flatnonzero((lo_y > by0) & (hi_y < by1))
            if cols.size and rows.size:
                built[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = True
    single = (count == 1) & rect[np.maximum(owner, 0)] if len(buildings) else count < 0
    classes = np.where(count == 0, _FREE, np.where(single, _RECT, _MIXED)).astype(np.int8)
    classes[built] = _BUILT
    owner[~single] = -1
    return step, nx, ny, classes.reshape(-1), owner.reshape(-1)


def _is_axis_rectangle(fp: Float) -> bool:
    """Whether footprint (K, 2) has 4 vertices whose sides alternate between vertical and
    horizontal (then it is its bounding box, of positive area)."""
    if fp.shape[0] != 4:
        return False
    nxt = np.roll(fp, -1, axis=0)
    vertical = (fp[:, 0] == nxt[:, 0]) & (fp[:, 1] != nxt[:, 1])
    horizontal = (fp[:, 1] == nxt[:, 1]) & (fp[:, 0] != nxt[:, 0])
    return bool((vertical[0::2].all() and horizontal[1::2].all())
                or (horizontal[0::2].all() and vertical[1::2].all()))


def _odd_crossings(a: Float, x: Float, y: Float) -> Bool:
    """(n,) even-odd rule: point (x, y) (n,) each against polygon (n, K, 2)."""
    b = np.roll(a, -1, axis=1)
    py = y[:, None]
    crosses = (a[..., 1] > py) != (b[..., 1] > py)
    dy = np.where(crosses, b[..., 1] - a[..., 1], 1.0)
    xint = a[..., 0] + (py - a[..., 1]) * (b[..., 0] - a[..., 0]) / dy
    return np.asarray(np.sum(crosses & (x[:, None] < xint), axis=1) % 2 == 1)
