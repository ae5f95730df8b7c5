"""Guidance Π2: Eq. 49-54, the joint search and the tie-break."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.citymap import Building, CityMap, Intersection, Segment
from planner.config import GuidanceParams, UavParams
from planner.geodesy import GeodeticOrigin
from planner.guidance import _exhaustive, candidate_tables, collision_penalty, plan_guidance
from planner.kinematics import UavState
from planner.visibility import VisibilityModel

UAV = UavParams()
PARAMS = GuidanceParams()


@dataclass(frozen=True)
class Cells:
    """A probability map given cell by cell: prob (k*, P), cell_xy (k*, P, 2)."""

    prob: np.ndarray
    cell_xy: np.ndarray


def open_map(buildings: tuple[Building, ...] = ()) -> CityMap:
    """A straight north-south road of 2 km with no buildings unless given."""
    nodes = tuple(Intersection(i, 0.0, 100.0 * i) for i in range(21))
    segs = tuple(Segment(i, i, i + 1, 20.0) for i in range(20))
    return CityMap.build(buildings, nodes, segs, cell_size=10.0, origin=GeodeticOrigin(0, 0))


def point_mass(xy: list[tuple[float, float]]) -> Cells:
    """All probability at one point per step."""
    return Cells(np.ones((len(xy), 1)), np.array(xy, dtype=float)[:, None, :])


def test_eq54_known_answers() -> None:
    # f(d_min) = ½[1 − tanh(−4)] and f(d_min + Δd) = ½[1 − tanh(4)].
    assert float(collision_penalty(50.0, 50.0, 40.0)) == pytest.approx(0.5 * (1 + math.tanh(4)))
    assert float(collision_penalty(90.0, 50.0, 40.0)) == pytest.approx(0.5 * (1 - math.tanh(4)))
    assert float(collision_penalty(70.0, 50.0, 40.0)) == pytest.approx(0.5)


def test_target_straight_ahead_gives_zero_rate() -> None:
    city = open_map()
    vis = VisibilityModel.for_map(city, sensor_range=400.0)
    # Target 380 m ahead driving north at 15 m/s; only flying straight keeps it within R_C.
    uav = UavState(uav_id=1, x=0.0, y=-380.0, z=100.0, psi=0.0, speed=29.0)
    pred = point_mass([(0.0, 15.0 * m) for m in range(1, 8)])
    res = plan_guidance([uav], pred, vis, uav=UAV, params=PARAMS, dt=1.0)
    assert res.success
    assert res.psi_rates[0] == 0.0
    assert res.costs["visibility"] == 0.0


def test_eq51_counts_lost_probability() -> None:
    # A wall between the UAV and half of the probability: J¹ counts exactly that half.
    wall = Building(np.array([[-100.0, 40.0], [100.0, 40.0], [100.0, 60.0], [-100.0, 60.0]]), 500.0)
    nodes = (Intersection(0, 300.0, -300.0), Intersection(1, 300.0, -200.0))
    city = CityMap.build((wall,), nodes, (Segment(0, 0, 1, 20.0),), cell_size=10.0,
                         origin=GeodeticOrigin(0, 0))
    vis = VisibilityModel.for_map(city, sensor_range=400.0)
    uav = UavState(uav_id=1, x=0.0, y=0.0, z=100.0, psi=math.pi / 2, speed=1e-6)
    pred = Cells(np.full((1, 2), 0.5), np.array([[[0.0, -50.0], [0.0, 150.0]]]))
    t = candidate_tables([uav], pred, vis, uav=UAV, params=PARAMS, dt=1.0)
    np.testing.assert_allclose(t.visibility_loss[0], 0.5)
    # Eq. 52 normalised: ½·k*·(u/u_max)² with u = v·ψ̇.
    frac = np.array(PARAMS.rate_fractions) * 1e-6 / 29.0
    np.testing.assert_allclose(t.control[0], 0.5 * frac**2)


def test_head_on_uavs_separate() -> None:
    city = open_map()
    vis = VisibilityModel.for_map(city, sensor_range=400.0)
    # Two UAVs 380 m apart flying at each other at the same altitude, the target between them.
    a = UavState(uav_id=1, x=-190.0, y=500.0, z=100.0, psi=math.pi / 2, speed=29.0)
    b = UavState(uav_id=2, x=190.0, y=500.0, z=100.0, psi=-math.pi / 2, speed=29.0)
    pred = point_mass([(0.0, 500.0)] * 7)
    res = plan_guidance([a, b], pred, vis, uav=UAV, params=PARAMS, dt=1.0)
    d = np.linalg.norm(res.paths[0] - res.paths[1], axis=-1)
    straight = plan_guidance([a, b], pred, vis, uav=UAV, params=GuidanceParams(w3=0.0), dt=1.0)
    d_straight = np.linalg.norm(straight.paths[0] - straight.paths[1], axis=-1)
    assert d_straight.min() < 50.0  # without the penalty they would pass within d_min
    assert d.min() > 50.0
    assert res.costs["collision"] < 0.1 * PARAMS.w3


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-300, 1300), st.floats(-300, 1300), st.floats(0, 2 * math.pi)),
        min_size=1, max_size=4,
    )
)
def test_no_command_exceeds_u_max(states: list[tuple[float, float, float]]) -> None:
    city = open_map()
    vis = VisibilityModel.for_map(city, sensor_range=400.0)
    uavs = [UavState(uav_id=i, x=x, y=y, z=100.0 + 10 * i, psi=p, speed=29.0)
            for i, (x, y, p) in enumerate(states)]
    pred = point_mass([(0.0, 100.0 + 10.0 * m) for m in range(1, 8)])
    res = plan_guidance(uavs, pred, vis, uav=UAV, params=PARAMS, dt=1.0)
    assert np.all(np.abs(res.psi_rates * 29.0) <= UAV.u_max + 1e-9)
    assert np.all(np.abs(res.psi_rates) <= UAV.psi_rate_max + 1e-12)


def test_exhaustive_search_is_the_true_minimum() -> None:
    city = open_map()
    vis = VisibilityModel.for_map(city, sensor_range=400.0)
    uavs = [UavState(uav_id=i, x=50.0 * i, y=300.0, z=100.0, psi=0.3 * i, speed=29.0)
            for i in range(3)]
    pred = point_mass([(0.0, 200.0 + 5.0 * m) for m in range(1, 8)])
    t = candidate_tables(uavs, pred, vis, uav=UAV, params=PARAMS, dt=1.0)
    best, evaluated = _exhaustive(t, PARAMS)
    assert evaluated == 9**3
    unary = PARAMS.w1 * t.visibility_loss + PARAMS.w2 * t.control + t.tie_break

    def cost(c: tuple[int, int, int]) -> float:
        s = sum(unary[i, c[i]] for i in range(3))
        s += sum(PARAMS.w3 * t.pair_penalty[i, c[i], j, c[j]]
                 for i in range(3) for j in range(3) if i != j)
        return float(s)

    brute = min(np.ndindex(9, 9, 9), key=cost)
    assert cost(tuple(int(v) for v in best)) == pytest.approx(cost(brute))


def test_tie_break_only_when_nothing_is_seen() -> None:
    city = open_map()
    vis = VisibilityModel.for_map(city, sensor_range=400.0)
    far = UavState(uav_id=1, x=0.0, y=2000.0, z=100.0, psi=0.0, speed=29.0)  # flying away
    near = UavState(uav_id=2, x=0.0, y=0.0, z=110.0, psi=0.0, speed=29.0)
    pred = point_mass([(0.0, 100.0)] * 7)
    t = candidate_tables([far, near], pred, vis, uav=UAV, params=PARAMS, dt=1.0)
    assert np.all(t.tie_break[0] > 0) and np.ptp(t.tie_break[0]) > 0
    assert np.all(t.tie_break[1] == 0)
    strict = candidate_tables([far, near], pred, vis, uav=UAV,
                              params=GuidanceParams(tie_break=False), dt=1.0)
    assert np.all(strict.tie_break == 0)
    # Strictly, the far UAV's candidates all cost the same loss and it flies straight on.
    assert np.ptp(strict.visibility_loss[0]) == 0
    res = plan_guidance([far], pred, vis, uav=UAV, params=GuidanceParams(tie_break=False), dt=1.0)
    assert res.psi_rates[0] == 0.0
    res = plan_guidance([far], pred, vis, uav=UAV, params=PARAMS, dt=1.0)
    assert abs(res.psi_rates[0]) == pytest.approx(UAV.psi_rate_max)  # turns back hard
