"""Planning-step time of the ``paper`` and ``cooperative`` planners on one scenario.

Runs the same closed-loop scenario (Table 1 city, 2 UAVs) with each planner, alternating
them ``--repeats`` times so that both see the same machine load, and prints the median and
p90 of the full step over all repetitions and the run's visibility; then times the
cooperative step's parts (the H-step prediction, line of sight of the candidate paths, the
candidate tables as a whole, the whole guidance) on one fixed state. A benchmark, not a
test: compare figures measured in one run.

    .venv/bin/python benchmarks/cooperative_step.py [--steps 300] [--level all] [--repeats 3]
        [--config configs/paper.yaml]

With ``--config`` the planner parameters come from that file's ``planner:`` section (as the
daemon and the campaign read it), so a variant's step time is measured on its own settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from numpy.typing import NDArray

from gcs.settings import load_settings
from planner._coop_visibility import map_entries, visibility_matrix
from planner.config import PlannerConfig
from planner.cooperative import cooperative_tables, plan_cooperative
from planner.errors import ConfigError
from planner.kinematics import UavState
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.prediction import Predictor
from planner.session import PlannerSession
from planner.visibility import VisibilityModel
from sim_bridge.closed_loop import ScenarioSpec, run_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--level", default="all")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--behaviour", default="traffic_rules")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--config", metavar="FILE",
                    help="configuration file whose planner section is timed "
                         "(default: embedded paper defaults)")
    args = ap.parse_args()
    try:
        base = load_settings(args.config).planner if args.config else PlannerConfig()
    except ConfigError as exc:
        ap.error(str(exc))
    city = generate_manhattan(ManhattanSpec(), np.random.default_rng(0))
    spec = ScenarioSpec(behaviour=args.behaviour, duration=float(args.steps))
    # One visibility model for every run, as a campaign shares one per map: its shadow rows
    # are filled on the first run, so the later ones time the steady state.
    vis = VisibilityModel.for_map(city, sensor_range=base.sensor.range)
    steps: dict[str, list[NDArray[np.float64]]] = {"paper": [], "cooperative": []}
    ratio: dict[str, float] = {}
    for _ in range(max(args.repeats, 1)):
        for planner in steps:
            config = base.with_level(args.level).with_planner(planner)
            result = run_scenario(city, config, spec, np.random.SeedSequence(args.seed),
                                  visibility=vis)
            steps[planner].append(result.plan_step_s * 1e3)
            ratio[planner] = result.visibility_ratio
    for planner, runs in steps.items():
        ms = np.concatenate(runs[1:] or runs)  # the first run also fills the shadow rows
        print(f"{planner:12s} full step median {np.median(ms):7.2f} ms  "
              f"p90 {np.percentile(ms, 90):7.2f} ms  visibility {ratio[planner]:.3f}")

    config = base.with_level(args.level).with_planner("cooperative")
    session = PlannerSession(city, config, seed=0)
    session.cue(0.0, (500.0, 500.0), (10.0, 0.0))
    uavs = [UavState(uav_id=i, x=500.0 + 200 * i, y=300.0, z=100.0 + 10 * i, psi=0.0,
                     speed=29.0) for i in range(2)]
    plan = session.step(0.0, uavs, [])
    assert plan.estimate is not None and plan.prediction is not None
    h = config.guidance.cooperative.horizon
    predictor = Predictor(city, params=dataclasses.replace(config.prediction, horizon=h),
                          target=config.target, dt=config.dt)
    parts: dict[str, list[float]] = {"prediction": [], "line of sight": [], "tables": [],
                                     "whole guidance": []}
    for _ in range(50):
        t0 = time.perf_counter()
        pred = predictor.predict(plan.estimate, session.rng, accuracies=plan.accuracies)
        t1 = time.perf_counter()
        tables = cooperative_tables(uavs, pred, session.visibility, uav=config.uav,
                                    params=config.guidance, dt=config.dt)
        t2 = time.perf_counter()
        plan_cooperative(uavs, pred, session.visibility, uav=config.uav,
                         params=config.guidance, dt=config.dt)
        t3 = time.perf_counter()
        entries = map_entries(pred, config.guidance.cooperative.entry_grid)
        t4 = time.perf_counter()
        visibility_matrix(tables.paths, entries, session.visibility)
        t5 = time.perf_counter()
        parts["prediction"].append((t1 - t0) * 1e3)
        parts["line of sight"].append((t5 - t4) * 1e3)
        parts["tables"].append((t2 - t1) * 1e3)
        parts["whole guidance"].append((t3 - t2) * 1e3)
    print(f"cooperative parts (H = {h}, one fixed state, {entries.prob.size} map entries, "
          "50 repetitions):")
    for name, values in parts.items():
        print(f"  {name:15s} median {np.median(values):7.2f} ms")


if __name__ == "__main__":
    main()
