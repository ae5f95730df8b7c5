"""Median planning-step time of PlannerSession: 2 UAVs, N_sim default, t* = 7 (paper Table 1).

Prints the median and p90 of a full step and of its parts (prediction, guidance), measured
over a closed-loop run on the Table 1 city. A benchmark, not a test: run it on a quiet machine
and compare ratios measured in one run.

    .venv/bin/python benchmarks/plan_step.py [--steps 300] [--level all] [--uavs 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from planner.config import PlannerConfig
from planner.guidance import plan_guidance
from planner.kinematics import UavState
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.session import PlannerSession
from sim_bridge.closed_loop import ScenarioSpec, run_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--level", default="all")
    ap.add_argument("--uavs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    city = generate_manhattan(ManhattanSpec(), np.random.default_rng(0))
    config = PlannerConfig().with_level(args.level)
    spec = ScenarioSpec(behaviour="traffic_rules", duration=float(args.steps), n_uavs=args.uavs)
    result = run_scenario(city, config, spec, np.random.SeedSequence(args.seed),
                          snapshot_step=args.steps // 2)
    step_ms = result.plan_step_s * 1e3
    print(f"planning step, {args.uavs} UAVs, N_sim {config.prediction.n_sim}, "
          f"t* {config.prediction.horizon}, level {args.level}, {result.steps} steps")
    print(f"  full step   median {np.median(step_ms):7.2f} ms   "
          f"p90 {np.percentile(step_ms, 90):7.2f} ms")

    # The parts, re-run on one fixed state so that they are measured on equal inputs.
    session = PlannerSession(city, config, seed=0)
    session.cue(0.0, (500.0, 500.0), (10.0, 0.0))
    uavs = [UavState(uav_id=i, x=500.0 + 200 * i, y=300.0, z=100.0 + 10 * i, psi=0.0,
                     speed=29.0) for i in range(args.uavs)]
    plan = session.step(0.0, uavs, [])
    assert plan.estimate is not None
    pred_ms, guid_ms = [], []
    for _ in range(50):
        t0 = time.perf_counter()
        pred = session.predictor.predict(plan.estimate, session.rng, accuracies=plan.accuracies)
        t1 = time.perf_counter()
        plan_guidance(uavs, pred, session.visibility, uav=config.uav, params=config.guidance,
                      dt=config.dt)
        t2 = time.perf_counter()
        pred_ms.append((t1 - t0) * 1e3)
        guid_ms.append((t2 - t1) * 1e3)
    print(f"  prediction  median {np.median(pred_ms):7.2f} ms")
    print(f"  guidance    median {np.median(guid_ms):7.2f} ms  (visibility + joint search)")
    print(f"  visibility ratio of the run {result.visibility_ratio:.3f}")


if __name__ == "__main__":
    main()
