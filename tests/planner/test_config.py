"""Planner configuration parsing and validation."""

from __future__ import annotations

import pytest

from planner.config import MAX_HORIZON, MAX_N_SIM, PlannerConfig, planner_config_from_mapping
from planner.errors import ConfigError


def test_defaults_are_the_documented_ones() -> None:
    c = PlannerConfig()
    assert (c.uav.speed, c.uav.r_min, c.prediction.horizon, c.dt) == (29.0, 100.0, 7, 1.0)
    assert (c.target.v1, c.target.v2, c.target.v3) == (22.0, 18.0, 4.0)
    assert (c.sensor.range, c.prediction.n_sim) == (400.0, 100)
    assert (c.guidance.w1, c.guidance.w2, c.guidance.w3) == (1.0, 0.01, 10.0)
    assert c.guidance.rate_fractions == (-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0)


def test_parse_nested_values() -> None:
    c = planner_config_from_mapping(
        {"uav": {"speed": 30, "altitudes": [90, 120]}, "prediction": {"level": "road"}})
    assert c.uav.speed == 30.0 and isinstance(c.uav.speed, float)
    assert c.uav.altitudes == (90.0, 120.0)
    assert c.prediction.level == "road"


def test_further_uavs_fly_stacked_above_the_altitude_list() -> None:
    # The campaign, the bench and the daemon all fly UAV i at uav.altitude(i): a third UAV
    # of (100, 110) is above both, not at the first one's height.
    uav = PlannerConfig().uav
    assert [uav.altitude(i) for i in range(5)] == [100.0, 110.0, 120.0, 130.0, 140.0]
    one = planner_config_from_mapping({"uav": {"altitudes": [90]}}).uav
    assert [one.altitude(i) for i in range(3)] == [90.0, 100.0, 110.0]


# Options that measured as no gain or a loss and were removed (docs/research/): a file that
# still sets one is refused, naming the field, rather than quietly planning without it.
REMOVED = [
    ("prediction", "speed_sigma", 2.0),
    ("prediction", "speed_cap", True),
    ("prediction", "decision_distance", 40.0),
    ("prediction", "record_prior", True),
    ("prediction", "negative_information", True),
    ("prediction", "road_heading", True),
    ("prediction", "road_hedge", 0.2),
    ("prediction", "n_sim", 200),
    ("prediction", "midblock_uturn_prob", 0.005),
    ("guidance", "tempering", 0.7),
    ("guidance", "terminal_views", [100.0]),
    ("guidance", "terminal_view_weight", 1.0),
]


@pytest.mark.parametrize(("section", "name", "value"), REMOVED)
def test_removed_options_are_refused_as_unknown_fields(section: str, name: str,
                                                       value: object) -> None:
    with pytest.raises(ConfigError) as err:
        planner_config_from_mapping({section: {"cooperative": {name: value}}})
    assert err.value.field == f"{section}.cooperative.{name}"
    assert err.value.reason.startswith("unknown field")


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


@pytest.mark.parametrize(
    ("data", "field", "reason"),
    [
        # An int beyond a double's range (YAML reads 1 followed by 400 zeros as an int).
        ({"dt": 10**400}, "dt", "must be a finite number, not 1000"),
        ({"uav": {"speed": -(10**400)}}, "uav.speed", "must be a finite number"),
        # Sizes the prediction allocates (N_sim x k*): numpy's error or an OOM kill before.
        ({"prediction": {"n_sim": 10**30}}, "prediction.n_sim", "must be in 1..100000"),
        ({"prediction": {"horizon": 10**30}}, "prediction.horizon", "must be in 1..1000"),
        ({"guidance": {"cooperative": {"segment_steps": [3, 10**30]}}},
         "guidance.cooperative.segment_steps", "more than 1000"),
        # Four segments of Eq. 49's nine rates: 6561 sequences, 1.4 GB of tables at the
        # first step.
        ({"guidance": {"cooperative": {"segment_steps": [3, 3, 3, 3],
                                       "segment_fractions": [[-1, -0.75, -0.5, -0.25, 0, 0.25,
                                                              0.5, 0.75, 1]] * 4}}},
         "guidance.cooperative.segment_fractions", "6561 command sequences"),
        ({"prediction": {"level": "\0"}}, "prediction.level", "is not one of"),
    ],
)
def test_out_of_range_numbers(data: dict, field: str, reason: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ConfigError) as err:
        planner_config_from_mapping(data)
    assert err.value.field == field and reason in err.value.reason


def test_error_quotes_a_long_value_briefly() -> None:
    with pytest.raises(ConfigError) as err:
        planner_config_from_mapping({"dt": [[list(range(1000))] * 1000] * 1000})
    assert err.value.field == "dt" and len(err.value.reason) < 200


def test_limits_admit_the_defaults_by_far() -> None:
    cfg = planner_config_from_mapping({"prediction": {"n_sim": MAX_N_SIM, "horizon": MAX_HORIZON}})
    assert cfg.prediction.n_sim == MAX_N_SIM and cfg.prediction.horizon == MAX_HORIZON
    assert planner_config_from_mapping({"dt": 10**300}).dt == 1e300
