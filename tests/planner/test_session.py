"""PlannerSession: the one entry point, closed over the planner's own kinematics."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from planner.citymap import CityMap
from planner.config import PLANNERS, GuidanceParams, PlannerConfig
from planner.kinematics import UavState, step_uav
from planner.modes import MODES, CooperativePlanner, PaperPlanner
from planner.seeds import ScenarioStreams
from planner.session import PlannerSession
from planner.tracking import Detection
from planner.visibility import VisibilityModel


def scripted_target(t: float) -> tuple[float, float, float, float]:
    """A target driving east along the road y = 500 at 8 m/s from x = 100 (x, y, vx, vy)."""
    return 100.0 + 8.0 * t, 500.0, 8.0, 0.0


def fly(
    city: CityMap, config: PlannerConfig, uavs: list[UavState], steps: int, seed: int,
    target=scripted_target,  # type: ignore[no-untyped-def]
) -> tuple[list[list[float]], list[bool]]:
    """Closed loop over Eq. 10; returns the commands and whether any UAV saw the target."""
    session = PlannerSession(city, config, seed=seed)
    vis = VisibilityModel.for_map(city, sensor_range=config.sensor.range)
    x, y, vx, vy = target(0.0)
    session.cue(0.0, (x, y), (vx, vy))
    rng = np.random.default_rng(seed + 1)
    commands, seen_log = [], []
    for k in range(steps):
        t = float(k)
        x, y, vx, vy = target(t)
        seen = vis.visible(np.array([[u.x, u.y, u.z] for u in uavs]),
                           np.broadcast_to([x, y], (len(uavs), 2)))
        seen_log.append(bool(seen.any()))
        dets = [Detection(t=t, x=x + rng.normal(0, 3), y=y + rng.normal(0, 3), source=u.uav_id)
                for u, s in zip(uavs, seen, strict=True) if s]
        plan = session.step(t, uavs, dets)
        commands.append([c.psi_rate for c in plan.commands])
        uavs = [
            UavState(uav_id=u.uav_id, x=float(nx), y=float(ny), z=u.z, psi=float(np_),
                     speed=u.speed)
            for u, c in zip(uavs, plan.commands, strict=True)
            for nx, ny, np_ in [step_uav(u.x, u.y, u.psi, u.speed, c.psi_rate, config.dt)]
        ]
    return commands, seen_log


def two_uavs() -> list[UavState]:
    return [UavState(uav_id=1, x=300.0, y=300.0, z=100.0, psi=0.0, speed=29.0),
            UavState(uav_id=2, x=-100.0, y=700.0, z=110.0, psi=2.0, speed=29.0)]


def test_same_seed_same_commands_over_100_steps(table1_city: CityMap) -> None:
    a, _ = fly(table1_city, PlannerConfig(), two_uavs(), 100, seed=5)
    b, _ = fly(table1_city, PlannerConfig(), two_uavs(), 100, seed=5)
    assert a == b
    c, _ = fly(table1_city, PlannerConfig(), two_uavs(), 100, seed=6)
    assert c != a


def test_uav_far_away_comes_back_and_sees_the_target(table1_city: CityMap) -> None:
    # One UAV 1 km from a slow target, flying away from it.
    far = [UavState(uav_id=1, x=100.0, y=1500.0, z=100.0, psi=0.0, speed=29.0)]
    _, seen = fly(table1_city, PlannerConfig(), far, 150, seed=3,
                  target=lambda t: (100.0 + 2.0 * t, 500.0, 2.0, 0.0))
    assert not seen[0]
    # Turning round and flying back 1 km takes some 40 s at 29 m/s.
    assert any(seen[:70]), "the UAV never came back to see the target"
    assert np.mean(seen[60:]) > 0.3, "it came back but did not keep the target in sight"
    strict = PlannerConfig().replace(guidance=GuidanceParams(tie_break=False))
    _, seen_strict = fly(table1_city, strict, far, 150, seed=3,
                         target=lambda t: (100.0 + 2.0 * t, 500.0, 2.0, 0.0))
    assert not any(seen_strict), "the strict paper's method flies straight on"


def test_no_commands_before_any_observation(table1_city: CityMap) -> None:
    session = PlannerSession(table1_city, seed=0)
    plan = session.step(0.0, two_uavs(), [])
    assert plan.commands == () and plan.guidance is None and plan.estimate is None


def test_detection_starts_track_and_lost_time_grows(table1_city: CityMap) -> None:
    session = PlannerSession(table1_city, seed=0)
    uavs = two_uavs()
    for k in range(5):
        plan = session.step(float(k), uavs, [Detection(t=float(k), x=100 + 8.0 * k, y=500.0)])
        assert plan.tracked
    assert plan.estimate is not None and plan.estimate.lost_for == 0.0
    assert len(plan.commands) == 2
    for k in range(5, 15):
        plan = session.step(float(k), uavs, [])
    assert plan.estimate is not None
    assert plan.estimate.lost_for == pytest.approx(10.0)
    assert plan.estimate.t == pytest.approx(4.0)  # predicts from the last estimate


def test_commands_match_bank_and_acceleration(table1_city: CityMap) -> None:
    session = PlannerSession(table1_city, seed=0)
    session.cue(0.0, (100.0, 500.0), (8.0, 0.0))
    plan = session.step(0.0, two_uavs(), [])
    for c in plan.commands:
        assert c.lateral_accel == pytest.approx(29.0 * c.psi_rate)
        assert c.bank_angle == pytest.approx(math.atan(29.0 * c.psi_rate / 9.80665))
        assert abs(c.lateral_accel) <= PlannerConfig().uav.u_max + 1e-9


@pytest.mark.parametrize("planner", ["paper", "cooperative"])
def test_a_uav_faster_than_configured_keeps_within_u_max(
    table1_city: CityMap, planner: str,
) -> None:
    # An aircraft reporting 38 m/s against the configured 29 m/s: Eq. 49's full rate would
    # need u = 38·ψ̇_max = 11.0 m/s² (48° of bank) against u_max = 8.41 m/s² (40.6°).
    config = PlannerConfig().with_planner(planner)
    fast = [dataclasses.replace(u, speed=38.0) for u in two_uavs()]
    u_max = config.uav.u_max
    session = PlannerSession(table1_city, config, seed=0)
    session.cue(0.0, (100.0, 500.0), (8.0, 0.0))
    turned = 0.0
    for k in range(12):
        plan = session.step(float(k), fast, [])
        for c in plan.commands:
            assert abs(c.lateral_accel) <= u_max * (1 + 1e-12)
            assert abs(c.psi_rate) <= config.uav.psi_rate_max
            turned = max(turned, abs(c.lateral_accel))
        fast = [dataclasses.replace(u, psi=u.psi + c.psi_rate * config.dt)
                for u, c in zip(fast, plan.commands, strict=True)]
    assert turned > 0.5 * u_max  # the UAVs did turn: the bound was tested


def test_operator_can_switch_level(table1_city: CityMap) -> None:
    session = PlannerSession(table1_city, seed=0)
    session.cue(0.0, (100.0, 500.0), (8.0, 0.0))
    session.set_level("none")
    plan = session.step(0.0, two_uavs(), [])
    assert plan.prediction is not None and plan.prediction.level == "none"
    with pytest.raises(ValueError, match="prediction.level"):
        session.set_level("psychic")


def test_exhaustive_max_uavs_selects_the_search() -> None:
    """guidance.exhaustive_max_uavs reaches Π2: 1 forces coordinate descent for two UAVs."""
    from planner.config import planner_config_from_mapping
    from planner.manhattan import ManhattanSpec, generate_manhattan

    city = generate_manhattan(ManhattanSpec(), np.random.default_rng(3))
    start = city.roads.node_xy[city.roads.node_xy.shape[0] // 2]
    uavs = [UavState(uav_id=i, x=float(start[0]) + 150.0 * (i + 1), y=float(start[1]),
                     z=100.0 + 10.0 * i, psi=0.0, speed=29.0) for i in range(2)]
    searches = []
    for limit in (3, 1):
        cfg = planner_config_from_mapping({"guidance": {"exhaustive_max_uavs": limit}})
        session = PlannerSession(city, cfg, seed=5)
        session.cue(0.0, start, (10.0, 0.0))
        step = session.step(1.0, uavs)
        assert step.guidance is not None
        searches.append(step.guidance.search)
    assert searches == ["exhaustive", "coordinate"]


def test_patterns_are_measured_at_each_fix_and_kept_while_lost(table1_city: CityMap) -> None:
    session = PlannerSession(table1_city, PlannerConfig(), seed=3)
    session.cue(0.0, (100.0, 500.0), (8.0, 0.0))
    uavs = two_uavs()
    first = session.step(0.0, uavs, [Detection(t=0.0, x=100.0, y=500.0, source=1)])
    lost = session.step(1.0, uavs)
    assert lost.accuracies is first.accuracies  # no new fix: the same measurement
    fresh = session.step(2.0, uavs, [Detection(t=2.0, x=116.0, y=500.0, source=1)])
    assert fresh.accuracies is not first.accuracies
    session.set_level("road")  # no patterns below level all
    assert session.step(3.0, uavs).accuracies.origin_node is None


def _slowing_after(session: PlannerSession, t0: float) -> list[tuple[str, bool]]:
    """Six steps of a new track 600 m from the old one, driving east at 8 m/s."""
    uavs = two_uavs()
    out = []
    for j in range(1, 7):
        t = t0 + j
        # Seen by both UAVs in turn: two sources that agree re-initialise the track.
        plan = session.step(t, uavs, [Detection(t=t, x=700.0 + 8.0 * j, y=100.0,
                                                source=1 + j % 2)])
        out.append((plan.detections[0].reason, plan.accuracies.slowing_down))
    return out


def _after_a_track(city: CityMap) -> PlannerSession:
    """A session that tracked a target driving east at 12 m/s for 12 s."""
    session = PlannerSession(city, PlannerConfig(), seed=3)
    session.cue(0.0, (100.0, 500.0), (12.0, 0.0))
    for k in range(1, 13):
        session.step(float(k), two_uavs(),
                     [Detection(t=float(k), x=100.0 + 12.0 * k, y=500.0, source=1)])
    return session


def test_a_reset_track_measures_its_deceleration_on_its_own_speeds(
    table1_city: CityMap,
) -> None:
    # Eq. 36-37's slowing-down test fits the recent speeds; after the tracker resets onto a
    # new track, the old track's speeds must not enter the fit.
    after = _slowing_after(_after_a_track(table1_city), 12.0)
    assert "reset" in [reason for reason, _ in after]
    alone = _slowing_after(PlannerSession(table1_city, PlannerConfig(), seed=3), 12.0)
    first = [reason for reason, _ in after].index("reset")
    assert [s for _, s in after[first:]] == [s for _, s in alone[:len(after) - first]]


def test_a_cue_starts_the_deceleration_fit_afresh(table1_city: CityMap) -> None:
    session = _after_a_track(table1_city)
    session.cue(12.5, (700.0, 100.0), (8.0, 0.0))
    fresh = PlannerSession(table1_city, PlannerConfig(), seed=3)
    fresh.cue(12.5, (700.0, 100.0), (8.0, 0.0))
    assert [s for _, s in _slowing_after(session, 12.5)] == [
        s for _, s in _slowing_after(fresh, 12.5)]


def test_cooperative_mode_predicts_with_its_refinements(table1_city: CityMap) -> None:
    config = PlannerConfig().with_planner("cooperative")
    session = PlannerSession(table1_city, config, seed=4)
    session.cue(0.0, (100.0, 500.0), (24.0, 0.0))
    plan = session.step(0.0, two_uavs())
    assert plan.prediction is not None
    assert plan.prediction.horizon == config.guidance.cooperative.horizon
    coop = CooperativePlanner(table1_city).predictor(session.predictor, config)
    assert coop.cooperative == config.prediction.cooperative
    assert coop.params.horizon == config.guidance.cooperative.horizon
    assert session.predictor.cooperative is None  # the paper mode's is section 4's
    paper = PaperPlanner(table1_city)
    assert paper.predictor(session.predictor, config.with_planner("paper")) is session.predictor


def test_every_configurable_planner_name_is_a_mode() -> None:
    assert set(MODES) == set(PLANNERS)


def test_scenario_streams_are_a_fresh_sequence_s_children_and_consume_nothing() -> None:
    seq = np.random.SeedSequence([3, 1, 4])
    streams = ScenarioStreams.of(seq)
    assert seq.n_children_spawned == 0
    fresh = np.random.SeedSequence([3, 1, 4]).spawn(6)
    names = ("target", "uavs", "noise", "planner", "record", "sixth")
    for name, child in zip(names, fresh, strict=True):
        mine = getattr(streams, name)
        assert mine.spawn_key == child.spawn_key
        assert np.array_equal(mine.generate_state(4), child.generate_state(4))
    assert ScenarioStreams.of(7).planner.spawn_key == (3,)
