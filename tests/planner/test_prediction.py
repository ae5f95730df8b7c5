"""Prediction of future target positions (paper section 4): PMFs, election, propagation, maps."""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any

import numpy as np
import pytest
import scipy.stats
from hypothesis import given, settings
from hypothesis import strategies as st

from planner._free_space import FreeSpace
from planner.citymap import DIRECTION_VECTORS, CityMap, Intersection, Segment
from planner.config import (
    INFORMATION_LEVELS,
    CooperativePredictionParams,
    PlannerConfig,
    PredictionParams,
    TargetParams,
    dataclass_from_mapping,
)
from planner.errors import ConfigError
from planner.geodesy import GeodeticOrigin
from planner.mapformat import point_in_polygon
from planner.patterns import PatternAccuracies
from planner.prediction import (
    MANOEUVRE_CARDINAL_SHIFT,
    PredictionError,
    Predictor,
    ProbabilityMap,
    TargetEstimate,
    refine_pmf,
    turn_election,
    turn_pmf_dynamics,
    turn_pmf_road,
    velocity_update,
)

TARGET = TargetParams()  # V1 = 22, V2 = 18, V3 = 4, v_max = 25 m/s
ORIGIN = GeodeticOrigin(40.0, -74.0)
ROAD_LEVELS = ("road", "dynamics", "all")


def _city(
    nodes: list[tuple[float, float]], segs: list[tuple[int, int, bool]], width: float = 20.0
) -> CityMap:
    """A map without buildings: nodes (x, y) m, segments (start, end, oneway), ``width`` m."""
    inter = tuple(Intersection(i, x, y) for i, (x, y) in enumerate(nodes))
    segments = tuple(Segment(k, a, b, width, ow) for k, (a, b, ow) in enumerate(segs))
    return CityMap.build((), inter, segments, cell_size=10.0, origin=ORIGIN)


def _predictor(city: CityMap, **params: Any) -> Predictor:
    return Predictor(city, params=PredictionParams(**params), target=TARGET, dt=1.0)


def _estimate(x: float, y: float, vx: float, vy: float, **kw: float) -> TargetEstimate:
    return TargetEstimate(t=0.0, position=np.array([x, y]), velocity=np.array([vx, vy]), **kw)


# A plus: centre 0 at (0, 0), arms 200 m long to N (1), E (2), S (3), W (4). The east arm is
# one-way towards the centre, so leaving the centre eastwards breaks the traffic rules.
PLUS_NODES = [(0.0, 0.0), (0.0, 200.0), (200.0, 0.0), (0.0, -200.0), (-200.0, 0.0)]
PLUS_ONEWAY_EAST = _city(PLUS_NODES, [(1, 0, False), (2, 0, True), (3, 0, False), (4, 0, False)])
PLUS_TWO_WAY = _city(PLUS_NODES, [(1, 0, False), (2, 0, False), (3, 0, False), (4, 0, False)])
# A T: the north arm is missing.
TEE = _city(PLUS_NODES[:1] + PLUS_NODES[2:], [(1, 0, False), (2, 0, False), (3, 0, False)])
# A corner: south and east arms only.
CORNER = _city(PLUS_NODES[:1] + PLUS_NODES[2:4], [(1, 0, False), (2, 0, False)])
# One straight road, 1000 m, west to east.
STRAIGHT = _city([(0.0, 0.0), (1000.0, 0.0)], [(0, 1, False)])
STRAIGHT_ONEWAY = _city([(0.0, 0.0), (1000.0, 0.0)], [(0, 1, True)])


def _arm_fractions(samples: np.ndarray) -> dict[str, float]:
    """Share of (N, 2) samples on each arm of the plus, more than 20 m from the centre."""
    x, y = samples[:, 0], samples[:, 1]
    n = samples.shape[0]
    return {
        "N": float(np.sum(y > 20.0)) / n,
        "E": float(np.sum(x > 20.0)) / n,
        "S": float(np.sum(y < -20.0)) / n,
        "W": float(np.sum(x < -20.0)) / n,
    }


# --- Eq. 22 and Alg. 2 ---------------------------------------------------------------------------


def test_velocity_update_follows_eq22() -> None:
    north = np.array([0.0, 10.0])
    np.testing.assert_array_equal(velocity_update(0, north), [0.0, 10.0])  # straight
    np.testing.assert_array_equal(velocity_update(1, north), [0.0, -10.0])  # U-turn
    np.testing.assert_array_equal(velocity_update(2, north), [10.0, 0.0])  # right: N -> E
    np.testing.assert_array_equal(velocity_update(3, north), [-10.0, 0.0])  # left: N -> W
    east = np.array([3.0, 0.0])
    np.testing.assert_array_equal(velocity_update(2, east), [0.0, -3.0])  # right: E -> S
    np.testing.assert_array_equal(velocity_update(3, east), [0.0, 3.0])  # left: E -> N
    # Vectorised, one manoeuvre per velocity.
    out = velocity_update(np.array([0, 1, 2, 3]), np.tile(north, (4, 1)))
    np.testing.assert_array_equal(out, [[0, 10], [0, -10], [10, 0], [-10, 0]])


def test_manoeuvre_cardinal_shift_matches_velocity_update() -> None:
    # Straight keeps N, U-turn gives S, right gives E, left gives W.
    np.testing.assert_array_equal(MANOEUVRE_CARDINAL_SHIFT, [0, 2, 1, 3])
    for h in range(4):
        for x in range(4):
            rotated = velocity_update(x, DIRECTION_VECTORS[h])
            expected = DIRECTION_VECTORS[(h + MANOEUVRE_CARDINAL_SHIFT[x]) % 4]
            np.testing.assert_allclose(rotated, expected, atol=1e-12)


@given(st.integers(0, 3), st.floats(-40, 40), st.floats(-40, 40))
def test_velocity_update_keeps_speed(x: int, vx: float, vy: float) -> None:
    v = np.array([vx, vy])
    assert np.isclose(np.linalg.norm(velocity_update(x, v)), np.linalg.norm(v))
    # Two right turns are a U-turn; a right then a left is straight on.
    np.testing.assert_allclose(velocity_update(2, velocity_update(2, v)), velocity_update(1, v))
    np.testing.assert_allclose(velocity_update(3, velocity_update(2, v)), v)


# --- Eq. 24-25 -----------------------------------------------------------------------------------


def test_turn_pmf_road_eq24() -> None:
    np.testing.assert_array_equal(turn_pmf_road(True), [0.25, 0.25, 0.25, 0.25])  # U{0, 3}
    np.testing.assert_array_equal(turn_pmf_road(False), [0.5, 0.5, 0.0, 0.0])  # U{0, 1}
    np.testing.assert_array_equal(turn_pmf_road(np.array([True, False])),
                                  [[0.25] * 4, [0.5, 0.5, 0.0, 0.0]])


# --- Eq. 27-29 -----------------------------------------------------------------------------------

THIRD = 1.0 / 3.0


@pytest.mark.parametrize(
    ("speed", "at_intersection", "expected"),
    [
        # v <= V2: every manoeuvre; numerator [1, 1, 1, 1], denominator 1 + 1 + 2.
        (10.0, True, [0.25, 0.25, 0.25, 0.25]),
        (10.0, False, [0.5, 0.5, 0.0, 0.0]),
        # V2 < v <= V1: no U-turn; numerator [1, 0, 1, 1], denominator 1 + 0 + 2.
        (20.0, True, [THIRD, 0.0, THIRD, THIRD]),
        (20.0, False, [1.0, 0.0, 0.0, 0.0]),
        # v > V1: straight on only.
        (25.0, True, [1.0, 0.0, 0.0, 0.0]),
        (25.0, False, [1.0, 0.0, 0.0, 0.0]),
        # Stopped: counted as V3 = 4 m/s (which, V3 < V2, selects the same indicators).
        (0.0, True, [0.25, 0.25, 0.25, 0.25]),
        # The indicator intervals are closed at V2 and V1.
        (18.0, False, [0.5, 0.5, 0.0, 0.0]),
        (22.0, True, [THIRD, 0.0, THIRD, THIRD]),
        (22.01, True, [1.0, 0.0, 0.0, 0.0]),
    ],
)
def test_turn_pmf_dynamics_eq27(speed: float, at_intersection: bool, expected: list[float]) -> None:
    np.testing.assert_allclose(turn_pmf_dynamics(speed, at_intersection, TARGET), expected)


def test_turn_pmf_dynamics_vectorised() -> None:
    out = turn_pmf_dynamics(np.array([10.0, 20.0, 25.0]), True, TARGET)
    assert out.shape == (3, 4)
    np.testing.assert_allclose(out[1], [THIRD, 0.0, THIRD, THIRD])


@given(st.floats(0.0, 60.0), st.booleans())
def test_turn_pmf_dynamics_is_a_pmf(speed: float, at_intersection: bool) -> None:
    f = turn_pmf_dynamics(speed, at_intersection, TARGET)
    assert np.all(f >= 0.0)
    assert np.isclose(f.sum(), 1.0)
    if not at_intersection:
        assert f[2] == f[3] == 0.0  # no turn between intersections


# --- Eq. 30-32 -----------------------------------------------------------------------------------


def test_refine_pmf_eq30_unit_accuracy() -> None:
    # Uniform, allowed {0, 2}, A = 1, K = 0.95: r = [0, 0.2375, 0, 0.2375].
    f = refine_pmf(np.full(4, 0.25), np.array([True, False, True, False]), 1.0, 0.95)
    np.testing.assert_allclose(f, np.array([0.25, 0.0125, 0.25, 0.0125]) / 0.525)


def test_refine_pmf_eq30_partial_accuracy_and_no_effect() -> None:
    f = np.array([0.5, 0.0, 0.25, 0.25])
    # A = 0.5, K = 0.95, allowed {2, 3}: straight loses 0.5 · 0.5 · 0.95 = 0.2375.
    expected = np.array([0.2625, 0.0, 0.25, 0.25]) / 0.7625
    np.testing.assert_allclose(refine_pmf(f, np.array([False, False, True, True]), 0.5, 0.95),
                               expected)
    np.testing.assert_allclose(refine_pmf(f, np.array([False] * 4), 1.0, 0.95), f)
    np.testing.assert_allclose(refine_pmf(f, np.array([True, False, False, False]), 0.0, 0.95), f)


def test_refine_pmf_rejects_bad_arguments() -> None:
    with pytest.raises(PredictionError, match="accuracy"):
        refine_pmf(np.full(4, 0.25), np.ones(4, bool), 1.5, 0.95)
    with pytest.raises(PredictionError, match="k"):
        refine_pmf(np.full(4, 0.25), np.ones(4, bool), 1.0, 1.0)


# Entries are 0 or at least 1e-6 (subnormal masses underflow to 0 when scaled).
masses = st.one_of(st.just(0.0), st.floats(1e-6, 1.0))
pmfs = st.lists(masses, min_size=4, max_size=4).filter(lambda v: sum(v) > 0.0)


@given(pmfs, st.lists(st.booleans(), min_size=4, max_size=4), st.floats(0.0, 1.0),
       st.floats(0.0, 0.99))
def test_refine_pmf_properties(raw: list[float], mask: list[bool], a: float, k: float) -> None:
    f = np.array(raw) / sum(raw)
    allowed = np.array(mask)
    g = refine_pmf(f, allowed, a, k)
    assert np.all(g >= 0.0)
    assert np.isclose(g.sum(), 1.0)
    assert np.all((g > 0) == (f > 0))  # nothing is reduced to 0 (K < 1)
    assert g[allowed].sum() >= f[allowed].sum() - 1e-12  # allowed mass never shrinks


# --- Alg. 1 --------------------------------------------------------------------------------------


def test_turn_election_alg1() -> None:
    pmf = np.tile([0.25, 0.25, 0.25, 0.25], (6, 1))
    p = np.array([0.0, 0.1, 0.25, 0.6, 0.75, 0.99])
    np.testing.assert_array_equal(turn_election(p, pmf), [0, 0, 1, 2, 3, 3])
    # Zero-mass manoeuvres are never elected, also where the CDF rounds below one.
    # 0.7 + 0.2 + 0.1 sums to 1 − 2⁻⁵³ in floating point.
    pmf = np.array([[0.0, 0.5, 0.5, 0.0], [0.0, 0.0, 1.0, 0.0], [0.7, 0.2, 0.1, 0.0]])
    p = np.array([0.0, 0.3, np.nextafter(1.0, 0.0)])
    np.testing.assert_array_equal(turn_election(p, pmf), [1, 2, 2])


@given(pmfs, st.floats(0.0, 1.0, exclude_max=True))
def test_turn_election_elects_only_possible_manoeuvres(raw: list[float], p: float) -> None:
    f = np.array(raw) / sum(raw)
    x = int(turn_election(np.array([p]), f[None, :])[0])
    assert f[x] > 0.0


def test_turn_election_frequencies_match_the_pmf() -> None:
    f = np.array([0.5, 0.1, 0.3, 0.1])
    n = 40_000
    x = turn_election(np.random.default_rng(3).random(n), np.tile(f, (n, 1)))
    freq = np.bincount(x, minlength=4) / n
    np.testing.assert_allclose(freq, f, atol=4 * np.sqrt(0.25 / n))


# --- Propagation on small maps: known answers ----------------------------------------------------


@pytest.mark.parametrize("level", ROAD_LEVELS)
def test_straight_two_way_road_moves_speed_times_dt(level: str) -> None:
    pred = _predictor(STRAIGHT, n_sim=200)
    m = pred.predict(_estimate(300.0, 0.0, 10.0, 0.0), np.random.default_rng(0), level=level)
    x = m.samples[..., 0]
    # Every step covers 10 m, forwards or, after a mid-block U-turn, backwards.
    np.testing.assert_allclose(np.abs(np.diff(x, axis=0)), 10.0, atol=1e-9)
    np.testing.assert_allclose(np.abs(x[0] - 300.0), 10.0, atol=1e-9)
    # The lateral place is kept and lies within the 20 m road width.
    y = m.samples[..., 1]
    assert np.all(y == y[0]) and np.all(np.abs(y) <= 10.0)
    assert np.std(y[0]) > 3.0  # spread across the road, not on the centreline


def test_straight_road_without_uturns_is_exact() -> None:
    pred = _predictor(STRAIGHT, n_sim=50, midblock_uturn_prob=0.0)
    m = pred.predict(_estimate(300.0, 3.0, 10.0, 0.0), np.random.default_rng(1), level="road")
    expected = 300.0 + 10.0 * np.arange(1, 8)
    np.testing.assert_allclose(m.samples[..., 0], np.tile(expected[:, None], (1, 50)))
    # Westbound target: samples move west.
    m = pred.predict(_estimate(300.0, 0.0, -10.0, 0.0), np.random.default_rng(1), level="road")
    np.testing.assert_allclose(m.samples[-1, :, 0], 230.0)


def test_samples_at_the_road_edge_go_to_the_nearest_road_cell() -> None:
    # A 26 m road on 10 m cells: road cells span |y| < 10 (centres within 13 m of the
    # centreline), the samples |y| <= 13; those beyond 10 m lie in a non-road cell.
    wide = _city([(0.0, 0.0), (1000.0, 0.0)], [(0, 1, False)], width=26.0)
    pred = _predictor(wide, n_sim=500)
    m = pred.predict(_estimate(300.0, 0.0, 10.0, 0.0), np.random.default_rng(3), level="road")
    assert np.any(np.abs(m.samples[..., 1]) > 10.0)
    assert np.all(wide.cells.is_road[m.cells[m.cells >= 0]])
    np.testing.assert_allclose(m.prob.sum(axis=1), 1.0)


def test_slow_and_stopped_targets_drive_at_v3() -> None:
    pred = _predictor(STRAIGHT, n_sim=400, midblock_uturn_prob=0.0)
    m = pred.predict(_estimate(300.0, 0.0, 1.0, 0.0), np.random.default_rng(2), level="dynamics")
    np.testing.assert_allclose(m.samples[-1, :, 0], 300.0 + 4.0 * 7)  # V3 = 4 m/s, eastwards
    # Stopped: each sample picks its direction, about half each way, still at V3.
    m = pred.predict(_estimate(300.0, 0.0, 0.0, 0.0), np.random.default_rng(2), level="dynamics")
    end = m.samples[-1, :, 0]
    assert np.all(np.isclose(end, 328.0) | np.isclose(end, 272.0))
    assert 0.4 < np.mean(end > 300.0) < 0.6


def test_position_sigma_spreads_samples_along_the_road() -> None:
    pred = _predictor(STRAIGHT, n_sim=4000, midblock_uturn_prob=0.0)
    m = pred.predict(_estimate(300.0, 0.0, 10.0, 0.0, position_sigma=5.0),
                     np.random.default_rng(4), level="road")
    offset = m.samples[0, :, 0] - 310.0
    assert abs(np.mean(offset)) < 0.3
    assert abs(np.std(offset) - 5.0) < 0.3


def test_leftover_distance_is_carried_round_a_corner() -> None:
    # Northbound, 15 m before the corner at 10 m/s: step 2 ends 5 m past it, east (right)
    # or back south (U-turn); straight and left have no exit.
    pred = _predictor(CORNER, n_sim=2000, midblock_uturn_prob=0.0)
    m = pred.predict(_estimate(0.0, -15.0, 0.0, 10.0), np.random.default_rng(5), level="dynamics")
    x, y = m.samples[1, :, 0], m.samples[1, :, 1]
    east = np.isclose(x, 5.0) & (np.abs(y) <= 10.0)
    south = np.isclose(y, -5.0) & (np.abs(x) <= 10.0)
    assert np.all(east | south)
    assert abs(np.mean(east) - 0.5) < 0.05  # Eq. 27 at 10 m/s renormalised over two exits


def test_no_midblock_uturn_within_the_intersection_radius() -> None:
    # 5 m before the centre (intersection radius 10 m), even a certain mid-block U-turn is
    # not drawn: the sample reaches the centre and takes one of its four exits, 5 m on.
    pred = _predictor(PLUS_TWO_WAY, n_sim=400, midblock_uturn_prob=1.0)
    m = pred.predict(_estimate(0.0, -5.0, 0.0, 10.0), np.random.default_rng(5), level="road")
    x, y = m.samples[0, :, 0], m.samples[0, :, 1]
    five_on = np.isclose(np.abs(x), 5.0) | np.isclose(np.abs(y), 5.0)
    assert np.all(five_on & (np.minimum(np.abs(x), np.abs(y)) <= 10.0))
    frac = np.mean(np.isclose(x, 5.0)), np.mean(np.isclose(y, 5.0))
    assert all(0.15 < f < 0.35 for f in frac)


def test_fallback_to_existing_exits_when_dynamics_forbid_them_all() -> None:
    # At 25 m/s (> V1) Eq. 27 allows only straight on, which the corner does not have: the
    # existing exits (right, U-turn) share the mass. Step 2 ends 20 m past the corner.
    pred = _predictor(CORNER, n_sim=2000, midblock_uturn_prob=0.0)
    m = pred.predict(_estimate(0.0, -30.0, 0.0, 25.0), np.random.default_rng(6), level="dynamics")
    x, y = m.samples[1, :, 0], m.samples[1, :, 1]
    east = np.isclose(x, 20.0) & (np.abs(y) <= 10.0)
    south = np.isclose(y, -20.0) & (np.abs(x) <= 10.0)
    assert np.all(east | south)
    assert 0.45 < np.mean(east) < 0.55


def test_tee_at_20_mps_turns_right_or_left_never_back() -> None:
    # Eq. 27 at 20 m/s: [1/3, 0, 1/3, 1/3]; no north exit, so right and left get 1/2 each.
    pred = _predictor(TEE, n_sim=4000)
    m = pred.predict(_estimate(0.0, -45.0, 0.0, 20.0), np.random.default_rng(7), level="dynamics")
    frac = _arm_fractions(m.samples[-1])
    assert frac["S"] == 0.0 and frac["N"] == 0.0
    assert abs(frac["E"] - 0.5) < 0.03 and abs(frac["W"] - 0.5) < 0.03


def test_plus_at_20_mps_by_dynamics() -> None:
    # Through the centre at 20 m/s: straight, right and left 1/3 each (Eq. 27), no U-turn.
    pred = _predictor(PLUS_TWO_WAY, n_sim=6000)
    m = pred.predict(_estimate(0.0, -45.0, 0.0, 20.0), np.random.default_rng(8), level="dynamics")
    frac = _arm_fractions(m.samples[-1])
    assert frac["S"] == 0.0
    for arm in "NEW":
        assert abs(frac[arm] - THIRD) < 0.03
    # Above V1 straight on only.
    m = pred.predict(_estimate(0.0, -45.0, 0.0, 24.0), np.random.default_rng(8), level="dynamics")
    assert _arm_fractions(m.samples[-1])["N"] == 1.0


def test_snap_uses_the_velocity_near_an_intersection() -> None:
    # Inside the centre, 2 m from the north arm's centreline and 3 m from the east arm's,
    # moving east: the east arm, not the nearer north arm.
    pred = _predictor(PLUS_TWO_WAY, n_sim=100, midblock_uturn_prob=0.0)
    m = pred.predict(_estimate(2.0, 3.0, 10.0, 0.0), np.random.default_rng(9), level="road")
    np.testing.assert_allclose(m.samples[0, :, 0], 12.0)
    assert np.all(np.abs(m.samples[0, :, 1]) <= 10.0)
    # Mid-block the nearest segment wins whatever the velocity says.
    m = pred.predict(_estimate(4.0, 100.0, 10.0, 0.0), np.random.default_rng(9), level="road")
    assert np.all(np.abs(m.samples[:, :, 0]) <= 10.0)


# --- Behavioural patterns ------------------------------------------------------------------------

THROUGH_CENTRE = _estimate(0.0, -25.0, 0.0, 10.0)  # 45 m past the centre after 7 steps


def test_traffic_rules_take_mass_off_a_forbidden_exit() -> None:
    pred = _predictor(PLUS_ONEWAY_EAST, n_sim=4000, midblock_uturn_prob=0.0)
    road = _arm_fractions(pred.predict(THROUGH_CENTRE, np.random.default_rng(10),
                                       level="road").samples[-1])
    acc = PatternAccuracies(traffic_rules=1.0)
    rules = _arm_fractions(pred.predict(THROUGH_CENTRE, np.random.default_rng(10), level="all",
                                        accuracies=acc).samples[-1])
    # road ignores one-way flags: 1/4 each.
    assert abs(road["E"] - 0.25) < 0.03
    # Eq. 30-32 with A = 1, K = 0.95: east 0.0125 / 0.7625 = 0.016, the others 0.328.
    assert abs(rules["E"] - 0.0125 / 0.7625) < 0.01
    for arm in "NSW":
        assert abs(rules[arm] - 0.25 / 0.7625) < 0.03


def test_traffic_rules_suppress_midblock_uturns_on_a_one_way() -> None:
    pred = _predictor(STRAIGHT_ONEWAY, n_sim=4000, midblock_uturn_prob=0.5)
    est = _estimate(300.0, 0.0, 10.0, 0.0)
    road = pred.predict(est, np.random.default_rng(11), level="road")
    rules = pred.predict(est, np.random.default_rng(11), level="all",
                         accuracies=PatternAccuracies(traffic_rules=1.0))
    back_road = np.mean(np.isclose(road.samples[0, :, 0], 290.0))
    back_rules = np.mean(np.isclose(rules.samples[0, :, 0], 290.0))
    assert abs(back_road - 0.5) < 0.03
    assert abs(back_rules - 0.025 / 0.525) < 0.015  # 0.5 · 0.05 / (0.5 + 0.025)


def test_shortest_path_pattern_avoids_turning_back() -> None:
    pred = _predictor(PLUS_TWO_WAY, n_sim=4000, midblock_uturn_prob=0.0)
    south = 3  # node row of p_T(0); road distance grows along N, E, W from the centre
    acc = PatternAccuracies(shortest_path=1.0, origin_node=south)
    frac = _arm_fractions(pred.predict(THROUGH_CENTRE, np.random.default_rng(12), level="all",
                                       accuracies=acc).samples[-1])
    assert abs(frac["S"] - 0.0125 / 0.7625) < 0.01
    # Without an origin node the pattern cannot be applied: dynamics alone, 1/4 each.
    frac = _arm_fractions(pred.predict(THROUGH_CENTRE, np.random.default_rng(12), level="all",
                                       accuracies=PatternAccuracies(shortest_path=1.0))
                          .samples[-1])
    assert abs(frac["S"] - 0.25) < 0.03


@pytest.mark.parametrize(
    ("acc", "expected"),
    [
        # Decelerating, slowing: turns allowed -> [0.0125, 0.0125, 0.25, 0.25] / 0.525.
        (PatternAccuracies(decelerating=1.0, slowing_down=True),
         {"N": 0.0125 / 0.525, "S": 0.0125 / 0.525, "E": 0.25 / 0.525, "W": 0.25 / 0.525}),
        # Decelerating pattern, not slowing: straight on -> [0.25, 3 x 0.0125] / 0.2875.
        (PatternAccuracies(decelerating=1.0, slowing_down=False),
         {"N": 0.25 / 0.2875, "S": 0.0125 / 0.2875, "E": 0.0125 / 0.2875, "W": 0.0125 / 0.2875}),
        # High turning ratio: turns allowed.
        (PatternAccuracies(high_turn_ratio=1.0),
         {"N": 0.0125 / 0.525, "S": 0.0125 / 0.525, "E": 0.25 / 0.525, "W": 0.25 / 0.525}),
        # Accuracy 0 is no pattern: dynamics, 1/4 each.
        (PatternAccuracies(high_turn_ratio=0.0), {"N": 0.25, "S": 0.25, "E": 0.25, "W": 0.25}),
    ],
)
def test_turn_patterns_at_an_intersection(acc: PatternAccuracies,
                                          expected: dict[str, float]) -> None:
    pred = _predictor(PLUS_TWO_WAY, n_sim=4000, midblock_uturn_prob=0.0)
    m = pred.predict(THROUGH_CENTRE, np.random.default_rng(13), level="all", accuracies=acc)
    frac = _arm_fractions(m.samples[-1])
    for arm, p in expected.items():
        assert abs(frac[arm] - p) < 0.03, (arm, frac)


def test_patterns_only_act_at_level_all() -> None:
    pred = _predictor(PLUS_ONEWAY_EAST, n_sim=300)
    acc = PatternAccuracies(traffic_rules=1.0, high_turn_ratio=1.0)
    a = pred.predict(THROUGH_CENTRE, np.random.default_rng(14), level="dynamics", accuracies=acc)
    b = pred.predict(THROUGH_CENTRE, np.random.default_rng(14), level="dynamics")
    np.testing.assert_array_equal(a.samples, b.samples)
    c = pred.predict(THROUGH_CENTRE, np.random.default_rng(14), level="all", accuracies=acc)
    assert not np.array_equal(a.samples, c.samples)


# --- The cooperative mode's refinements (ours) ------------------------------------------------


def _braking_predictor(city: CityMap, **coop: Any) -> Predictor:
    return Predictor(city, params=PredictionParams(n_sim=6000, midblock_uturn_prob=0.0),
                     target=TARGET, dt=1.0, cooperative=CooperativePredictionParams(**coop))


def _along(samples: np.ndarray) -> dict[str, np.ndarray]:
    """Distance from the plus's centre of the samples on each arm (beyond 20 m), m."""
    x, y = samples[:, 0], samples[:, 1]
    return {"N": y[y > 20.0], "S": -y[y < -20.0], "E": x[x > 20.0], "W": -x[x < -20.0]}


@pytest.mark.parametrize(
    ("distance", "expected"),
    [
        # 24 m/s, 10 m before the node: v_arr² = 576 − 2·3·10 = 516, 22.7 m/s > V1: straight.
        (10.0, {"N": 1.0, "E": 0.0, "W": 0.0, "S": 0.0}),
        # 20 m: v_arr² = 456, 21.4 m/s in (V2, V1]: straight, right, left 1/3 each (Eq. 27).
        (20.0, {"N": THIRD, "E": THIRD, "W": THIRD, "S": 0.0}),
        # 50 m: v_arr² = 276, 16.6 m/s <= V2: all four 1/4.
        (50.0, {"N": 0.25, "E": 0.25, "W": 0.25, "S": 0.25}),
    ],
)
def test_braking_evaluates_eq27_at_the_slowest_reachable_arrival_speed(
    distance: float, expected: dict[str, float]
) -> None:
    pred = _braking_predictor(PLUS_TWO_WAY)
    m = pred.predict(_estimate(0.0, -distance, 0.0, 24.0), np.random.default_rng(21),
                     level="dynamics")
    frac = _arm_fractions(m.samples[-1])
    for arm, p in expected.items():
        assert abs(frac[arm] - p) < 0.03, (arm, frac)
    # Without braking (the paper's model) 24 m/s > V1 goes straight on from anywhere.
    paper = _predictor(PLUS_TWO_WAY, n_sim=500, midblock_uturn_prob=0.0)
    m = paper.predict(_estimate(0.0, -distance, 0.0, 24.0), np.random.default_rng(21),
                      level="dynamics")
    assert _arm_fractions(m.samples[-1])["N"] == 1.0


def test_braking_sets_turning_samples_back_by_the_speed_they_shed() -> None:
    # 24 m/s, 50 m before the centre; after 4 s, 46 m past it. A turn brakes to V1 = 22 and
    # back: (24 − 22)²/3 = 4/3 m lost; a U-turn to V2 = 18: (24 − 18)²/3 = 12 m lost.
    pred = _braking_predictor(PLUS_TWO_WAY)
    m = pred.predict(_estimate(0.0, -50.0, 0.0, 24.0), np.random.default_rng(22),
                     level="dynamics")
    along = _along(m.samples[3])
    np.testing.assert_allclose(along["N"], 46.0)
    np.testing.assert_allclose(along["E"], 46.0 - 4.0 / 3.0)
    np.testing.assert_allclose(along["W"], 46.0 - 4.0 / 3.0)
    np.testing.assert_allclose(along["S"], 46.0 - 12.0)


# Two pluses 100 m apart on a north-south road: A at (0, 0), B at (0, 100).
TWO_PLUSES = _city(
    [(0.0, 0.0), (0.0, 100.0), (0.0, -200.0), (200.0, 0.0), (-200.0, 0.0), (0.0, 300.0),
     (200.0, 100.0), (-200.0, 100.0)],
    [(0, 1, False), (2, 0, False), (3, 0, False), (4, 0, False), (1, 5, False), (1, 6, False),
     (1, 7, False)],
)


def test_braking_gives_the_next_node_the_whole_block_to_brake_in() -> None:
    # 24 m/s, 10 m before A: straight on through A (as above V1). B is 100 m further: braking
    # there from 24 m/s would stop (576 − 2·3·100 < 0), so all four manoeuvres, 1/4 each. After
    # 7 s, 168 m driven: 58 m past B, a turn 4/3 m less, a U-turn 12 m less (46 m south of B).
    pred = _braking_predictor(TWO_PLUSES)
    m = pred.predict(_estimate(0.0, -10.0, 0.0, 24.0), np.random.default_rng(23),
                     level="dynamics")
    x, y = m.samples[-1, :, 0], m.samples[-1, :, 1]
    north, south = np.isclose(y, 158.0), np.isclose(y, 54.0)
    east, west = np.isclose(x, 58.0 - 4.0 / 3.0), np.isclose(x, -(58.0 - 4.0 / 3.0))
    assert np.all(north | south | east | west)
    for arm in (north, south, east, west):
        assert abs(float(np.mean(arm)) - 0.25) < 0.03


def test_cooperative_pattern_weights_scale_the_accuracies() -> None:
    acc = PatternAccuracies(high_turn_ratio=1.0)
    off = _braking_predictor(PLUS_TWO_WAY, braking=False, high_turn_ratio_weight=0.0)
    plain = _predictor(PLUS_TWO_WAY, n_sim=6000, midblock_uturn_prob=0.0)
    a = off.predict(THROUGH_CENTRE, np.random.default_rng(24), level="all", accuracies=acc)
    b = plain.predict(THROUGH_CENTRE, np.random.default_rng(24), level="all")
    np.testing.assert_array_equal(a.samples, b.samples)
    # Weight 1 without braking is the paper's model, bit for bit.
    same = _braking_predictor(PLUS_TWO_WAY, braking=False)
    c = same.predict(THROUGH_CENTRE, np.random.default_rng(24), level="all", accuracies=acc)
    d = plain.predict(THROUGH_CENTRE, np.random.default_rng(24), level="all", accuracies=acc)
    np.testing.assert_array_equal(c.samples, d.samples)


@pytest.mark.parametrize(
    ("distance", "straight"),
    [
        # 24 m/s: braking distance to V1 (576 − 484)/6 = 15.3 m, + 24 m for one step = 39.3 m.
        # 30 m before the node (v_arr² = 396, 19.9 m/s: S, R, L 1/3 each before the pattern):
        # "not slowing, so straight" applies: [1/3, 0, 1/3·0.05, 1/3·0.05] / 0.3667.
        (30.0, (1.0 / 3.0) / (1.0 / 3.0 + 2.0 / 3.0 * 0.05)),
        # 45 m before (v_arr² = 306, 17.5 m/s: all four 1/4): beyond its range, no refinement.
        (45.0, 0.25),
    ],
)
def test_decelerating_ahead_speaks_only_within_braking_distance(
    distance: float, straight: float
) -> None:
    pred = _braking_predictor(PLUS_TWO_WAY, decelerating_ahead=True)
    acc = PatternAccuracies(decelerating=1.0, slowing_down=False)
    m = pred.predict(_estimate(0.0, -distance, 0.0, 24.0), np.random.default_rng(25),
                     level="all", accuracies=acc)
    assert abs(_arm_fractions(m.samples[-1])["N"] - straight) < 0.03


@pytest.mark.parametrize("name", ["traffic_rules_weight", "shortest_path_weight",
                                  "decelerating_weight", "high_turn_ratio_weight"])
def test_cooperative_prediction_weights_are_validated(name: str) -> None:
    for bad in (-0.1, float("nan"), 1.5):
        with pytest.raises(ConfigError, match=f"prediction.cooperative.{name}"):
            PlannerConfig(prediction=PredictionParams(
                cooperative=CooperativePredictionParams(**{name: bad})))


# --- The Table 1 city: maps and invariants -------------------------------------------------------


@pytest.fixture(scope="module")
def table1_predictor(table1_city: CityMap) -> Predictor:
    return Predictor(table1_city, params=PredictionParams(), target=TARGET, dt=1.0)


@st.composite
def road_estimates(draw: st.DrawFn, city: CityMap) -> TargetEstimate:
    """An estimate somewhere on a road of ``city``, moving along or across it."""
    roads = city.roads
    k = draw(st.integers(0, len(roads.segments) - 1))
    a, b = roads.node_xy[roads.seg_nodes[k]]
    frac = draw(st.floats(0.0, 1.0))
    along = (b - a) / np.linalg.norm(b - a)
    side = draw(st.floats(-9.0, 9.0))
    pos = a + frac * (b - a) + side * np.array([-along[1], along[0]])
    speed = draw(st.floats(0.0, 30.0))
    angle = draw(st.floats(0.0, 2 * np.pi))
    return TargetEstimate(
        t=0.0, position=pos, velocity=speed * np.array([np.cos(angle), np.sin(angle)]),
        position_sigma=draw(st.floats(0.0, 20.0)), lost_for=draw(st.sampled_from([0.0, 3.0])),
    )


accuracies = st.builds(
    PatternAccuracies,
    traffic_rules=st.floats(0.0, 1.0), shortest_path=st.floats(0.0, 1.0),
    decelerating=st.floats(0.0, 1.0), high_turn_ratio=st.floats(0.0, 1.0),
    slowing_down=st.booleans(), origin_node=st.one_of(st.none(), st.integers(0, 120)),
)


def _check_map_structure(m: ProbabilityMap, city: CityMap, n_sim: int) -> None:
    k = m.samples.shape[0]
    assert m.samples.shape == (k, n_sim, 2)
    assert m.cells.shape == m.prob.shape == m.cell_xy.shape[:2]
    np.testing.assert_allclose(m.prob.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    pad = m.cells < 0
    assert np.all(m.prob[pad] == 0.0) and np.all(m.prob[~pad] > 0.0)
    for row in range(k):
        real = m.cells[row][~pad[row]]
        assert np.all(np.diff(real) > 0)  # unique, ascending
        assert np.all(pad[row][real.size:])  # padding only at the end
        np.testing.assert_array_equal(m.cell_xy[row][~pad[row]], city.cells.centres[real])
    assert np.all(np.isfinite(m.cell_xy))


def test_probability_map_counts_samples_per_cell(table1_predictor: Predictor,
                                                 table1_city: CityMap) -> None:
    est = _estimate(502.0, 430.0, 0.0, 12.0, position_sigma=3.0)
    m = table1_predictor.predict(est, np.random.default_rng(20), level="none")
    road = table1_city.cells.road_cells
    for row in range(m.horizon):
        # Each sample counts in its closest road cell (section 4, after Eq. 20).
        held = table1_city.cells.cell_of(m.samples[row])
        centres = table1_city.cells.centres
        cells = table1_predictor._nearest_road_cell[held]
        d = np.linalg.norm(centres[held][:, None, :] - centres[road][None, :, :], axis=2)
        np.testing.assert_allclose(np.linalg.norm(centres[held] - centres[cells], axis=1),
                                   d.min(axis=1), atol=1e-9)  # a closest one, among ties
        counts = np.bincount(cells, minlength=table1_city.cells.n_cells)
        real = m.cells[row][m.cells[row] >= 0]
        np.testing.assert_array_equal(np.flatnonzero(counts), real)
        np.testing.assert_allclose(m.prob[row][: real.size], counts[real] / 100)


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_every_step_sums_to_one_and_road_samples_sit_on_road_cells(
    table1_predictor: Predictor, table1_city: CityMap, data: st.DataObject
) -> None:
    est = data.draw(road_estimates(table1_city))
    level = data.draw(st.sampled_from(INFORMATION_LEVELS))
    acc = data.draw(accuracies)
    seed = data.draw(st.integers(0, 2**32 - 1))
    m = table1_predictor.predict(est, np.random.default_rng(seed), accuracies=acc, level=level)
    assert m.level == level and m.horizon == 7
    _check_map_structure(m, table1_city, 100)
    # Every level's samples go to road cells, none's too (section 4, after Eq. 20).
    assert np.all(table1_city.cells.is_road[m.cells[m.cells >= 0]])
    if level != "none":
        # Every sample is on a road: within half the width of a centreline.
        dist = table1_city.roads.point_to_segment_distance(m.samples.reshape(-1, 2))
        assert np.all(dist.min(axis=1) <= 10.0 + 1e-9)


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_none_samples_avoid_buildings_and_stay_within_the_radius(
    table1_predictor: Predictor, table1_city: CityMap, data: st.DataObject
) -> None:
    est = data.draw(road_estimates(table1_city))
    seed = data.draw(st.integers(0, 2**32 - 1))
    m = table1_predictor.predict(est, np.random.default_rng(seed), level="none")
    pts = m.samples.reshape(-1, 2)
    for b in table1_city.buildings:
        assert not point_in_polygon(pts, b.footprint).any()
    x0, y0, x1, y1 = table1_city.extent
    assert np.all((pts[:, 0] >= x0) & (pts[:, 0] < x1) & (pts[:, 1] >= y0) & (pts[:, 1] < y1))
    radius = TARGET.v_max * (np.arange(1, 8) + est.lost_for)  # dt = 1 s
    dist = np.linalg.norm(m.samples - est.position, axis=2)
    assert np.all(dist <= radius[:, None] + 1e-9)


def test_none_samples_fill_the_disk(table1_predictor: Predictor) -> None:
    # Uniform over the disk (Eq. 19-20): about half the samples beyond r / sqrt(2).
    pred = Predictor(table1_predictor.city, params=PredictionParams(n_sim=4000), target=TARGET,
                     dt=1.0)
    est = _estimate(500.0, 500.0, 0.0, 0.0)  # an intersection; buildings at >= 14 m
    m = pred.predict(est, np.random.default_rng(21), level="none")
    dist = np.linalg.norm(m.samples[0] - est.position, axis=1)
    assert dist.max() <= 25.0
    assert 0.3 < np.mean(dist > 25.0 / np.sqrt(2.0)) < 0.6  # fewer: buildings cut the rim


def _spread(samples: np.ndarray) -> float:
    """RMS distance of (N, 2) samples from their centroid, m."""
    return float(np.sqrt(np.mean(np.sum((samples - samples.mean(axis=0)) ** 2, axis=1))))


@pytest.mark.parametrize("level", INFORMATION_LEVELS)
def test_lost_target_window_widens(table1_predictor: Predictor, level: str) -> None:
    tracked = _estimate(500.0, 430.0, 0.0, 10.0)
    lost = dataclasses.replace(tracked, lost_for=10.0)
    spreads = []
    for est in (tracked, lost):
        m = table1_predictor.predict(est, np.random.default_rng(22), level=level)
        spreads.append((_spread(m.samples[0]), _spread(m.samples[-1]),
                        np.count_nonzero(m.cells[-1] >= 0)))
    (first0, last0, cells0), (first10, last10, cells10) = spreads
    assert first10 > first0 and last10 > last0
    assert cells10 > cells0


def test_lost_target_propagates_the_extra_steps() -> None:
    # 10 s lost at 10 m/s on a straight road without U-turns: step 1 is 110 m on.
    pred = _predictor(STRAIGHT, n_sim=20, midblock_uturn_prob=0.0)
    est = _estimate(300.0, 0.0, 10.0, 0.0, lost_for=10.0)
    m = pred.predict(est, np.random.default_rng(23), level="road")
    np.testing.assert_allclose(m.samples[:, :, 0], np.tile((410.0 + 10.0 * np.arange(7))[:, None],
                                                           (1, 20)))


@pytest.mark.parametrize("level", INFORMATION_LEVELS)
def test_deterministic_given_the_rng_state(table1_predictor: Predictor, level: str) -> None:
    est = _estimate(502.0, 430.0, 3.0, 15.0, position_sigma=4.0, lost_for=2.0)
    acc = PatternAccuracies(traffic_rules=0.8, shortest_path=1.0, decelerating=0.6,
                            high_turn_ratio=0.3, slowing_down=True, origin_node=5)
    a = table1_predictor.predict(est, np.random.default_rng(24), accuracies=acc, level=level)
    b = table1_predictor.predict(est, np.random.default_rng(24), accuracies=acc, level=level)
    for name in ("samples", "cells", "prob", "cell_xy"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    c = table1_predictor.predict(est, np.random.default_rng(25), accuracies=acc, level=level)
    assert not np.array_equal(a.samples, c.samples)


@pytest.mark.parametrize(("level", "acc"), [
    ("road", PatternAccuracies()),
    ("dynamics", PatternAccuracies()),
    ("all", PatternAccuracies(decelerating=0.7, high_turn_ratio=0.9, slowing_down=True)),
    ("all", PatternAccuracies(traffic_rules=0.9, shortest_path=1.0, origin_node=5)),
])
def test_drive_step_is_the_three_step_phases_bit_for_bit(
    table1_predictor: Predictor, level: str, acc: PatternAccuracies
) -> None:
    # The fused step (mid-block draw, drive, crossings) against the three calls it stands
    # for, from the same states and generator: the same states and the same draws after it.
    pred = table1_predictor
    for speed in (5.0, 12.0, 19.0, 24.0):  # the Eq. 28 classes and a pattern-free context
        ctx = pred._context(level, acc, speed)
        if level == "all" and acc.traffic_rules and speed <= TARGET.v2:
            assert ctx.mid_uniform is None  # the gathered bounds are exercised too
        full = pred._full_tables()
        rng = np.random.default_rng(int(speed))
        n = 400
        d = rng.integers(0, full.d_length.size, n)
        d = d[full.d_length[d] > 0.0]
        length = np.asarray(full.d_length[d], dtype=float)
        s = rng.uniform(0.0, 1.0, d.size) * length
        ds = np.full(d.size, speed)
        states = [(d.copy(), s.copy(), length.copy()), (d.copy(), s.copy(), length.copy())]
        gens = [np.random.default_rng(7), np.random.default_rng(7)]
        for _ in range(12):
            d1, s1, l1 = states[0]
            ctx.drive_step(d1, s1, l1, ds, gens[0])
            d2, s2, l2 = states[1]
            ctx.midblock_manoeuvre(d2, s2, l2, gens[1])
            s2 += ds
            ctx.cross_intersections(d2, s2, l2, gens[1])
            for a, b in zip(states[0], states[1], strict=True):
                assert np.array_equal(a, b)
            assert gens[0].bit_generator.state == gens[1].bit_generator.state
        assert not np.array_equal(states[0][0], d)  # samples did turn and cross


def test_default_level_comes_from_params(table1_city: CityMap) -> None:
    pred = Predictor(table1_city, params=PredictionParams(level="road"), target=TARGET, dt=1.0)
    m = pred.predict(_estimate(500.0, 430.0, 0.0, 10.0), np.random.default_rng(0))
    assert m.level == "road"


# --- Carrying samples while the target is lost (LostCarry) --------------------------------------


def _lost_chain(pred: Predictor, est: TargetEstimate, steps: int, seed: int, *,
                level: str, acc: PatternAccuracies | None = None) -> list[ProbabilityMap]:
    """``steps`` predictions of one loss, each given the previous one's carry."""
    rng = np.random.default_rng(seed)
    maps: list[ProbabilityMap] = []
    for j in range(steps):
        lost = dataclasses.replace(est, lost_for=est.lost_for + j * pred.dt)
        maps.append(pred.predict(lost, rng, accuracies=acc, level=level,
                                 carry=maps[-1].carry if maps else None))
    return maps


@pytest.fixture(scope="module")
def carrying(table1_city: CityMap) -> Predictor:
    """Carries from the first lost step on."""
    return Predictor(table1_city, params=PredictionParams(carry_after=0.0), target=TARGET,
                     dt=1.0)


ALL_ACC = PatternAccuracies(traffic_rules=0.8, shortest_path=1.0, decelerating=0.6,
                            high_turn_ratio=0.3, slowing_down=True, origin_node=5)


@pytest.mark.parametrize("level", INFORMATION_LEVELS)
def test_a_carried_prediction_keeps_the_previous_steps_2_to_k(
    carrying: Predictor, level: str
) -> None:
    est = _estimate(502.0, 430.0, 3.0, 15.0, position_sigma=4.0)
    maps = _lost_chain(carrying, est, 5, 30, level=level, acc=ALL_ACC)
    for before, after in itertools.pairwise(maps):
        np.testing.assert_array_equal(after.samples[:-1], before.samples[1:])
        assert not np.array_equal(after.samples[-1], before.samples[-1])
        assert after.carry is not None and after.carry.lost_for == before.carry.lost_for + 1.0
        road = after.carry.road
        assert (road is None) == (level == "none")
        assert road is None or not (road.d.flags.writeable or road.s.flags.writeable)


@pytest.mark.parametrize("level", INFORMATION_LEVELS)
def test_a_carried_step_has_the_distribution_of_fresh_draws(
    table1_city: CityMap, level: str
) -> None:
    # The last step of a prediction 4 s into a loss, continued from the three before it,
    # against the same step drawn afresh: the distance from the estimate has the same
    # distribution (two-sample Kolmogorov-Smirnov). A continuation one propagation step off
    # (10 m at 10 m/s) or a disk of the next step's radius is told apart.
    pred = Predictor(table1_city, params=PredictionParams(n_sim=4000, carry_after=0.0),
                     target=TARGET, dt=1.0)
    est = _estimate(502.0, 430.0, 0.0, 10.0, position_sigma=3.0)

    def distance(m: ProbabilityMap) -> np.ndarray:
        return np.hypot(*(m.samples[-1] - est.position).T)

    # Seeds 41/42: on the city of F_b read as 80 % of the side, the earlier pair 31/32 drew a
    # p-value of 3e-4 at level none (twelve other pairs: 0.09 to 0.81, as uniform as they
    # should be; the two distributions are the same by construction).
    carried = distance(_lost_chain(pred, est, 5, 41, level=level, acc=ALL_ACC)[-1])
    fresh, wrong = (
        distance(pred.predict(dataclasses.replace(est, lost_for=lost), np.random.default_rng(42),
                              accuracies=ALL_ACC, level=level))
        for lost in (4.0, 5.0)
    )
    assert scipy.stats.ks_2samp(carried, fresh).pvalue > 1e-3
    assert scipy.stats.ks_2samp(wrong, fresh).pvalue < 1e-6


@pytest.mark.parametrize("level", INFORMATION_LEVELS)
def test_a_carry_continues_only_the_same_loss(carrying: Predictor, level: str) -> None:
    # Anything but the same estimate, level and patterns one step on: drawn afresh, bit for
    # bit what a prediction without the carry gives.
    pred = carrying
    other = "dynamics" if level != "dynamics" else "none"
    est = _estimate(502.0, 430.0, 3.0, 15.0, position_sigma=4.0, lost_for=2.0)
    carry = pred.predict(est, np.random.default_rng(35), accuracies=ALL_ACC, level=level).carry
    one_on = dataclasses.replace(est, lost_for=3.0)
    moved = _estimate(510.0, 430.0, 3.0, 15.0, position_sigma=4.0, lost_for=3.0)
    cases: list[tuple[TargetEstimate, PatternAccuracies, str, Predictor]] = [
        (moved, ALL_ACC, level, pred),
        (dataclasses.replace(one_on, position_sigma=5.0), ALL_ACC, level, pred),
        (dataclasses.replace(one_on, t=1.0), ALL_ACC, level, pred),
        (dataclasses.replace(est, lost_for=4.0), ALL_ACC, level, pred),  # two steps on
        (dataclasses.replace(est, lost_for=2.5), ALL_ACC, level, pred),  # half a step on
        (est, ALL_ACC, level, pred),  # no step on
        (one_on, dataclasses.replace(ALL_ACC, decelerating=0.5), level, pred),
        (one_on, ALL_ACC, other, pred),
        (one_on, ALL_ACC, level, Predictor(pred.city, params=pred.params, target=TARGET,
                                          dt=1.0)),
    ]
    for e, acc, level, p in cases:
        with_carry = p.predict(e, np.random.default_rng(36), accuracies=acc, level=level,
                               carry=carry)
        without = p.predict(e, np.random.default_rng(36), accuracies=acc, level=level)
        np.testing.assert_array_equal(with_carry.samples, without.samples)
    continued = pred.predict(one_on, np.random.default_rng(36), accuracies=ALL_ACC,
                             level=level, carry=carry)
    assert carry is not None
    np.testing.assert_array_equal(continued.samples[:-1], carry.samples[1:])


def test_predictions_are_carried_only_from_carry_after_on(table1_city: CityMap) -> None:
    # carry_after None: every prediction is fresh, the same as one without a carry. 2.5 s:
    # the steps lost for 0, 1 and 2 s are fresh, those from 3 s carried.
    est = _estimate(502.0, 430.0, 3.0, 15.0, position_sigma=4.0)
    fresh_pred = Predictor(table1_city, params=PredictionParams(carry_after=None),
                           target=TARGET, dt=1.0)
    late = Predictor(table1_city, params=PredictionParams(carry_after=2.5), target=TARGET,
                     dt=1.0)
    for level in INFORMATION_LEVELS:
        chain = _lost_chain(fresh_pred, est, 4, 37, level=level, acc=ALL_ACC)
        assert all(m.carry is None for m in chain)
        rng = np.random.default_rng(37)
        for j, m in enumerate(chain):  # each the fresh prediction of its own lost_for
            fresh = late.predict(dataclasses.replace(est, lost_for=float(j)), rng,
                                 accuracies=ALL_ACC, level=level)
            np.testing.assert_array_equal(m.samples, fresh.samples)
        chain = _lost_chain(late, est, 6, 38, level=level, acc=ALL_ACC)
        carried = [np.array_equal(b.samples[1:], a.samples[:-1])
                   for b, a in itertools.pairwise(chain)]
        assert carried == [False, False, True, True, True]
    for bad in (-1.0, math.inf, math.nan):
        with pytest.raises(ConfigError, match="prediction.carry_after"):
            PlannerConfig(prediction=PredictionParams(carry_after=bad))
    with pytest.raises(ConfigError, match="prediction.carry_after: must be a number"):
        dataclass_from_mapping(PlannerConfig, {"prediction": {"carry_after": "soon"}})


# --- Errors and the free-space helper ------------------------------------------------------------


def test_invalid_inputs_raise(table1_predictor: Predictor, table1_city: CityMap) -> None:
    est = _estimate(500.0, 430.0, 0.0, 10.0)
    rng = np.random.default_rng(0)
    with pytest.raises(PredictionError, match="level"):
        table1_predictor.predict(est, rng, level="psychic")
    with pytest.raises(PredictionError, match="accuracies.decelerating"):
        table1_predictor.predict(est, rng, accuracies=PatternAccuracies(decelerating=2.0))
    with pytest.raises(PredictionError, match="dt"):
        Predictor(table1_city, params=PredictionParams(), target=TARGET, dt=0.0)
    with pytest.raises(PredictionError, match="position"):
        TargetEstimate(t=0.0, position=np.array([1.0, np.nan]), velocity=np.zeros(2))
    with pytest.raises(PredictionError, match="lost_for"):
        _estimate(0.0, 0.0, 0.0, 0.0, lost_for=-1.0)


def test_free_space_agrees_with_point_in_polygon(table1_city: CityMap) -> None:
    free = FreeSpace.of(table1_city.buildings, table1_city.extent)
    pts = np.random.default_rng(26).uniform(-20.0, 1020.0, (5000, 2))
    expected = np.zeros(len(pts), dtype=bool)
    for b in table1_city.buildings:
        expected |= point_in_polygon(pts, b.footprint)
    np.testing.assert_array_equal(free.in_building(pts), expected)
    assert expected.any() and not expected.all()
    x0, y0, x1, y1 = table1_city.extent
    in_map = (pts[:, 0] >= x0) & (pts[:, 0] < x1) & (pts[:, 1] >= y0) & (pts[:, 1] < y1)
    np.testing.assert_array_equal(free.contains(pts), in_map & ~expected)
