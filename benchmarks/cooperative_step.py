"""Planning-step time of the ``paper`` and ``cooperative`` planners on one scenario.

Runs the same closed-loop scenario (Table 1 city, 2 UAVs) with each planner and prints the
median and p90 of the full step and the run's visibility; then times the cooperative step's
parts (the H-step prediction, the candidate tables, the joint search) on one fixed state.
A benchmark, not a test: compare figures measured in one run on a quiet machine.

    .venv/bin/python benchmarks/cooperative_step.py [--steps 300] [--level all]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from planner.config import PlannerConfig
from planner.cooperative import cooperative_tables, plan_cooperative
from planner.kinematics import UavState
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.prediction import Predictor
from planner.session import PlannerSession
from sim_bridge.closed_loop import ScenarioSpec, run_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--level", default="all")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--behaviour", default="traffic_rules")
    args = ap.parse_args()
    city = generate_manhattan(ManhattanSpec(), np.random.default_rng(0))
    spec = ScenarioSpec(behaviour=args.behaviour, duration=float(args.steps))
    for planner in ("paper", "cooperative"):
        config = PlannerConfig().with_level(args.level).with_planner(planner)
        result = run_scenario(city, config, spec, np.random.SeedSequence(args.seed))
        ms = result.plan_step_s * 1e3
        print(f"{planner:12s} full step median {np.median(ms):7.2f} ms  "
              f"p90 {np.percentile(ms, 90):7.2f} ms  visibility {result.visibility_ratio:.3f}")

    config = PlannerConfig().with_level(args.level).with_planner("cooperative")
    session = PlannerSession(city, config, seed=0)
    session.cue(0.0, (500.0, 500.0), (10.0, 0.0))
    uavs = [UavState(uav_id=i, x=500.0 + 200 * i, y=300.0, z=100.0 + 10 * i, psi=0.0,
                     speed=29.0) for i in range(2)]
    plan = session.step(0.0, uavs, [])
    assert plan.estimate is not None and plan.prediction is not None
    h = config.guidance.cooperative.horizon
    predictor = Predictor(city, params=dataclasses.replace(config.prediction, horizon=h),
                          target=config.target, dt=config.dt)
    parts: dict[str, list[float]] = {"prediction": [], "tables": [], "whole guidance": []}
    for _ in range(50):
        t0 = time.perf_counter()
        pred = predictor.predict(plan.estimate, session.rng, accuracies=plan.accuracies)
        t1 = time.perf_counter()
        cooperative_tables(uavs, pred, session.visibility, uav=config.uav,
                           params=config.guidance, dt=config.dt)
        t2 = time.perf_counter()
        plan_cooperative(uavs, pred, session.visibility, uav=config.uav,
                         params=config.guidance, dt=config.dt)
        t3 = time.perf_counter()
        parts["prediction"].append((t1 - t0) * 1e3)
        parts["tables"].append((t2 - t1) * 1e3)
        parts["whole guidance"].append((t3 - t2) * 1e3)
    print(f"cooperative parts (H = {h}, one fixed state, 50 repetitions):")
    for name, values in parts.items():
        print(f"  {name:15s} median {np.median(values):7.2f} ms")


if __name__ == "__main__":
    main()
