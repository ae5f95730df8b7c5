"""The simulator starts each UAV at the altitude the daemon assigns it, and drives the
configured target."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from gcs.gcs_config import vehicle_altitude
from gcs.settings import load_settings
from planner.citymap import CityMap
from sim_bridge.simulator import SimConfig, Simulator


@pytest.mark.parametrize("n_uavs", [1, 2, 3, 4, 5])
def test_start_altitudes_are_the_daemon_s(city: CityMap, n_uavs: int) -> None:
    settings = load_settings(None)
    sim = Simulator(city, settings.planner, settings.vehicle, settings.scenario,
                    SimConfig(n_uavs=n_uavs))
    starts = [v.airframe.state.z for v in sim.vehicles]
    assert starts == [vehicle_altitude(settings.planner, i) for i in range(n_uavs)]
    # planner.uav.altitudes (100, 110), each further cycle 20 m above the last.
    assert starts == [100.0, 110.0, 120.0, 130.0, 140.0][:n_uavs]


def test_three_altitudes_stack_by_their_span(city: CityMap) -> None:
    settings = load_settings(None)
    planner = dataclasses.replace(
        settings.planner, uav=dataclasses.replace(settings.planner.uav,
                                                  altitudes=(80.0, 90.0, 120.0)))
    sim = Simulator(city, planner, settings.vehicle, settings.scenario, SimConfig(n_uavs=5))
    assert [v.airframe.state.z for v in sim.vehicles] == [80.0, 90.0, 120.0, 130.0, 140.0]


def test_persense_sim_drives_the_configured_simulated_target(city: CityMap,
                                                             tmp_path: Path) -> None:
    config = tmp_path / "slow.yaml"
    config.write_text("scenario:\n  target:\n    cruise_speed_range: [6.0, 6.0]\n"
                      "    stop_probability: 0.0\n")
    settings = load_settings(config)
    sim = Simulator(city, settings.planner, settings.vehicle, settings.scenario, SimConfig())
    assert sim.target.dynamics == settings.scenario.target
    assert sim.target.dynamics.cruise_speed_range == (6.0, 6.0)
    assert sim.target.state.speed == pytest.approx(6.0)  # it starts at its cruise speed
