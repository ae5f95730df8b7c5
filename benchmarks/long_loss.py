"""What one prediction costs the longer the target has been lost, with and without a carry.

Without ``prediction.carry_after`` the road levels propagate every lost step again at each
planning step (Alg. 3 from the last fix), so a prediction's time grows with the loss. With
it, each prediction after the first ``carry_after`` seconds continues the previous one
(:class:`planner.prediction.LostCarry`): one propagation step, whatever the loss.

Prints, per level and for a target lost for 1 s up to ``--longest`` s, the median time of
a fresh prediction (``--repeats`` calls at that ``lost_for``) and the median time of the
carried predictions of one continuous loss around that time (the chain of predictions a
planner makes once a second). A benchmark, not a test: run it on a quiet machine.

    .venv/bin/python benchmarks/long_loss.py [--longest 3600] [--carry-after 30]
        [--levels none,all] [--repeats 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from planner.config import INFORMATION_LEVELS, PredictionParams, TargetParams
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.patterns import PatternAccuracies
from planner.prediction import Predictor, ProbabilityMap, TargetEstimate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--longest", type=int, default=3600, help="longest loss, s")
    ap.add_argument("--carry-after", type=float, default=30.0, help="carry_after, s")
    ap.add_argument("--levels", default="none,all")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    levels = [lv for lv in args.levels.split(",") if lv in INFORMATION_LEVELS]
    city = generate_manhattan(ManhattanSpec(), np.random.default_rng(7))
    target = TargetParams()
    fresh = Predictor(city, params=PredictionParams(carry_after=None), target=target, dt=1.0)
    carrying = Predictor(city, params=PredictionParams(carry_after=args.carry_after),
                         target=target, dt=1.0)
    roads = city.roads
    a, b = roads.node_xy[roads.seg_nodes[0]]
    along = (b - a) / np.linalg.norm(b - a)
    fix = TargetEstimate(t=0.0, position=a + 0.4 * (b - a), velocity=12.0 * along,
                         position_sigma=3.0)
    acc = PatternAccuracies(traffic_rules=0.9, shortest_path=1.0, decelerating=0.7,
                            high_turn_ratio=0.5, slowing_down=True, origin_node=0)
    marks = [m for m in (1, 15, 60, 300, 1200, 3600, 10800) if m <= args.longest]

    print(f"Predictor.predict of a lost target, Table 1 city, N_sim 100, k* 7; carried from "
          f"{args.carry_after:g} s; medians in ms")
    print(f"{'level':9s} {'lost for':>9s} {'fresh':>9s} {'carried':>9s}")
    for level in levels:
        # One continuous loss, predicted once a second with each map's carry.
        rng = np.random.default_rng(1)
        chain: list[float] = []
        last: ProbabilityMap | None = None
        for j in range(args.longest + 1):
            est = dataclasses.replace(fix, lost_for=float(j))
            t0 = time.perf_counter()
            last = carrying.predict(est, rng, accuracies=acc, level=level,
                                    carry=last.carry if last is not None else None)
            chain.append(time.perf_counter() - t0)
        for mark in marks:
            times = []
            for r in range(args.repeats):
                est = dataclasses.replace(fix, lost_for=float(mark))
                t0 = time.perf_counter()
                fresh.predict(est, np.random.default_rng(r), accuracies=acc, level=level)
                times.append(time.perf_counter() - t0)
            window = chain[max(mark - 5, 0): mark + 5]
            print(f"{level:9s} {mark:>7d} s {np.median(times) * 1e3:9.2f} "
                  f"{np.median(window) * 1e3:9.2f}")


if __name__ == "__main__":
    main()
