"""``persense campaign --sweep``: paired campaigns over one configuration field."""

from __future__ import annotations

import csv
import io
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from gcs.cli import main
from planner.config import PlannerConfig
from planner.errors import ConfigError
from sim_bridge.campaign import Campaign, CampaignResult, RunOutcome, RunTask
from sim_bridge.closed_loop import ScenarioSpec
from sim_bridge.sweep import format_sweep, parse_sweep, summarise_sweep, with_value
from sim_bridge.vehicle import VehicleParams


def test_values_split_at_commas_outside_brackets_and_parse_as_yaml() -> None:
    spec = parse_sweep("scenario.target.cruise_speed_range=[5, 25],[8,20]")
    assert spec.key == "scenario.target.cruise_speed_range"
    assert spec.texts == ("[5, 25]", "[8,20]")
    assert spec.values == ([5, 25], [8, 20])
    spec = parse_sweep("planner.guidance.w2=0.1, 0.01,0.001")
    assert spec.values == (0.1, 0.01, 0.001)
    assert parse_sweep("planner.guidance.tie_break=true,false").values == (True, False)


@pytest.mark.parametrize(("text", "reason"), [
    ("planner.guidance.w2", "is not KEY=V1,V2"),
    ("w2=0.1,0.2", "dotted field path"),
    ("planner..w2=0.1,0.2", "dotted field path"),
    ("campaign.seed=1,2", "only the sections map, planner, vehicle, scenario"),
    ("planner.guidance.w2=0.1", "at least two"),
    ("planner.guidance.w2=0.1,,0.2", "at least two non-empty"),
    ("planner.guidance.w2=0.1,0.1", "given twice"),
    ("planner.guidance.w2=0.1,@x", "not valid YAML"),
])
def test_a_bad_sweep_says_what_is_wrong(text: str, reason: str) -> None:
    with pytest.raises(ValueError, match=reason.replace("[", r"\[")):
        parse_sweep(text)


def test_with_value_sets_one_field_in_a_copy() -> None:
    raw = {"planner": {"guidance": {"w1": 1.0}}}
    out = with_value(raw, "planner.guidance.w2", 0.01)
    assert out == {"planner": {"guidance": {"w1": 1.0, "w2": 0.01}}}
    assert raw == {"planner": {"guidance": {"w1": 1.0}}}  # untouched
    assert with_value({}, "map.manhattan.occupancy", 0.64) == {
        "map": {"manhattan": {"occupancy": 0.64}}}
    with pytest.raises(ConfigError, match="planner.guidance: is float"):
        with_value({"planner": {"guidance": 3.0}}, "planner.guidance.w2", 0.01)


def _result(campaign: Campaign, ratios: dict[tuple[str, str, int], float]) -> CampaignResult:
    outcomes = tuple(
        RunOutcome(task=RunTask("paper", b, lv, i), visibility_ratio=v, uav_visibility=(v,),
                   plan_step_s=np.zeros(1), wall_s=0.0)
        for (b, lv, i), v in ratios.items())
    return CampaignResult(campaign, outcomes, 0.0)


def test_the_paired_difference_and_its_standard_error_by_hand() -> None:
    campaign = Campaign(config=PlannerConfig(), vehicle=VehicleParams(),
                        scenario=ScenarioSpec(), behaviours=("random", "decelerating"),
                        levels=("none",), planners=("paper",), scenarios=2, seed=7)
    first = _result(campaign, {("random", "none", 0): 0.5, ("random", "none", 1): 0.6,
                               ("decelerating", "none", 0): 0.4,
                               ("decelerating", "none", 1): 0.3})
    # Paired differences 0.1, 0.3, 0.0, 0.2: mean 0.15, sample std sqrt(0.05/3), se /2.
    second = _result(campaign, {("random", "none", 0): 0.6, ("random", "none", 1): 0.9,
                                ("decelerating", "none", 0): 0.4,
                                ("decelerating", "none", 1): 0.5})
    spec = parse_sweep("planner.guidance.w2=0.1,0.01")
    summary = summarise_sweep(spec, [first, second])
    ref, other = summary["table"]["paper"]["none"]
    assert ref == {"value": "0.1", "mean": pytest.approx(0.45), "n": 4, "diff": None,
                   "se": None}
    assert other["mean"] == pytest.approx(0.6)
    assert other["diff"] == pytest.approx(0.15)
    assert other["se"] == pytest.approx(math.sqrt(0.05 / 3) / 2)
    text = format_sweep(summary)
    assert "| 0.1 | 0.450 |" in text
    assert f"| 0.01 | 0.600 (+0.150 ± {math.sqrt(0.05 / 3) / 2:.3f}) |" in text
    assert "4 scenarios (2 per behaviour), seed 7" in text


def _cli(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    saved = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = out, err
    try:
        status = main(["campaign", *argv])
    except SystemExit as exc:
        status = int(exc.code or 0)
    finally:
        sys.stdout, sys.stderr = saved
    return status, out.getvalue(), err.getvalue()


SMALL = ("--scenarios", "2", "--behaviours", "random", "--levels", "none,dynamics",
         "--duration", "60", "--seed", "3", "--workers", "1")


def test_a_sweep_pairs_the_campaigns_on_the_same_seeds(tmp_path: Path) -> None:
    status, out, err = _cli(*SMALL, "--sweep", "planner.guidance.w2=0.1,5",
                            "--out", str(tmp_path / "sweep"))
    assert status == 0, err
    summary = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert summary["key"] == "planner.guidance.w2" and summary["values"] == ["0.1", "5"]
    assert (tmp_path / "sweep" / "sweep.md").read_text() in out
    # The first value's runs are the plain campaign's, run for run (same seeds, same config).
    config = tmp_path / "w2.yaml"
    config.write_text("planner:\n  guidance:\n    w2: 0.1\n")
    status, _, err = _cli(*SMALL, "--config", str(config), "--out", str(tmp_path / "plain"))
    assert status == 0, err

    def ratios(path: Path) -> dict[tuple[str, str], str]:
        with path.open() as f:
            return {(r["level"], r["scenario"]): r["visibility_ratio"] for r in csv.DictReader(f)}

    plain = ratios(tmp_path / "plain" / "runs.csv")
    assert ratios(tmp_path / "sweep" / "runs-0.csv") == plain
    rows = summary["table"]["paper"]
    for level in ("none", "dynamics"):
        mean = np.mean([float(v) for (lv, _), v in plain.items() if lv == level])
        assert rows[level][0]["mean"] == pytest.approx(mean)
        swept = ratios(tmp_path / "sweep" / "runs-1.csv")
        diff = np.mean([float(swept[k]) - float(plain[k]) for k in plain if k[0] == level])
        assert rows[level][1]["diff"] == pytest.approx(diff)


@pytest.mark.parametrize(("value", "message"), [
    ("planner.guidance.w2=0.1,-1", "planner.guidance.w2=-1: "),
    ("planner.guidance.w9=1,2", "unknown field"),
    ("scenario.target.v_max=25,30", "exceeds planner.target.v_max"),
])
def test_a_sweep_value_the_config_refuses_is_named(tmp_path: Path, value: str,
                                                   message: str) -> None:
    status, _, err = _cli(*SMALL, "--sweep", value, "--out", str(tmp_path / "bad"))
    assert status == 2
    assert err.startswith("persense campaign: argument --sweep: ") and message in err
