"""``persense demo``: one closed-loop scenario on embedded defaults, printing its visibility."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from typing import Any

import numpy as np

from gcs.settings import load_map, load_settings
from sim_bridge.closed_loop import run_scenario
from sim_bridge.target import BEHAVIOURS


def add_parser(sub: Any) -> None:
    p = sub.add_parser("demo", help="run one closed-loop scenario and print its visibility ratio")
    p.add_argument("--config", help="configuration file (default: embedded paper defaults)")
    p.add_argument("--behaviour", default="traffic_rules", choices=BEHAVIOURS)
    p.add_argument("--duration", type=_positive, default=300.0, help="simulated seconds")
    p.add_argument("--uavs", type=int, default=2, choices=range(1, 17), metavar="N")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    p.set_defaults(run=run)


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return v


def run(args: argparse.Namespace) -> int:
    settings = load_settings(args.config)
    city = load_map(settings.map)
    spec = dataclasses.replace(settings.scenario, behaviour=args.behaviour,
                               duration=args.duration, n_uavs=args.uavs)
    started = time.perf_counter()
    result = run_scenario(city, settings.planner, spec, np.random.SeedSequence(args.seed),
                          vehicle=settings.vehicle)
    wall = time.perf_counter() - started
    ms = float(np.median(result.plan_step_s) * 1e3)
    print(f"behaviour {args.behaviour}, {args.uavs} UAVs, {result.steps} steps of "
          f"{settings.planner.dt:g} s, level {settings.planner.prediction.level}")
    print(f"visibility ratio {result.visibility_ratio:.3f}  "
          f"(median planning step {ms:.2f} ms, wall {wall:.1f} s)")
    if args.json:
        summary = {"visibility": result.visibility_ratio, "steps": result.steps,
                   "plan_step_ms_median": ms, "wall_s": wall, "behaviour": args.behaviour}
        print(json.dumps(summary))
    return 0
