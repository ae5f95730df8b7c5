"""Does a fast path lose visibility? The same campaign with and without it, paired.

Runs one campaign subset twice on the same seeds (so the same cities, targets, UAV starts
and detection noise), once per arm of ``--variant``:
* ``coordinate``: the exhaustive 9^N search of Π2 that the campaign uses for 2 UAVs against
  ``guidance.exhaustive_max_uavs = 1``, which forces sequential best response (coordinate
  descent, docs/performance.md);
* ``carry``: every prediction drawn afresh (``prediction.carry_after: null``) against
  predictions that continue the previous one once the target has been lost for
  ``--carry-after`` s (``prediction.carry_after``, docs/prediction.md).
Prints, per behaviour and level, the mean visibility ratio of each and the paired
difference (second arm − first, mean ± sample standard deviation and ± standard error over
the scenarios), how many runs flew bit-identical trajectories (every trace column equal)
and each arm's wall time. A benchmark, not a test.

    .venv/bin/python benchmarks/paired_campaign.py --variant coordinate|carry
        [--config configs/paper.yaml] [--scenarios 4] [--first 0] [--behaviours a,b]
        [--levels a,b] [--planner paper|cooperative] [--seed 0] [--workers 2]
        [--cache DIR] [--carry-after S]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import tempfile
import time

import numpy as np

from gcs.settings import load_settings
from planner.config import INFORMATION_LEVELS, PLANNERS, PlannerConfig, dataclass_from_mapping
from planner.manhattan import ManhattanSpec
from sim_bridge.campaign import Campaign, CampaignResult, RunOutcome, run_campaign, select_keys
from sim_bridge.target import BEHAVIOURS

_Key = tuple[str, str, int]  # behaviour, level, scenario index
_Arms = tuple[tuple[str, PlannerConfig], tuple[str, PlannerConfig]]


def _coordinate(config: PlannerConfig) -> _Arms:
    """The exhaustive search against coordinate descent (exhaustive_max_uavs = 1)."""
    coordinate = config.replace(
        guidance=dataclasses.replace(config.guidance, exhaustive_max_uavs=1)
    )
    return ("exhaustive", config), ("coordinate", coordinate)


def _carry(config: PlannerConfig, after: float) -> _Arms:
    """Fresh draws at every prediction against carrying samples once the target has been
    lost for ``after`` s."""
    def with_carry(value: float | None) -> PlannerConfig:
        return config.replace(
            prediction=dataclasses.replace(config.prediction, carry_after=value)
        )
    return ("fresh", with_carry(None)), ("carry", with_carry(after))


_VARIANTS = ("coordinate", "carry")


def _by_key(result: CampaignResult) -> dict[_Key, RunOutcome]:
    return {(o.task.behaviour, o.task.level, o.task.index): o for o in result.outcomes}


def _same_flight(a: RunOutcome, b: RunOutcome) -> bool:
    assert a.trace is not None and b.trace is not None
    return a.trace.keys() == b.trace.keys() and all(
        np.array_equal(a.trace[c], b.trace[c]) for c in a.trace
    )


def _cell(diffs: list[float]) -> str:
    d = np.asarray(diffs)
    std = float(d.std(ddof=1)) if len(d) > 1 else 0.0
    return f"{d.mean():+.3f} ± {std:.3f} (± {std / math.sqrt(len(d)):.3f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", choices=tuple(_VARIANTS), required=True)
    ap.add_argument("--config", default="configs/paper.yaml")
    ap.add_argument("--scenarios", type=int, default=4)
    ap.add_argument("--first", type=int, default=0, help="index of the first scenario")
    ap.add_argument("--carry-after", type=float, default=0.0,
                    help="--variant carry: prediction.carry_after of the second arm, s")
    ap.add_argument("--behaviours", default=",".join(BEHAVIOURS))
    ap.add_argument("--levels", default=",".join(INFORMATION_LEVELS))
    ap.add_argument("--planner", choices=PLANNERS, default="paper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cache", default=None,
                    help="visibility cache directory (default: a temporary one, so that the "
                         "second campaign reads the rows the first filled; same answers)")
    args = ap.parse_args()
    settings = load_settings(args.config)
    behaviours = select_keys(args.behaviours.split(","), BEHAVIOURS, "behaviour")
    levels = select_keys(args.levels.split(","), INFORMATION_LEVELS, "level")
    arms = (_coordinate(settings.planner) if args.variant == "coordinate"
            else _carry(settings.planner, args.carry_after))
    manhattan = dataclass_from_mapping(ManhattanSpec, settings.map.manhattan, "map.manhattan")

    with tempfile.TemporaryDirectory(prefix="persense-paired-") as tmp:
        cache = args.cache or tmp
        results = []
        for name, config in arms:
            campaign = Campaign(
                config=config, vehicle=settings.vehicle, scenario=settings.scenario,
                behaviours=behaviours, levels=levels, planners=(args.planner,),
                scenarios=args.scenarios, seed=args.seed, first=args.first,
                manhattan=manhattan, traces=True, cache_dir=cache,
            )
            started = time.perf_counter()
            results.append(_by_key(run_campaign(campaign, workers=args.workers)))
            print(f"{name}: {campaign.n_runs} runs, {settings.scenario.n_uavs} UAVs, "
                  f"{time.perf_counter() - started:.1f} s", flush=True)

    (first_name, _), (second_name, _) = arms
    ex, co = results
    print()
    print(f"Paired difference {second_name} − {first_name} of the visibility ratio, mean ± "
          f"std (± standard error) over {args.scenarios} scenarios per behaviour from index "
          f"{args.first}, seed {args.seed}; identical: runs whose trajectories are "
          f"bit-identical")
    print()
    print(f"| behaviour | level | {first_name} | {second_name} | difference | identical |")
    print("|---|---|---:|---:|---:|---:|")
    all_diffs: dict[str, list[float]] = {lv: [] for lv in levels}
    all_same: dict[str, int] = {lv: 0 for lv in levels}
    for b in behaviours:
        for lv in levels:
            keys = [(b, lv, i) for i in range(args.first, args.first + args.scenarios)]
            e = [ex[k].visibility_ratio for k in keys]
            c = [co[k].visibility_ratio for k in keys]
            same = sum(_same_flight(ex[k], co[k]) for k in keys)
            diffs = [ci - ei for ci, ei in zip(c, e, strict=True)]
            all_diffs[lv] += diffs
            all_same[lv] += same
            print(f"| {b} | {lv} | "
                  f"{np.mean(e):.3f} | {np.mean(c):.3f} | {_cell(diffs)} | "
                  f"{same}/{len(keys)} |")
    for lv in levels:
        n = len(all_diffs[lv])
        e_mean = np.mean([ex[k].visibility_ratio for k in ex if k[1] == lv])
        c_mean = np.mean([co[k].visibility_ratio for k in co if k[1] == lv])
        print(f"| all behaviours | {lv} | {e_mean:.3f} | {c_mean:.3f} | "
              f"{_cell(all_diffs[lv])} | {all_same[lv]}/{n} |")
    every = [d for lv in levels for d in all_diffs[lv]]
    print(f"| all behaviours | every level | "
          f"{np.mean([o.visibility_ratio for o in ex.values()]):.3f} | "
          f"{np.mean([o.visibility_ratio for o in co.values()]):.3f} | {_cell(every)} | "
          f"{sum(all_same.values())}/{len(every)} |")


if __name__ == "__main__":
    main()
