"""The safety envelope, proven over random scenarios, maps and target behaviours.

Each run is the in-process closed loop (``run_scenario``) with every command passed through
``Geofence.check_command`` exactly as ``GcsDaemon._step`` passes it, the envelope built by
the daemon's ``envelope_for`` from a random margin around a random Manhattan map (tight enough
that the envelope has to act). Asserted at every step of every run: no UAV outside the area,
none below the altitude floor, no two closer than the configured separation. 8 runs in the
normal suite; PERSENSE_SLOW=1 runs 200.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os
from typing import Any

import numpy as np
import pytest

from gcs.gcs_config import GcsSettings, GeofenceSettings, envelope_for
from gcs.safety import Geofence, SafeCommand
from gcs.settings import load_settings
from planner.manhattan import ManhattanSpec, generate_manhattan
from sim_bridge.closed_loop import run_scenario
from sim_bridge.target import BEHAVIOURS


class _CountingGeofence(Geofence):
    """The daemon's geofence, counting how often it replaced a command."""

    replaced = 0

    def check_command(self, **kwargs: Any) -> SafeCommand:
        safe = super().check_command(**kwargs)
        type(self).replaced += safe.replaced
        return safe


def _sweep(runs: int, duration: float) -> dict[str, float]:
    s = load_settings(None)
    rng = np.random.default_rng(20240607)
    worst = {"outside": 0.0, "min_alt": math.inf, "min_sep": math.inf, "runs": 0.0}
    _CountingGeofence.replaced = 0
    for i in range(runs):
        blocks = int(rng.integers(6, 11))
        city = generate_manhattan(ManhattanSpec(blocks_x=blocks, blocks_y=blocks),
                                  np.random.default_rng(int(rng.integers(1 << 31))))
        # Wider than the UAVs start from the target (<= 300 m) plus the buffer (200 m):
        # every UAV starts inside with room to turn back. A UAV starting 10 m from the edge
        # heading out leaves by a few metres before any turn can bring it back.
        margin = float(rng.uniform(510.0, 700.0))
        settings = GcsSettings(geofence=GeofenceSettings(margin=margin, min_altitude=60.0,
                                                         min_separation=10.0))
        fence = envelope_for(settings, city, s.planner,
                             bank_limit=math.radians(s.vehicle.bank_limit_deg))
        envelope = _CountingGeofence(fence.polygon, min_altitude=fence.min_altitude,
                                     bank_limit=fence.bank_limit, buffer=fence.buffer)
        behaviour = BEHAVIOURS[i % len(BEHAVIOURS)]
        spec = dataclasses.replace(s.scenario, duration=duration, behaviour=behaviour)
        seed = np.random.SeedSequence(int(rng.integers(1 << 31)))
        run = run_scenario(city, s.planner, spec, seed, vehicle=s.vehicle, record_trace=True,
                           envelope=envelope)
        assert run.trace is not None
        tr = run.trace
        n = spec.n_uavs
        for j in range(n):
            xy = np.column_stack([tr[f"uav{j}_x"], tr[f"uav{j}_y"]])
            worst["outside"] += float((~envelope.contains(xy)).sum())
            worst["min_alt"] = min(worst["min_alt"], float(tr[f"uav{j}_z"].min()))
        for a, b in itertools.combinations(range(n), 2):
            d = np.sqrt((tr[f"uav{a}_x"] - tr[f"uav{b}_x"]) ** 2
                        + (tr[f"uav{a}_y"] - tr[f"uav{b}_y"]) ** 2
                        + (tr[f"uav{a}_z"] - tr[f"uav{b}_z"]) ** 2)
            worst["min_sep"] = min(worst["min_sep"], float(d.min()))
        worst["runs"] += 1
    worst["replaced"] = float(_CountingGeofence.replaced)
    return worst


def _check(worst: dict[str, float]) -> None:
    assert worst["outside"] == 0
    assert worst["min_alt"] >= 60.0
    assert worst["min_sep"] >= 10.0
    assert worst["replaced"] > 0  # the envelope had to act, and the UAVs stayed inside


def test_the_envelope_holds_over_random_scenarios() -> None:
    _check(_sweep(8, 120.0))


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.skipif(os.environ.get("PERSENSE_SLOW") != "1",
                    reason="set PERSENSE_SLOW=1 for the 200-run sweep")
def test_the_envelope_holds_over_200_random_scenarios() -> None:
    worst = _sweep(200, 150.0)
    print(f"envelope sweep: {worst}")
    _check(worst)
