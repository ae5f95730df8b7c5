"""Where does an information level's sharper prediction go? Prediction accuracy against
visibility, per level, on the campaign's own scenarios.

For every scenario (behaviour b, index i of the campaign with seed S: the same city, target,
UAV starts and noise as ``persense campaign``) and level, the closed loop is flown as the
campaign flies it, and at every planning step the planner's probability map is compared with
the true target: for horizon step m (m·ΔT ahead) the probability mass of the predicted cells
within ``--radius`` m of the true position then. Prints per level the mean visibility ratio,
the mean mass near the truth over all steps and horizon steps, the same at the last horizon
step (k*), and the mean mass while no UAV sees the target (the steps the prediction has to
bring it back). A benchmark, not a test: it measures, it asserts nothing.

    .venv/bin/python benchmarks/prediction_accuracy.py [--config FILE] [--scenarios 2]
        [--first 0] [--seed 0] [--behaviours a,b] [--levels a,b] [--planner paper]
        [--radius 20] [--workers 2]
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from gcs.settings import Settings, load_settings
from planner.config import INFORMATION_LEVELS, PLANNERS, dataclass_from_mapping
from planner.manhattan import ManhattanSpec
from planner.prediction import Predictor
from planner.session import PlanStep
from planner.visibility import VisibilityModel
from sim_bridge.campaign import Campaign, run_seed, select_keys
from sim_bridge.closed_loop import run_scenario, simulate_target
from sim_bridge.target import BEHAVIOURS


def _observer(true_xy: np.ndarray, radius: float, mass: list[float], last: list[float],
              steps: list[int]) -> Callable[[int, PlanStep], None]:
    """run_scenario's ``observe``: appends each step's mass near the truth to the lists."""
    def observe(k: int, plan: PlanStep) -> None:
        p = plan.prediction
        if p is None:
            return
        ahead = []
        for m in range(p.horizon):  # horizon step m + 1 is (m + 1)·ΔT after step k
            if k + m + 1 >= true_xy.shape[0]:
                break
            d = np.linalg.norm(p.cell_xy[m] - true_xy[k + m + 1], axis=1)
            ahead.append(float(p.prob[m][d <= radius].sum()))
        if ahead:
            mass.append(float(np.mean(ahead)))
            last.append(ahead[-1])
            steps.append(k)
    return observe


def _scenario(job: tuple[Settings, str, tuple[str, ...], str, int, int, float]
              ) -> dict[str, dict[str, float]]:
    settings, planner, levels, behaviour, index, seed, radius = job
    manhattan = dataclass_from_mapping(ManhattanSpec, settings.map.manhattan, "map.manhattan")
    campaign = Campaign(config=settings.planner, vehicle=settings.vehicle,
                        scenario=settings.scenario, behaviours=(behaviour,), levels=levels,
                        planners=(planner,), scenarios=1, seed=seed, first=index,
                        manhattan=manhattan)
    cfg = settings.planner
    city = campaign.map_for(behaviour, index)
    spec = dataclasses.replace(settings.scenario, behaviour=behaviour)
    b = BEHAVIOURS.index(behaviour)
    truth = simulate_target(city, spec, run_seed(seed, b, index), cfg.dt)
    true_xy = np.array([[s.x, s.y] for s in truth.states])  # (steps + 1, 2), m
    visibility = VisibilityModel.for_map(city, sensor_range=cfg.sensor.range)
    predictor = Predictor(city, params=cfg.prediction, target=cfg.target, dt=cfg.dt)
    out = {}
    for level in levels:
        mass: list[float] = []  # per step, the mean over the horizon
        last: list[float] = []  # per step, at step k*
        steps: list[int] = []
        observe = _observer(true_xy, radius, mass, last, steps)
        result = run_scenario(city, cfg.with_planner(planner).with_level(level), spec,
                              run_seed(seed, b, index), vehicle=settings.vehicle,
                              visibility=visibility, predictor=predictor, truth=truth,
                              observe=observe)
        seen = np.asarray(result.visible.any(axis=1))[np.asarray(steps, dtype=np.int64)]
        lost = [m for m, s in zip(mass, seen, strict=True) if not s]
        out[level] = {"visibility": result.visibility_ratio, "mass": float(np.mean(mass)),
                      "mass_last": float(np.mean(last)),
                      "mass_lost": float(np.mean(lost)) if lost else float("nan"),
                      "lost_steps": float(len(lost))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--scenarios", type=int, default=2)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--behaviours", default=",".join(BEHAVIOURS))
    ap.add_argument("--levels", default=",".join(INFORMATION_LEVELS))
    ap.add_argument("--planner", choices=PLANNERS, default="paper")
    ap.add_argument("--radius", type=float, default=20.0,
                    help="mass within this distance of the true position counts, m")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    settings = load_settings(args.config)
    behaviours = select_keys(args.behaviours.split(","), BEHAVIOURS, "behaviour")
    levels = select_keys(args.levels.split(","), INFORMATION_LEVELS, "level")
    jobs = [(settings, args.planner, levels, b, i, args.seed, args.radius)
            for b in behaviours for i in range(args.first, args.first + args.scenarios)]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        results: list[dict[str, Any]] = list(pool.map(_scenario, jobs))
    n = len(jobs)
    print(f"planner {args.planner}, {n} scenarios ({args.scenarios} per behaviour from index "
          f"{args.first}), seed {args.seed}, config {args.config or '<defaults>'}; mass: "
          f"predicted probability within {args.radius:g} m of the true position, mean over "
          f"the planning steps and the k* horizon steps (± standard error over scenarios)")
    print()
    print("| level | visibility | mass near truth | mass at step k* | mass while unseen "
          "| unseen steps |")
    print("|---|---:|---:|---:|---:|---:|")
    for lv in levels:
        cells = []
        for key in ("visibility", "mass", "mass_last", "mass_lost", "lost_steps"):
            v = np.array([r[lv][key] for r in results])
            v = v[np.isfinite(v)]
            se = v.std(ddof=1) / np.sqrt(v.size) if v.size > 1 else 0.0
            cells.append(f"{v.mean():.0f}" if key == "lost_steps"
                         else f"{v.mean():.3f} ± {se:.3f}")
        print(f"| {lv} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
