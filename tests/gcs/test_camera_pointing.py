"""Camera pointing closed through the real policy and the simulator's core over MAVLink
(:func:`sim_bridge.memory_loop.run_in_memory`): a narrow camera sees the target more when
the ground station points it (``gcs.point_camera``), which fails if either side ignores the
region of interest."""

from __future__ import annotations

import dataclasses

import pytest

from gcs.gcs_config import gcs_settings
from gcs.settings import load_map, load_settings
from sim_bridge.closed_loop import scenario_record
from sim_bridge.mavlink_vehicle import Autopilot
from sim_bridge.memory_loop import InMemoryRun, run_in_memory
from sim_bridge.simulator import CameraParams

SEED = 3


def _run(point: bool, autopilot: Autopilot, fov: float | None = 30.0) -> InMemoryRun:
    s = load_settings(None)
    city = load_map(s.map)
    spec = dataclasses.replace(s.scenario, duration=40.0)
    gcs = dataclasses.replace(gcs_settings(s), point_camera=point,
                              profile="px4" if autopilot is Autopilot.PX4 else "auto")
    return run_in_memory(city, s.planner, gcs, spec, SEED, vehicle=s.vehicle,
                         initial_record=scenario_record(city, spec, SEED), autopilot=autopilot,
                         camera=CameraParams(fov_deg=fov))


@pytest.mark.parametrize("autopilot", [Autopilot.ARDUPILOT, Autopilot.PX4])
def test_pointing_a_narrow_camera_at_the_estimate_keeps_the_target_in_view(
        autopilot: Autopilot) -> None:
    on, off = _run(True, autopilot), _run(False, autopilot)
    assert on.lockstep_timeouts == off.lockstep_timeouts == 0
    counters = on.status["counters"]
    assert counters["roi_ok"] > 0 and counters["roi_refused"] == 0
    assert off.status["counters"]["roi_ok"] == 0
    # Looking straight down through 30 degrees the UAVs rarely see the target; pointed at
    # the estimate, far more often.
    assert on.visibility_ratio > off.visibility_ratio + 0.2
