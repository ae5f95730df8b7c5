"""Median Predictor.predict() time per information level on the Table 1 city.

N_sim and k* default to the configuration's (100 and 7). Each call predicts from a fresh
estimate on a random road position, with all four patterns recognised at level ``all``.
A benchmark, not a test: run it on a quiet machine.

    .venv/bin/python benchmarks/prediction_bench.py [--calls 500] [--n-sim 100] [--horizon 7]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from planner.config import INFORMATION_LEVELS, PredictionParams, TargetParams
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.patterns import PatternAccuracies
from planner.prediction import Predictor, TargetEstimate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=500)
    ap.add_argument("--n-sim", type=int, default=100)
    ap.add_argument("--horizon", type=int, default=7)
    ap.add_argument("--lost-for", type=float, default=0.0, help="s since the last detection")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    city = generate_manhattan(ManhattanSpec(), np.random.default_rng(7))
    params = PredictionParams(n_sim=args.n_sim, horizon=args.horizon)
    t0 = time.perf_counter()
    predictor = Predictor(city, params=params, target=TargetParams(), dt=1.0)
    build_ms = (time.perf_counter() - t0) * 1e3
    acc = PatternAccuracies(traffic_rules=0.9, shortest_path=1.0, decelerating=0.7,
                            high_turn_ratio=0.5, slowing_down=True, origin_node=0)

    rng = np.random.default_rng(args.seed)
    roads = city.roads
    estimates = []
    for _ in range(args.calls):
        k = int(rng.integers(len(roads.segments)))
        a, b = roads.node_xy[roads.seg_nodes[k]]
        along = (b - a) / np.linalg.norm(b - a)
        estimates.append(TargetEstimate(
            t=0.0, position=a + rng.random() * (b - a),
            velocity=rng.uniform(0.0, 25.0) * along * rng.choice([-1.0, 1.0]),
            position_sigma=3.0, lost_for=args.lost_for,
        ))

    print(f"Predictor.predict, Table 1 city, N_sim {args.n_sim}, k* {args.horizon}, "
          f"lost_for {args.lost_for:g} s, {args.calls} calls (construction {build_ms:.0f} ms)")
    for level in INFORMATION_LEVELS:
        times = []
        for i, est in enumerate(estimates):
            draw = np.random.default_rng(i)
            t0 = time.perf_counter()
            predictor.predict(est, draw, accuracies=acc, level=level)
            times.append(time.perf_counter() - t0)
        ms = np.array(times) * 1e3
        print(f"  {level:9s} median {np.median(ms):6.2f} ms   p90 {np.percentile(ms, 90):6.2f} ms")


if __name__ == "__main__":
    main()
