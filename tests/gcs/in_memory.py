"""The two-process closed loop's reference: the same scenario through the same two cores in
one process (:func:`sim_bridge.memory_loop.run_in_memory`), on the embedded defaults."""

from __future__ import annotations

import dataclasses
import functools

from gcs.gcs_config import gcs_settings
from gcs.settings import load_map, load_settings
from sim_bridge.closed_loop import scenario_record
from sim_bridge.memory_loop import InMemoryRun, run_in_memory


@functools.cache
def in_memory_run(seed: int, duration: float,
                  plan_view_steps: tuple[int, ...] = ()) -> InMemoryRun:
    """Scenario ``seed`` of the default map and configuration for ``duration`` s, the daemon
    given the behavioural record ``persense gcs --initial-record`` gets in the closed loop
    (the station's plan view kept after ``plan_view_steps``)."""
    s = load_settings(None)
    city = load_map(s.map)
    spec = dataclasses.replace(s.scenario, duration=duration)
    return run_in_memory(city, s.planner, gcs_settings(s), spec, seed, vehicle=s.vehicle,
                         initial_record=scenario_record(city, spec, seed),
                         plan_view_steps=plan_view_steps)
