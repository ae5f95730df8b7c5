"""sim_bridge.bench: the reference implementation and the joint search on closed-loop steps."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gcs.settings import read_map_file
from planner.citymap import CityMap
from planner.config import PlannerConfig
from planner.errors import ConfigError
from planner.guidance import plan_guidance
from planner.manhattan import ManhattanSpec, generate_manhattan
from sim_bridge.bench import (
    BenchSettings,
    RealCity,
    _closed_loop,
    _real_city_bench,
    reference_predict,
)

CONFIG = PlannerConfig().with_level("all")
MAPS = Path(__file__).parents[1] / "data" / "maps"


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


def test_a_real_map_is_measured_beside_the_table_1_city() -> None:
    # The hand-made askew city stands in for a real one: its tables are built for every road
    # cell at each UAV's altitude, survive the daemon's disk cache unchanged, and its steps
    # are compared with the Table 1 figures given.
    real = RealCity("irregular.json", read_map_file(MAPS / "irregular.json"))
    settings = BenchSettings(steps=4, warmup=1, uav_counts=(2, 3), real_uavs=(2, 3),
                             real_build_uavs=(3,))
    table1 = {f"plan_step_ms_median_{n}uav{s}": 1.0 for n in (2, 3) for s in ("", "_warm")}
    lines: list[str] = []
    out = _real_city_bench(settings, CONFIG, real, table1, lines.append)
    roads = int(real.city.cells.road_cells.size)
    (build,) = out["builds"]
    assert build["altitudes"] == 3
    assert build["visibility_mb"] > 0.0 and build["prediction_mb"] > 0.0
    assert out["cache"]["rows_loaded"] == 3 * roads  # every road cell, each altitude
    assert out["cache"]["same_rows"] is True
    assert [row["uavs"] for row in out["steps"]] == [2, 3]
    for row in out["steps"]:
        assert row["ratio"] == row["total_median_ms"] and row["table1_median_ms"] == 1.0
    assert any("irregular.json" in line for line in lines)


def test_real_map_uav_counts_must_have_a_table_1_figure() -> None:
    with pytest.raises(ConfigError) as exc:
        BenchSettings(uav_counts=(2, 16), real_uavs=(2, 4))
    assert exc.value.field == "real_uavs"
