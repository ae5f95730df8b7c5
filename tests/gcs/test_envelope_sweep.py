"""The safety envelope, proven over random scenarios, maps, target behaviours and profiles.

Each run is the MAVLink closed loop in one process (``run_in_memory``): the simulator's core
against the ground station's own policy (``GroundStation``, which passes every command
through ``Geofence.check_command`` and keeps every position setpoint inside the area), the
envelope built by ``envelope_for`` from a random margin around a random Manhattan map (tight
enough that the envelope has to act). The runs rotate through the three guidance profiles
(ArduPlane attitude, position targets, PX4 offboard), since the promise is each profile's.
Asserted at every step of every run: no UAV outside the area, none below the altitude floor,
no two closer than the configured separation. 9 runs in the normal suite; PERSENSE_SLOW=1
runs 201.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import os

import numpy as np
import pytest

from gcs.gcs_config import GcsSettings, GeofenceSettings, envelope_for
from gcs.settings import load_settings
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.seeds import ScenarioStreams
from sim_bridge.mavlink_vehicle import Autopilot
from sim_bridge.memory_loop import run_in_memory
from sim_bridge.target import BEHAVIOURS, TargetSimulator

# (gcs.profile, the simulated autopilot): every way the station guides a vehicle.
PROFILES = (("ardupilot", Autopilot.ARDUPILOT), ("position", Autopilot.ARDUPILOT),
            ("px4", Autopilot.PX4))


def _sweep(runs: int, duration: float) -> dict[str, float]:
    s = load_settings(None)
    rng = np.random.default_rng(20240607)
    worst = {"outside": 0.0, "min_alt": math.inf, "min_sep": math.inf, "runs": 0.0,
             "replaced": 0.0, "timeouts": 0.0}
    replaced_by_profile = dict.fromkeys((p for p, _ in PROFILES), 0)
    for i in range(runs):
        blocks = int(rng.integers(9, 13))
        city = generate_manhattan(ManhattanSpec(blocks_x=blocks, blocks_y=blocks),
                                  np.random.default_rng(int(rng.integers(1 << 31))))
        behaviour = BEHAVIOURS[i % len(BEHAVIOURS)]
        spec = dataclasses.replace(s.scenario, duration=duration, behaviour=behaviour)
        # The operating area: the map with a margin around it, its east part cut off, so
        # that the target drives out of it and the planner would follow: the envelope has
        # to hold the UAVs back. The scenario is one whose target starts far enough west of
        # the cut that every UAV (<= 300 m from it) starts inside with room (the buffer,
        # 200 m) to turn back: a UAV starting 10 m from the edge heading out leaves by a few
        # metres before any turn can bring it back.
        margin = float(rng.uniform(300.0, 500.0))
        around = envelope_for(GcsSettings(geofence=GeofenceSettings(margin=margin)), city,
                              s.planner, bank_limit=math.radians(s.vehicle.bank_limit_deg))
        (west, south), (east, north) = around.polygon.min(axis=0), around.polygon.max(axis=0)
        cut = float(east - margin - (east - west - 2 * margin) * rng.uniform(0.15, 0.3))
        polygon = ((west, south), (cut, south), (cut, north), (west, north))
        for _ in range(100):
            seed = np.random.SeedSequence(int(rng.integers(1 << 31)))
            start = TargetSimulator(city, behaviour, np.random.default_rng(
                ScenarioStreams.of(seed).target), t0=0.0).state
            if start.x < cut - 480.0:
                break
        else:
            raise AssertionError("no scenario starts far enough inside the area")
        profile, autopilot = PROFILES[i % len(PROFILES)]
        settings = GcsSettings(profile=profile, geofence=GeofenceSettings(
            polygon=polygon, min_altitude=60.0, min_separation=10.0))
        envelope = envelope_for(settings, city, s.planner,
                                bank_limit=math.radians(s.vehicle.bank_limit_deg))
        run = run_in_memory(city, s.planner, settings, spec, seed, vehicle=s.vehicle,
                            autopilot=autopilot)
        counters = run.status["counters"]
        replaced_by_profile[profile] += counters["replacements"]
        worst["replaced"] += counters["replacements"]
        worst["timeouts"] += run.lockstep_timeouts
        tr = run.truth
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
    worst.update({f"replaced_{p}": float(n) for p, n in replaced_by_profile.items()})
    return worst


def _check(worst: dict[str, float]) -> None:
    assert worst["outside"] == 0
    assert worst["min_alt"] >= 60.0
    assert worst["min_sep"] >= 10.0
    # The envelope had to act on every profile, and the UAVs stayed inside; every step was
    # answered (a vehicle flying on alone would not test the station).
    assert all(worst[f"replaced_{p}"] > 0 for p, _ in PROFILES)
    assert worst["timeouts"] == 0


def test_the_envelope_holds_over_random_scenarios() -> None:
    _check(_sweep(9, 120.0))


@pytest.mark.slow
@pytest.mark.timeout(3600)
@pytest.mark.skipif(os.environ.get("PERSENSE_SLOW") != "1",
                    reason="set PERSENSE_SLOW=1 for the 201-run sweep")
def test_the_envelope_holds_over_200_random_scenarios() -> None:
    worst = _sweep(201, 150.0)
    print(f"envelope sweep: {worst}")
    _check(worst)
