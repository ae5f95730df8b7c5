"""``persense sim``'s command line: bad input is one line naming the field (exit status 2),
SIGTERM and SIGINT end a run cleanly, saying where it stopped."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gcs.cli import main

# Valid except where a test says: a short, fast run that never gets started.
BASE = ["sim", "--duration", "2", "--speed", "1000", "--mavlink", "udpout:127.0.0.1:9"]


def _fails(capsys: pytest.CaptureFixture[str], argv: list[str], field: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert field in err, err
    return err


@pytest.mark.parametrize(("args", "field"), [
    (["--seed", "-1"], "--seed"),
    (["--duration", "nan"], "--duration"),
    (["--duration", "-1"], "--duration"),
    (["--speed", "nan"], "--speed"),
    (["--speed", "0"], "--speed"),
    (["--uavs", "0"], "--uavs"),
    (["--mavlink", "foo:bar"], "--mavlink"),
    (["--port-per-vehicle", "65530"], "--port-per-vehicle"),
    (["--port-per-vehicle", "-5"], "--port-per-vehicle"),
    (["--initial-mode", "-1"], "--initial-mode"),
    (["--initial-mode", str(2**32)], "--initial-mode"),
    (["--truth-log", "/proc/no/such/truth.csv"], "--truth-log"),
    (["--truth-log", "/"], "--truth-log: cannot write /: Is a directory"),
    (["--signing-key", "/no/such/key"], "--signing-key"),
    (["--done-file", "/"], "--done-file: / is a directory"),
])
def test_bad_option_is_one_line_naming_it(
    capsys: pytest.CaptureFixture[str], args: list[str], field: str,
) -> None:
    _fails(capsys, [*BASE, *args], field)


@pytest.mark.parametrize(("section", "field"), [
    ("autopilot: foo", "sim.autopilot"),
    ("mavlink: [foo]", "sim.mavlink"),
    ("mavlink: []", "sim.mavlink"),
    ("lockstep_timeout: -1", "sim.lockstep_timeout"),
    ("rates: {HEARTBEAT: -1}", "sim.rates.HEARTBEAT"),
    ("camera: {sigma: -3}", "sim.camera.sigma"),
    ("camera: {rate_hz: -1}", "sim.camera.rate_hz"),
    ("camera: {rate_hz: 0}", "sim.camera.rate_hz"),
    ("camera: {sigma_alt: -1}", "sim.camera.sigma_alt"),
    ("camera: {range: 0}", "sim.camera.range"),
    ("camera: {fov_deg: 0}", "sim.camera.fov_deg"),
    ("camera: {fov_deg: 400}", "sim.camera.fov_deg"),
    ("camera: {fov_deg: .nan}", "sim.camera.fov_deg"),
])
def test_bad_sim_section_is_one_line_naming_the_field(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, section: str, field: str,
) -> None:
    config = tmp_path / "sim.yaml"
    config.write_text(f"sim:\n  {section}\n", encoding="utf-8")
    argv = ["sim", "--config", str(config), "--duration", "2", "--speed", "1000"]
    if "mavlink" not in section:
        argv += ["--mavlink", "udpout:127.0.0.1:9"]
    _fails(capsys, argv, field)


def test_fault_with_nan_duration_is_refused(
    capsys: pytest.CaptureFixture[str], tmp_path: Path,
) -> None:
    faults = tmp_path / "faults.yaml"
    faults.write_text("faults:\n  - {start: 1, duration: .nan, fault: pause}\n",
                      encoding="utf-8")
    _fails(capsys, [*BASE, "--faults", str(faults)], "faults[0].duration")


def test_a_speed_run_reports_no_lockstep_timeouts(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO):
        assert main(BASE) == 0
    done = [r.getMessage() for r in caplog.records if r.getMessage().startswith("done:")]
    # A --speed run has no lockstep: "0 lockstep timeouts" there read as a lockstep result.
    assert len(done) == 1 and "lockstep" not in done[0] and "packets rejected" in done[0]


@pytest.mark.parametrize(("signum", "status"), [
    (signal.SIGTERM, 0),
    # Ctrl-C: the run was flushed too, but ended without a line saying where it stopped.
    (signal.SIGINT, 130),
])
def test_a_signal_flushes_the_truth_log_and_says_where_the_run_stopped(
        tmp_path: Path, signum: signal.Signals, status: int) -> None:
    truth = tmp_path / "truth.csv"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs.cli", "sim", "--duration", "3600", "--speed", "20",
         "--mavlink", "udpout:127.0.0.1:9", "--truth-log", str(truth)],
        stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:  # the sockets are open: the run has begun
            if "carries sysid" in proc.stderr.readline():
                break
        time.sleep(1.0)  # ~20 simulated steps, all still in the file's buffer
        proc.send_signal(signum)
        _, err = proc.communicate(timeout=30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == status, err
    assert f"persense sim: {signum.name}: stopped after " in err, err
    rows = truth.read_text(encoding="utf-8").splitlines()
    assert rows[0].startswith("t,")
    assert len(rows) > 5


def test_a_held_run_writes_its_done_file_and_stays_up_until_stopped(tmp_path: Path) -> None:
    # --hold: after the duration the links stay open (a ground station stopping then has its
    # exit commands acknowledged) until SIGTERM, which ends it with status 0.
    done = tmp_path / "done.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs.cli", "sim", "--duration", "2", "--speed", "1000",
         "--mavlink", "udpout:127.0.0.1:9", "--done-file", str(done), "--hold"],
        stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 60.0
        while not done.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.02)
        assert json.loads(done.read_text(encoding="utf-8")) == {"steps": 2, "sim_time": 2.0}
        time.sleep(0.3)
        assert proc.poll() is None  # held
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "holding the links open" in err and "done: 2 steps" in err, err


@pytest.mark.parametrize(("option", "text", "reason"), [
    # A FIFO without a writer blocked the read for ever.
    ("--faults", None, "cannot read: not a regular file"),
    ("--signing-key", None, "--signing-key: cannot read"),
    # PyYAML kept the second list silently; the configuration loader's rules apply.
    ("--faults", "faults:\n  - {start: 1, duration: 2, fault: pause}\nfaults: []\n",
     "duplicate key 'faults' at line 3"),
    ("--faults", "faults: [\n", "not valid YAML"),
])
def test_fault_and_key_files_are_read_with_the_config_bounds(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, option: str, text: str | None,
    reason: str,
) -> None:
    path = tmp_path / "input"
    if text is None:
        os.mkfifo(path)
    else:
        path.write_text(text, encoding="utf-8")
    _fails(capsys, [*BASE, option, str(path)], reason)
