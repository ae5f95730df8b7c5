"""``persense demo``: the main job, on embedded defaults.

Starts ``persense gcs`` and ``persense sim`` as two processes talking MAVLink over loopback
UDP, in lockstep (2 UAVs, a ``traffic_rules`` target, 300 s by default; detections come
over MAVLink, so no broker is needed), and prints the visibility ratio measured from the
simulator's truth log. The tlog, the truth log and a trajectory PNG go to ``--out DIR``
(default ``runs/<timestamp>/``). ``--in-process`` runs the same scenario in one process
without MAVLink (``sim_bridge.closed_loop.run_scenario``); with ``--out`` its trace goes
there as ``truth.csv``, with the trajectory PNG. ``--map FILE`` flies a persense map (for
example a town from ``persense map import``) instead of the configured one, in both modes.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import dataclasses
import datetime
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs.commands.arguments import (
    first_free_dir,
    human_lines,
    unused_dir,
    writable_dir,
)
from gcs.gcs_config import check_planner_level
from gcs.settings import Settings, load_map, load_settings, read_map_file
from planner.citymap import CityMap
from planner.errors import ConfigError
from sim_bridge.closed_loop import run_scenario, trace_columns
from sim_bridge.closed_loop_run import ClosedLoopSpec, read_truth_log, run_closed_loop
from sim_bridge.faults import load_fault_schedule
from sim_bridge.target import BEHAVIOURS

__all__ = ["add_parser", "run"]


def add_parser(sub: Any) -> None:
    p = sub.add_parser("demo", help="the MAVLink closed loop (simulator + daemon) on defaults")
    p.add_argument("--config", help="configuration file (default: embedded paper defaults)")
    p.add_argument("--map", metavar="FILE",
                   help="persense map JSON to fly, e.g. from persense map import (default: "
                        "the configured map); both programs are given it")
    p.add_argument("--behaviour", default="traffic_rules", choices=BEHAVIOURS,
                   help="the target's behaviour (default traffic_rules)")
    p.add_argument("--duration", type=_positive, default=300.0, metavar="S",
                   help="simulated seconds (default 300)")
    p.add_argument("--uavs", type=int, default=2, choices=range(1, 17), metavar="N",
                   help="UAVs, 1 to 16 (default 2)")
    p.add_argument("--seed", type=int, default=1,
                   help="scenario seed, >= 0: target, UAV starts, noise, planner (default 1)")
    p.add_argument("--out", metavar="DIR",
                   help="output folder (default runs/<timestamp>/; with --in-process, none: "
                        "nothing is written unless --out is given)")
    p.add_argument("--faults", metavar="FILE", help="simulator fault schedule (YAML)")
    p.add_argument("--in-process", action="store_true",
                   help="one process, no MAVLink (the campaign's closed loop)")
    p.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    p.set_defaults(run=run)


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    # inf passed here and failed later, in-process as scenario.duration and over MAVLink
    # as a traceback when the simulator refused it.
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"{text!r} must be a finite number > 0")
    return v


def _output_folder(out: str | None) -> Path:
    """``--out``, which must not hold a run already (a run is never overwritten), or a new
    ``runs/<timestamp>[-n]/`` (the first free n: demos started in the same second).

    Raises:
        ConfigError: ``--out`` holds a run.
    """
    if out is not None:
        return unused_dir(out, option="--out", results=("gcs.tlog", "truth.csv"))
    stamp = datetime.datetime.now().strftime("%Y%m%dT%H%M%S")
    return first_free_dir(Path("runs") / stamp, option="--out")


def run(args: argparse.Namespace) -> int:
    # What the two processes would refuse is checked here first: a bad value is then one
    # line naming it, not a process that failed.
    settings = load_settings(args.config)
    city = _city(args, settings)
    check_planner_level(settings, city, args.map or settings.map.file)
    if args.seed < 0:
        raise ConfigError("--seed", f"must be >= 0, not {args.seed}")
    if args.in_process:
        if args.faults:
            # The fault schedule acts on the simulator's links, which the in-process loop
            # has none of: accepting it would run a different experiment than asked.
            raise ConfigError("--faults", "needs the two-process demo; --in-process has no "
                              "MAVLink links to fault")
        return _run_in_process(args, settings, city)
    if args.faults:
        load_fault_schedule(args.faults, n_uavs=args.uavs)
    out = writable_dir(_output_folder(args.out))
    say = human_lines(json_out=args.json)
    spec = ClosedLoopSpec(seed=args.seed, behaviour=args.behaviour, n_uavs=args.uavs,
                          duration=args.duration, config=args.config, map=args.map,
                          faults=args.faults)
    say(f"closed loop: persense sim + persense gcs over loopback UDP, lockstep; "
        f"{args.behaviour}, {args.uavs} UAVs, {args.duration:g} s, seed {args.seed}"
        f"{_on_map(args)}; output {out}/")
    result = asyncio.run(run_closed_loop(spec, out))
    from sim_bridge.figures import plot_trajectory

    png = out / "trajectory.png"
    plot_trajectory(city, read_truth_log(result.truth_log), args.uavs, png,
                    title=f"{args.behaviour}, seed {args.seed}: visibility "
                          f"{result.visibility:.3f} (MAVLink closed loop)")
    latency = result.final_status.get("latency_ms", {})
    say(f"visibility ratio {result.visibility:.3f} over {result.steps} steps "
        f"(wall {result.wall_s:.1f} s; step latency median "
        f"{_ms(latency.get('median'))}, p99 {_ms(latency.get('p99'))})")
    say(f"tlog {result.tlog}\ntruth log {result.truth_log}\ntrajectory {png}")
    if args.json:
        print(json.dumps({
            "visibility": result.visibility, "steps": result.steps, "tlog": str(result.tlog),
            "truth_log": str(result.truth_log), "trajectory": str(png),
            "wall_s": result.wall_s, "latency_ms": latency, "behaviour": args.behaviour,
            "seed": args.seed, "mode": "mavlink"}))
    return 0


def _city(args: argparse.Namespace, settings: Settings) -> CityMap:
    """The map to fly: ``--map``, else the configuration's (a file or a generated city)."""
    return read_map_file(args.map) if args.map else load_map(settings.map)


def _on_map(args: argparse.Namespace) -> str:
    return f", on the map {args.map}" if args.map else ""


def _ms(value: Any) -> str:
    return f"{value:.1f} ms" if isinstance(value, int | float) else "n/a"


def _write_truth_log(path: Path, trace: dict[str, NDArray[np.float64]], n_uavs: int) -> None:
    """The in-process run's trace as the simulator writes its truth log: the same columns
    (``closed_loop.trace_columns``), every value at full precision."""
    cols = trace_columns(n_uavs)
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(cols)
        w.writerows(np.column_stack([trace[c] for c in cols]).tolist())


def _run_in_process(args: argparse.Namespace, settings: Settings, city: CityMap) -> int:
    """``run_scenario`` on the demo's scenario. With ``--out``, the files of the MAVLink
    demo that exist without MAVLink go there: ``truth.csv`` (the run's trace, which is its
    truth) and ``trajectory.png``; there is no tlog, status or process log. Without
    ``--out`` nothing is written: the in-process run is the quick check of a scenario."""
    out = writable_dir(_output_folder(args.out)) if args.out is not None else None
    spec = dataclasses.replace(settings.scenario, behaviour=args.behaviour,
                               duration=args.duration, n_uavs=args.uavs)
    started = time.perf_counter()
    # Recording the trace does not change the run (it only copies states).
    result = run_scenario(city, settings.planner, spec, np.random.SeedSequence(args.seed),
                          vehicle=settings.vehicle, record_trace=out is not None)
    wall = time.perf_counter() - started
    ms = float(np.median(result.plan_step_s) * 1e3)
    say = human_lines(json_out=args.json)
    say(f"behaviour {args.behaviour}, {args.uavs} UAVs, {result.steps} steps of "
        f"{settings.planner.dt:g} s, level {settings.planner.prediction.level}{_on_map(args)} "
        f"(in process)")
    say(f"visibility ratio {result.visibility_ratio:.3f}  "
        f"(median planning step {ms:.2f} ms, wall {wall:.1f} s)")
    files: dict[str, str] = {}
    if out is not None:
        from sim_bridge.figures import plot_trajectory

        assert result.trace is not None
        truth, png = out / "truth.csv", out / "trajectory.png"
        _write_truth_log(truth, result.trace, args.uavs)
        plot_trajectory(city, result.trace, args.uavs, png,
                        title=f"{args.behaviour}, seed {args.seed}: visibility "
                              f"{result.visibility_ratio:.3f} (in process)")
        say(f"truth log {truth}\ntrajectory {png}")
        files = {"truth_log": str(truth), "trajectory": str(png)}
    if args.json:
        print(json.dumps({"visibility": result.visibility_ratio, "steps": result.steps,
                          "plan_step_ms_median": ms, "wall_s": wall,
                          "behaviour": args.behaviour, "seed": args.seed,
                          "mode": "in-process", **files}))
    return 0
