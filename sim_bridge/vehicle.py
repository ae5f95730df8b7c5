"""The fixed-wing vehicle model flown by both the in-process campaign and the MAVLink simulator.

A coordinated-turn point mass at constant airspeed, integrated at a fixed physics rate:
roll follows its command through a first-order lag (time constant τ) up to the bank limit,
ψ̇ = g·tan(φ)/v, and the altitude moves towards its target at a bounded climb rate. The
planner's Eq. 10 stays the planner's internal model; the lag and the discrete physics rate
are the realistic mismatch between the plan and the flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from gcs.settings import VehicleParams

__all__ = ["GRAVITY", "FixedWing", "VehicleParams", "VehicleState", "bank_for_turn_rate"]

GRAVITY = 9.80665  # m/s²


def bank_for_turn_rate(speed: float, psi_rate: float) -> float:
    """Coordinated-turn bank angle φ = atan(v·ψ̇/g), rad (right turn positive)."""
    return math.atan(speed * psi_rate / GRAVITY)


@dataclass(frozen=True, kw_only=True)
class VehicleState:
    """Truth state: map frame (x east, y north, z up; m), ψ from north clockwise, φ roll."""

    x: float
    y: float
    z: float
    psi: float
    phi: float = 0.0
    target_z: float | None = None


class FixedWing:
    """One vehicle; ``advance(dt)`` integrates in fixed physics steps of 1/physics_hz.

    The roll command is set by the caller (a bank-angle command, or one of the built-in
    lateral guidance laws: ``loiter_bank`` and ``goto_bank``).
    """

    def __init__(self, state: VehicleState, params: VehicleParams | None = None) -> None:
        self.params = params or VehicleParams()
        self.state = state if state.target_z is not None else replace(state, target_z=state.z)
        self.bank_command = 0.0

    @property
    def turn_rate(self) -> float:
        """ψ̇ = g·tan(φ)/v, rad/s."""
        return GRAVITY * math.tan(self.state.phi) / self.params.airspeed

    def set_bank(self, phi: float) -> None:
        lim = self.params.bank_limit
        self.bank_command = max(-lim, min(lim, phi))

    def set_altitude(self, z: float) -> None:
        self.state = replace(self.state, target_z=z)

    def loiter_bank(
        self, cx: float, cy: float, radius: float | None = None, *, clockwise: bool = True
    ) -> float:
        """Bank that converges onto a circle of ``radius`` about (cx, cy).

        Plane loiters clockwise by default (positive WP_LOITER_RAD); ``clockwise=False`` is
        its counter-clockwise loiter (negative radius, or DO_REPOSITION's loiter_ccw). The
        law aims the velocity at the circle's tangent point corrected by the radial error,
        then turns with a proportional heading controller plus the circle's feed-forward bank.
        """
        r = radius if radius is not None else self.params.loiter_radius
        s, v = self.state, self.params.airspeed
        dx, dy = s.x - cx, s.y - cy
        dist = math.hypot(dx, dy)
        if dist < 1e-6:
            return self.params.bank_limit
        # Bearing from the centre (from north, clockwise); clockwise tangent is +90°.
        bearing = math.atan2(dx, dy)
        err = (dist - r) / r
        sense = 1.0 if clockwise else -1.0
        desired = bearing + sense * (math.pi / 2 + math.atan(2.0 * err))
        heading_error = (desired - s.psi + math.pi) % (2 * math.pi) - math.pi
        ff = math.atan(v * v / (GRAVITY * r)) if dist < 3 * r else 0.0
        return sense * ff + 1.5 * heading_error

    def goto_bank(self, tx: float, ty: float) -> float:
        """Bank that turns the vehicle towards the point (tx, ty)."""
        s = self.state
        return self.heading_bank(math.atan2(tx - s.x, ty - s.y))

    def heading_bank(self, psi: float) -> float:
        """Bank that turns the vehicle onto the heading ``psi`` (rad, from north, clockwise)."""
        heading_error = (psi - self.state.psi + math.pi) % (2 * math.pi) - math.pi
        return 1.5 * heading_error

    def advance(self, dt: float) -> VehicleState:
        """Integrate ``dt`` seconds at the physics rate (dt rounded to whole physics steps)."""
        p = self.params
        h = 1.0 / p.physics_hz
        n = max(1, round(dt * p.physics_hz))
        s = self.state
        x, y, z, psi, phi = s.x, s.y, s.z, s.psi, s.phi
        tz = s.target_z if s.target_z is not None else z
        alpha = 1.0 - math.exp(-h / p.roll_tau)
        lim = p.bank_limit
        # The loop is the simulator's hot path (50 Hz per UAV): constants and functions are
        # bound to locals, and every expression keeps its operands and their order, so the
        # floats are those of the plain formulas (the MAVLink simulator flies this model).
        cmd, v = self.bank_command, p.airspeed
        climb = p.climb_rate * h
        two_pi = 2 * math.pi
        tan, sin, cos = math.tan, math.sin, math.cos
        for _ in range(n):
            phi += (cmd - phi) * alpha
            if phi > lim:  # |φ| <= bank limit
                phi = lim
            elif phi < -lim:
                phi = -lim
            psi_rate = GRAVITY * tan(phi) / v
            # Mid-point heading over the step keeps the arc accurate at 50 Hz.
            mid = psi + 0.5 * psi_rate * h
            x += v * sin(mid) * h
            y += v * cos(mid) * h
            psi = (psi + psi_rate * h) % two_pi
            if z != tz:  # bounded climb rate; at the target altitude dz = 0 changes nothing
                dz = tz - z
                z += -climb if dz < -climb else (climb if dz > climb else dz)
        self.state = VehicleState(x=x, y=y, z=z, psi=psi, phi=phi, target_z=tz)
        return self.state
