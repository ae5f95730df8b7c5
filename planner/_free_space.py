"""The feasible region of Eq. 16: inside the map, outside every building footprint."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .citymap import Building

__all__ = ["FreeSpace"]

Float = NDArray[np.float64]
Bool = NDArray[np.bool_]


@dataclass(frozen=True, eq=False)
class FreeSpace:
    """Footprints grouped by vertex count so that one group is tested in one array pass.

    Attributes:
        extent: (xmin, ymin, xmax, ymax) of the map, m.
        groups: per vertex count K, ``(footprints (B, K, 2) m, bbox (B, 4) m)``.
    """

    extent: tuple[float, float, float, float]
    groups: tuple[tuple[Float, Float], ...]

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
        return FreeSpace(extent, tuple(groups))

    def in_building(self, points: Float) -> Bool:
        """(P,) whether each point (P, 2), m, lies inside a footprint (even-odd rule)."""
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
            a = fp[bi]  # (n, K, 2) each candidate pair's polygon
            b = np.roll(a, -1, axis=1)
            py = y[pi][:, None]
            crosses = (a[..., 1] > py) != (b[..., 1] > py)
            dy = np.where(crosses, b[..., 1] - a[..., 1], 1.0)
            xint = a[..., 0] + (py - a[..., 1]) * (b[..., 0] - a[..., 0]) / dy
            odd = np.sum(crosses & (x[pi][:, None] < xint), axis=1) % 2 == 1
            inside[pi[odd]] = True
        return inside

    def contains(self, points: Float) -> Bool:
        """(P,) whether each point (P, 2), m, is inside the map extent and in no building."""
        x0, y0, x1, y1 = self.extent
        x, y = points[:, 0], points[:, 1]
        in_map = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        return np.asarray(in_map & ~self.in_building(points))
