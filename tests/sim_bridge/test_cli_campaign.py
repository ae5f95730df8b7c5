"""``persense campaign`` through the real command-line entry point."""

from __future__ import annotations

import csv
import io
import json
import platform
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib.image
import numpy as np
import pytest
import scipy

from gcs.cli import main
from planner.config import PLANNERS
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.mapformat import map_from_json, map_to_json
from sim_bridge.campaign_report import RUNS_COLUMNS, SUMMARY_KEYS
from sim_bridge.closed_loop import trace_columns
from sim_bridge.commands.campaign import MAX_RUNS
from sim_bridge.target import BEHAVIOURS

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
FIGURES = ("fig5_probability_map.png", "fig6_trajectory.png", "fig7_visibility.png")
# Every behaviour, 2 scenarios each, two levels, 20 s: the suite's small campaign.
SMALL = ["--scenarios", "2", "--levels", "none,all", "--duration", "20", "--seed", "5"]


@dataclass
class Ran:
    status: int
    out: Path
    stdout: str
    stderr: str

    @property
    def summary(self) -> dict[str, Any]:
        data: dict[str, Any] = json.loads((self.out / "summary.json").read_text())
        return data


Run = Callable[..., Ran]


@pytest.fixture(scope="module")
def run_cli(tmp_path_factory: pytest.TempPathFactory) -> Run:
    capture = pytest.MonkeyPatch()

    def run(*argv: str, name: str) -> Ran:
        import io
        import sys

        out = tmp_path_factory.mktemp(name)
        stdout, stderr = io.StringIO(), io.StringIO()
        with capture.context() as m:
            m.setattr(sys, "stdout", stdout)
            m.setattr(sys, "stderr", stderr)
            try:
                status = main(["campaign", *argv, "--out", str(out)])
            except SystemExit as exc:
                status = int(exc.code or 0)
        return Ran(status, out, stdout.getvalue(), stderr.getvalue())

    return run


@pytest.fixture(scope="module")
def small(run_cli: Run) -> Ran:
    ran = run_cli(*SMALL, "--workers", "1", "--traces", "--json", name="small1")
    assert ran.status == 0, ran.stderr
    return ran


# --- the files ------------------------------------------------------------------------------

def test_summary_has_the_issue_s_keys_and_shape(small: Ran) -> None:
    s = small.summary
    assert tuple(s) == SUMMARY_KEYS
    for key in ("table", "std", "delta_pct"):
        assert list(s[key]) == ["paper"]
        assert list(s[key]["paper"]) == list(BEHAVIOURS)
        assert all(list(row) == ["none", "all"] for row in s[key]["paper"].values())
    assert all(0.0 <= v <= 1.0 for row in s["table"]["paper"].values() for v in row.values())
    assert (s["runs"], s["scenarios_per_behaviour"], s["steps"], s["seed"]) == (20, 2, 20, 5)
    assert s["sensor_range_m"] == 400.0
    assert s["wall_s"] > 0 and s["plan_step_ms_median"] > 0
    assert isinstance(s["version"], str) and s["version"]
    # The numerics that computed it: ratios are bit-identical only within one such set.
    assert s["environment"] == {"python": platform.python_version(),
                                "numpy": np.__version__, "scipy": scipy.__version__}


def test_json_prints_the_summary_alone_on_stdout(small: Ran) -> None:
    # As `persense demo --json`: the table and the progress go to stderr.
    assert len(small.stdout.splitlines()) == 1
    assert json.loads(small.stdout) == small.summary


def test_table_2_is_printed_with_the_paper_s_rows_and_columns(small: Ran) -> None:
    lines = small.stderr.splitlines()  # --json: the human-readable lines are on stderr
    header = next(line for line in lines if line.startswith("Target's behaviour"))
    assert header.split("  ")[0] == "Target's behaviour"
    assert header.index("No information") < header.index("All information")
    s = small.summary["table"]["paper"]["decelerating"]
    row = next(line for line in lines if line.startswith("Decelerating target (DT)"))
    assert f"{s['none']:.2f} ±" in row and f"{s['all']:.2f} ±" in row
    assert "Target's behaviour" in (small.out / "table2.md").read_text()


def test_a_folder_holding_a_campaign_is_never_overwritten(small: Ran) -> None:
    before = {p.name: p.read_bytes() for p in small.out.iterdir() if p.is_file()}
    stdout, stderr = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as m:
        m.setattr(sys, "stdout", stdout)
        m.setattr(sys, "stderr", stderr)
        status = main(["campaign", *SMALL, "--workers", "1", "--out", str(small.out)])
    assert status == 2
    assert stdout.getvalue() == ""
    assert stderr.getvalue().splitlines() == [
        f"persense campaign: argument --out: {small.out} already holds a run (summary.json); "
        "results are never overwritten: give a new folder"]
    assert {p.name: p.read_bytes() for p in small.out.iterdir() if p.is_file()} == before


def test_the_default_folder_moves_on_when_it_holds_a_campaign(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "campaign").mkdir(parents=True)
    (tmp_path / "runs" / "campaign" / "summary.json").write_text("{}", encoding="utf-8")
    argv = ["campaign", "--scenarios", "1", "--behaviours", "random", "--levels", "none",
            "--duration", "4", "--workers", "1", "--seed", "3"]
    assert main(argv) == 0
    assert main(argv) == 0
    assert (tmp_path / "runs" / "campaign" / "summary.json").read_text() == "{}"
    for n in (1, 2):
        assert (tmp_path / "runs" / f"campaign-{n}" / "summary.json").is_file()
    assert f"files to {Path('runs') / 'campaign-2'}" in capsys.readouterr().out


def test_runs_csv_has_one_row_per_run(small: Ran) -> None:
    with (small.out / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == RUNS_COLUMNS
    assert len(rows) == 20
    assert {(r["behaviour"], r["level"], r["scenario"]) for r in rows} == {
        (b, lv, str(i)) for b in BEHAVIOURS for lv in ("none", "all") for i in range(2)}
    table = small.summary["table"]["paper"]
    mean = np.mean([float(r["visibility_ratio"]) for r in rows
                    if (r["behaviour"], r["level"]) == ("random", "all")])
    assert mean == pytest.approx(table["random"]["all"], abs=1e-12)


def test_figures_are_valid_pngs(small: Ran) -> None:
    for name in FIGURES:
        p = small.out / name
        assert p.read_bytes()[:8] == PNG_SIGNATURE, name
        image = matplotlib.image.imread(p)
        assert image.shape[0] > 200 and image.shape[1] > 200
        assert float(np.ptp(image[..., :3])) > 0.5, f"{name} is blank"


def test_traces_have_the_issue_s_columns_and_a_map_per_scenario(small: Ran) -> None:
    traces = sorted((small.out / "traces").iterdir())
    assert [p.name for p in traces] == sorted(
        f"{b}_{lv}_{i}.csv" for b in BEHAVIOURS for lv in ("none", "all") for i in range(2))
    with traces[0].open() as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == trace_columns(2)
    assert len(rows) == 1 + 20
    data = np.array(rows[1:], dtype=float)
    assert data[:, 0].tolist() == [float(k) for k in range(20)]
    vis = data[:, [rows[0].index("uav0_visible"), rows[0].index("uav1_visible")]]
    np.testing.assert_array_equal(data[:, -1], vis.max(axis=1))
    maps = sorted(p.name for p in (small.out / "maps").iterdir())
    assert maps == sorted(f"{b}_{i}.json" for b in BEHAVIOURS for i in range(2))
    city = map_from_json((small.out / "maps" / "random_0.json").read_text())
    x0, y0, x1, y1 = city.extent
    with (small.out / "traces" / "random_none_0.csv").open() as f:
        tr = list(csv.DictReader(f))
    assert all(x0 <= float(r["target_x"]) <= x1 and y0 <= float(r["target_y"]) <= y1
               for r in tr)


# --- reproducibility and parallelism -------------------------------------------------------

def test_two_workers_give_the_identical_table(small: Ran, run_cli: Run) -> None:
    ran = run_cli(*SMALL, "--workers", "2", name="small2")
    assert ran.status == 0, ran.stderr
    for key in ("table", "std", "delta_pct"):
        assert ran.summary[key] == small.summary[key]


def test_another_seed_gives_another_table(small: Ran, run_cli: Run) -> None:
    argv = [a if a != "5" else "6" for a in SMALL]
    ran = run_cli(*argv, "--workers", "1", "--behaviours", "random,high_turn_ratio",
                  name="seed6")
    assert ran.status == 0, ran.stderr
    assert ran.summary["table"] != {"paper": {b: small.summary["table"]["paper"][b]
                                              for b in ("random", "high_turn_ratio")}}


def test_first_reruns_one_scenario_alone(small: Ran, run_cli: Run) -> None:
    ran = run_cli(*SMALL, "--behaviours", "shortest_path", "--first", "1", "--scenarios", "1",
                  "--workers", "1", name="first")
    assert ran.status == 0, ran.stderr

    def ratios(out: Path) -> dict[str, str]:
        with (out / "runs.csv").open() as f:
            return {r["level"]: r["visibility_ratio"] for r in csv.DictReader(f)
                    if (r["behaviour"], r["scenario"]) == ("shortest_path", "1")}

    assert ratios(ran.out) == ratios(small.out)
    assert len(ratios(ran.out)) == 2


@pytest.mark.timeout(180)
def test_a_dask_scheduler_gives_the_identical_table(small: Ran, run_cli: Run) -> None:
    distributed = pytest.importorskip("distributed")
    # Two threads on one worker: runs of one campaign execute concurrently in one process.
    # No dashboard, and the scheduler's HTTP server (health routes) on a free port: its
    # default 8787 is taken by any other Dask on the machine, and the warning that it moved
    # fails the test.
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None,
                                  scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                                  ) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        ran = run_cli(*SMALL, "--scheduler", address, name="dask")
    assert ran.status == 0, ran.stderr
    assert ran.summary["table"] == small.summary["table"]
    assert ran.summary["std"] == small.summary["std"]


def test_several_planners_run_on_common_numbers_and_print_side_by_side(
    run_cli: Run
) -> None:
    if len(PLANNERS) < 2:
        pytest.skip("one planner mode only")
    names = ",".join(PLANNERS[:2])
    ran = run_cli("--planner", names, "--behaviours", "traffic_rules", "--levels", "all",
                  "--scenarios", "1", "--duration", "8", "--workers", "1", "--traces",
                  name="planners")
    assert ran.status == 0, ran.stderr
    s = ran.summary
    for key in ("table", "std", "delta_pct"):
        assert list(s[key]) == list(PLANNERS[:2])
    title = next(line for line in ran.stdout.splitlines() if line.startswith("planner "))
    assert all(f"planner {p}:" in title for p in PLANNERS[:2])
    traces = {p.name: p for p in (ran.out / "traces").iterdir()}
    assert set(traces) == {f"{p}_traffic_rules_all_0.csv" for p in PLANNERS[:2]}
    # Both planners face the same target.
    target_x = []
    for t in traces.values():
        with t.open() as f:
            target_x.append([r["target_x"] for r in csv.DictReader(f)])
    assert target_x[0] == target_x[1]


# --- maps and configuration -----------------------------------------------------------------

def test_a_user_map_is_used_for_every_scenario_and_written_back(
    run_cli: Run, tmp_path: Path
) -> None:
    city = generate_manhattan(ManhattanSpec(blocks_x=4, blocks_y=3), np.random.default_rng(2))
    path = tmp_path / "city.json"
    path.write_text(map_to_json(city))
    ran = run_cli("--map", str(path), "--behaviours", "random,traffic_rules", "--levels",
                  "road", "--scenarios", "1", "--duration", "8", "--workers", "1",
                  "--traces", name="usermap")
    assert ran.status == 0, ran.stderr
    assert map_from_json((ran.out / "map.json").read_text()).content_hash == city.content_hash
    assert not (ran.out / "maps").exists()
    x0, y0, x1, y1 = city.extent
    for name in ("random_road_0.csv", "traffic_rules_road_0.csv"):
        with (ran.out / "traces" / name).open() as f:
            xy = [(float(r["target_x"]), float(r["target_y"])) for r in csv.DictReader(f)]
        assert xy and all(x0 <= x <= x1 and y0 <= y <= y1 for x, y in xy)


def test_the_campaign_section_supplies_defaults(run_cli: Run, tmp_path: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("campaign:\n  scenarios: 2\n  behaviours: [traffic_rules]\n"
                   "  levels: [dynamics]\n  seed: 9\n  maps: shared\n"
                   "scenario:\n  duration: 6\n"
                   "map:\n  seed: 3\n  manhattan: {blocks_x: 4, blocks_y: 4}\n")
    ran = run_cli("--config", str(cfg), "--workers", "1", "--traces", name="section")
    assert ran.status == 0, ran.stderr
    s = ran.summary
    assert (s["runs"], s["steps"], s["seed"]) == (2, 6, 9)
    assert list(s["table"]["paper"]) == ["traffic_rules"]
    # maps: shared puts both scenarios on the map section's city.
    city = generate_manhattan(ManhattanSpec(blocks_x=4, blocks_y=4), np.random.default_rng(3))
    assert map_from_json((ran.out / "map.json").read_text()).content_hash == city.content_hash


def test_the_disk_cache_is_opt_in(run_cli: Run, tmp_path: Path,
                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """No --cache and no $PERSENSE_CACHE: nothing is written (not even under ~/.cache);
    --cache DIR writes the tables there; --no-cache wins over $PERSENSE_CACHE."""
    monkeypatch.delenv("PERSENSE_CACHE", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    few = ["--scenarios", "1", "--behaviours", "traffic_rules", "--levels", "all",
           "--duration", "5", "--workers", "1"]
    assert run_cli(*few, name="nocache").status == 0
    assert not (tmp_path / "home").exists() and not (tmp_path / "xdg").exists()
    assert run_cli(*few, "--cache", str(tmp_path / "dir"), name="withcache").status == 0
    assert list((tmp_path / "dir").glob("*.npz"))
    monkeypatch.setenv("PERSENSE_CACHE", str(tmp_path / "env"))
    assert run_cli(*few, "--no-cache", name="envnocache").status == 0
    assert not (tmp_path / "env").exists()
    assert run_cli(*few, name="envcache").status == 0
    assert list((tmp_path / "env").glob("*.npz"))


def test_an_out_path_that_is_a_file_is_refused(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "taken"
    out.write_text("")
    assert main(["campaign", "--scenarios", "1", "--out", str(out)]) == 2
    assert f"argument --out: {out} exists and is not a directory" in capsys.readouterr().err


# --- bad arguments --------------------------------------------------------------------------

@pytest.mark.parametrize(("argv", "message"), [
    (["--scenarios", "0"], "argument --scenarios: must be >= 1, not 0"),
    (["--scenarios", "two"], "argument --scenarios: 'two' is not an integer"),
    (["--workers", "0"], "argument --workers: must be >= 1, not 0"),
    (["--seed", "-1"], "argument --seed: must be >= 0"),
    (["--first", "-2"], "argument --first: must be >= 0"),
    (["--duration", "0"], "argument --duration: must be a finite number > 0"),
    (["--duration", "0.2"], "argument --duration: 0.2 s is shorter than one time step"),
    (["--behaviours", "random,zigzag"],
     "argument --behaviours: unknown behaviour 'zigzag'; valid: random, traffic_rules, "
     "shortest_path, high_turn_ratio, decelerating"),
    (["--levels", "all,all"], "argument --levels: level 'all' given twice"),
    (["--levels", "most"], "argument --levels: unknown level 'most'; valid: none, dynamics, "
                           "road, all"),
    (["--planner", "greedy"],
     f"argument --planner: unknown planner 'greedy'; valid: {', '.join(PLANNERS)}"),
    (["--scheduler", "http://127.0.0.1:8786"],
     "argument --scheduler: 'http://127.0.0.1:8786' is not of the form tcp://HOST:PORT"),
    (["--scheduler", "tcp://127.0.0.1"], "is not of the form tcp://HOST:PORT"),
    (["--scheduler", "tcp://127.0.0.1:70000"], "argument --scheduler: port 70000"),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"],
     "argument --scheduler: not allowed with argument --workers"),
    # The run list would be built before the first run (2e10 records): refused first.
    (["--scenarios", str(10**9)], "argument --scenarios: 1000000000 scenarios make "
                                  "20000000000 runs, more than 100000; split the campaign "
                                  "with --first"),
])
def test_bad_arguments_exit_2_naming_the_argument(
    run_cli: Run, argv: list[str], message: str
) -> None:
    ran = run_cli(*argv, name="bad")
    assert ran.status == 2
    assert message in ran.stderr
    assert not (ran.out / "summary.json").exists()


def test_too_many_scenarios_in_the_campaign_section(run_cli: Run, tmp_path: Path) -> None:
    config = tmp_path / "many.yaml"
    config.write_text("campaign: {scenarios: 30000, levels: [none, all]}\n")
    ran = run_cli("--config", str(config), name="many")
    assert ran.status == 2
    assert (f"{config}: campaign.scenarios: 30000 scenarios make 300000 runs, more than "
            f"{MAX_RUNS}") in ran.stderr
    assert not (ran.out / "summary.json").exists()


def test_a_bad_map_file_names_the_file_and_the_element(run_cli: Run, tmp_path: Path) -> None:
    city = generate_manhattan(ManhattanSpec(blocks_x=2, blocks_y=2), np.random.default_rng(0))
    data = json.loads(map_to_json(city))
    data["buildings"][1]["height"] = -5
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(data))
    ran = run_cli("--map", str(bad), name="badmap")
    assert ran.status == 2
    assert f"argument --map: invalid map: {bad}: buildings[1].height" in ran.stderr
    missing = tmp_path / "none.json"
    ran = run_cli("--map", str(missing), name="nomap")
    assert ran.status == 2
    assert f"argument --map: invalid map: {missing}: cannot read" in ran.stderr


def test_an_unreachable_scheduler_names_the_argument(run_cli: Run) -> None:
    pytest.importorskip("distributed")
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ran = run_cli("--scenarios", "1", "--behaviours", "random", "--levels", "none",
                  "--duration", "2", "--scheduler", f"tcp://127.0.0.1:{port}", name="nosched")
    assert ran.status == 2
    # One line and nothing else: the progress bar was drawn before the error.
    lines = ran.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"persense campaign: invalid configuration: --scheduler: cannot reach "
        f"tcp://127.0.0.1:{port}: "), ran.stderr
    assert ran.stdout == "" and list(ran.out.iterdir()) == []


def test_a_bad_campaign_section_names_the_file_and_field(run_cli: Run, tmp_path: Path) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("campaign:\n  levels: [none, everything]\n")
    ran = run_cli("--config", str(cfg), name="badsection")
    assert ran.status == 2
    assert f"{cfg}: campaign.levels" in ran.stderr and "unknown level 'everything'" in ran.stderr


@pytest.mark.parametrize("out", ["/proc/persense-campaign", "/etc/passwd/sub"])
def test_an_unwritable_out_is_refused_before_any_run(
    out: str, capsys: pytest.CaptureFixture[str],
) -> None:
    argv = ["campaign", "--scenarios", "1", "--behaviours", "random", "--levels", "none",
            "--duration", "2", "--workers", "1", "--out", out]
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.err.strip().startswith(f"persense campaign: argument --out: cannot write "
                                           f"in {out}: ")
    assert "campaign:" not in captured.out  # no run was started


@pytest.mark.parametrize(("section", "field"), [
    ("n_uavs: 0", "scenario.n_uavs"),
    ("duration: -1", "scenario.duration"),
    ("start_distance: [300, 150]", "scenario.start_distance"),
    ("start_distance: [-10, 150]", "scenario.start_distance"),
    ("behaviour: zigzag", "scenario.behaviour"),
    ("record_length: 0", "scenario.record_length"),
    ("record_length: 1000000000000000000", "scenario.record_length"),  # set-up without end
])
def test_a_bad_scenario_section_names_the_file_and_field(
    run_cli: Run, tmp_path: Path, section: str, field: str,
) -> None:
    cfg = tmp_path / "s.yaml"
    cfg.write_text(f"scenario:\n  {section}\n")
    ran = run_cli("--config", str(cfg), "--scenarios", "1", "--duration", "2",
                  "--workers", "1", name="badscenario")
    assert ran.status == 2
    assert len(ran.stderr.strip().splitlines()) == 1, ran.stderr
    assert f"{cfg}: {field}" in ran.stderr


def test_ctrl_c_keeps_the_runs_that_finished(tmp_path: Path) -> None:
    """SIGINT (Ctrl-C) after the first run: exit 130, and the finished runs in
    runs.partial.csv, each row the one a complete campaign writes for that run."""
    import csv
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "interrupted"
    argv = [sys.executable, "-m", "gcs.cli", "campaign", "--scenarios", "4", "--behaviours",
            "random", "--levels", "all", "--duration", "20", "--workers", "1", "--no-cache",
            "--out", str(out)]
    err = tmp_path / "err.txt"
    with err.open("wb") as stderr:
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=stderr,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            deadline = time.monotonic() + 120.0
            while " 1/4 runs" not in err.read_text(errors="replace"):
                assert proc.poll() is None and time.monotonic() < deadline
                time.sleep(0.05)
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=60) == 130
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert "runs finished, written to" in err.read_text()
    assert not (out / "runs.csv").exists()
    with (out / "runs.partial.csv").open(newline="") as f:
        partial = list(csv.DictReader(f))
    assert 1 <= len(partial) < 4
    full = tmp_path / "full"
    assert main(["campaign", *argv[argv.index("--scenarios"):argv.index("--out")],
                 "--out", str(full)]) == 0
    with (full / "runs.csv").open(newline="") as f:
        rows = {r["scenario"]: r for r in csv.DictReader(f)}
    for r in partial:
        expected = rows[r["scenario"]]
        assert (r["visibility_ratio"], r["steps"]) == (expected["visibility_ratio"],
                                                       expected["steps"])
