"""``persense gcs`` through the real command-line entry point: start-up errors are one line
naming the option or field, exit status 2; a run never overwrites or trips over another's
tlog."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from gcs.cli import main

START_S = 60.0


def _lines(capsys: pytest.CaptureFixture[str]) -> list[str]:
    return [line for line in capsys.readouterr().err.splitlines()
            if line.startswith("persense gcs: invalid")]


@pytest.mark.parametrize(("args", "config", "named"), [
    (["--mavlink", "udpin:10.255.255.1:14550"], "", "--mavlink: cannot open"),
    (["--mavlink", "udpout:nonexistent.invalid:14550"], "", "--mavlink: cannot open"),
    (["--tlog", "/proc/persense/x.tlog"], "", "--tlog: cannot write"),
    (["--status-file", "/proc/persense/status.json"], "", "--status-file: cannot write"),
    (["--evaluation-seed", "-1"], "", "--evaluation-seed"),
    (["--initial-record", "/nonexistent/record.json"], "", "--initial-record: cannot read"),
    ([], "gcs: {tlog_max_bytes: 0}", "gcs.tlog_max_bytes"),
    ([], "gcs: {planner_seed: -1}", "gcs.planner_seed"),
    ([], "gcs: {mqtt: {prefix: 'a/#'}}", "gcs.mqtt.prefix"),
    ([], "gcs: {geofence: {margin: -5000}}", "gcs.geofence.margin"),
    # Checked when the command line replaced the field: named as the option given.
    (["--vehicles", "1,1"], "", "--vehicles: system ids must be distinct"),
    (["--mavlink", "udpin:0.0.0.0:99999"], "", "--mavlink: bad MAVLink link URL"),
    (["--forward", "udpout:127.0.0.1"], "", "--forward: bad MAVLink link URL"),
    (["--mavlink", "udpin:127.0.0.1:14999", "--forward", "udpout:127.0.0.1:14999"], "",
     "--forward: udpout:127.0.0.1:14999 is a vehicle link's address"),
    ([], "gcs: {forward: [tcpx:127.0.0.1:1]}", "gcs.forward[0]: bad MAVLink link URL"),
    (["--forward", "udpin:10.255.255.1:14550"], "", "--forward: cannot open"),
    # Read by the daemon's MQTT task, a missing password file was a traceback (exit 1).
    ([], "gcs: {mqtt: {host: 127.0.0.1, username: u, password_file: /no/such/pw}}",
     "gcs.mqtt.password_file: cannot read /no/such/pw"),
    # A FIFO without a writer blocked the read for ever.
    ([], "gcs: {signing: {key_file: FIFO}}", "gcs.signing.key_file: cannot read"),
    ([], "gcs: {mqtt: {host: 127.0.0.1, username: u, password_file: FIFO}}",
     "gcs.mqtt.password_file: cannot read"),
    ([], "gcs: {mqtt: {port: 1883}}\ngcs: {}\n", "duplicate key 'gcs'"),
    # The console: an exposed one needs a token file; its address must be bindable.
    (["--http", "0.0.0.0:8080"], "", "--http: needed to serve the console on 0.0.0.0"),
    (["--http", "nope"], "", "--http: 'nope' is not HOST:PORT"),
    (["--http", "10.255.255.1:8080"], "gcs: {http: {token_file: TOKEN}}",
     "--http: cannot listen on 10.255.255.1:8080"),
    ([], "gcs: {http: {bind: '127.0.0.1:0', push_hz: 1}}", "gcs.http.push_hz: must be 5..60"),
    ([], "gcs: {http: {bind: '127.0.0.1:0', token_file: FIFO}}",
     "gcs.http.token_file: cannot read"),
])
def test_start_up_errors_are_one_line_and_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], config: str,
        named: str) -> None:
    cfg = tmp_path / "gcs.yaml"
    if "FIFO" in config:
        os.mkfifo(tmp_path / "fifo")
        config = config.replace("FIFO", str(tmp_path / "fifo"))
    if "TOKEN" in config:
        (tmp_path / "token").write_text("a-console-token-0123456789\n", encoding="utf-8")
        config = config.replace("TOKEN", str(tmp_path / "token"))
    cfg.write_text(config or "gcs: {}\n", encoding="utf-8")
    link = [] if "--mavlink" in args else ["--mavlink", "udpin:127.0.0.1:0"]
    argv = ["gcs", "--config", str(cfg), "--no-cache", *link, "--tlog",
            str(tmp_path / "g.tlog"), *args]
    assert main(argv) == 2
    lines = _lines(capsys)
    assert len(lines) == 1 and named in lines[0], lines


@pytest.mark.parametrize("option", [
    # The log was written as the file DIR-1 beside the directory.
    "--tlog",
    # The daemon started and then crashed on the ready file (IsADirectoryError, exit 1).
    "--ready-file",
    # The daemon ran, logging every period that it could not write the status file.
    "--status-file",
])
def test_an_output_file_that_is_a_directory_is_refused_at_start_up(
        tmp_path: Path, option: str) -> None:
    taken = tmp_path / "taken"
    taken.mkdir()
    # A process, so that a daemon which starts anyway is stopped by the timeout.
    proc = subprocess.run(
        [sys.executable, "-m", "gcs.cli", "gcs", "--no-cache", "--mavlink", "udpin:127.0.0.1:0",
         "--tlog", str(tmp_path / "g.tlog"), option, str(taken)],
        capture_output=True, text=True, timeout=20.0)
    lines = proc.stderr.splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0] == f"persense gcs: invalid configuration: {option}: {taken} is a directory"
    assert [p.name for p in tmp_path.iterdir()] == ["taken"]  # nothing ran, nothing written


def test_a_udp_port_in_use_is_an_error_naming_the_link(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        assert main(["gcs", "--no-cache", "--mavlink", f"udpin:127.0.0.1:{port}",
                     "--tlog", str(tmp_path / "g.tlog")]) == 2
    lines = _lines(capsys)
    assert len(lines) == 1 and "--mavlink: cannot open" in lines[0] and "in use" in lines[0]
    assert not (tmp_path / "g.tlog").exists()  # a run that never started leaves no tlog


async def _daemon(tmp_path: Path, name: str, *args: str) -> asyncio.subprocess.Process:
    ready = tmp_path / f"{name}.ready"
    with (tmp_path / f"{name}.log").open("wb") as log:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "gcs.cli", "gcs", "--no-cache", "--mavlink",
            "udpin:127.0.0.1:0", "--ready-file", str(ready), *args, stderr=log)
    async with asyncio.timeout(START_S):
        while not ready.exists():
            assert proc.returncode is None, (tmp_path / f"{name}.log").read_text()
            await asyncio.sleep(0.05)
    return proc


async def _stop(*procs: asyncio.subprocess.Process) -> list[int]:
    for proc in procs:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
    codes = []
    for proc in procs:
        try:
            async with asyncio.timeout(20.0):
                codes.append(await proc.wait())
        except TimeoutError:
            proc.kill()
            codes.append(await proc.wait())
    return codes


def test_restarts_and_daemons_started_together_never_share_a_tlog(tmp_path: Path) -> None:
    cfg = tmp_path / "gcs.yaml"
    cfg.write_text(f"gcs: {{tlog_dir: {tmp_path / 'runs'}}}\n", encoding="utf-8")

    async def run() -> None:
        # Two daemons at once on the default name (one-second resolution).
        a, b = await asyncio.gather(_daemon(tmp_path, "a", "--config", str(cfg)),
                                    _daemon(tmp_path, "b", "--config", str(cfg)))
        assert await _stop(a, b) == [0, 0]
        assert len(list((tmp_path / "runs").glob("gcs-*.tlog"))) == 2
        # The same --tlog twice (a restart): the second run is gcs-1.tlog.
        fixed = tmp_path / "fixed" / "gcs.tlog"
        for name in ("c", "d"):
            proc = await _daemon(tmp_path, name, "--tlog", str(fixed))
            assert await _stop(proc) == [0]
        assert sorted(p.name for p in fixed.parent.iterdir()) == ["gcs-1.tlog", "gcs.tlog"]
        assert f"tlog {fixed.parent / 'gcs-1.tlog'}" in (tmp_path / "d.log").read_text()

    asyncio.run(run())
