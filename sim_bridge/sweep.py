"""A sensitivity study: paired campaigns over the values of one configuration parameter.

``persense campaign --sweep KEY=V1,V2,...`` runs the same campaign once per value of the
configuration field ``KEY`` (a dotted path into the configuration file, ``planner.guidance.w2``,
``map.manhattan.occupancy``, ``scenario.target.cruise_speed_range``). Every campaign has the
same seed, so scenario (behaviour b, index i) has the same city, target, UAV starts and
detection noise under every value (common random numbers, sim_bridge.campaign): the
difference between two values of one scenario is the parameter's and not the dice's. For
every planner, level and value the study reports the mean visibility ratio and the paired
difference to the first value, mean and standard error over the scenarios.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs.settings import parse_yaml
from planner.config import brief_repr
from planner.errors import ConfigError

from .campaign import CampaignResult

__all__ = [
    "SWEEP_SECTIONS",
    "SweepSpec",
    "format_sweep",
    "parse_sweep",
    "summarise_sweep",
    "with_value",
]

# The sections a swept key may lie in: what a run depends on. ``campaign`` (the grid itself,
# its seed) and the daemon's and simulator's own sections are not parameters of a run.
SWEEP_SECTIONS = ("map", "planner", "vehicle", "scenario")
_MAX_VALUES = 20


@dataclass(frozen=True)
class SweepSpec:
    """``KEY=V1,V2,...`` parsed.

    Attributes:
        key: the dotted configuration path (``planner.guidance.w2``).
        texts: each value as given on the command line.
        values: each value parsed as YAML (``0.1``, ``[8, 20]``, ``true``).
    """

    key: str
    texts: tuple[str, ...]
    values: tuple[Any, ...]


def _split_values(text: str) -> list[str]:
    """Split at the commas outside brackets: ``0.1,[8, 20]`` -> ``0.1``, ``[8, 20]``."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts]


def parse_sweep(text: str) -> SweepSpec:
    """Parse ``KEY=V1,V2,...``.

    Raises:
        ValueError: no ``=``, a key outside :data:`SWEEP_SECTIONS` or with an empty part,
            fewer than two values, more than 20, a value that is not YAML, or a value given
            twice; the message says which.
    """
    key, eq, rest = text.partition("=")
    key = key.strip()
    if not eq:
        raise ValueError(f"{brief_repr(text)} is not KEY=V1,V2,...")
    parts = key.split(".")
    if len(parts) < 2 or not all(parts):
        raise ValueError(f"key {brief_repr(key)} is not a dotted field path such as "
                         "planner.guidance.w2")
    if parts[0] not in SWEEP_SECTIONS:
        raise ValueError(f"key {brief_repr(key)}: only the sections "
                         f"{', '.join(SWEEP_SECTIONS)} can be swept")
    texts = _split_values(rest)
    if len(texts) < 2 or not all(texts):
        raise ValueError(f"{key}: needs at least two non-empty values, V1,V2,...")
    if len(texts) > _MAX_VALUES:
        raise ValueError(f"{key}: {len(texts)} values, more than {_MAX_VALUES}")
    values = []
    for t in texts:
        try:
            values.append(parse_yaml(t))
        except ValueError as exc:
            raise ValueError(f"{key}: value {brief_repr(t)}: {exc}") from None
    for i, v in enumerate(values):
        if v in values[:i]:
            raise ValueError(f"{key}: value {brief_repr(texts[i])} given twice")
    return SweepSpec(key, tuple(texts), tuple(values))


def with_value(raw: dict[str, Any], key: str, value: Any) -> dict[str, Any]:
    """A deep copy of the configuration mapping ``raw`` with the field ``key`` set.

    Raises:
        ConfigError: a section or field on the way to ``key`` is set to something that is
            not a mapping.
    """
    out = copy.deepcopy(raw)
    node = out
    parts = key.split(".")
    for depth, name in enumerate(parts[:-1]):
        child = node.get(name)
        if child is None:
            child = node[name] = {}
        if not isinstance(child, dict):
            raise ConfigError(".".join(parts[: depth + 1]),
                              f"is {type(child).__name__}, so --sweep cannot set {key} in it")
        node = child
    node[parts[-1]] = value
    return out


def _outcomes(result: CampaignResult) -> dict[tuple[str, str, str, int], float]:
    return {(o.task.planner, o.task.level, o.task.behaviour, o.task.index): o.visibility_ratio
            for o in result.outcomes}


def summarise_sweep(spec: SweepSpec, results: list[CampaignResult]) -> dict[str, Any]:
    """The study's figures: ``{"key", "values", "scenarios", "seed", "table": {planner:
    {level: [{"value", "mean", "diff", "se", "n"} per value]}}}``; ``diff`` and ``se`` are
    the paired difference to the first value and its standard error (None for the first
    value, and ``se`` for a single scenario)."""
    first = results[0].campaign
    by_value = [_outcomes(r) for r in results]
    table: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for planner in first.planners:
        table[planner] = {}
        for level in first.levels:
            keys = [(planner, level, b, i) for b in first.behaviours for i in first.indices]
            ref = np.array([by_value[0][k] for k in keys])
            rows = []
            for text, outcomes in zip(spec.texts, by_value, strict=True):
                vis = np.array([outcomes[k] for k in keys])
                d = vis - ref
                row: dict[str, Any] = {"value": text, "mean": float(vis.mean()), "n": len(keys),
                                       "diff": None, "se": None}
                if outcomes is not by_value[0]:
                    row["diff"] = float(d.mean())
                    if len(keys) > 1:
                        row["se"] = float(d.std(ddof=1) / math.sqrt(len(keys)))
                rows.append(row)
            table[planner][level] = rows
    return {"key": spec.key, "values": list(spec.texts), "scenarios": first.scenarios,
            "first": first.first, "behaviours": list(first.behaviours), "seed": first.seed,
            "steps": first.steps, "table": table}


def format_sweep(summary: dict[str, Any]) -> str:
    """The study as Markdown tables, one per planner: a row per value, a column per level,
    each cell the mean visibility ratio and (after the first row) the paired difference to
    the first value ± its standard error."""
    lines = []
    n = len(summary["behaviours"]) * summary["scenarios"]
    for planner, levels in summary["table"].items():
        names = list(levels)
        lines.append(f"planner {planner}, {summary['key']}: mean visibility ratio (paired "
                     f"difference to {summary['values'][0]} ± standard error), {n} scenarios "
                     f"({summary['scenarios']} per behaviour), seed {summary['seed']}")
        lines.append("")
        lines.append(f"| {summary['key']} | " + " | ".join(names) + " |")
        lines.append("|---|" + "---:|" * len(names))
        for j, value in enumerate(summary["values"]):
            cells = []
            for lv in names:
                row = levels[lv][j]
                cell = f"{row['mean']:.3f}"
                if row["diff"] is not None:
                    se = f" ± {row['se']:.3f}" if row["se"] is not None else ""
                    cell += f" ({row['diff']:+.3f}{se})"
                cells.append(cell)
            lines.append(f"| {value} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"
