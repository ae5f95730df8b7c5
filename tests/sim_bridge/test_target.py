"""The ground-target simulators of paper section 6: dynamics, behaviours, determinism."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.behaviour import STRAIGHT, TURNINGS, UTURN, Passage, manoeuvre_of
from planner.citymap import CityMap, Intersection, Segment
from planner.config import TargetParams
from planner.errors import ConfigError
from planner.geodesy import GeodeticOrigin
from planner.manhattan import ManhattanSpec, generate_manhattan
from sim_bridge.target import (
    BEHAVIOURS,
    TargetDynamics,
    TargetSimulator,
    TargetState,
    UnknownBehaviourError,
    initial_behavioural_record,
)

DYN = TargetDynamics()
V1, V2, VMAX = DYN.v1, DYN.v2, DYN.v_max
N_, E_, S_, W_ = 0.0, 90.0, 180.0, 270.0  # headings, degrees
RIGHT, LEFT = TURNINGS


@pytest.fixture(scope="module")
def city() -> CityMap:
    return generate_manhattan(ManhattanSpec(), np.random.default_rng(7))


def corridor(length: float = 200.0) -> CityMap:
    """Two intersections joined by one two-way road running east: dead ends at both."""
    return CityMap.build(
        (),
        (Intersection(0, 0.0, 0.0), Intersection(1, length, 0.0)),
        (Segment(0, 0, 1, 20.0),),
        cell_size=10.0,
        origin=GeodeticOrigin(40.0, -74.0),
    )


def plus_with_a_stub() -> CityMap:
    """A crossing (node 0) with 200-m arms west (1), north (2) and south (3), all dead ends,
    and a 20-m dead-end stub east (4): from the 17 m/s of its U-turn a target can enter the
    stub at no more than sqrt(17² + 2·3·20) = 20.2 m/s. The north arm has an intersection (5)
    40 m from the crossing, so that a block of it is shorter than the approach window."""
    nodes = (
        (0, 0.0, 0.0), (1, -200.0, 0.0), (2, 0.0, 200.0), (3, 0.0, -200.0), (4, 20.0, 0.0),
        (5, 0.0, 40.0),
    )  # fmt: skip
    ends = ((1, 0), (0, 5), (5, 2), (0, 3), (0, 4))
    return CityMap.build(
        (),
        tuple(Intersection(*n) for n in nodes),
        tuple(Segment(k, a, b, 20.0) for k, (a, b) in enumerate(ends)),
        cell_size=10.0,
        origin=GeodeticOrigin(40.0, -74.0),
    )


def drive(sim: TargetSimulator, steps: int, dt: float) -> list[TargetState]:
    return [sim.state] + [sim.step(dt) for _ in range(steps)]


def arrays(states: list[TargetState]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.array([s.t for s in states])
    xy = np.array([[s.x, s.y] for s in states])
    v = np.array([[s.vx, s.vy] for s in states])
    return t, xy, v


def traversals(city: CityMap, xy: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each sample clear of every intersection: the segment it is on and the sign of its
    velocity along that segment's start -> end (+1 with, -1 against, 0 at rest).

    Asserts that every sample lies on a road centreline."""
    roads = city.roads
    ends = roads.node_xy[roads.seg_nodes]  # (S, 2, 2)
    a, ab = ends[:, 0], ends[:, 1] - ends[:, 0]
    segs, signs = [], []
    for lo in range(0, len(xy), 1000):  # chunks keep the (P, S) temporaries small
        p, vel = xy[lo : lo + 1000], v[lo : lo + 1000]
        rel = p[:, None, :] - a[None]  # (P, S, 2)
        u = np.clip(np.einsum("psk,sk->ps", rel, ab) / np.einsum("sk,sk->s", ab, ab), 0.0, 1.0)
        gap = np.linalg.norm(rel - u[..., None] * ab[None], axis=2)
        seg = np.argmin(gap, axis=1)
        assert np.max(gap[np.arange(len(seg)), seg]) < 1e-6, "off the road centrelines"
        clear = (u[np.arange(len(seg)), seg] * roads.seg_length[seg] > 1.0) & (
            (1.0 - u[np.arange(len(seg)), seg]) * roads.seg_length[seg] > 1.0
        )
        along = np.einsum("ij,ij->i", vel, ab[seg])
        segs.append(seg[clear])
        signs.append(np.sign(np.where(np.abs(along) < 1e-9, 0.0, along))[clear])
    return np.concatenate(segs), np.concatenate(signs)


# -- known answers ----------------------------------------------------------------------------


def test_state_speed_and_heading() -> None:
    east = TargetState(0.0, 0.0, 0.0, 3.0, 0.0)
    assert east.speed == 3.0
    assert east.heading == pytest.approx(math.pi / 2)
    south_west = TargetState(0.0, 0.0, 0.0, -3.0, -4.0)
    assert south_west.speed == 5.0
    assert south_west.heading == pytest.approx(math.pi + math.atan2(3.0, 4.0))


def test_dynamics_from_the_predictors_target_params() -> None:
    assert TargetDynamics.from_params(TargetParams()) == DYN
    other = TargetDynamics.from_params(TargetParams(v1=15.0, v2=10.0, v_max=30.0, accel_max=2.0))
    assert (other.v1, other.v2, other.v_max, other.decel_max) == (15.0, 10.0, 30.0, 2.0)
    assert other.turn_speed_cap == pytest.approx(14.0)
    assert other.fast_cruise_speed_range == (22.5, 30.0)


def test_dynamics_caps_follow_v1_v2_and_the_lateral_limit() -> None:
    assert DYN.turn_speed_cap == pytest.approx(21.0)
    assert DYN.uturn_speed_cap == pytest.approx(17.0)
    cautious = TargetDynamics(lateral_accel_max=4.9)  # sqrt(4.9 * 10) = 7 m/s
    assert cautious.turn_speed_cap == pytest.approx(6.0)
    assert cautious.uturn_speed_cap == pytest.approx(6.0)


@pytest.mark.parametrize(
    "bad",
    [
        {"v1": 17.0},  # below V2
        {"v_max": 20.0},  # below V1
        {"integration_step": 0.2},
        {"stop_probability": 1.5},
        {"fast_cruise_speed_range": (20.0, 25.0)},  # not above V1
        {"cruise_speed_range": (5.0, 30.0)},  # above v_max
        {"decel_max": 0.0},
        {"accel_max": math.nan},
    ],
)
def test_dynamics_rejects_inconsistent_values(bad: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        TargetDynamics(**bad)  # type: ignore[arg-type]


def test_unknown_behaviour_names_the_key_and_the_valid_ones(city: CityMap) -> None:
    for call in (
        lambda: TargetSimulator(city, "kamikaze", np.random.default_rng(0)),
        lambda: initial_behavioural_record(city, "kamikaze", np.random.default_rng(0)),
    ):
        with pytest.raises(UnknownBehaviourError) as info:
            call()
        assert isinstance(info.value, ValueError)
        assert info.value.key == "kamikaze"
        message = str(info.value)
        assert "kamikaze" in message
        assert all(b in message for b in BEHAVIOURS)


def test_bad_start_node_and_dt_are_rejected(city: CityMap) -> None:
    with pytest.raises(ConfigError, match="start_node"):
        TargetSimulator(city, "random", np.random.default_rng(0), start_node=10_000)
    sim = TargetSimulator(city, "random", np.random.default_rng(0))
    for dt in (-0.1, math.inf, math.nan):
        with pytest.raises(ValueError, match="dt"):
            sim.step(dt)


def test_constant_cruise_along_a_dead_end_corridor() -> None:
    """Hand computation: 10 m/s east for 200 m (20 s), U-turn at the dead end, back west."""
    dyn = TargetDynamics(
        cruise_speed_range=(10.0, 10.0), stop_probability=0.0, midblock_uturn_probability=0.0
    )
    sim = TargetSimulator(corridor(), "random", np.random.default_rng(0), dynamics=dyn,
                          start_node=0, t0=100.0)  # fmt: skip
    assert sim.state == TargetState(100.0, 0.0, 0.0, 10.0, 0.0)
    s = sim.step(5.0)
    assert (s.t, s.x, s.y, s.vx, s.vy) == pytest.approx((105.0, 50.0, 0.0, 10.0, 0.0))
    s = sim.step(20.0)
    assert (s.x, s.vx) == pytest.approx((150.0, -10.0))
    (p,) = sim.passages
    assert type(p) is Passage  # the planner's own record type
    assert (p.t, p.approach_speed, p.speed_at_node) == pytest.approx((120.0, 10.0, 10.0))
    assert (p.node, p.entry_heading, p.exit_heading, p.manoeuvre, p.decelerated, p.legal) == (
        1, E_, W_, UTURN, False, True)
    assert sim.odometer == pytest.approx(250.0)


def test_brakes_at_3_m_s2_for_a_dead_end_u_turn() -> None:
    """Hand computation: 25 -> V2 - 1 = 17 m/s at 3 m/s² takes (625 - 289) / 6 = 56 m and
    8/3 s, so braking starts at x = 144 m (t = 5.76 s) and the U-turn is at t = 8.4267 s; the
    fastest of the last 50 m is sqrt(17² + 2·3·50) = 24.27 m/s."""
    dyn = TargetDynamics(
        cruise_speed_range=(25.0, 25.0), stop_probability=0.0, midblock_uturn_probability=0.0
    )
    sim = TargetSimulator(corridor(), "random", np.random.default_rng(0), dynamics=dyn,
                          start_node=0)  # fmt: skip
    assert sim.step(5.5).speed == pytest.approx(25.0)
    assert sim.step(1.5).speed == pytest.approx(25.0 - 3.0 * (7.0 - 5.76), abs=0.1)
    sim.step(3.0)
    (p,) = sim.passages
    assert p.manoeuvre == UTURN
    assert p.t == pytest.approx(5.76 + 8.0 / 3.0, abs=DYN.integration_step)
    assert p.speed_at_node == pytest.approx(17.0, abs=1e-6)
    assert p.approach_speed == pytest.approx(math.sqrt(17.0**2 + 300.0), abs=1e-3)
    assert p.decelerated


# -- behaviours -------------------------------------------------------------------------------


def test_traffic_rules_never_drives_against_a_one_way(city: CityMap) -> None:
    sim = TargetSimulator(city, "traffic_rules", np.random.default_rng(11))
    _, xy, v = arrays(drive(sim, 10_000, 1.0))
    seg, sign = traversals(city, xy, v)
    oneway = city.roads.seg_oneway[seg]
    assert np.count_nonzero(oneway & (sign > 0)) > 1000  # it does use one-way roads
    assert not np.any(oneway & (sign < 0))
    roads = city.roads
    passages = sim.passages
    assert len(passages) > 1000
    assert all(p.legal for p in passages)
    for p in passages:  # the segment taken at every intersection, against start -> end
        k = roads.exit_segment[p.node, roads.exit_slot(p.node, p.exit_heading)]
        if roads.seg_oneway[k]:
            assert roads.seg_nodes[k, 0] == p.node


def test_a_random_target_does_drive_against_one_ways(city: CityMap) -> None:
    """The one-way check above has teeth: a random target is caught by it."""
    sim = TargetSimulator(city, "random", np.random.default_rng(11))
    _, xy, v = arrays(drive(sim, 2000, 1.0))
    seg, sign = traversals(city, xy, v)
    assert np.any(city.roads.seg_oneway[seg] & (sign < 0))
    assert not all(p.legal for p in sim.passages)


def test_decelerating_slows_below_v1_for_turns_only(city: CityMap) -> None:
    sim = TargetSimulator(city, "decelerating", np.random.default_rng(3))
    dt = 0.1
    states = [sim.state]
    odo = [sim.odometer]
    for _ in range(30_000):
        states.append(sim.step(dt))
        odo.append(sim.odometer)
    t, _, v = arrays(states)
    speed = np.linalg.norm(v, axis=1)
    odo_arr = np.array(odo)
    passages = sim.passages
    n_turn = n_straight = 0
    for p in passages:
        at_node = float(np.interp(p.t, t, odo_arr))
        window = (odo_arr >= at_node - 50.0) & (odo_arr < at_node - 1.0)
        early = (odo_arr >= at_node - 50.0) & (odo_arr < at_node - 30.0)
        assert np.any(window)
        if p.manoeuvre == STRAIGHT:
            n_straight += 1
            assert np.all(speed[window] > V1)
            assert not p.decelerated
        else:
            n_turn += 1
            assert p.manoeuvre in (RIGHT, LEFT)
            assert p.speed_at_node <= V1
            assert np.all(speed[early] > V1)  # above V1 30-50 m out: it had to slow down
            assert p.decelerated
            before = np.flatnonzero(t <= p.t)[-1]
            assert speed[before] <= V1 + 3.0 * dt
    assert n_turn > 200
    assert n_straight > 100


def test_decelerating_never_brakes_for_a_straight() -> None:
    """Cruising at 23.5-25 m/s, going on into the stub would need braking to 20.2 m/s: the
    target turns there instead, and no straight anywhere is a decelerated one."""
    city = plus_with_a_stub()
    straights = 0
    for seed in range(20):
        sim = TargetSimulator(city, "decelerating", np.random.default_rng(seed), start_node=1)
        drive(sim, 300, 1.0)
        passages = sim.passages
        first = next(p for p in passages if p.node == 0)
        assert first.entry_heading == E_
        assert first.manoeuvre in TURNINGS
        for p in passages:
            if p.manoeuvre == STRAIGHT:
                straights += 1
                assert not p.decelerated
            else:
                assert p.speed_at_node <= V1
    assert straights > 20


def test_high_turn_ratio_turns_at_85_percent_or_more(city: CityMap) -> None:
    sim = TargetSimulator(city, "high_turn_ratio", np.random.default_rng(5))
    drive(sim, 3000, 1.0)
    passages = sim.passages
    turns = sum(p.manoeuvre in (RIGHT, LEFT) for p in passages)
    assert len(passages) > 250
    assert turns / len(passages) >= 0.85
    assert turns < len(passages)  # it does go on at times


def test_a_random_target_turns_far_less(city: CityMap) -> None:
    sim = TargetSimulator(city, "random", np.random.default_rng(5))
    drive(sim, 3000, 1.0)
    passages = sim.passages
    turns = sum(p.manoeuvre in (RIGHT, LEFT) for p in passages)
    assert turns / len(passages) < 0.7


def test_shortest_path_drives_dijkstra_routes_between_destinations(city: CityMap) -> None:
    sim = TargetSimulator(city, "shortest_path", np.random.default_rng(21), start_node=0)
    drive(sim, 3000, 1.0)
    roads = city.roads
    passages = sim.passages
    assert all(p.legal for p in passages)
    # Walk the passages, adding up the segments driven, and close a route at each destination.
    dests = sim.destinations
    here, k, driven, done = 0, 0, 0.0, 0
    for p in passages:
        assert roads.exit_node[here].tolist().count(p.node) >= 1
        seg = roads.exit_segment[p.node, roads.exit_slot(p.node, (p.entry_heading + 180.0) % 360.0)]
        driven += float(roads.seg_length[seg])
        here = p.node
        if p.node == dests[k]:
            start = 0 if k == 0 else dests[k - 1]
            assert driven == pytest.approx(float(roads.road_distance[start, dests[k]]))
            k, driven, done = k + 1, 0.0, done + 1
    assert done >= 20


def test_feasibility_no_u_turn_it_cannot_brake_for(city: CityMap) -> None:
    """Deciding 40 m out at 25 m/s it can still brake to a turn's 21 m/s but not to a U-turn's
    17 m/s, so a fast random target never U-turns; a slow one does."""
    fast = replace(DYN, cruise_speed_range=(25.0, 25.0), stop_probability=0.0)
    slow = replace(DYN, cruise_speed_range=(5.0, 10.0))
    counts = []
    for dyn in (fast, slow):
        sim = TargetSimulator(city, "random", np.random.default_rng(2), dynamics=dyn)
        drive(sim, 3000, 1.0)
        counts.append(sum(p.manoeuvre == UTURN for p in sim.passages))
        assert any(p.manoeuvre in (RIGHT, LEFT) for p in sim.passages)
    assert counts[0] == 0
    assert counts[1] > 10


@pytest.mark.parametrize("behaviour", BEHAVIOURS)
def test_dynamic_limits_and_road_hold_for_every_behaviour(city: CityMap, behaviour: str) -> None:
    sim = TargetSimulator(city, behaviour, np.random.default_rng(13))
    dt = DYN.integration_step
    _, xy, v = arrays(drive(sim, 20_000, dt))  # 1000 s, every grid point
    speed = np.linalg.norm(v, axis=1)
    assert np.max(speed) <= VMAX + 1e-9
    assert np.max(np.abs(np.diff(speed))) <= DYN.accel_max * dt + 1e-9
    assert np.all(city.cells.is_road[city.cells.cell_of(xy)])
    traversals(city, xy, v)  # asserts the position is on a centreline
    # A change of course between two samples is a manoeuvre: check the speed it was made at.
    moving = (speed[:-1] > 1e-6) & (speed[1:] > 1e-6)
    cos = np.einsum("ij,ij->i", v[:-1], v[1:]) / np.maximum(speed[:-1] * speed[1:], 1e-12)
    turn = moving & (np.abs(cos) < 0.5)
    uturn = moving & (cos < -0.5)
    assert np.any(turn)
    assert np.all(np.maximum(speed[:-1], speed[1:])[turn] <= V1 + 1e-9)
    assert np.all(np.maximum(speed[:-1], speed[1:])[uturn] <= V2 + 1e-9)
    for p in sim.passages:
        if p.manoeuvre in (RIGHT, LEFT):
            assert p.speed_at_node <= V1
        elif p.manoeuvre == UTURN:
            assert p.speed_at_node <= V2
        assert p.t <= sim.state.t
    for u in sim.midblock_uturns:
        assert u.speed <= V2
    if behaviour != "random":
        assert not sim.midblock_uturns


def test_random_makes_rare_slow_mid_block_u_turns(city: CityMap) -> None:
    sim = TargetSimulator(city, "random", np.random.default_rng(4))
    drive(sim, 4000, 1.0)
    uturns = sim.midblock_uturns
    assert 0 < len(uturns) < 0.1 * len(sim.passages)
    node_xy = city.roads.node_xy
    for u in uturns:
        assert u.speed <= DYN.uturn_speed_cap + 1e-9
        gap = np.min(np.linalg.norm(node_xy - [u.x, u.y], axis=1))
        assert gap >= DYN.stop_clearance - 1e-9
    none = TargetSimulator(city, "random", np.random.default_rng(4),
                           dynamics=replace(DYN, midblock_uturn_probability=0.0))  # fmt: skip
    drive(none, 2000, 1.0)
    assert not none.midblock_uturns


def test_stops_last_their_drawn_duration_and_decelerating_never_stops(city: CityMap) -> None:
    dyn = replace(DYN, stop_probability=1.0, stop_duration_range=(3.0, 6.0))
    sim = TargetSimulator(city, "traffic_rules", np.random.default_rng(8), dynamics=dyn)
    dt = DYN.integration_step
    t, xy, v = arrays(drive(sim, 20_000, dt))
    at_rest = np.linalg.norm(v, axis=1) == 0.0
    edges = np.flatnonzero(np.diff(at_rest.astype(int)))
    starts, ends = edges[::2] + 1, edges[1::2] + 1
    durations = t[ends] - t[starts[: len(ends)]]
    assert len(durations) > 20
    assert np.all(durations >= 3.0 - 2 * dt)
    assert np.all(durations <= 6.0 + 2 * dt)
    gap = np.min(np.linalg.norm(xy[at_rest][:, None] - city.roads.node_xy[None], axis=2), axis=1)
    assert np.all(gap >= DYN.stop_clearance - 1e-6)

    dec = TargetSimulator(city, "decelerating", np.random.default_rng(8), dynamics=dyn)
    speeds = [s.speed for s in drive(dec, 3000, 1.0)]
    assert min(speeds) > V2


# -- determinism ------------------------------------------------------------------------------


@pytest.mark.parametrize("behaviour", BEHAVIOURS)
def test_same_seed_same_trajectory_different_seed_different(city: CityMap, behaviour: str) -> None:
    runs = [
        drive(TargetSimulator(city, behaviour, np.random.default_rng(seed)), 600, 1.0)
        for seed in (1, 1, 2)
    ]
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


@pytest.mark.parametrize("behaviour", BEHAVIOURS)
def test_the_trajectory_does_not_depend_on_the_step_sizes(city: CityMap, behaviour: str) -> None:
    coarse = TargetSimulator(city, behaviour, np.random.default_rng(9))
    fine = TargetSimulator(city, behaviour, np.random.default_rng(9))
    for _ in range(300):
        a = coarse.step(1.0)
        for _ in range(50):
            b = fine.step(0.02)
        assert b == a  # to the bit: both land on the same grid point
    assert fine.passages == coarse.passages


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(min_value=0.0, max_value=3.0), min_size=1, max_size=60))
def test_any_dt_sequence_lands_on_the_same_trajectory(dts: list[float]) -> None:
    city = generate_manhattan(ManhattanSpec(blocks_x=4, blocks_y=4), np.random.default_rng(1))
    free = TargetSimulator(city, "random", np.random.default_rng(3))
    for dt in dts:
        free.step(dt)
    total = free.state.t
    reference = TargetSimulator(city, "random", np.random.default_rng(3))
    ref = reference.step(total)
    got = free.state
    assert (got.x, got.y, got.vx, got.vy) == pytest.approx((ref.x, ref.y, ref.vx, ref.vy),
                                                           abs=1e-6)  # fmt: skip
    assert free.passages == reference.passages


# -- initial behavioural record ---------------------------------------------------------------


def check_chain(city: CityMap, record: list[Passage], t_end: float) -> None:
    roads = city.roads
    assert len(record) == 10
    times = [p.t for p in record]
    assert times == sorted(times)
    assert times[-1] < t_end
    for p, q in itertools.pairwise(record):
        assert roads.exit_node[p.node, roads.exit_slot(p.node, p.exit_heading)] == q.node
        assert q.entry_heading == p.exit_heading  # straight grid roads keep their cardinal
    for p in record:
        assert p.manoeuvre == manoeuvre_of(p.entry_heading, p.exit_heading)
        assert roads.exit_segment[p.node, roads.exit_slot(p.node, p.exit_heading)] >= 0
        assert p.legal == bool(roads.allowed[p.node, roads.exit_slot(p.node, p.exit_heading)])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_initial_record_is_true_to_each_behaviour(city: CityMap, seed: int) -> None:
    roads = city.roads
    records = {
        b: initial_behavioural_record(city, b, np.random.default_rng(seed), t_end=50.0)
        for b in BEHAVIOURS
    }
    for record in records.values():
        check_chain(city, record, 50.0)
    assert all(p.legal for p in records["traffic_rules"])
    assert all(p.legal for p in records["shortest_path"])
    htr = records["high_turn_ratio"]
    assert sum(p.manoeuvre in (RIGHT, LEFT) for p in htr) / len(htr) >= 0.85
    for p in records["decelerating"]:
        assert p.decelerated == (p.manoeuvre != STRAIGHT)
        if p.manoeuvre != STRAIGHT:
            assert p.speed_at_node <= V1 < p.approach_speed
    sp = records["shortest_path"]
    first, last = sp[0], sp[-1]
    back = roads.exit_slot(first.node, (first.entry_heading + 180.0) % 360.0)
    origin = int(roads.exit_node[first.node, back])
    ahead = int(roads.exit_node[last.node, roads.exit_slot(last.node, last.exit_heading)])
    reached = [origin] + [p.node for p in sp] + [ahead]
    distance = roads.road_distance[origin, reached]
    assert np.all(np.diff(distance) > 0)  # Cond_SP (Eq. 34) at every intersection


def test_initial_record_is_deterministic_and_sized(city: CityMap) -> None:
    a = initial_behavioural_record(city, "random", np.random.default_rng(4), n=25)
    b = initial_behavioural_record(city, "random", np.random.default_rng(4), n=25)
    assert a == b
    assert len(a) == 25
    assert a[-1].t == pytest.approx(-1.0)
    with pytest.raises(ConfigError):
        initial_behavioural_record(city, "random", np.random.default_rng(4), n=0)
    with pytest.raises(ConfigError, match="shortest route"):  # 11 x 11 grid: at most 20 legs
        initial_behavioural_record(city, "shortest_path", np.random.default_rng(4), n=40)
