"""Planner configuration parsing and validation."""

from __future__ import annotations

import pytest

from planner.config import PlannerConfig, planner_config_from_mapping
from planner.errors import ConfigError


def test_defaults_are_the_documented_ones() -> None:
    c = PlannerConfig()
    assert (c.uav.speed, c.uav.r_min, c.prediction.horizon, c.dt) == (29.0, 100.0, 7, 1.0)
    assert (c.target.v1, c.target.v2, c.target.v3) == (22.0, 18.0, 4.0)
    assert (c.sensor.range, c.prediction.n_sim) == (400.0, 100)
    assert (c.guidance.w1, c.guidance.w2, c.guidance.w3) == (1.0, 0.1, 10.0)
    assert c.guidance.rate_fractions == (-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0)


def test_parse_nested_values() -> None:
    c = planner_config_from_mapping(
        {"uav": {"speed": 30, "altitudes": [90, 120]}, "prediction": {"level": "road"}})
    assert c.uav.speed == 30.0 and isinstance(c.uav.speed, float)
    assert c.uav.altitudes == (90.0, 120.0)
    assert c.prediction.level == "road"


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"uav": {"sped": 1}}, "uav.sped"),
        ({"prediction": {"level": "psychic"}}, "prediction.level"),
        ({"uav": {"speed": "fast"}}, "uav.speed"),
        ({"uav": {"speed": float("nan")}}, "uav.speed"),
        ({"prediction": {"n_sim": 0}}, "prediction.n_sim"),
        ({"prediction": {"n_sim": 1.5}}, "prediction.n_sim"),
        ({"guidance": {"tie_break": "yes"}}, "guidance.tie_break"),
        ({"guidance": {"exhaustive_max_uavs": 0}}, "guidance.exhaustive_max_uavs"),
        ({"guidance": {"exhaustive_max_uavs": 2.5}}, "guidance.exhaustive_max_uavs"),
        ({"guidance": {"rate_fractions": [0, 2]}}, r"guidance.rate_fractions\[1\]"),
        ({"target": {"v1": 10.0}}, "target"),
        ({"uav": []}, "uav"),
    ],
)
def test_errors_name_the_field(data: dict, field: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ConfigError, match=field):
        planner_config_from_mapping(data)


def test_with_level_and_planner() -> None:
    c = PlannerConfig().with_level("none").with_planner("paper")
    assert (c.prediction.level, c.guidance.planner) == ("none", "paper")
    with pytest.raises(ConfigError):
        PlannerConfig().with_level("bogus")
