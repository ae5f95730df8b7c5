"""UAV Eq. 10 and the target's Eq. 12-14."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.config import UavParams
from planner.kinematics import course_vector, propagate_target, propagate_uav, step_uav


def test_eq10_heading_from_north_clockwise() -> None:
    # Heading 0 flies north, 90° flies east.
    x, y, psi = step_uav(0.0, 0.0, 0.0, 29.0, 0.0, 1.0)
    assert (float(x), float(y), float(psi)) == pytest.approx((0.0, 29.0, 0.0))
    x, y, _ = step_uav(0.0, 0.0, math.pi / 2, 29.0, 0.0, 1.0)
    assert (float(x), float(y)) == pytest.approx((29.0, 0.0), abs=1e-12)
    # ψ(k+1) = ψ(k) + u/v · ΔT with u = v·ψ̇.
    _, _, psi = step_uav(0.0, 0.0, 0.1, 29.0, 0.29, 2.0)
    assert float(psi) == pytest.approx(0.1 + 0.58)


def test_propagate_matches_repeated_steps() -> None:
    px, py, pp = propagate_uav(10.0, -5.0, 0.3, 29.0, 0.2, 1.0, 7)
    x, y, p = 10.0, -5.0, 0.3
    for m in range(7):
        x, y, p = (float(v) for v in step_uav(x, y, p, 29.0, 0.2, 1.0))
        assert (px[m], py[m], pp[m]) == pytest.approx((x, y, p))


def test_propagate_broadcasts_candidates() -> None:
    rates = np.linspace(-0.29, 0.29, 9)
    px, _, _ = propagate_uav(np.zeros((2, 1)), 0.0, 0.0, 29.0, rates[None, :], 1.0, 7)
    assert px.shape == (2, 9, 7)


def test_u_max_and_rate_limit() -> None:
    u = UavParams()
    assert u.u_max == pytest.approx(29.0**2 / 100.0)  # u_max = v²/R_min
    assert u.psi_rate_max == pytest.approx(0.29)


def test_target_eq12_and_course_vector() -> None:
    np.testing.assert_allclose(propagate_target([1.0, 2.0], [3.0, -4.0], 0.5), [2.5, 0.0])
    # Eq. 14: θ = 0 east, π/2 north, π west, 3π/2 south; c is [N, E, S, W].
    assert list(course_vector(1.0, 0.0)) == [0, 1, 0, 0]
    assert list(course_vector(0.0, 1.0)) == [1, 0, 0, 0]
    assert list(course_vector(-1.0, 0.0)) == [0, 0, 0, 1]
    assert list(course_vector(0.0, -1.0)) == [0, 0, 1, 0]
    assert list(course_vector(0.0, 0.0)) == [0, 0, 0, 0]
