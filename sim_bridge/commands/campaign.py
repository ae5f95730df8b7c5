"""``persense campaign``: the Monte Carlo campaign of paper section 6, reproducing Table 2.

Command-line options override the configuration's ``campaign:`` section, which overrides the
defaults of :class:`sim_bridge.campaign.CampaignSettings`. Every invalid argument ends the
program with exit status 2 and a message naming it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from gcs.commands.arguments import (
    first_free_dir,
    human_lines,
    int_at_least,
    unused_dir,
    writable_dir,
)
from gcs.gcs_config import ROAD_LEVELS, check_level_on_map
from gcs.progress import ProgressBar, format_duration
from gcs.settings import Settings, load_map, load_settings, read_map_file, settings_from_mapping
from planner.config import INFORMATION_LEVELS, PLANNERS, dataclass_from_mapping
from planner.errors import ConfigError, MapError
from planner.manhattan import ManhattanSpec
from sim_bridge.campaign import (
    Campaign,
    CampaignInterrupted,
    CampaignSettings,
    check_scheduler,
    run_campaign,
    select_keys,
)
from sim_bridge.campaign_report import (
    SampleFigures,
    format_tables,
    summarise,
    write_outputs,
    write_runs_csv,
)
from sim_bridge.sweep import SweepSpec, format_sweep, parse_sweep, summarise_sweep, with_value
from sim_bridge.target import BEHAVIOURS

__all__ = ["MAX_RUNS", "add_parser", "run"]

_SCHEDULER = re.compile(r"^tcp://(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>\d{1,5})$")


def _key_list(valid: Sequence[str], what: str) -> Callable[[str], tuple[str, ...]]:
    def parse(text: str) -> tuple[str, ...]:
        try:
            return select_keys([v.strip() for v in text.split(",") if v.strip()], valid, what)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return parse


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, not {text}")
    return v


def _scheduler(text: str) -> str:
    m = _SCHEDULER.match(text)
    if m is None:
        raise argparse.ArgumentTypeError(f"{text!r} is not of the form tcp://HOST:PORT")
    if not 1 <= int(m["port"]) <= 65535:
        raise argparse.ArgumentTypeError(f"port {m['port']} is not in 1..65535")
    return text


def _sweep(text: str) -> SweepSpec:
    try:
        return parse_sweep(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "campaign", help="run the Monte Carlo campaign of paper section 6 (Table 2)",
        description="Run every behaviour, information level and planner over N scenarios "
                    "per behaviour and print Table 2; write summary.json, runs.csv, "
                    "table2.md and figures to --out.")
    p.add_argument("--config", metavar="FILE",
                   help="configuration file (default: embedded paper defaults)")
    p.add_argument("--scenarios", type=int_at_least(1), metavar="N",
                   help="scenarios per behaviour (default 20, the paper's)")
    p.add_argument("--behaviours", type=_key_list(BEHAVIOURS, "behaviour"), metavar="A,B",
                   help=f"behaviour sets (default all: {','.join(BEHAVIOURS)})")
    p.add_argument("--levels", type=_key_list(INFORMATION_LEVELS, "level"), metavar="A,B",
                   help=f"information levels (default all: {','.join(INFORMATION_LEVELS)})")
    p.add_argument("--first", type=int_at_least(0), default=0, metavar="I",
                   help="index of the first scenario (default 0): --first 17 --scenarios 1 "
                        "reruns scenario 17 alone")
    p.add_argument("--planner", type=_key_list(PLANNERS, "planner"), metavar="NAME[,NAME]",
                   help=f"planner modes, tables side by side (default paper, the "
                        f"paper's method; valid: {','.join(PLANNERS)})")
    p.add_argument("--map", metavar="FILE",
                   help="run every scenario on this persense map instead of generated cities")
    p.add_argument("--seed", type=int_at_least(0), metavar="S",
                   help="run seeds are SeedSequence([S, behaviour index, scenario index])")
    p.add_argument("--duration", type=_positive, metavar="SECONDS",
                   help="simulated seconds per run (default: scenario.duration, 300)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int_at_least(1), metavar="K",
                       help="processes (default: every core; 1 runs in this process)")
    where.add_argument("--scheduler", type=_scheduler, metavar="tcp://HOST:PORT",
                       help="send the runs to this Dask distributed scheduler")
    p.add_argument("--out", metavar="DIR",
                   help="output directory, which must not hold an earlier campaign's results "
                        "(default: runs/campaign, or the first free runs/campaign-N)")
    p.add_argument("--traces", action="store_true",
                   help="also write every run's trace CSV and the maps they ran on")
    p.add_argument("--sweep", type=_sweep, metavar="KEY=V1,V2,...",
                   help="a sensitivity study: run the campaign once per value of the "
                        "configuration field KEY (planner.guidance.w2=0.1,0.01; lists in "
                        "brackets: scenario.target.cruise_speed_range=[5,25],[8,20]) on the "
                        "same seeds, and print per level each value's mean and its paired "
                        "difference to the first value with its standard error; writes "
                        "sweep.md, sweep.json and runs-J.csv per value to --out")
    p.add_argument("--json", action="store_true",
                   help="print summary.json's content as the last line of stdout")
    cache = p.add_mutually_exclusive_group()
    cache.add_argument("--cache", metavar="DIR",
                       help="keep the per-map visibility tables in this directory across "
                            "runs (default: $PERSENSE_CACHE when set, else memory only: on "
                            "generated cities filling the rows costs no more than reading "
                            "them, docs/performance.md)")
    cache.add_argument("--no-cache", action="store_true",
                       help="keep the visibility tables in memory only, even with "
                            "$PERSENSE_CACHE set")
    p.set_defaults(run=run)


# Runs per campaign: the runs are listed before the first starts and every outcome is kept
# until the tables are written, so --scenarios 10**9 asked for 2·10^10 run records (terabytes
# of memory) before anything ran. 100000 runs (a day on one core at the paper's settings) is
# 250 times the full Table 2; a longer campaign is split with --first.
MAX_RUNS = 100_000


def _error(argument: str, message: str) -> int:
    print(f"persense campaign: argument {argument}: {message}", file=sys.stderr)
    return 2


def _cache_dir(args: argparse.Namespace) -> str | None:
    """The campaign's disk cache: ``--cache``, else ``$PERSENSE_CACHE``, else none.

    Unlike the daemon's, a campaign's cache is opt-in: a full Table 2 campaign on 100 generated
    cities took 150.5 s without it, 198.5 s writing it and 149.6 s reading it back (2 workers),
    because each city's rows are filled about as fast as they are read and decompressed.
    """
    if args.no_cache:
        return None
    if args.cache:
        return str(args.cache)
    env = os.environ.get("PERSENSE_CACHE")
    return env if env else None


# What a campaign leaves in its folder; a folder holding one of them is never written again.
CAMPAIGN_RESULTS = ("summary.json", "runs.csv", "runs.partial.csv", "table2.md", "sweep.json")


def _output_dir(args: argparse.Namespace, cs: CampaignSettings, section: Any,
                where: str) -> Path:
    """Where the campaign writes: ``--out`` or ``campaign.out``, refused when it holds an
    earlier campaign's results; the embedded default ``runs/campaign`` moves on to the first
    free ``runs/campaign-N`` instead."""
    if args.out is not None:
        return unused_dir(args.out, option="--out", results=CAMPAIGN_RESULTS)
    if "out" in section:
        return unused_dir(cs.out, option=f"{where}: campaign.out", results=CAMPAIGN_RESULTS)
    try:
        return unused_dir(cs.out, option="--out", results=CAMPAIGN_RESULTS)
    except ConfigError:
        return first_free_dir(Path(cs.out), option="--out")


def run(args: argparse.Namespace) -> int:
    settings = load_settings(args.config)
    where = settings.path or "<defaults>"
    try:
        cs = dataclass_from_mapping(CampaignSettings, settings.section("campaign"), "campaign")
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc.field}", exc.reason) from None
    overrides = {"scenarios": args.scenarios, "behaviours": args.behaviours,
                 "levels": args.levels, "planners": args.planner, "seed": args.seed,
                 "out": args.out}
    cs = dataclasses.replace(cs, **{k: v for k, v in overrides.items() if v is not None})
    scenario = settings.scenario
    if args.duration is not None:
        scenario = dataclasses.replace(scenario, duration=args.duration)
        if round(args.duration / settings.planner.dt) < 1:
            return _error("--duration", f"{args.duration:g} s is shorter than one time step "
                                        f"({settings.planner.dt:g} s)")
    if args.map is not None:
        try:
            city = read_map_file(args.map)
        except MapError as exc:
            return _error("--map", str(exc))
        maps = f"the map {args.map}"
    elif settings.map.file is not None:
        city = load_map(settings.map)
        maps = f"the map {settings.map.file}"
    elif cs.maps == "shared":
        city = load_map(settings.map)
        maps = f"one generated city (map.seed {settings.map.seed})"
    else:
        city = None
        maps = "a generated city per scenario"
    # A road level on a map without road cells would fail every run of that level.
    road_levels = [lv for lv in cs.levels if lv in ROAD_LEVELS]
    if city is not None and road_levels:
        try:
            check_level_on_map(road_levels[0], city, field=f"{where}: campaign.levels",
                               map_name=maps)
        except ConfigError as exc:
            if args.levels:
                return _error("--levels", exc.reason)
            raise
    runs = len(cs.planners) * len(cs.behaviours) * cs.scenarios * len(cs.levels)
    if runs > MAX_RUNS:
        message = (f"{cs.scenarios} scenarios make {runs} runs, more than {MAX_RUNS}; split "
                   "the campaign with --first")
        if args.scenarios is not None:
            return _error("--scenarios", message)
        raise ConfigError(f"{where}: campaign.scenarios", message)
    if args.scheduler is not None:
        # Before anything is printed: run_campaign would draw the progress bar first.
        check_scheduler(args.scheduler)
    # Every file is written after the last run: a directory that cannot be written must
    # stop the campaign before the first (and is made only once the inputs are valid).
    try:
        out = writable_dir(_output_dir(args, cs, settings.section("campaign"), where))
    except ConfigError as exc:
        if exc.field != "--out":
            raise
        return _error("--out", exc.reason)
    if args.sweep is not None:
        return _run_sweep(args, settings, cs, scenario, city, out)
    manhattan = dataclass_from_mapping(ManhattanSpec, settings.map.manhattan, "map.manhattan")
    campaign = Campaign(
        config=settings.planner, vehicle=settings.vehicle, scenario=scenario,
        behaviours=cs.behaviours, levels=cs.levels, planners=cs.planners,
        scenarios=cs.scenarios, seed=cs.seed, first=args.first, manhattan=manhattan,
        city=city,
        traces=args.traces,
        cache_dir=_cache_dir(args),
    )
    runner = (f"Dask scheduler {args.scheduler}" if args.scheduler
              else f"{args.workers or 'every core as'} worker(s)")
    say = human_lines(json_out=args.json)
    say(f"campaign: {campaign.n_runs} runs ({len(cs.planners)} planner(s) x "
          f"{len(cs.behaviours)} behaviour(s) x {cs.scenarios} scenario(s)"
          f"{f' from index {args.first}' if args.first else ''} x "
          f"{len(cs.levels)} level(s)), {campaign.steps} steps each, seed {cs.seed}, "
          f"on {maps}, {runner}")
    # The sample run's figures are drawn on the first core the pool leaves idle.
    figures = SampleFigures(campaign, out)
    try:
        result = run_campaign(campaign, workers=args.workers, scheduler=args.scheduler,
                              progress=ProgressBar(sys.stderr), tail=figures.start)
    except CampaignInterrupted as exc:
        # The runs that finished are kept, under a name that no complete campaign writes.
        partial = out / "runs.partial.csv"
        write_runs_csv(partial, exc.partial)
        print(f"\ninterrupted: {len(exc.partial.outcomes)} of {campaign.n_runs} runs "
              f"finished, written to {partial}", file=sys.stderr, flush=True)
        raise
    summary = summarise(result)
    written = write_outputs(result, out, summary, sample_figures=figures.join())
    say("")
    say(format_tables(summary))
    say("")
    say(f"wall time {format_duration(result.wall_s)} ({result.wall_s:.1f} s), median "
        f"planning step {summary['plan_step_ms_median']:.2f} ms")
    if len(cs.planners) > 1:
        for p in cs.planners:
            steps = np.concatenate([o.plan_step_s for o in result.outcomes
                                    if o.task.planner == p])
            say(f"  planner {p}: median planning step {float(np.median(steps)) * 1e3:.2f} ms")
    traces = sum(1 for p in written if p.parent.name == "traces")
    say(f"wrote {len(written) - traces} files to {out}"
        + (f" and {traces} traces to {out / 'traces'}" if traces else ""))
    if args.json:
        print(json.dumps(json.loads((out / "summary.json").read_text(encoding="utf-8"))))
    return 0


def _run_sweep(args: argparse.Namespace, settings: Settings, cs: CampaignSettings,
               scenario: Any, city: Any, out: Path) -> int:
    """``--sweep``: one campaign per value on the same seeds, then the paired table."""
    spec: SweepSpec = args.sweep
    where = settings.path or "<defaults>"
    if spec.key.startswith("map.") and (args.map is not None or settings.map.file is not None):
        return _error("--sweep", f"{spec.key} has no effect: the campaign runs on a map file")
    say = human_lines(json_out=args.json)
    every = []
    for j, value in enumerate(spec.values):  # every value checked before the first run
        try:
            every.append(settings_from_mapping(with_value(settings.raw, spec.key, value),
                                               settings.path))
        except ConfigError as exc:
            return _error("--sweep", f"{spec.key}={spec.texts[j]}: {exc}")
    results = []
    for j, swept in enumerate(every):
        run_scenario_spec = dataclasses.replace(swept.scenario, duration=scenario.duration)
        run_city = city
        if city is not None and settings.map.file is None and args.map is None:
            run_city = load_map(swept.map)  # campaign.maps shared: the swept city
        manhattan = dataclass_from_mapping(ManhattanSpec, swept.map.manhattan, "map.manhattan")
        campaign = Campaign(
            config=swept.planner, vehicle=swept.vehicle, scenario=run_scenario_spec,
            behaviours=cs.behaviours, levels=cs.levels, planners=cs.planners,
            scenarios=cs.scenarios, seed=cs.seed, first=args.first, manhattan=manhattan,
            city=run_city, cache_dir=_cache_dir(args),
        )
        say(f"sweep {spec.key}={spec.texts[j]} ({j + 1}/{len(spec.values)}): "
            f"{campaign.n_runs} runs, {campaign.steps} steps each, seed {cs.seed} ({where})")
        result = run_campaign(campaign, workers=args.workers, scheduler=args.scheduler,
                              progress=ProgressBar(sys.stderr))
        write_runs_csv(out / f"runs-{j}.csv", result)
        results.append(result)
    summary = summarise_sweep(spec, results)
    text = format_sweep(summary)
    (out / "sweep.md").write_text(text, encoding="utf-8")
    (out / "sweep.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    say("")
    say(text.rstrip())
    say(f"wrote sweep.md, sweep.json and {len(results)} runs-J.csv to {out}")
    if args.json:
        print(json.dumps(summary))
    return 0
