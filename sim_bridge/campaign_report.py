"""A campaign's results as files and text: summary.json, runs.csv, table2.md, traces, Table 2.

The summary's ``table``, ``std`` and ``delta_pct`` are always nested planner first,
``{planner: {behaviour: {level: value}}}``, even with one planner.
"""

from __future__ import annotations

import csv
import json
import math
import platform
import threading
from pathlib import Path
from typing import Any

import numpy as np
import scipy
from numpy.typing import NDArray

from gcs.version import persense_version
from planner.mapformat import map_to_json

from .campaign import Campaign, CampaignResult, RunOutcome
from .closed_loop import trace_columns

__all__ = [
    "BEHAVIOUR_LABELS",
    "LEVEL_LABELS",
    "SUMMARY_KEYS",
    "SampleFigures",
    "format_tables",
    "numerics_versions",
    "summarise",
    "table_markdown",
    "write_outputs",
    "write_runs_csv",
    "write_sample_figures",
    "write_trace_csv",
]

SUMMARY_KEYS: tuple[str, ...] = (
    "table", "std", "delta_pct", "runs", "scenarios_per_behaviour", "steps", "seed",
    "sensor_range_m", "wall_s", "plan_step_ms_median", "version", "environment",
)

# Row and column names of the paper's Table 2.
BEHAVIOUR_LABELS: dict[str, str] = {
    "random": "Random behaviour",
    "traffic_rules": "Target that follows traffic rules (TFTR)",
    "shortest_path": "Shortest path target (SPT)",
    "high_turn_ratio": "High turning ratio target (HTRT)",
    "decelerating": "Decelerating target (DT)",
}
LEVEL_LABELS: dict[str, str] = {
    "none": "No information",
    "dynamics": "Dynamic information",
    "road": "Road information",
    "all": "All information",
}
RUNS_COLUMNS: tuple[str, ...] = (
    "planner", "behaviour", "level", "scenario", "seed", "visibility_ratio", "steps",
    "uav_visibility", "plan_step_ms_median", "wall_s",
)


def numerics_versions() -> dict[str, str]:
    """The Python, numpy and scipy versions that computed a result.

    A campaign's ratios are bit-identical only within one such set (a numpy or scipy release
    may round a sum differently), so summary.json records it beside persense's version.
    """
    return {"python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__}


def _std(values: NDArray[np.float64]) -> float | None:
    """Sample standard deviation (n - 1); None (null in summary.json) for a single
    scenario, which has none."""
    return float(np.std(values, ddof=1)) if values.size > 1 else None


def summarise(result: CampaignResult, *, version: str | None = None) -> dict[str, Any]:
    """summary.json's content (keys :data:`SUMMARY_KEYS`, in that order).

    ``delta_pct`` is Eq. 55, ``100 · (V_level − V_none) / V_none`` on the scenario means; it
    is null for every level when ``none`` was not run (or its mean is 0).
    """
    c = result.campaign
    ratios: dict[tuple[str, str, str], list[float]] = {}
    for o in result.outcomes:
        t = o.task
        ratios.setdefault((t.planner, t.behaviour, t.level), []).append(o.visibility_ratio)
    table: dict[str, dict[str, dict[str, float]]] = {}
    std: dict[str, dict[str, dict[str, float | None]]] = {}
    delta: dict[str, dict[str, dict[str, float | None]]] = {}
    for p in c.planners:
        table[p], std[p], delta[p] = {}, {}, {}
        for b in c.behaviours:
            vals = {lv: np.array(ratios[(p, b, lv)]) for lv in c.levels}
            table[p][b] = {lv: float(v.mean()) for lv, v in vals.items()}
            std[p][b] = {lv: _std(v) for lv, v in vals.items()}
            base = table[p][b].get("none")
            delta[p][b] = {
                lv: (100.0 * (m - base) / base if base else None)
                for lv, m in table[p][b].items()
            }
    steps = np.concatenate([o.plan_step_s for o in result.outcomes])
    return {
        "table": table,
        "std": std,
        "delta_pct": delta,
        "runs": len(result.outcomes),
        "scenarios_per_behaviour": c.scenarios,
        "steps": c.steps,
        "seed": c.seed,
        "sensor_range_m": c.config.sensor.range,
        "wall_s": result.wall_s,
        "plan_step_ms_median": float(np.median(steps) * 1e3) if steps.size else 0.0,
        "version": persense_version() if version is None else version,
        "environment": numerics_versions(),
    }


def _levels(summary: dict[str, Any], planner: str) -> list[str]:
    first = next(iter(summary["table"][planner].values()))
    return [lv for lv in LEVEL_LABELS if lv in first]


def _mean_over_behaviours(summary: dict[str, Any], planner: str, level: str) -> float:
    return float(np.mean([row[level] for row in summary["table"][planner].values()]))


def _mean_sd(mean: float, sd: float | None) -> str:
    """``mean ± sd``, or the mean alone when one scenario leaves no standard deviation."""
    return f"{mean:.2f}" if sd is None else f"{mean:.2f} ± {sd:.2f}"


def _planner_rows(summary: dict[str, Any], planner: str) -> list[list[str]]:
    """Header, one row per behaviour, the average row and the Eq. 55 row of one planner."""
    levels = _levels(summary, planner)
    rows = [["Target's behaviour", *(LEVEL_LABELS[lv] for lv in levels)]]
    for b, row in summary["table"][planner].items():
        sd = summary["std"][planner][b]
        rows.append([BEHAVIOUR_LABELS[b], *(_mean_sd(row[lv], sd[lv]) for lv in levels)])
    means = {lv: _mean_over_behaviours(summary, planner, lv) for lv in levels}
    rows.append(["Average", *(f"{means[lv]:.2f}" for lv in levels)])
    if "none" in means and means["none"] > 0:
        rows.append(["Δ of the average, Eq. 55", *(
            f"{100.0 * (means[lv] - means['none']) / means['none']:+.1f} %" for lv in levels
        )])
    return rows


def _text_block(rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[j]) for r in rows) for j in range(len(rows[0]))]
    lines = []
    for k, r in enumerate(rows):
        cells = [r[0].ljust(widths[0]), *(c.rjust(w) for c, w in zip(r[1:], widths[1:],
                                                                     strict=True))]
        lines.append("  ".join(cells))
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return lines


def format_tables(summary: dict[str, Any]) -> str:
    """Table 2 in the paper's layout, mean ± std (the mean alone for one scenario), one
    block per planner side by side."""
    blocks = []
    for p in summary["table"]:
        body = _text_block(_planner_rows(summary, p))
        title = (f"planner {p}: visibility ratio, {summary['scenarios_per_behaviour']} "
                 f"scenarios per behaviour, {summary['steps']} steps")
        blocks.append([title, *body])
    height = max(len(b) for b in blocks)
    widths = [max(len(line) for line in b) for b in blocks]
    lines = []
    for k in range(height):
        parts = [(b[k] if k < len(b) else "").ljust(w) for b, w in zip(blocks, widths,
                                                                       strict=True)]
        lines.append("   |   ".join(parts).rstrip())
    return "\n".join(lines)


def table_markdown(summary: dict[str, Any]) -> str:
    """table2.md: one Markdown table per planner."""
    spread = ("mean ± sample standard deviation over the scenarios"
              if summary["scenarios_per_behaviour"] > 1
              else "one scenario per cell, so no standard deviation")
    out = [
        "# Table 2: average visibility",
        "",
        f"{summary['scenarios_per_behaviour']} scenarios per behaviour, {summary['steps']} "
        f"steps each, seed {summary['seed']}, sensor range {summary['sensor_range_m']:g} m; "
        f"{spread}. Δ is Eq. 55 on the average.",
    ]
    for p in summary["table"]:
        rows = _planner_rows(summary, p)
        out += ["", f"## planner `{p}`", ""]
        out.append("| " + " | ".join(rows[0]) + " |")
        out.append("|" + "|".join(["---"] + ["---:"] * (len(rows[0]) - 1)) + "|")
        out += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(out) + "\n"


def write_runs_csv(path: Path, result: CampaignResult) -> None:
    """runs.csv: one row per run (``uav_visibility``: per-UAV ratios joined by ``;``)."""
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(RUNS_COLUMNS)
        for o in result.outcomes:
            t = o.task
            w.writerow([
                t.planner, t.behaviour, t.level, t.index, result.campaign.seed,
                repr(o.visibility_ratio), o.steps,
                ";".join(f"{v:.6f}" for v in o.uav_visibility),
                f"{float(np.median(o.plan_step_s)) * 1e3:.3f}" if o.steps else "",
                f"{o.wall_s:.3f}",
            ])


def write_trace_csv(path: Path, trace: dict[str, NDArray[np.float64]], n_uavs: int) -> None:
    """One run's trace: ``closed_loop.trace_columns`` in the map frame, m, rad; 0/1 flags."""
    cols = trace_columns(n_uavs)
    data = np.column_stack([trace[c] for c in cols])
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(cols)
        flags = [c.endswith("visible") for c in cols]
        for row in data:
            w.writerow([str(int(v)) if flag else f"{v:.4f}"
                        for v, flag in zip(row, flags, strict=True)])


def _finite(obj: Any) -> Any:
    """NaN or inf would make invalid JSON: they become null."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    return obj


def write_sample_figures(campaign: Campaign, sample: RunOutcome, out: Path) -> list[Path]:
    """Fig. 6 (the sample run's trajectories) and Fig. 5 (its mid-run probability map, when
    recorded) into ``out`` (created); returns the paths written."""
    from .figures import plot_probability_map, plot_trajectory

    out.mkdir(parents=True, exist_ok=True)
    city = campaign.map_for(sample.task.behaviour, sample.task.index)
    assert sample.trace is not None
    written = []
    p = out / "fig6_trajectory.png"
    plot_trajectory(city, sample.trace, campaign.scenario.n_uavs, p,
                    title=f"{BEHAVIOUR_LABELS[sample.task.behaviour]}, level "
                          f"{sample.task.level}, scenario {sample.task.index}: "
                          f"visibility {sample.visibility_ratio:.2f}")
    written.append(p)
    if sample.snapshot is not None:
        p = out / "fig5_probability_map.png"
        plot_probability_map(city, sample.snapshot, sample.trace, campaign.steps // 2,
                             campaign.scenario.n_uavs, p)
        written.append(p)
    return written


class SampleFigures:
    """The sample run's figures drawn in a background thread while the campaign ends.

    ``start`` is :func:`sim_bridge.campaign.run_campaign`'s ``tail``: when a core has no
    more runs and the sample run is done, its figures (about a second of matplotlib) are
    drawn on that core instead of after the last run. ``join`` waits for them.
    """

    def __init__(self, campaign: Campaign, out: Path) -> None:
        self.campaign = campaign
        self.out = out
        self._thread: threading.Thread | None = None
        self._written: list[Path] | None = None
        self._error: BaseException | None = None

    def start(self, outcomes: tuple[RunOutcome, ...]) -> None:
        sample = next((o for o in outcomes if o.task == self.campaign.sample), None)
        if sample is None or self._thread is not None:
            return

        def draw() -> None:
            try:
                self._written = write_sample_figures(self.campaign, sample, self.out)
            except BaseException as exc:  # re-raised by join, in the caller's thread
                self._error = exc

        self._thread = threading.Thread(target=draw, name="sample-figures", daemon=True)
        self._thread.start()

    def join(self) -> list[Path] | None:
        """The paths written, or None when drawing never started.

        Raises:
            BaseException: whatever drawing raised.
        """
        if self._thread is None:
            return None
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._written


def write_outputs(result: CampaignResult, out: Path, summary: dict[str, Any], *,
                  sample_figures: list[Path] | None = None) -> list[Path]:
    """Write every file of a campaign into ``out`` (created); returns the paths written.

    Traces (when the campaign recorded them) go to ``traces/{behaviour}_{level}_{index}.csv``
    (a planner prefix is added with several planners), and the maps they ran on to
    ``map.json`` (one map for every scenario) or ``maps/{behaviour}_{index}.json`` (one city
    per scenario). ``sample_figures``: the paths of :func:`write_sample_figures` when it
    already ran (:class:`SampleFigures`), else they are drawn here.
    """
    from .figures import plot_visibility_bars

    c = result.campaign
    out.mkdir(parents=True, exist_ok=True)
    written = []
    p = out / "summary.json"
    p.write_text(json.dumps(_finite(summary), indent=2, allow_nan=False) + "\n",
                 encoding="utf-8")
    written.append(p)
    p = out / "runs.csv"
    write_runs_csv(p, result)
    written.append(p)
    p = out / "table2.md"
    p.write_text(table_markdown(summary), encoding="utf-8")
    written.append(p)

    if c.traces:
        tdir = out / "traces"
        tdir.mkdir(exist_ok=True)
        for o in result.outcomes:
            t = o.task
            assert o.trace is not None
            prefix = f"{t.planner}_" if len(c.planners) > 1 else ""
            p = tdir / f"{prefix}{t.behaviour}_{t.level}_{t.index}.csv"
            write_trace_csv(p, o.trace, c.scenario.n_uavs)
            written.append(p)
        if c.city is not None:
            p = out / "map.json"
            p.write_text(map_to_json(c.city, indent=1) + "\n", encoding="utf-8")
            written.append(p)
        else:
            mdir = out / "maps"
            mdir.mkdir(exist_ok=True)
            for b in c.behaviours:
                for i in c.indices:
                    p = mdir / f"{b}_{i}.json"
                    p.write_text(map_to_json(c.map_for(b, i), indent=1) + "\n",
                                 encoding="utf-8")
                    written.append(p)

    p = out / "fig7_visibility.png"
    plot_visibility_bars(summary, p)
    written.append(p)
    if sample_figures is None:
        sample_figures = write_sample_figures(c, result.outcome(c.sample), out)
    written += sample_figures
    return written
