"""UAV and target kinematics: paper Eq. 9-14.

Heading ψ is measured from north, clockwise (Eq. 9): ẋ = v·sin ψ, ẏ = v·cos ψ, ψ̇ = u / v.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:
    from .config import UavParams

__all__ = [
    "UavState",
    "course_vector",
    "propagate_target",
    "propagate_uav",
    "step_uav",
    "turn_rate_limits",
    "wrap_angle",
]

Float = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class UavState:
    """A UAV's state in the map frame.

    Attributes:
        uav_id: the vehicle's identity (its MAVLink system id in the daemon).
        x, y: m, map frame (east, north). z: height above the origin, m.
        psi: heading, rad, from north clockwise.
        speed: airspeed v, m/s.
    """

    uav_id: int
    x: float
    y: float
    z: float
    psi: float
    speed: float

    @property
    def position(self) -> Float:
        return np.array([self.x, self.y, self.z])


def wrap_angle(a: ArrayLike) -> Float:
    """Wrap radians to [-π, π)."""
    return np.asarray((np.asarray(a, dtype=float) + math.pi) % (2.0 * math.pi) - math.pi)


def step_uav(
    x: ArrayLike, y: ArrayLike, psi: ArrayLike, speed: ArrayLike, psi_rate: ArrayLike, dt: float
) -> tuple[Float, Float, Float]:
    """One step of Eq. 10 (forward Euler of Eq. 9), broadcast over any shape.

    Args:
        x, y: m. psi: rad. speed: v, m/s. psi_rate: ψ̇ = u/v, rad/s (Eq. 50). dt: ΔT, s.

    Returns:
        (x, y, ψ) at k+1.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    psi = np.asarray(psi, dtype=float)
    v = np.asarray(speed, dtype=float)
    return (
        x + v * np.sin(psi) * dt,
        y + v * np.cos(psi) * dt,
        psi + np.asarray(psi_rate, dtype=float) * dt,
    )


def turn_rate_limits(uav: UavParams, uavs: Sequence[UavState]) -> Float:
    """The heading-rate limit of each UAV, rad/s: ψ̇_max (Eq. 50), and u_max / speed for one
    flying faster than the configured v (``UavParams.rate_scale``; exactly ψ̇_max at or
    below v), so that speed·ψ̇ never exceeds u_max."""
    return np.array([uav.psi_rate_max * uav.rate_scale(u.speed) for u in uavs], dtype=float)


def propagate_uav(
    x: ArrayLike,
    y: ArrayLike,
    psi: ArrayLike,
    speed: ArrayLike,
    psi_rate: ArrayLike,
    dt: float,
    steps: int,
) -> tuple[Float, Float, Float]:
    """Hold ``psi_rate`` for ``steps`` steps of Eq. 10.

    All inputs broadcast to a common shape S. Returns (x, y, ψ), each (*S, steps): the states
    at k+1 .. k+steps (the horizon's positions p_i(t + m·ΔT), m = 1..k*).
    """
    xs, ys, ps, v, r = (np.asarray(a, dtype=float) for a in (x, y, psi, speed, psi_rate))
    # Each operand keeps its own shape: broadcasting gives every element the same
    # operations, in the same order, as on the broadcast arrays.
    m = np.arange(steps, dtype=float)  # heading used during step m is ψ_k + m·ψ̇·ΔT
    rate = r[..., None]
    headings = ps[..., None] + rate * m * dt
    out_x = xs[..., None] + np.cumsum(v[..., None] * np.sin(headings) * dt, axis=-1)
    out_y = ys[..., None] + np.cumsum(v[..., None] * np.cos(headings) * dt, axis=-1)
    out_psi = headings + rate * dt
    if not out_x.shape == out_y.shape == out_psi.shape:  # together they meet every input
        shape = np.broadcast_shapes(out_x.shape, out_y.shape, out_psi.shape)
        out_x, out_y, out_psi = (np.broadcast_to(a, shape).copy() for a in (out_x, out_y, out_psi))
    return out_x, out_y, out_psi


def propagate_target(position: ArrayLike, velocity: ArrayLike, dt: float) -> Float:
    """Eq. 12 for the point-mass target: p(k+1) = p(k) + v·Δt. Shapes (..., 2)."""
    return np.asarray(np.asarray(position, dtype=float) + np.asarray(velocity, dtype=float) * dt)


def course_vector(vx: float, vy: float) -> NDArray[np.int64]:
    """The course vector c of Eq. 13-14: one-hot over [N, E, S, W].

    θ_T = atan2(v_Ty, v_Tx) is measured from the x (east) axis (Eq. 13); the cardinal
    nearest to θ_T is set. A zero velocity has no course and gives all zeros.
    """
    c = np.zeros(4, dtype=np.int64)
    if vx == 0.0 and vy == 0.0:
        return c
    theta = math.atan2(vy, vx) % (2.0 * math.pi)
    sector = int(((theta + math.pi / 4.0) // (math.pi / 2.0)) % 4)  # 0 E, 1 N, 2 W, 3 S
    c[(1, 0, 3, 2)[sector]] = 1
    return c
