"""WGS-84 geodetic <-> local ENU (map frame) conversion shared by every package.

The map frame is x east, y north, z up, metres, tangent at a geodetic origin. A UAV's z is
its height above the origin, which is what MAVLink calls ``relative_alt`` when home is at the
origin's altitude. The conversion goes exactly through ECEF (no flat-earth approximation), so
it stays accurate over the few kilometres of a city map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ConfigError

__all__ = ["WGS84_A", "WGS84_F", "GeodeticOrigin"]

WGS84_A = 6378137.0  # semi-major axis, m
WGS84_F = 1.0 / 298.257223563  # flattening
_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
_B = WGS84_A * (1.0 - WGS84_F)  # semi-minor axis, m
_EP2 = (WGS84_A**2 - _B**2) / _B**2  # second eccentricity squared

Float = NDArray[np.float64]


def _geodetic_to_ecef(lat: Float, lon: Float, alt: Float) -> tuple[Float, Float, Float]:
    """Radians and metres to ECEF metres."""
    sin_lat = np.sin(lat)
    n = WGS84_A / np.sqrt(1.0 - _E2 * sin_lat**2)
    x = (n + alt) * np.cos(lat) * np.cos(lon)
    y = (n + alt) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - _E2) + alt) * sin_lat
    return x, y, z


def _ecef_to_geodetic(x: Float, y: Float, z: Float) -> tuple[Float, Float, Float]:
    """ECEF metres to radians and metres (Bowring's method plus two Newton refinements)."""
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    theta = np.arctan2(z * WGS84_A, p * _B)
    lat = np.arctan2(z + _EP2 * _B * np.sin(theta) ** 3, p - _E2 * WGS84_A * np.cos(theta) ** 3)
    for _ in range(2):
        n = WGS84_A / np.sqrt(1.0 - _E2 * np.sin(lat) ** 2)
        lat = np.arctan2(z + _E2 * n * np.sin(lat), p)
    n = WGS84_A / np.sqrt(1.0 - _E2 * np.sin(lat) ** 2)
    cos_lat = np.cos(lat)
    # Away from the poles p / cos(lat) is well conditioned; near them use z instead.
    alt = np.where(
        np.abs(cos_lat) > 1e-8,
        p / np.where(np.abs(cos_lat) > 1e-8, cos_lat, 1.0) - n,
        np.abs(z) - _B,
    )
    return lat, lon, alt


@dataclass(frozen=True)
class GeodeticOrigin:
    """The geodetic point at the map frame's origin.

    Attributes:
        lat_deg: latitude, degrees, WGS-84, in [-90, 90].
        lon_deg: longitude, degrees, WGS-84, in [-180, 180].
        alt_m: ellipsoid (or AMSL, consistently with the vehicles) altitude of the origin, m.
    """

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"origin.{name}", "must be a finite number")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ConfigError("origin.lat_deg", f"{self.lat_deg} is outside [-90, 90]")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ConfigError("origin.lon_deg", f"{self.lon_deg} is outside [-180, 180]")

    def _rotation(self) -> Float:
        """ECEF -> ENU rotation matrix (3, 3)."""
        lat = math.radians(self.lat_deg)
        lon = math.radians(self.lon_deg)
        sl, cl = math.sin(lat), math.cos(lat)
        so, co = math.sin(lon), math.cos(lon)
        return np.array(
            [
                [-so, co, 0.0],
                [-sl * co, -sl * so, cl],
                [cl * co, cl * so, sl],
            ]
        )

    def _origin_ecef(self) -> Float:
        x, y, z = _geodetic_to_ecef(
            np.radians(np.asarray(self.lat_deg)),
            np.radians(np.asarray(self.lon_deg)),
            np.asarray(self.alt_m, dtype=float),
        )
        return np.array([x, y, z], dtype=float)

    def to_enu(
        self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike = 0.0
    ) -> tuple[Float, Float, Float]:
        """Geodetic to map frame.

        Args:
            lat_deg, lon_deg: degrees, any broadcastable shape.
            alt_m: altitude on the same datum as ``alt_m`` of the origin, m.

        Returns:
            (x east, y north, z up), metres, each of the broadcast shape.
        """
        lat = np.radians(np.asarray(lat_deg, dtype=float))
        lon = np.radians(np.asarray(lon_deg, dtype=float))
        alt = np.asarray(alt_m, dtype=float)
        lat, lon, alt = np.broadcast_arrays(lat, lon, alt)
        x, y, z = _geodetic_to_ecef(lat, lon, alt)
        d = np.stack([x, y, z], axis=-1) - self._origin_ecef()
        enu = d @ self._rotation().T
        return enu[..., 0], enu[..., 1], enu[..., 2]

    def to_geodetic(
        self, x: ArrayLike, y: ArrayLike, z: ArrayLike = 0.0
    ) -> tuple[Float, Float, Float]:
        """Map frame to geodetic.

        Args:
            x, y, z: east, north, up, metres, any broadcastable shape.

        Returns:
            (lat_deg, lon_deg, alt_m), each of the broadcast shape.
        """
        e, n, u = np.broadcast_arrays(
            np.asarray(x, dtype=float), np.asarray(y, dtype=float), np.asarray(z, dtype=float)
        )
        enu = np.stack([e, n, u], axis=-1)
        ecef = enu @ self._rotation() + self._origin_ecef()
        lat, lon, alt = _ecef_to_geodetic(ecef[..., 0], ecef[..., 1], ecef[..., 2])
        return np.degrees(lat), np.degrees(lon), alt
