"""The target simulators, both planners and the in-process loop on the hand-made maps of
tests/data/maps (junctions of degree 3 to 6, a diagonal avenue, curved streets)."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest

from planner.behaviour import TURNINGS, BehaviourHistory, manoeuvre_of, record_measures
from planner.citymap import CityMap
from planner.config import PlannerConfig
from planner.mapformat import map_from_dict
from planner.patterns import BEHAVIOURS
from sim_bridge._target_legs import LegTable
from sim_bridge.closed_loop import ScenarioSpec, run_scenario
from sim_bridge.target import TargetDynamics, TargetSimulator, initial_behavioural_record

MAPS = Path(__file__).parents[1] / "data" / "maps"
NAMES = ("irregular", "diagonal", "curved")
CITIES = {n: map_from_dict(json.loads((MAPS / f"{n}.json").read_text(encoding="utf-8")))
          for n in NAMES}
DYN = TargetDynamics()


def _off_road(city: CityMap, xy: np.ndarray) -> np.ndarray:
    """(P,) distance of each point to the nearest centreline, m."""
    return np.asarray(city.roads.point_to_segment_distance(xy).min(axis=1))


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("behaviour", BEHAVIOURS)
def test_every_target_drives_legally_on_the_road(name: str, behaviour: str) -> None:
    city = CITIES[name]
    roads = city.roads
    sim = TargetSimulator(city, behaviour, np.random.default_rng(4))
    states = [sim.step(0.5) for _ in range(800)]  # 400 s
    xy = np.array([(s.x, s.y) for s in states])
    speed = np.array([s.speed for s in states])
    assert np.all(_off_road(city, xy) <= 1e-6)  # on a centreline, curves included
    assert np.max(speed) <= DYN.v_max + 1e-9
    passages = sim.passages
    assert len(passages) >= 15
    caps = DYN.manoeuvre_caps
    for p in passages:
        assert p.manoeuvre == manoeuvre_of(p.entry_heading, p.exit_heading)
        assert p.speed_at_node <= caps[p.manoeuvre] + 1e-9  # Eq. 27's feasibility
        if behaviour in ("traffic_rules", "shortest_path"):
            assert p.legal
    for p, q in itertools.pairwise(passages):
        far = int(roads.exit_node[p.node, roads.exit_slot(p.node, p.exit_heading)])
        # The road left by leads to the next node passed, unless it turned mid-block.
        assert q.node == far or (behaviour == "random" and q.node == p.node), (p, q)
    if behaviour == "high_turn_ratio":
        assert sum(p.manoeuvre in TURNINGS for p in passages) / len(passages) >= 0.85


def test_a_curve_limits_the_speed_through_lateral_acceleration() -> None:
    city = CITIES["curved"]
    cautious = dataclasses.replace(DYN, lateral_accel_max=2.0)
    legs = LegTable.of(city, lateral_accel=cautious.lateral_accel_max)
    bends = {leg: c for leg, c in enumerate(legs.curves) if c}
    assert bends and min(cap for c in bends.values() for _, cap in c) < DYN.v_max
    vertices = np.array([legs.at(leg, s_j)[:2] for leg, c in bends.items() for s_j, _ in c])
    vertex_cap = np.array([cap for c in bends.values() for _, cap in c])
    fastest: dict[str, float] = {}
    for label, dyn in (("cautious", cautious), ("default", DYN)):
        over = -math.inf
        for seed in range(4):
            sim = TargetSimulator(city, "random", np.random.default_rng(seed), dynamics=dyn,
                                  start_node=42)  # (0, 600): the S-bend's west end
            for _ in range(3000):  # 150 s at the integration step
                st = sim.step(dyn.integration_step)
                gap = np.hypot(vertices[:, 0] - st.x, vertices[:, 1] - st.y)
                near = gap <= 0.7
                if near.any():
                    # At most what 3 m/s² (braking or speeding up) changes over the gap.
                    limit = np.sqrt(vertex_cap[near] ** 2 + 2.0 * dyn.accel_max * gap[near])
                    over = max(over, float(np.max(st.speed - limit)))
        fastest[label] = over
    # Near a bend the cautious driver keeps to its cap; the default one (48.4 m/s², the
    # paper's V1²/R_min^T, for which these bends set no limit) drives them faster.
    assert -math.inf < fastest["cautious"] <= 1e-9
    assert fastest["default"] > 1.0


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("planner", ["paper", "cooperative"])
def test_both_planners_fly_the_in_process_loop(name: str, planner: str) -> None:
    city = CITIES[name]
    config = PlannerConfig().with_planner(planner).with_level("all")
    spec = ScenarioSpec(behaviour="shortest_path", duration=15.0)
    result = run_scenario(city, config, spec, np.random.SeedSequence([0, 2, 0]))
    assert result.steps == 15
    assert 0.0 <= result.visibility_ratio <= 1.0
    assert np.all(np.isfinite(result.plan_step_s))


@pytest.mark.parametrize("name", NAMES)
def test_a_shortest_path_record_is_recognised_on_curved_and_diagonal_roads(name: str) -> None:
    city = CITIES[name]
    config = PlannerConfig()
    strict = dataclasses.replace(config.prediction, shortest_path_min_legs=9)  # all of it
    hits = 0
    for seed in range(8):
        record = initial_behavioural_record(city, "shortest_path", np.random.default_rng(seed))
        for params in (config.prediction, strict):
            # Cond_SP: Eq. 34, and ours, a run of legs that is exactly a shortest route (the
            # polyline's length driven, not the distance between the nodes).
            measures = record_measures(BehaviourHistory(tuple(record)), city=city,
                                       params=params, target=config.target)
            hits += measures.cond_sp
    assert hits == 16
