"""``persense bench --quick --json`` through the real command-line entry point.

Timing is a benchmark's business: this checks the figures exist and that the fast path and
the reference implementation agree, never how long anything took.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from gcs.cli import main

KEYS = ("plan_step_ms_median_2uav", "plan_step_ms_p99_2uav", "plan_step_ms_median_16uav",
        "plan_step_ms_median_2uav_warm", "plan_step_ms_median_16uav_warm",
        "campaign_full_wall_s", "reference_speedup")


def test_quick_bench_reports_figures_and_agrees_with_the_reference(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["bench", "--quick", "--json", "--workers", "2"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    figures = json.loads(out[-1])
    for key in KEYS:
        assert isinstance(figures[key], float) and math.isfinite(figures[key]) \
            and figures[key] > 0.0, key
    assert figures["campaign_full_wall_how"].startswith("extrapolated")
    assert figures["reference_steps"] >= 2
    # Same generator state, same samples; same inputs, same commands.
    assert figures["reference_same_samples"] is True
    assert figures["reference_same_commands"] is True
    assert {(c["uavs"], c["horizon"], c["blocks"]) for c in figures["configs"]} == {
        (2, 7, 10), (16, 7, 10)}
    assert any("speed-up" in line for line in out[:-1])
    # The Helsinki extract of the source tree, imported and measured beside the 10x10 city.
    real = figures["real_city"]
    assert real["name"] == "helsinki.osm.pbf" and real["buildings"] > 400
    assert [b["uavs"] for b in real["builds"]] == [2]
    assert real["cache"]["same_rows"] is True
    assert real["cache"]["rows_loaded"] == 2 * real["road_cells"]
    for row in real["steps"]:
        assert row["table1_median_ms"] == figures[f"plan_step_ms_median_{row['uavs']}uav"]
    assert [row["uavs"] for row in real["steps"]] == [2, 16]


def test_a_map_that_cannot_be_read_exits_2_naming_the_file(
    capsys: pytest.CaptureFixture[str], tmp_path: Path,
) -> None:
    bad = tmp_path / "city.json"
    bad.write_text('{"format": "persense-map"')
    assert main(["bench", "--quick", "--map", str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "message"), [
    (["--steps", "0"], "argument --steps: must be >= 1, not 0"),
    (["--steps", "-1"], "argument --steps: must be >= 1, not -1"),
    (["--workers", "0"], "argument --workers: must be >= 1, not 0"),
])
def test_bad_arguments_exit_2_naming_the_argument(
    capsys: pytest.CaptureFixture[str], argv: list[str], message: str,
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--quick", *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
