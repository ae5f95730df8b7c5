"""The safety envelope: the operating area (a geofence polygon) and the minimum altitude.

Pure. The daemon never commands a UAV outside the area nor below the minimum altitude: a
planned command whose path leaves the area is replaced by a turn back inside at the bank
limit, towards the area's centroid, and the replacement is reported for the log. Altitudes
are checked once, at start-up (:meth:`Geofence.check_altitude`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from planner.errors import ConfigError

__all__ = ["Geofence", "SafeCommand"]


@dataclass(frozen=True, slots=True)
class SafeCommand:
    """A command after the envelope: ``replaced`` with ``reason`` when it was not safe."""

    bank: float
    replaced: bool = False
    reason: str = ""


@dataclass(frozen=True, eq=False)
class Geofence:
    """The operating area.

    Attributes:
        polygon: (N, 2) vertices, map frame (x east, y north), m; N >= 3, any orientation.
        min_altitude: the lowest height above home a UAV may be commanded to, m.
        bank_limit: |φ| of the turn back inside, rad.
        buffer: how far inside the boundary a planned path must stay, m. The turn back
            needs room: a UAV flying straight out at the edge leaves the area by about its
            turn radius (plus its roll-in) before it points inside again.
    """

    polygon: NDArray[np.float64]
    min_altitude: float = 60.0
    bank_limit: float = math.radians(45.0)
    buffer: float = 0.0

    def __post_init__(self) -> None:
        poly = np.asarray(self.polygon, dtype=float)
        if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
            raise ConfigError("gcs.geofence.polygon", "needs at least 3 [x, y] vertices")
        if abs(_signed_area(poly)) <= 0.0:
            raise ConfigError("gcs.geofence.polygon", "has no area")
        object.__setattr__(self, "polygon", poly)

    @property
    def centroid(self) -> tuple[float, float]:
        p = self.polygon
        x, y = p[:, 0], p[:, 1]
        xn, yn = np.roll(x, -1), np.roll(y, -1)
        cross = x * yn - xn * y
        a = cross.sum() / 2.0
        return float(((x + xn) * cross).sum() / (6 * a)), float(((y + yn) * cross).sum() / (6 * a))

    def contains(self, points: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Strictly inside: the even-odd test, and a point on the boundary (an edge or a
        vertex) is outside. ``points``: (K, 2+) map frame, m. Returns (K,) bool.

        The even-odd crossing count alone counts a point on a left or bottom edge in and one
        on a right or top edge out; the boundary test makes every edge the same. "On" is
        exact in floating point: the cross product of the edge and the point is zero and the
        point lies within the edge's bounds.
        """
        pts = np.atleast_2d(np.asarray(points, dtype=float))[:, :2]
        x, y = pts[:, 0:1], pts[:, 1:2]
        p = self.polygon
        x0, y0 = p[:, 0], p[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        straddles = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside = np.logical_and(straddles, x < x_cross).sum(axis=1) % 2 == 1
        on_edge = (((x1 - x0) * (y - y0) - (y1 - y0) * (x - x0)) == 0) & (
            (np.minimum(x0, x1) <= x) & (x <= np.maximum(x0, x1))
            & (np.minimum(y0, y1) <= y) & (y <= np.maximum(y0, y1)))
        return np.asarray(inside & ~on_edge.any(axis=1))

    def boundary_distance(self, points: NDArray[np.float64]) -> NDArray[np.float64]:
        """Distance from each point to the nearest edge, m. ``points``: (K, 2+)."""
        pts = np.atleast_2d(np.asarray(points, dtype=float))[:, :2]
        a = self.polygon
        b = np.roll(a, -1, axis=0)
        ab = b - a  # (E, 2)
        ap = pts[:, None, :] - a[None, :, :]  # (K, E, 2)
        u = np.clip((ap * ab).sum(axis=2) / (ab * ab).sum(axis=1), 0.0, 1.0)
        nearest = a[None] + u[..., None] * ab[None]
        return np.asarray(np.linalg.norm(pts[:, None, :] - nearest, axis=2).min(axis=1))

    def check_altitude(self, altitude: float, where: str) -> None:
        """Raise ConfigError when ``altitude`` is below the minimum."""
        if altitude < self.min_altitude:
            raise ConfigError(where, f"{altitude} m is below gcs.geofence.min_altitude "
                                     f"{self.min_altitude} m")

    def check_command(
        self, *, x: float, y: float, psi: float, bank: float, path: NDArray[np.float64]
    ) -> SafeCommand:
        """Keep a command inside the area.

        Args:
            x, y: the UAV, map frame, m. psi: its heading, rad from north clockwise.
            bank: the planned bank φ, rad. path: (k*, 2+) the path under that bank, m.

        Returns:
            The planned bank if the UAV and its whole path stay inside; otherwise a turn at
            the bank limit towards the centroid, with the reason.
        """
        pts = np.vstack([[x, y], np.asarray(path, dtype=float)[:, :2]]) if len(path) else \
            np.array([[x, y]])
        inside = self.contains(pts)
        if self.buffer > 0:
            # The UAV itself may be in the buffer (it is turning back); its path may not.
            inside[1:] &= self.boundary_distance(pts[1:]) >= self.buffer
        if inside.all():
            return SafeCommand(bank)
        cx, cy = self.centroid
        bearing = math.atan2(cx - x, cy - y)
        error = (bearing - psi + math.pi) % (2 * math.pi) - math.pi
        turn = math.copysign(self.bank_limit, error) if abs(error) > 1e-3 else 0.0
        where = "is outside" if not inside[0] else f"leaves it at step {int(np.argmin(inside))}"
        return SafeCommand(turn, True, f"the UAV {where} the operating area; "
                                       f"planned bank {math.degrees(bank):.1f}°, "
                                       f"turning back at {math.degrees(turn):.1f}°")


def _signed_area(p: NDArray[np.float64]) -> float:
    x, y = p[:, 0], p[:, 1]
    return float((x * np.roll(y, -1) - np.roll(x, -1) * y).sum() / 2.0)
