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
    """

    extent: tuple[float, float, float, float]
    groups: tuple[tuple[Float, Float], ...]
    padded: Float
    bbox: Float
    bucket_nx: int
    bucket_ny: int
    bucket_members: Int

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
        for a in (padded, all_bbox, table):
            a.setflags(write=False)
        return FreeSpace(extent, tuple(groups), padded, all_bbox, nx, ny, table)

    def in_building(self, points: Float) -> Bool:
        """(P,) whether each point (P, 2), m, lies inside a footprint (even-odd rule)."""
        x0, y0, x1, y1 = self.extent
        x, y = points[:, 0], points[:, 1]
        on_grid = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        inside = self._in_building_on_grid(points, on_grid)
        off = np.flatnonzero(~on_grid)
        if off.size:
            inside[off] = self._in_building_all(points[off])
        return inside

    def _in_building_on_grid(self, points: Float, on_grid: Bool) -> Bool:
        """:meth:`in_building` for the points inside the extent (False for the others)."""
        x0, y0 = self.extent[0], self.extent[1]
        x, y = points[:, 0], points[:, 1]
        inside = np.zeros(points.shape[0], dtype=bool)
        on = np.flatnonzero(on_grid)
        if on.size == 0 or len(self.bbox) == 0:
            return inside
        ix = np.minimum(((x[on] - x0) // _BUCKET).astype(np.int64), self.bucket_nx - 1)
        iy = np.minimum(((y[on] - y0) // _BUCKET).astype(np.int64), self.bucket_ny - 1)
        cand = self.bucket_members[iy * self.bucket_nx + ix]  # (n, C)
        pi, ci = np.nonzero(cand >= 0)
        bi = cand[pi, ci]
        px, py_ = x[on][pi], y[on][pi]
        box = self.bbox[bi]
        near = (px >= box[:, 0]) & (px <= box[:, 2]) & (py_ >= box[:, 1]) & (py_ <= box[:, 3])
        pi, bi, px, py_ = pi[near], bi[near], px[near], py_[near]
        if pi.size == 0:
            return inside
        odd = _odd_crossings(self.padded[bi], px, py_)
        inside[on[pi[odd]]] = True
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
        x0, y0, x1, y1 = self.extent
        x, y = points[:, 0], points[:, 1]
        in_map = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        return np.asarray(in_map & ~self._in_building_on_grid(points, in_map))


def _odd_crossings(a: Float, x: Float, y: Float) -> Bool:
    """(n,) even-odd rule: point (x, y) (n,) each against polygon (n, K, 2)."""
    b = np.roll(a, -1, axis=1)
    py = y[:, None]
    crosses = (a[..., 1] > py) != (b[..., 1] > py)
    dy = np.where(crosses, b[..., 1] - a[..., 1], 1.0)
    xint = a[..., 0] + (py - a[..., 1]) * (b[..., 0] - a[..., 0]) / dy
    return np.asarray(np.sum(crosses & (x[:, None] < xint), axis=1) % 2 == 1)
