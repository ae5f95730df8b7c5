"""What MAVLink's wire types do to the numbers the planner sees, in one place.

The ground station decodes positions, headings and detections from MAVLink fields with the
``*_from_wire`` functions here, and the simulator encodes them with the ``*_to_wire`` ones.
Wire types (MAVLink common.xml):

- GLOBAL_POSITION_INT, CAMERA_TRACKING_GEO_STATUS, FOLLOW_TARGET: ``lat``/``lon`` int32 degE7
  (about 1.1 cm); GLOBAL_POSITION_INT ``relative_alt`` int32 mm;
- ATTITUDE ``yaw``, CAMERA_TRACKING_GEO_STATUS ``h_acc``, SET_ATTITUDE_TARGET ``q``: float32;
- ``time_boot_ms``: uint32 ms.

Positions go through the map's :class:`planner.geodesy.GeodeticOrigin`, the project's one
WGS-84 <-> ENU conversion. Pure: no I/O, no clock.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from planner.geodesy import GeodeticOrigin

__all__ = [
    "TargetCue",
    "WirePosition",
    "f32",
    "heading_from_attitude_yaw",
    "heading_to_attitude_yaw",
    "ms_from_seconds",
    "position_from_wire",
    "position_to_wire",
    "roll_quaternion",
    "seconds_from_ms",
]

_F32 = struct.Struct("<f")


def f32(x: float) -> float:
    """``x`` as a float32 field holds it (round to nearest even)."""
    return float(_F32.unpack(_F32.pack(x))[0])


@dataclass(frozen=True, slots=True)
class WirePosition:
    """A position as GLOBAL_POSITION_INT carries it.

    Attributes:
        lat_e7, lon_e7: WGS-84 degrees × 1e7 (int32).
        relative_alt_mm: height above home (the map origin), mm (int32).
        alt_mm: height above mean sea level, mm (int32).
    """

    lat_e7: int
    lon_e7: int
    relative_alt_mm: int
    alt_mm: int


def position_to_wire(origin: GeodeticOrigin, x: float, y: float, z: float) -> WirePosition:
    """Map frame (m) to GLOBAL_POSITION_INT fields, as the simulator (and a GPS) reports it."""
    lat, lon, _ = origin.to_geodetic(x, y, z)
    return WirePosition(
        lat_e7=round(float(lat) * 1e7),
        lon_e7=round(float(lon) * 1e7),
        relative_alt_mm=round(z * 1000),
        alt_mm=round((origin.alt_m + z) * 1000),
    )


def position_from_wire(
    origin: GeodeticOrigin, lat_e7: int, lon_e7: int, relative_alt_mm: int
) -> tuple[float, float, float]:
    """GLOBAL_POSITION_INT (or a degE7 detection with ``relative_alt_mm``) to the map frame.

    Returns:
        (x east, y north, z), m; z is ``relative_alt`` (home is the map origin).
    """
    z = relative_alt_mm / 1000.0
    x, y, _ = origin.to_enu(lat_e7 * 1e-7, lon_e7 * 1e-7, origin.alt_m + z)
    return float(x), float(y), z


def heading_to_attitude_yaw(psi: float) -> float:
    """ψ (rad, from north, clockwise) to ATTITUDE.yaw: wrapped to [-π, π), float32."""
    return f32((psi + math.pi) % (2.0 * math.pi) - math.pi)


def heading_from_attitude_yaw(yaw: float) -> float:
    """ATTITUDE.yaw (rad, NED: from north, clockwise) to ψ in [0, 2π)."""
    return yaw % (2.0 * math.pi)


def ms_from_seconds(t: float) -> int:
    """Seconds since boot to ``time_boot_ms`` (uint32, wraps after 49.7 days)."""
    return round(t * 1000) & 0xFFFFFFFF


def seconds_from_ms(ms: int) -> float:
    return ms / 1000.0


def roll_quaternion(phi: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a pure roll φ (rad), float32 as SET_ATTITUDE_TARGET.q carries it.

    Pitch and yaw are zero; with ``type_mask = 0b11000110`` ArduPlane reads only the roll
    (GCS_MAVLINK_Plane::handleMessage, SET_ATTITUDE_TARGET).
    """
    return (f32(math.cos(phi / 2.0)), f32(math.sin(phi / 2.0)), 0.0, 0.0)


@dataclass(frozen=True, slots=True)
class TargetCue:
    """The target's state from a sensor other than the UAV cameras (paper 3.1).

    Attributes:
        t: s, vehicles' clock.
        x, y: map frame, m. vx, vy: m/s (east, north).
        sigma: 1σ position accuracy per axis, m.
    """

    t: float
    x: float
    y: float
    vx: float
    vy: float
    sigma: float
