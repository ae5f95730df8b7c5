"""Behaviour recognition: Eq. 33-38 known answers, the seeded record, and passage detection
on synthetic tracks driven through a Manhattan map."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.behaviour import (
    BehaviourError,
    BehaviourHistory,
    Passage,
    PassageDetector,
    manoeuvre_of,
    passages_from_json,
    passages_to_json,
    pattern_accuracies,
    record_measures,
)
from planner.citymap import DIRECTION_VECTORS, CityMap, Intersection, Segment
from planner.config import PlannerConfig, PredictionParams, TargetParams
from planner.geodesy import GeodeticOrigin
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.patterns import PatternAccuracies
from planner.tracking import Detection, TrackEstimator

N, E, S, W = 0.0, 90.0, 180.0, 270.0
PARAMS = PredictionParams()
TARGET = TargetParams()  # V1 = 22, V2 = 18, V3 = 4, v_max = 25
CRUISE = np.array([25.0, 0.0])  # a velocity above V1, heading east


def grid3() -> CityMap:
    """3 x 3 nodes, id j*3+i at (100 i, 100 j); one-way 0 -> 1 and 4 -> 1, the rest two-way.

    Node 1 is the only node with an exit d_M forbids (W towards 0 and N towards 4). Directed
    road distances, by hand: from 0: 1 -> 100, 2 -> 200, 3 -> 100, 4 -> 200 (via 3), 5 -> 300;
    from 1: 2 -> 100, 5 -> 200, 4 -> 300 (1 -> 2 -> 5 -> 4); from 5: 4 -> 100, 3 -> 200.
    """
    nodes = tuple(Intersection(j * 3 + i, 100.0 * i, 100.0 * j) for j in range(3) for i in range(3))
    ends = [(0, 1, True), (1, 2, False), (3, 4, False), (4, 5, False), (6, 7, False),
            (7, 8, False), (0, 3, False), (4, 1, True), (2, 5, False), (3, 6, False),
            (4, 7, False), (5, 8, False)]
    segs = tuple(Segment(k, a, b, 20.0, ow) for k, (a, b, ow) in enumerate(ends))
    return CityMap.build((), nodes, segs, cell_size=10.0, origin=GeodeticOrigin(0.0, 0.0))


GRID3 = grid3()


def passage(node: int, entry: float, exit_: float, *, t: float = 0.0, approach: float = 25.0,
            at: float = 25.0, decelerated: bool = False, legal: bool = True) -> Passage:
    return Passage(t=t, node=node, entry_heading=entry, exit_heading=exit_,
                   manoeuvre=manoeuvre_of(entry, exit_), approach_speed=approach,
                   speed_at_node=at, decelerated=decelerated, legal=legal)


def accuracies(passages: Sequence[Passage], *, city: CityMap = GRID3,
               params: PredictionParams = PARAMS, position: Sequence[float] = (50.0, 200.0),
               velocity: Sequence[float] = (25.0, 0.0), acceleration: float = 0.0,
               ) -> PatternAccuracies:
    return pattern_accuracies(BehaviourHistory(tuple(passages)), city=city, params=params,
                              target=TARGET, position=position, velocity=velocity,
                              acceleration=acceleration)


def test_manoeuvre_of_eq22() -> None:
    assert [manoeuvre_of(N, d) for d in (N, E, S, W)] == [0, 2, 1, 3]
    assert [manoeuvre_of(W, d) for d in (W, N, E, S)] == [0, 2, 1, 3]


def test_hand_map_road_distances() -> None:
    d = GRID3.roads.road_distance
    assert (d[0, 4], d[0, 5], d[1, 4], d[1, 5], d[5, 3]) == (200.0, 300.0, 300.0, 200.0, 200.0)
    assert list(GRID3.roads.allowed[1]) == [False, True, False, False]


# Eq. 33 -------------------------------------------------------------------------------------
def test_traffic_rules_needs_evidence() -> None:
    assert accuracies([]).traffic_rules == 0.0
    # Node 4 and node 0 forbid nothing: passing them cannot show an infraction.
    assert accuracies([passage(0, N, E), passage(4, N, N, t=1)]).traffic_rules == 0.0


@pytest.mark.parametrize(("infractions", "expected"), [(0, 1.0), (1, 2 / 3), (3, 0.4), (4, 0.0)])
def test_traffic_rules_eq33(infractions: int, expected: float) -> None:
    legal = [passage(1, E, E, t=0), passage(4, N, N, t=1)]  # node 1 forbids W and N
    illegal = [passage(1, E, W, t=2 + k, legal=False) for k in range(infractions)]
    assert accuracies(legal + illegal).traffic_rules == pytest.approx(expected)


def test_traffic_rules_gamma_threshold() -> None:
    one = [passage(1, E, W, legal=False)]
    assert accuracies(one).traffic_rules == pytest.approx(2 / 3)
    strict = dataclasses.replace(PARAMS, gamma=0)
    assert accuracies(one, params=strict).traffic_rules == 0.0


# Eq. 34-35 ----------------------------------------------------------------------------------
def route(nodes: Sequence[int], exits: Sequence[int]) -> list[Passage]:
    return [passage(n, x, x, t=float(k)) for k, (n, x) in enumerate(zip(nodes, exits, strict=True))]


def test_shortest_path_increasing() -> None:
    acc = accuracies(route([0, 1, 2, 5], [E, E, N, N]), velocity=(0.0, 20.0))
    assert (acc.shortest_path, acc.origin_node) == (1.0, 0)


def test_shortest_path_not_increasing_starts_a_new_route() -> None:
    # 5 is 300 m from 0, 4 only 200 m: the target has turned back towards its next destination.
    acc = accuracies(route([0, 1, 2, 5, 4], [E, E, N, W, W]), velocity=(-20.0, 0.0))
    assert (acc.shortest_path, acc.origin_node) == (0.0, 5)
    # From the new origin 5, node 3 (200 m) is farther than node 4 (100 m).
    acc = accuracies(route([0, 1, 2, 5, 4, 3], [E, E, N, W, W, W]), velocity=(-20.0, 0.0))
    assert (acc.shortest_path, acc.origin_node) == (1.0, 5)


def test_shortest_path_uses_directed_road_distance() -> None:
    # Euclidean (and undirected) distance from 1 grows from 4 (100 m) to 5 (~141 m); the legal
    # road distance falls from 300 m (1 -> 2 -> 5 -> 4) to 200 m.
    acc = accuracies(route([1, 4, 5], [N, E, E]))
    assert (acc.shortest_path, acc.origin_node) == (0.0, 4)


def test_shortest_path_between_passages() -> None:
    nodes = route([0, 1, 2], [E, E, N])  # left node 2 (200, 0) northwards, towards node 5
    on_road = (203.0, 40.0)
    assert accuracies(nodes, position=on_road, velocity=(0.0, 15.0)).shortest_path == 1.0
    # U-turned mid-block: back towards node 2, nearer the origin.
    assert accuracies(nodes, position=on_road, velocity=(0.0, -15.0)).shortest_path == 0.0
    # Below V3 it counts as stopped; and off that road the check does not apply.
    assert accuracies(nodes, position=on_road, velocity=(0.0, -2.0)).shortest_path == 1.0
    assert accuracies(nodes, position=(100.0, 150.0), velocity=(0.0, -15.0)).shortest_path == 1.0
    # Without a position, the velocity alone tells.
    back = pattern_accuracies(BehaviourHistory(tuple(nodes)), city=GRID3, params=PARAMS,
                              target=TARGET, velocity=(0.0, -15.0), acceleration=0.0)
    assert back.shortest_path == 0.0
    assert accuracies(nodes[:1]).shortest_path == 0.0  # no step yet
    assert accuracies([]).origin_node is None


# Eq. 36-37 ----------------------------------------------------------------------------------
def decelerating_record() -> list[Passage]:
    fast_turns = [passage(4, N, E), passage(4, N, W, decelerated=True),
                  passage(4, E, S, decelerated=True), passage(4, S, E, decelerated=True)]
    fast_forward = [passage(4, N, N, decelerated=k == 0) for k in range(5)]
    # Left out: approached at or below V1 = 22, and a U-turn (not a turning).
    slow = [passage(4, N, N, approach=15.0, at=10.0, decelerated=True) for _ in range(2)]
    uturn = [passage(4, N, S, approach=25.0, at=5.0, decelerated=True)]
    return fast_turns + fast_forward + slow + uturn


def test_decelerating_eq36_37() -> None:
    # N1 = 3/4, N2 = 4/5: A = 0.2 * 0.75 + 0.8 * 0.8 = 0.79.
    acc = accuracies(decelerating_record(), velocity=(25.0, 0.0))
    assert acc.decelerating == pytest.approx(0.79)
    assert not acc.slowing_down


def test_decelerating_applies_above_v1_or_braking() -> None:
    rec = decelerating_record()
    assert accuracies(rec, velocity=(15.0, 0.0)).decelerating == 0.0
    braking = accuracies(rec, velocity=(15.0, 0.0), acceleration=-1.0)
    assert braking.slowing_down
    assert braking.decelerating == pytest.approx(0.79)
    assert not accuracies(rec, acceleration=-0.4).slowing_down


def test_decelerating_empty_terms_are_zero() -> None:
    turns_only = [passage(4, N, E, decelerated=True), passage(4, N, W)]
    assert accuracies(turns_only).decelerating == pytest.approx(0.2 * 0.5)
    forward_only = [passage(4, N, N), passage(4, N, N, decelerated=True)]
    assert accuracies(forward_only).decelerating == pytest.approx(0.8 * 0.5)
    assert accuracies([]).decelerating == 0.0


# Eq. 38 -------------------------------------------------------------------------------------
def turn_record(turnings: int, others: int, other_exit: int = N) -> list[Passage]:
    turns = [passage(4, N, E if k % 2 else W, t=k) for k in range(turnings)]
    return turns + [passage(4, N, other_exit, t=turnings + k) for k in range(others)]


@pytest.mark.parametrize(
    ("turnings", "others", "expected"), [(17, 3, 0.75), (20, 0, 1.0), (16, 4, 0.0), (0, 0, 0.0)]
)
def test_high_turn_ratio_eq38(turnings: int, others: int, expected: float) -> None:
    assert accuracies(turn_record(turnings, others)).high_turn_ratio == pytest.approx(expected)


def test_uturns_are_not_turnings() -> None:
    # 17 turns and 3 U-turns: T_r = 0.85, as with 3 straights.
    assert accuracies(turn_record(17, 3, other_exit=S)).high_turn_ratio == pytest.approx(0.75)


# The initial behavioural record (section 6) -------------------------------------------------
def test_seeded_record_is_recognised_from_the_start() -> None:
    record = [passage(1, E, E, t=-30), passage(2, E, N, t=-26), passage(5, N, N, t=-21)]
    seeded = BehaviourHistory.seeded(iter(record))
    assert seeded.passages == tuple(record)
    built = BehaviourHistory()
    for p in record:
        built = built.with_passage(p)
    assert built == seeded
    acc = pattern_accuracies(seeded, city=GRID3, params=PARAMS, target=TARGET,
                             position=(200.0, 130.0), velocity=(0.0, 20.0), acceleration=0.0)
    assert (acc.traffic_rules, acc.shortest_path, acc.origin_node) == (1.0, 1.0, 1)
    # with_passage returns a new record and leaves the old one as it was.
    longer = seeded.with_passage(passage(8, N, N, t=-16))
    assert len(longer.passages) == 4 and len(seeded.passages) == 3


def test_record_measures_reused_give_the_same_accuracies() -> None:
    record = BehaviourHistory((passage(0, E, E, t=0), passage(1, E, E, t=4, legal=False),
                               passage(2, E, N, t=8), passage(5, N, N, t=13)))
    measures = record_measures(record, city=GRID3, params=PARAMS, target=TARGET)
    fixes = [((200.0, 130.0), (0.0, 20.0), 0.0), ((200.0, 180.0), (0.0, -10.0), -2.0),
             ((50.0, 200.0), (25.0, 0.0), -0.6), ((210.0, 150.0), (0.0, 3.0), 1.0)]
    seen = set()
    for position, velocity, acceleration in fixes:
        kwargs = dict(city=GRID3, params=PARAMS, target=TARGET, position=position,
                      velocity=velocity, acceleration=acceleration)
        fresh = pattern_accuracies(record, **kwargs)  # type: ignore[arg-type]
        assert pattern_accuracies(record, record=measures, **kwargs) == fresh  # type: ignore[arg-type]
        seen.add((fresh.shortest_path, fresh.decelerating > 0.0, fresh.slowing_down))
    assert len(seen) >= 3  # the fixes change the per-fix parts


def test_bad_records_are_refused() -> None:
    with pytest.raises(BehaviourError, match="manoeuvre"):
        dataclasses.replace(passage(1, E, E), manoeuvre=2)
    with pytest.raises(BehaviourError, match="earlier"):
        BehaviourHistory.seeded([passage(1, E, E, t=5), passage(2, E, E, t=4)])
    with pytest.raises(BehaviourError, match="entry_heading"):
        passage(1, 400.0, E)
    with pytest.raises(BehaviourError, match="node"):
        accuracies([passage(9, E, E)])


# Accuracies stay within [0, 1] --------------------------------------------------------------
passages_st = st.builds(
    lambda node, entry, exit_, approach, at, decel, legal: passage(
        node, entry, exit_, approach=approach, at=at, decelerated=decel, legal=legal),
    st.integers(0, 8), st.integers(0, 3), st.integers(0, 3), st.floats(0, 40), st.floats(0, 40),
    st.booleans(), st.booleans())


@settings(max_examples=200, deadline=None)
@given(
    st.lists(passages_st, max_size=30),
    st.integers(0, 6),
    st.floats(0.0, 1.0),
    st.tuples(st.floats(-50, 250), st.floats(-50, 250)),
    st.tuples(st.floats(-30, 30), st.floats(-30, 30)),
    st.floats(-5.0, 5.0),
)
def test_accuracies_are_within_0_1(
    record: list[Passage], gamma: int, threshold: float, position: tuple[float, float],
    velocity: tuple[float, float], acceleration: float,
) -> None:
    params = dataclasses.replace(PARAMS, gamma=gamma, turn_ratio_threshold=threshold)
    acc = accuracies(record, params=params, position=position, velocity=velocity,
                     acceleration=acceleration)
    for value in (acc.traffic_rules, acc.shortest_path, acc.decelerating, acc.high_turn_ratio):
        assert 0.0 <= value <= 1.0
    if record:
        assert acc.origin_node is not None and 0 <= acc.origin_node < 9
    else:
        assert acc.origin_node is None


# Passage detection --------------------------------------------------------------------------
MANHATTAN = generate_manhattan(ManhattanSpec(blocks_x=4, blocks_y=4), np.random.default_rng(3))
XY = MANHATTAN.roads.node_xy
QUARTER_TURNS = (0, 2, 1, 3)  # Eq. 22 manoeuvre -> quarter turns clockwise


@dataclasses.dataclass(frozen=True)
class Drive:
    """A target driven along a polyline: samples every ``dt`` and the truth at each node."""

    samples: list[tuple[float, np.ndarray, np.ndarray]]
    node_times: list[float]


def drive(
    waypoints: Sequence[Sequence[float]], speed: Callable[[float], float], *,
    node_s: Sequence[float], phase: float = 0.0, dt: float = 1.0,
) -> Drive:
    """Drive ``waypoints`` with ``speed(s)`` (s = path length, m) from s = ``phase``."""
    way = np.asarray(waypoints, dtype=float)
    legs = np.diff(way, axis=0)
    lengths = np.linalg.norm(legs, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    samples, crossed = [], []
    s, t = phase, 0.0
    while s <= cum[-1]:
        k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(legs) - 1)
        u = legs[k] / lengths[k]
        v = speed(s)
        samples.append((t, way[k] + (s - cum[k]) * u, v * u))
        s_next = s + v * dt
        crossed += [t + (sn - s) / v * dt for sn in node_s if s <= sn < s_next]
        s, t = s_next, t + dt
    return Drive(samples, crossed)


def run(detector: PassageDetector, samples: Sequence[tuple[float, np.ndarray, np.ndarray]]
        ) -> list[Passage]:
    return [p for p in _updates(detector, samples) if p is not None]


def braking_profile(cruise: float, slow_at: Sequence[tuple[float, float]], accel: float = 3.0
                    ) -> Callable[[float], float]:
    """Cruise, braking and accelerating at ``accel`` around (s, speed) points."""
    def speed(s: float) -> float:
        v = cruise
        for s_k, v_k in slow_at:
            v = min(v, math.sqrt(v_k**2 + 2.0 * accel * abs(s - s_k)))
        return v
    return speed


def detector() -> PassageDetector:
    return PassageDetector(MANHATTAN, params=PARAMS, target=TARGET)


@pytest.mark.parametrize("speed", [10.0, 17.0, 25.0])
@pytest.mark.parametrize("phase", [0.0, 7.0, 12.5])
def test_straight_drive_passes_every_intersection(speed: float, phase: float) -> None:
    # Along y = 200 from x = 30 to x = 370: nodes 11, 12, 13 at x = 100, 200, 300.
    trip = drive([(30, 200), (370, 200)], lambda s: speed, node_s=[70, 170, 270], phase=phase)
    found = run(detector(), trip.samples)
    assert [(p.node, p.entry_heading, p.exit_heading, p.manoeuvre) for p in found] == [
        (n, E, E, 0) for n in (11, 12, 13)]
    for p, t in zip(found, trip.node_times, strict=True):
        assert p.t == pytest.approx(t, abs=0.05)
        assert p.legal == MANHATTAN.roads.allowed[p.node, MANHATTAN.roads.exit_slot(p.node, E)]
        assert p.approach_speed == pytest.approx(speed) and not p.decelerated


def test_jump_across_the_radius_is_a_passage() -> None:
    # At 25 m/s the samples straddle node 12 at x = 187.5 and 212.5: none is within 10 m.
    trip = drive([(30, 200), (370, 200)], lambda s: 25.0, node_s=[70, 170, 270], phase=7.5)
    xs = np.array([p[0] for _, p, _ in trip.samples])
    assert np.min(np.abs(xs - 200.0)) > PARAMS.intersection_radius
    assert [p.node for p in run(detector(), trip.samples)] == [11, 12, 13]


@pytest.mark.parametrize(
    ("manoeuvre", "exit_dir", "end", "v_node"),
    [(2, S, (200, 130), 15.0), (3, N, (200, 270), 15.0), (1, W, (130, 200), 5.0)],
)
def test_turns_at_an_intersection(
    manoeuvre: int, exit_dir: float, end: tuple[float, float], v_node: float
) -> None:
    # Cruise east at 25 m/s along y = 200 through node 11, then brake for node 12 (200, 200).
    way = [(30, 200), (200, 200), end]
    trip = drive(way, braking_profile(25.0, [(170.0, v_node)]), node_s=[70, 170], phase=3.0)
    found = run(detector(), trip.samples)
    assert [(p.node, p.manoeuvre) for p in found] == [(11, 0), (12, manoeuvre)]
    turn = found[1]
    assert (turn.entry_heading, turn.exit_heading) == (E, exit_dir)
    assert turn.legal == MANHATTAN.roads.allowed[12, MANHATTAN.roads.exit_slot(12, exit_dir)]
    assert turn.decelerated
    # The median speed over the last 100 m driven; braking for a U-turn at 3 m/s² from 25 m/s
    # takes all of them.
    if manoeuvre != 1:
        assert turn.approach_speed > TARGET.v1
    assert turn.speed_at_node == pytest.approx(v_node, abs=3.0)
    assert turn.t == pytest.approx(trip.node_times[1], abs=1.0)


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_random_routes_are_read_back(data: st.DataObject) -> None:
    cruise = data.draw(st.floats(20.0, 25.0))
    phase = data.draw(st.floats(0.0, 25.0))
    # Start heading east into node 6 (100, 100) of the 4 x 4 blocks; stay off the border.
    # Interior nodes have all four roads, so their exit slots are the cardinals 0 N .. 3 W.
    node, heading = 6, 1
    nodes: list[int] = []
    dirs: list[tuple[float, float]] = []
    manoeuvres: list[int] = []
    for _ in range(data.draw(st.integers(1, 6))):
        exits = {m: (heading + QUARTER_TURNS[m]) % 4 for m in (0, 1, 2, 3)}
        options = [m for m, d in exits.items()
                   if _interior(int(MANHATTAN.roads.exit_node[node, d]))]
        m = data.draw(st.sampled_from(options))
        nodes.append(node)
        dirs.append((90.0 * heading, 90.0 * exits[m]))
        manoeuvres.append(m)
        heading = exits[m]
        node = int(MANHATTAN.roads.exit_node[node, heading])
    last = XY[node] - 40.0 * DIRECTION_VECTORS[heading]  # 60 m past the last node
    way = [XY[6] - (60.0, 0.0), *(XY[n] for n in nodes), last]
    node_s = [60.0 + 100.0 * k for k in range(len(nodes))]
    slow = [(s, 15.0 if m in (2, 3) else 6.0) for s, m in zip(node_s, manoeuvres, strict=True) if m]
    trip = drive(way, braking_profile(cruise, slow), node_s=node_s, phase=phase)
    found = run(detector(), trip.samples)
    assert [(p.node, p.entry_heading, p.exit_heading, p.manoeuvre) for p in found] == [
        (n, a, b, m) for n, (a, b), m in zip(nodes, dirs, manoeuvres, strict=True)]
    for k, (p, t, m) in enumerate(zip(found, trip.node_times, manoeuvres, strict=True)):
        assert p.t == pytest.approx(t, abs=1.0)
        slot = MANHATTAN.roads.exit_slot(p.node, p.exit_heading)
        assert p.legal == MANHATTAN.roads.allowed[p.node, slot]
        # Straights never read as decelerated; a manoeuvre does when the target had cruised
        # into it (after two manoeuvres a block apart it never reaches a steady cruise).
        if m == 0:
            assert not p.decelerated
        elif k == 0 or manoeuvres[k - 1] == 0:
            assert p.decelerated


def _interior(node: int) -> bool:
    return node >= 0 and 100.0 <= XY[node][0] <= 300.0 and 100.0 <= XY[node][1] <= 300.0


def test_tracked_estimate_through_turns() -> None:
    """The real track estimator fed noisy detections (σ = 3 m), as a planner session does:
    only accepted fixes reach the detector (the filter gates some detections in the turns)."""
    nodes = [6, 7, 12, 11, 16]  # E through 6, left at 7, left at 12, right at 11, on through 16
    expected = [(6, 0), (7, 3), (12, 3), (11, 2), (16, 0)]
    way = [XY[6] - (60.0, 0.0), *(XY[n] for n in nodes), XY[16] + (0.0, 60.0)]
    node_s = [60.0, 160.0, 260.0, 360.0, 460.0]
    profile = braking_profile(20.0, [(160.0, 12.0), (260.0, 12.0), (360.0, 12.0)])
    for seed in range(10):
        rng = np.random.default_rng(seed)
        trip = drive(way, profile, node_s=node_s, phase=float(rng.uniform(0.0, 20.0)))
        tracker, det, found = TrackEstimator(), detector(), []
        for t, p, _ in trip.samples:
            z = p + rng.normal(0.0, 3.0, 2)
            if tracker.update(Detection(t=t, x=float(z[0]), y=float(z[1]), sigma=3.0)).accepted:
                tracker.predict_to(t)
                got = det.update(t, tracker.position, tracker.velocity)
                if got is not None:
                    found.append((got.node, got.manoeuvre))
        assert found == expected, seed


def test_tracked_straights_do_not_read_as_decelerated(table1_city: CityMap) -> None:
    # 24 m/s along y = 500 through the nine intersections x = 100 .. 900, tracked from noisy
    # detections: the estimate's speed jitters by ~1.7 m/s, which a highest-minus-lowest
    # reading would take for braking at most of them.
    found: list[Passage] = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        tracker = TrackEstimator()
        det = PassageDetector(table1_city, params=PARAMS, target=TARGET)
        for k in range(40):
            z = np.array([30.0 + 24.0 * k, 500.0]) + rng.normal(0.0, 3.0, 2)
            if tracker.update(Detection(t=float(k), x=float(z[0]), y=float(z[1]))).accepted:
                tracker.predict_to(float(k))
                got = det.update(float(k), tracker.position, tracker.velocity)
                if got is not None:
                    found.append(got)
    assert [p.manoeuvre for p in found] == [0] * 27
    assert sum(p.decelerated for p in found) <= 4
    assert np.median([p.approach_speed for p in found]) == pytest.approx(24.0, abs=1.0)


@pytest.mark.parametrize("short", [10.0, 15.0])
def test_stopped_near_the_stop_line_is_one_passage(short: float) -> None:
    # North along x = 200 towards node 12 (200, 200); stop ``short`` of the centre for 30 s, the
    # estimate jittering (σ = 3 m, 0.5 m/s) in and out of the radius; then drive on straight.
    y0 = 200.0 - short
    for seed in range(10):
        rng = np.random.default_rng(seed)
        samples = [(float(k), np.array([200.0, y0 - 65.0 + 13.0 * k]), np.array([0.0, 13.0]))
                   for k in range(6)]
        samples += [(float(k), np.array([200.0, y0]) + rng.normal(0.0, 3.0, 2),
                     rng.normal(0.0, 0.5, 2)) for k in range(6, 36)]
        samples += [(36.0 + k, np.array([200.0, y0 + 12.0 * k]), np.array([0.0, 12.0]))
                    for k in range(1, 6)]
        found = run(detector(), samples)
        assert [(p.node, p.entry_heading, p.exit_heading) for p in found] == [(12, N, N)], seed
        # Stopped outside the radius, the stop still shows as a deceleration on the approach.
        assert found[0].decelerated and found[0].approach_speed == pytest.approx(13.0)
        if short <= PARAMS.intersection_radius:
            assert found[0].speed_at_node < 2.0


def test_overshooting_estimate_in_a_turn() -> None:
    # A constant-velocity estimate runs 12 m past node 12 northwards before it swings east
    # onto the road the target took: a right turn, not a straight passage.
    north, east = np.array([0.0, 12.0]), np.array([12.0, 0.0])
    samples = [(0.0, np.array([200.0, 150.0]), north), (1.0, np.array([200.0, 170.0]), north),
               (2.0, np.array([200.0, 190.0]), north), (3.0, np.array([201.0, 212.0]), north),
               (4.0, np.array([214.0, 207.0]), east), (5.0, np.array([230.0, 202.0]), east),
               (6.0, np.array([245.0, 200.0]), east)]
    found = run(detector(), samples)
    assert [(p.node, p.entry_heading, p.exit_heading, p.manoeuvre)
            for p in found] == [(12, N, E, 2)]


def test_corner_cut_between_sparse_samples() -> None:
    # A right turn at node 12 sampled every 2 s at 20 m/s: samples at 20 m before and after,
    # the chord passes 14 m from the centre.
    east, south = np.array([20.0, 0.0]), np.array([0.0, -20.0])
    samples = [(0.0, np.array([140.0, 200.0]), east), (2.0, np.array([180.0, 200.0]), east),
               (4.0, np.array([200.0, 180.0]), south), (6.0, np.array([200.0, 140.0]), south)]
    found = run(detector(), samples)
    assert [(p.node, p.entry_heading, p.exit_heading, p.manoeuvre)
            for p in found] == [(12, E, S, 2)]


def test_track_discontinuity_restarts_without_a_passage() -> None:
    # Driving east towards node 12, then the estimate jumps 300 m north after a 6 s gap.
    samples = [(float(k), np.array([120.0 + 15.0 * k, 200.0]), np.array([15.0, 0.0]))
               for k in range(5)]  # x = 120 .. 180: node 12 not reached
    samples += [(10.0 + k, np.array([320.0 + 15.0 * k, 400.0]), np.array([15.0, 0.0]))
                for k in range(3)]
    assert run(detector(), samples) == []


def test_several_intersections_in_one_step() -> None:
    # Nodes 10 m apart: one 25 m step reaches up to three of them; each is reported, in order,
    # one per call.
    xs = [0.0, 100.0, 110.0, 120.0, 130.0, 230.0]
    nodes = tuple(Intersection(k, x, 0.0) for k, x in enumerate(xs))
    segs = tuple(Segment(k, k, k + 1, 6.0) for k in range(len(xs) - 1))
    city = CityMap.build((), nodes, segs, cell_size=10.0, origin=GeodeticOrigin(0.0, 0.0))
    det = PassageDetector(city, params=dataclasses.replace(PARAMS, intersection_radius=4.0),
                          target=TARGET, exit_radius=4.5, max_gap=2.0)
    samples = [(float(k), np.array([10.0 + 25.0 * k, 0.0]), np.array([25.0, 0.0]))
               for k in range(9)]  # x = 10, 35, .., 210
    out = [det.update(t, p, v) for t, p, v in samples]
    assert [None if p is None else p.node for p in out] == [
        None, None, None, None, 1, 2, 3, 4, None]
    assert all(p is None or p.manoeuvre == 0 for p in out)


def test_track_starting_inside_an_intersection() -> None:
    # Moving east 5 m before node 12's centre: it came along the road from the west.
    east = np.array([15.0, 0.0])
    samples = [(float(k), np.array([195.0 + 15.0 * k, 200.0]), east) for k in range(4)]
    found = run(detector(), samples)
    assert [(p.node, p.entry_heading, p.exit_heading) for p in found] == [(12, E, E)]
    # Stopped there, or at node 10 (0, 200) heading east with no road to the west of it: the
    # road it came by is unknown, and no passage is made up.
    stopped = [(0.0, np.array([195.0, 200.0]), np.zeros(2)),
               *((float(k), np.array([195.0 + 15.0 * k, 200.0]), east) for k in range(1, 4))]
    assert run(detector(), stopped) == []
    border = [(float(k), np.array([5.0 + 15.0 * k, 200.0]), east) for k in range(4)]
    assert run(detector(), border) == []


def test_crawling_out_of_an_intersection() -> None:
    # Leaving node 12 eastwards at 3 m/s, below V3: the passage is made 40 m out (twice the
    # exit radius), where jitter cannot have carried a stopped target.
    samples = [(float(k), np.array([150.0 + 15.0 * k, 200.0]), np.array([15.0, 0.0]))
               for k in range(4)]  # up to x = 195
    samples += [(4.0 + k, np.array([198.0 + 3.0 * k, 200.0]), np.array([3.0, 0.0]))
                for k in range(16)]  # x = 198 .. 243
    out = _updates(detector(), samples)
    done = [(k, p) for k, p in enumerate(out) if p is not None]
    assert len(done) == 1
    k, p = done[0]
    assert (p.node, p.entry_heading, p.exit_heading) == (12, E, E)
    assert samples[k][1][0] > 240.0 >= samples[k - 1][1][0]


def _updates(det: PassageDetector, samples: Sequence[tuple[float, np.ndarray, np.ndarray]]
             ) -> list[Passage | None]:
    return [det.update(t, p, v) for t, p, v in samples]


def test_detector_refuses_bad_samples() -> None:
    det = detector()
    det.update(0.0, (120.0, 200.0), (15.0, 0.0))
    with pytest.raises(BehaviourError, match="does not follow"):
        det.update(0.0, (135.0, 200.0), (15.0, 0.0))
    with pytest.raises(BehaviourError, match="finite"):
        det.update(1.0, (math.nan, 200.0), (15.0, 0.0))


def test_shortest_path_run_needs_legs_of_exact_shortest_route() -> None:
    strict = dataclasses.replace(PARAMS, shortest_path_min_legs=3)
    # 0 -> 1 -> 2 -> 5: three legs, exactly the 300 m road distance from 0 to 5.
    acc = accuracies(route([0, 1, 2, 5], [E, E, N, N]), velocity=(0.0, 20.0), params=strict)
    assert (acc.shortest_path, acc.origin_node) == (1.0, 0)
    # Two legs only: Eq. 34 as written already fires, the strict run does not yet.
    two = route([0, 1, 2], [E, E, N])
    assert accuracies(two, velocity=(0.0, 20.0), position=(200.0, 30.0)).shortest_path == 1.0
    assert accuracies(two, velocity=(0.0, 20.0), position=(200.0, 30.0),
                      params=strict).shortest_path == 0.0


def test_shortest_path_run_restarts_on_a_detour() -> None:
    strict = dataclasses.replace(PARAMS, shortest_path_min_legs=3)
    # 0 -> 1 -> 2 -> 5 -> 4: 400 m driven to a node 200 m from 0, so the run restarts at 5.
    acc = accuracies(route([0, 1, 2, 5, 4], [E, E, N, W, W]), velocity=(-20.0, 0.0),
                     params=strict)
    assert (acc.shortest_path, acc.origin_node) == (0.0, 5)
    with pytest.raises(ValueError, match="shortest_path_min_legs"):
        PlannerConfig().replace(prediction=dataclasses.replace(PARAMS, shortest_path_min_legs=-1))


def test_a_record_round_trips_through_json_and_bad_ones_name_the_field() -> None:
    record = (passage(1, E, E, t=-30), passage(2, E, N, t=-26, legal=False))
    assert passages_from_json(json.loads(json.dumps(passages_to_json(record)))) == record
    good = passages_to_json(record)
    cases = [
        ({"not": "a list"}, "passages"),
        ([good[0], 7], "passages[1]"),
        ([{**good[0], "speed": 3.0}], "passages[0].speed"),
        ([{k: v for k, v in good[0].items() if k != "legal"}], "passages[0].legal"),
        ([{**good[0], "node": 1.5}], "passages[0].node"),
        ([{**good[0], "legal": 1}], "passages[0].legal"),
        ([{**good[0], "node": True}], "passages[0].node"),
        ([{**good[0], "t": 10**400}], "passages[0].t"),
        ([{**good[0], "manoeuvre": 2}], "passages[0].manoeuvre"),
        ([{**good[0], "approach_speed": -1.0}], "passages[0].approach_speed"),
    ]
    for doc, field in cases:
        with pytest.raises(BehaviourError) as info:
            passages_from_json(doc)
        assert info.value.what == field, (doc, info.value)
