"""sim_bridge.bench: the reference implementation and the joint search on closed-loop steps."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from planner.citymap import CityMap
from planner.config import PlannerConfig
from planner.errors import ConfigError
from planner.guidance import plan_guidance
from planner.manhattan import ManhattanSpec, generate_manhattan
from sim_bridge.bench import BenchSettings, _closed_loop, reference_predict

CONFIG = PlannerConfig().with_level("all")


@pytest.fixture(scope="module")
def city() -> CityMap:
    return generate_manhattan(ManhattanSpec(), np.random.default_rng(11))


# Measured over 200 steps on two cities: N = 2 96-98 %, N = 3 87.5-95.5 % (docs/performance.md).
@pytest.mark.parametrize(("n_uavs", "rate"), [(2, 0.95), (3, 0.85)])
def test_coordinate_descent_matches_the_exhaustive_optimum(
    city: CityMap, n_uavs: int, rate: float
) -> None:
    # Sequential best response from the previous plan, as plan_guidance runs it beyond
    # exhaustive_max_uavs, against the 9^N search on the same closed-loop steps.
    _, recorded, vis, _ = _closed_loop(city, CONFIG, n_uavs, 80, 0, 3, record=80)
    assert len(recorded) >= 70
    g, previous, same = CONFIG.guidance, None, 0
    sequential = dataclasses.replace(g, exhaustive_max_uavs=1)
    for rec in recorded:
        exhaustive = plan_guidance(rec.uavs, rec.prediction, vis, uav=CONFIG.uav, params=g,
                                   dt=CONFIG.dt)
        coordinate = plan_guidance(rec.uavs, rec.prediction, vis, uav=CONFIG.uav,
                                   params=sequential, dt=CONFIG.dt, previous=previous)
        assert exhaustive.search == "exhaustive" and coordinate.search == "coordinate"
        assert coordinate.cost >= exhaustive.cost - 1e-9
        same += bool(np.array_equal(coordinate.choice, exhaustive.choice))
        previous = [int(c) for c in exhaustive.choice]
    assert same / len(recorded) >= rate


def test_reference_predictor_draws_the_same_samples(city: CityMap) -> None:
    # Fresh predictions and, while the target is lost, continued ones (LostCarry): the
    # reference continues a carry exactly when the predictor does.
    config = CONFIG.replace(prediction=dataclasses.replace(CONFIG.prediction, carry_after=0.0))
    _, recorded, _, predictor = _closed_loop(city, config, 2, 60, 0, 4, record=60)
    continued = [rec for rec in recorded if rec.carry is not None
                 and rec.estimate.lost_for > 0.0
                 and np.array_equal(rec.prediction.samples[:-1], rec.carry.samples[1:])]
    assert len(continued) >= 3
    for rec in recorded[::8] + continued[:3]:
        rng = np.random.default_rng()
        rng.bit_generator.state = rec.rng_state
        samples = reference_predict(predictor, rec.estimate, rng, accuracies=rec.accuracies,
                                    level=rec.level, carry=rec.carry)
        np.testing.assert_array_equal(samples, rec.prediction.samples)


@pytest.mark.parametrize(("fields", "name"), [
    ({"steps": 0, "warmup": 0}, "steps"),
    ({"steps": 10, "warmup": 10}, "warmup"),
    ({"steps": 10, "warmup": -1}, "warmup"),
    ({"reference_steps": 0}, "reference_steps"),
])
def test_bench_settings_without_a_timed_step_are_refused(
    fields: dict[str, int], name: str,
) -> None:
    with pytest.raises(ConfigError) as exc:
        BenchSettings(**fields)
    assert exc.value.field == name
