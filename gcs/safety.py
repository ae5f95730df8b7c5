"""The safety envelope: the operating area (a geofence polygon) and the minimum altitude.

Pure. The daemon never commands a UAV outside the area nor below the minimum altitude: a
planned command whose path leaves the area is replaced by a turn back inside at the bank
limit, towards the area's centroid, with that turn's own predicted path (Eq. 10, as the
planner predicts its candidates), and the replacement is reported for the log. Every
position setpoint (PX4 SET_POSITION_TARGET_GLOBAL_INT, DO_REPOSITION) is checked on its own
and moved inside when it is not (:meth:`Geofence.setpoint_inside`). Altitudes are checked
once, at start-up (:meth:`Geofence.check_altitude`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from planner.errors import ConfigError
from planner.kinematics import propagate_uav
from planner.session import GRAVITY

__all__ = ["Geofence", "SafeCommand"]


@dataclass(frozen=True, slots=True)
class SafeCommand:
    """A command after the envelope: ``replaced`` with ``reason`` when it was not safe.

    Attributes:
        bank: φ to fly, rad (right turn positive).
        path: (k*, 3) the path under ``bank``, map frame, m: the planned path when the
            command was kept, the replacement's own predicted path when it was replaced.
    """

    bank: float
    path: NDArray[np.float64] = field(repr=False)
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
        self, *, x: float, y: float, psi: float, bank: float, path: NDArray[np.float64],
        speed: float, dt: float,
    ) -> SafeCommand:
        """Keep a command inside the area.

        Args:
            x, y: the UAV, map frame, m. psi: its heading, rad from north clockwise.
            bank: the planned bank φ, rad. path: (k*, 3) the path under that bank, m.
            speed: the UAV's speed v, m/s. dt: the planner's step ΔT, s.

        Returns:
            The planned bank and path if the UAV and its whole path stay inside; otherwise
            a turn at the bank limit towards the centroid, with its own path (ψ̇ = g·tan φ / v
            held for the k* steps of ``path``, Eq. 10) and the reason.
        """
        pts = np.vstack([[x, y], np.asarray(path, dtype=float)[:, :2]]) if len(path) else \
            np.array([[x, y]])
        inside = self.contains(pts)
        if self.buffer > 0:
            # The UAV itself may be in the buffer (it is turning back); its path may not.
            inside[1:] &= self.boundary_distance(pts[1:]) >= self.buffer
        if inside.all():
            return SafeCommand(bank, np.asarray(path, dtype=float))
        cx, cy = self.centroid
        bearing = math.atan2(cx - x, cy - y)
        error = (bearing - psi + math.pi) % (2 * math.pi) - math.pi
        turn = math.copysign(self.bank_limit, error) if abs(error) > 1e-3 else 0.0
        where = "is outside" if not inside[0] else f"leaves it at step {int(np.argmin(inside))}"
        return SafeCommand(turn, self.turn_path(x=x, y=y, psi=psi, bank=turn, path=path,
                                                speed=speed, dt=dt),
                           True, f"the UAV {where} the operating area; "
                                 f"planned bank {math.degrees(bank):.1f}°, "
                                 f"turning back at {math.degrees(turn):.1f}°")

    @staticmethod
    def turn_path(
        *, x: float, y: float, psi: float, bank: float, path: NDArray[np.float64],
        speed: float, dt: float,
    ) -> NDArray[np.float64]:
        """The path of a UAV holding ``bank``: Eq. 10 with ψ̇ = g·tan φ / v (the coordinated
        turn the planner's ``bank_angle`` inverts), as many steps of ``dt`` as ``path`` has,
        at ``path``'s altitude. Returns (k*, 3), map frame, m."""
        planned = np.asarray(path, dtype=float)
        steps = len(planned)
        rate = GRAVITY * math.tan(bank) / speed if speed > 0 else 0.0
        px, py, _ = propagate_uav(x, y, psi, speed, rate, dt, steps)
        out = np.empty((steps, 3))
        out[:, 0], out[:, 1] = px, py
        out[:, 2] = planned[:, 2] if planned.ndim == 2 and planned.shape[1] > 2 else 0.0
        return out

    def setpoint_inside(self, x: float, y: float) -> tuple[float, float, bool]:
        """A position setpoint the vehicle may fly to: (x, y, moved).

        A point inside the area and at least ``buffer`` from its boundary is kept: an
        autopilot that reaches it loiters about it (Plane WP_LOITER_RAD, PX4
        NAV_LOITER_RAD), and the buffer (2·R_min by default) leaves room for that circle.
        Any other point is moved along the straight line towards the area's anchor (its
        centroid, or, when the centroid is not that far inside, the point of the area
        furthest from its boundary) to the nearest point of that line which is (found by
        bisection, to 1 cm; exact for a convex area). In an area too narrow for the buffer,
        the anchor's own distance from the boundary is asked instead.
        """
        ax, ay, clearance = self._anchor
        need = min(self.buffer, clearance)
        if self._clear(x, y, need):
            return x, y, False
        lo, hi = 0.0, 1.0  # fractions of the way to the anchor: lo fails, hi passes
        span = math.hypot(ax - x, ay - y)
        while (hi - lo) * span > 0.01:
            mid = 0.5 * (lo + hi)
            if self._clear(x + mid * (ax - x), y + mid * (ay - y), need):
                hi = mid
            else:
                lo = mid
        return x + hi * (ax - x), y + hi * (ay - y), True

    def _clear(self, x: float, y: float, need: float) -> bool:
        p = np.array([[x, y]])
        return bool(self.contains(p)[0]) and float(self.boundary_distance(p)[0]) >= need

    @functools.cached_property
    def _anchor(self) -> tuple[float, float, float]:
        """(x, y, distance to the boundary) of the point setpoints are moved towards."""
        cx, cy = self.centroid
        c = np.array([[cx, cy]])
        if self.contains(c)[0]:
            clearance = float(self.boundary_distance(c)[0])
            if clearance >= self.buffer:
                return cx, cy, clearance
        # A concave area: its centroid may be outside or near an edge. The grid point
        # furthest from the boundary (64 x 64 over the bounding box, in chunks).
        lo, hi = self.polygon.min(axis=0), self.polygon.max(axis=0)
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 64), np.linspace(lo[1], hi[1], 64))
        grid = np.column_stack([gx.ravel(), gy.ravel()])
        grid = grid[self.contains(grid)]
        best = (cx, cy, -1.0)
        for chunk in np.array_split(grid, max(1, len(grid) // 64)):
            if not len(chunk):
                continue
            d = self.boundary_distance(chunk)
            i = int(np.argmax(d))
            if d[i] > best[2]:
                best = (float(chunk[i, 0]), float(chunk[i, 1]), float(d[i]))
        return best


def _signed_area(p: NDArray[np.float64]) -> float:
    x, y = p[:, 0], p[:, 1]
    return float((x * np.roll(y, -1) - np.roll(x, -1) * y).sum() / 2.0)
