"""The fixed-wing model: its integration loop is the coordinated turn's plain formulas."""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.vehicle import GRAVITY, FixedWing, VehicleParams, VehicleState


def _plain_advance(fw: FixedWing, dt: float) -> None:
    """The model written out term by term: roll lag, ψ̇ = g·tan(φ)/v, mid-point heading,
    bounded climb rate. The MAVLink simulator and the campaign fly these floats."""
    p, s = fw.params, fw.state
    h = 1.0 / p.physics_hz
    x, y, z, psi, phi = s.x, s.y, s.z, s.psi, s.phi
    tz = s.target_z if s.target_z is not None else z
    alpha = 1.0 - math.exp(-h / p.roll_tau)
    lim = p.bank_limit
    for _ in range(max(1, round(dt * p.physics_hz))):
        phi += (fw.bank_command - phi) * alpha
        phi = max(-lim, min(lim, phi))
        psi_rate = GRAVITY * math.tan(phi) / p.airspeed
        mid = psi + 0.5 * psi_rate * h
        x += p.airspeed * math.sin(mid) * h
        y += p.airspeed * math.cos(mid) * h
        psi = (psi + psi_rate * h) % (2 * math.pi)
        dz = tz - z
        z += max(-p.climb_rate * h, min(p.climb_rate * h, dz))
    fw.state = VehicleState(x=x, y=y, z=z, psi=psi, phi=phi, target_z=tz)


def test_advance_gives_the_plain_formulas_floats_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        params = VehicleParams(airspeed=float(rng.uniform(15.0, 35.0)),
                               roll_tau=float(rng.uniform(0.1, 1.0)),
                               physics_hz=float(rng.choice([50.0, 100.0])),
                               climb_rate=float(rng.uniform(1.0, 8.0)))
        start = VehicleState(x=0.0, y=0.0, z=100.0, psi=float(rng.uniform(0.0, 6.0)))
        fast, plain = FixedWing(start, params), FixedWing(start, params)
        for k in range(60):
            bank = float(rng.uniform(-1.2, 1.2))  # beyond the 45° limit too
            fast.set_bank(bank)
            plain.set_bank(bank)
            if k % 20 == 0:  # climbs and descents, reached within a few steps or not
                z = float(rng.uniform(60.0, 140.0))
                fast.set_altitude(z)
                plain.set_altitude(z)
            dt = float(rng.choice([1.0, 0.02, 0.5]))
            fast.advance(dt)
            _plain_advance(plain, dt)
            assert fast.state == plain.state


def test_one_second_is_fifty_physics_steps() -> None:
    start = VehicleState(x=10.0, y=-5.0, z=90.0, psi=1.0, target_z=100.0)
    one, fifty = FixedWing(start), FixedWing(start)
    for bank in (0.4, -0.7, 0.0):
        one.set_bank(bank)
        fifty.set_bank(bank)
        one.advance(1.0)
        for _ in range(50):
            fifty.advance(0.02)
        assert one.state == fifty.state
    assert abs(one.state.phi) <= one.params.bank_limit
    assert one.state.z == 100.0  # 10 m at 5 m/s within 3 s
