"""``persense demo``'s command line: bad input stops it before either process starts, and
``--json`` leaves stdout to the JSON summary."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gcs.cli import main
from sim_bridge.closed_loop_run import read_truth_log


def _fails(capsys: pytest.CaptureFixture[str], argv: list[str], field: str) -> None:
    assert main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert len(err.splitlines()) == 1, err
    assert field in err, err
    assert captured.out == ""  # refused before anything started


@pytest.mark.parametrize("mode", [[], ["--in-process"]])
def test_negative_seed_is_refused(capsys: pytest.CaptureFixture[str], tmp_path: Path,
                                  mode: list[str]) -> None:
    _fails(capsys, ["demo", "--seed", "-1", "--duration", "2", "--out", str(tmp_path / "o"),
                    *mode], "--seed")


def test_missing_fault_file_is_refused(capsys: pytest.CaptureFixture[str],
                                       tmp_path: Path) -> None:
    missing = tmp_path / "no-such-faults.yaml"
    _fails(capsys, ["demo", "--faults", str(missing), "--duration", "2",
                    "--out", str(tmp_path / "o")], str(missing))
    assert not (tmp_path / "o" / "sim.log").exists()


def test_faults_are_refused_in_process(capsys: pytest.CaptureFixture[str],
                                      tmp_path: Path) -> None:
    # The schedule faults the simulator's links; the in-process loop would ignore it.
    faults = tmp_path / "faults.yaml"
    faults.write_text("faults:\n  - {start: 1, duration: 2, fault: pause}\n", encoding="utf-8")
    _fails(capsys, ["demo", "--in-process", "--faults", str(faults), "--duration", "2"],
           "--faults: needs the two-process demo")


@pytest.mark.parametrize("out", ["/proc/persense-demo", "/etc/passwd/sub"])
def test_unwritable_out_is_refused(capsys: pytest.CaptureFixture[str], out: str) -> None:
    _fails(capsys, ["demo", "--duration", "2", "--out", out], "--out")


def test_in_process_json_is_all_of_stdout(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["demo", "--in-process", "--duration", "10", "--json"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["mode"] == "in-process" and summary["steps"] == 10
    assert "visibility ratio" in captured.err


def test_in_process_writes_its_truth_log_and_trajectory_to_out(
        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "o"
    assert main(["demo", "--in-process", "--duration", "10", "--json", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["truth_log"] == str(out / "truth.csv")
    assert summary["trajectory"] == str(out / "trajectory.png")
    truth = read_truth_log(out / "truth.csv")
    assert len(truth["t"]) == summary["steps"] == 10
    assert truth["visible"].mean() == summary["visibility"]
    assert (out / "trajectory.png").stat().st_size > 0
    # A run is never overwritten, in process as over MAVLink.
    _fails(capsys, ["demo", "--in-process", "--duration", "10", "--out", str(out)], "--out")


def test_closed_loop_json_is_all_of_stdout(capsys: pytest.CaptureFixture[str],
                                           tmp_path: Path) -> None:
    assert main(["demo", "--duration", "3", "--json", "--out", str(tmp_path / "o")]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["mode"] == "mavlink" and summary["steps"] == 3
    assert Path(summary["truth_log"]).is_file()
    assert "visibility ratio" in captured.err


@pytest.mark.parametrize("value", ["inf", "-inf", "nan", "0"])
@pytest.mark.parametrize("mode", [[], ["--in-process"]])
def test_duration_must_be_finite_and_positive(capsys: pytest.CaptureFixture[str],
                                              tmp_path: Path, mode: list[str],
                                              value: str) -> None:
    # argparse's refusal: exit status 2, one usage line and one naming the option.
    with pytest.raises(SystemExit) as stop:
        main(["demo", *mode, f"--duration={value}", "--out", str(tmp_path / "o")])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"argument --duration: '{value}' must be a finite number > 0" in err
    assert not (tmp_path / "o").exists()


def test_help_gives_every_option_s_default(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["demo", "--help"])
    assert stop.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for option, default in (("--duration S", "default 300"), ("--seed SEED", "default 1"),
                            ("--uavs N", "default 2"), ("--behaviour", "default traffic_rules")):
        after = text.split(f" {option} ", 1)[1]
        assert default in after.split(" --", 1)[0], (option, after[:120])
