"""What pointing the camera changes: visibility with a field of view, pointing on and off.

Flies each seed through the ground station's own policy against the simulator's core over
MAVLink (:func:`sim_bridge.memory_loop.run_in_memory`, the lockstep closed loop in one
process) with the simulated camera's field of view ``sim.camera.fov_deg`` all around (the
paper's camera), 60 and 30 degrees, and ``gcs.point_camera`` on and off, and prints the
visibility (the share of steps in which some UAV saw the target) per setting, its mean
over the seeds, and the ROI commands the station had accepted per UAV and minute.

    .venv/bin/python benchmarks/camera_pointing.py [--seeds 1 2 3 4] [--duration 120]
        [--autopilot ardupilot]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from gcs.gcs_config import gcs_settings
from gcs.settings import load_map, load_settings
from sim_bridge.closed_loop import scenario_record
from sim_bridge.mavlink_vehicle import Autopilot
from sim_bridge.memory_loop import run_in_memory
from sim_bridge.simulator import CameraParams


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--duration", type=float, default=120.0, help="simulated s per run")
    ap.add_argument("--autopilot", choices=[a.value for a in Autopilot], default="ardupilot")
    args = ap.parse_args()
    s = load_settings(None)
    city = load_map(s.map)
    spec = dataclasses.replace(s.scenario, duration=args.duration)
    gcs = gcs_settings(s)
    if args.autopilot == "px4":
        gcs = dataclasses.replace(gcs, profile="px4")
    print(f"{len(args.seeds)} seeds x {args.duration:.0f} s, {spec.n_uavs} UAVs, "
          f"{args.autopilot}, Table 1 city, level {s.planner.prediction.level}")
    print(f"{'fov':>8} {'pointing':>8} {'visibility':>10}  {'per seed':<40} {'ROI/UAV/min':>11}")
    for fov in (None, 60.0, 30.0):
        for point in (True, False):
            seen, rois = [], 0
            for seed in args.seeds:
                run = run_in_memory(city, s.planner, dataclasses.replace(gcs, point_camera=point),
                                    spec, seed, vehicle=s.vehicle,
                                    initial_record=scenario_record(city, spec, seed),
                                    autopilot=Autopilot(args.autopilot),
                                    camera=CameraParams(fov_deg=fov))
                seen.append(run.visibility_ratio)
                rois += run.status["counters"]["roi_ok"]
            per_min = rois / len(args.seeds) / spec.n_uavs / (args.duration / 60.0)
            label = "all" if fov is None else f"{fov:.0f} deg"
            print(f"{label:>8} {'on' if point else 'off':>8} {np.mean(seen):10.3f}  "
                  f"{' '.join(f'{v:.3f}' for v in seen):<40} {per_min:11.1f}")


if __name__ == "__main__":
    main()
