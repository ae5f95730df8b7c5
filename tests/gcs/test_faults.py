"""Faults survived, with ``persense sim``, ``persense gcs`` and mosquitto as real processes.

A UAV's link dropping and returning is tests/gcs/test_closed_loop.py's
``test_link_loss_and_return_of_one_uav_during_a_demo_length_run``. Here: the daemon stopped
by SIGTERM and by SIGKILL, the broker going away and coming back, the simulator restarting,
and a 30 s camera outage. Every process is stopped before its test returns. In process,
over loopback UDP: an operator's level and planner kept across the simulator's restart.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import re
import signal
import socket
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gcs.daemon import GcsDaemon
from gcs.gcs_config import gcs_settings
from gcs.mavlink import dialect, read_tlog
from gcs.settings import load_map, load_settings
from sim_bridge.closed_loop import trace_columns
from sim_bridge.closed_loop_run import (
    ClosedLoopSpec,
    gcs_command,
    read_truth_log,
    run_closed_loop,
    sim_command,
    write_scenario_record,
)
from tests.conftest import Broker
from tests.gcs.plane import LoopbackPlane as _Vehicle
from tests.gcs.waiting import stop_processes, until

from .in_memory import in_memory_run

M = dialect
WAIT_S = 30.0
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
LOITER, GUIDED = 12, 15


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Programs:
    """Starts ``persense gcs`` / ``persense sim`` processes; stops whatever is left."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.procs: list[asyncio.subprocess.Process] = []

    async def start(self, name: str, cmd: list[str]) -> asyncio.subprocess.Process:
        with (self.out / f"{name}.log").open("ab") as log:
            proc = await asyncio.create_subprocess_exec(*cmd, stdout=log,
                                                        stderr=asyncio.subprocess.STDOUT,
                                                        env=ENV)
        self.procs.append(proc)
        return proc

    async def start_gcs(self, name: str, cmd: list[str]) -> asyncio.subprocess.Process:
        """``persense gcs`` (``cmd``, without ``--ready-file``), returned once its links are
        open: it writes its ready file then (a fixed sleep raced a slow start)."""
        ready = self.out / f"{name}.ready.json"
        ready.unlink(missing_ok=True)
        proc = await self.start(name, [*cmd, "--ready-file", str(ready)])
        async with asyncio.timeout(30.0):
            while not ready.exists():
                assert proc.returncode is None, (self.out / f"{name}.log").read_text()
                await asyncio.sleep(0.02)
        return proc

    async def start_pair(self, spec: ClosedLoopSpec, port: int, tlog: Path,
                         status: Path) -> asyncio.subprocess.Process:
        """The daemon on udpin ``port``, then, a second later, the simulator sending to it
        (truth log ``truth.csv``); returns the daemon."""
        gcs = await self.start_gcs("gcs", gcs_command(
            spec, mavlink=f"udpin:127.0.0.1:{port}", tlog=tlog, status=status,
            record=write_scenario_record(spec, self.out / "record.json")))
        await self.start("sim", sim_command(spec, mavlink=f"udpout:127.0.0.1:{port}",
                                            truth_log=self.out / "truth.csv"))
        return gcs

    async def start_long_pair(self, steps: int) -> asyncio.subprocess.Process:
        """:meth:`start_pair` of a 600 s run (seed 2) on a free port, with the tlog and status
        file ``gcs.tlog`` and ``status.json`` in ``out``, once ``steps`` steps are planned."""
        status = self.out / "status.json"
        gcs = await self.start_pair(ClosedLoopSpec(seed=2, duration=600.0), _free_udp_port(),
                                    self.out / "gcs.tlog", status)
        await _until(lambda: _steps(status) >= steps, f"{steps} planned steps")
        return gcs

    @staticmethod
    async def sigterm(gcs: asyncio.subprocess.Process) -> None:
        """SIGTERM the daemon; it must exit 0 within the wait."""
        gcs.send_signal(signal.SIGTERM)
        async with asyncio.timeout(WAIT_S):
            assert await gcs.wait() == 0

    def log(self, name: str) -> str:
        return (self.out / f"{name}.log").read_text()

    async def stop_all(self) -> None:
        await stop_processes(*self.procs)


async def _until(pred: Callable[[], bool], what: str, timeout: float = WAIT_S) -> None:
    await until(pred, what, timeout=timeout, poll=0.05)


def _status(path: Path) -> dict[str, Any]:
    with contextlib.suppress(OSError, ValueError):
        doc: dict[str, Any] = json.loads(path.read_text())
        return doc
    return {}


def _steps(path: Path) -> int:
    return int(_status(path).get("counters", {}).get("steps", 0))


def _in_process(seed: int, duration: float) -> Any:
    return in_memory_run(seed, duration).truth


def test_sigterm_leaves_every_uav_in_loiter_and_flushes_the_logs(tmp_path: Path) -> None:
    tlog, status = tmp_path / "gcs.tlog", tmp_path / "status.json"

    async def main() -> None:
        programs = Programs(tmp_path)
        try:
            await programs.sigterm(await programs.start_long_pair(20))
        finally:
            await programs.stop_all()

    asyncio.run(main())
    records = list(read_tlog(tlog))
    sent = [r.message for r in records if r.message.get_srcSystem() == 255]
    loiter = {m.target_system for m in sent if m.get_type() == "COMMAND_LONG"
              and m.command == M.MAV_CMD_DO_SET_MODE and m.param2 == LOITER}
    assert loiter == {1, 2}
    acks = {r.message.get_srcSystem() for r in records if r.message.get_type() == "COMMAND_ACK"
            and r.message.command == M.MAV_CMD_DO_SET_MODE
            and r.message.result == M.MAV_RESULT_ACCEPTED}
    assert acks == {1, 2}
    # The daemon's log holds its last words.
    assert "exit: 2 of 2 UAVs left in LOITER" in (tmp_path / "gcs.log").read_text()
    final = _status(status)
    assert final["counters"]["steps"] >= 20  # the status written on the way out


def test_sigkill_then_restart_resumes_guidance_and_the_tlog_survives(tmp_path: Path) -> None:
    config = tmp_path / "restart.yaml"
    config.write_text("sim:\n  lockstep_timeout: 0.3\n", encoding="utf-8")
    spec = ClosedLoopSpec(seed=2, duration=900.0, config=str(config))
    port = _free_udp_port()
    first, second = tmp_path / "first.tlog", tmp_path / "second.tlog"
    status1, status2 = tmp_path / "status1.json", tmp_path / "status2.json"
    killed_at_step: dict[str, int] = {}

    async def main() -> None:
        programs = Programs(tmp_path)
        try:
            gcs = await programs.start_gcs("gcs1", gcs_command(
                spec, mavlink=f"udpin:127.0.0.1:{port}", tlog=first, status=status1,
                record=write_scenario_record(spec, tmp_path / "record.json")))
            await programs.start("sim", sim_command(spec, mavlink=f"udpout:127.0.0.1:{port}",
                                                    truth_log=tmp_path / "truth.csv"))
            await _until(lambda: _steps(status1) >= 30, "30 planned steps")
            killed_at_step["steps"] = _steps(status1)
            # The tlog is flushed at least once a second: wait that long, then kill.
            await asyncio.sleep(2.0)
            gcs.kill()
            await gcs.wait()
            await programs.start("gcs2", gcs_command(
                spec, mavlink=f"udpin:127.0.0.1:{port}", tlog=second, status=status2,
                record=tmp_path / "record.json"))
            await _until(lambda: _steps(status2) >= 20, "20 steps after the restart")
        finally:
            await programs.stop_all()

    asyncio.run(main())
    # The killed daemon's tlog reads to its end, and holds what it sent before the status
    # reported the steps (written 2 s before the kill).
    setpoints = [r.message.time_boot_ms for r in read_tlog(first)
                 if r.message.get_type() == "SET_ATTITUDE_TARGET"]
    assert len(setpoints) >= 2 * killed_at_step["steps"]
    # The restarted daemon took both vehicles back and guides them from where they are.
    resumed = [r.message for r in read_tlog(second)
               if r.message.get_type() == "SET_ATTITUDE_TARGET"]
    assert {m.target_system for m in resumed} == {1, 2}
    assert min(m.time_boot_ms for m in resumed) > max(setpoints)
    assert _status(status2)["counters"]["steps"] >= 20


def test_broker_outage_keeps_mavlink_detections_and_the_client_reconnects(
        tmp_path: Path, broker: Callable[..., Broker]) -> None:
    b = broker()
    config = tmp_path / "mqtt.yaml"
    config.write_text("gcs:\n  mqtt:\n    reconnect_initial: 0.2\n    reconnect_max: 1.0\n",
                      encoding="utf-8")
    spec = ClosedLoopSpec(seed=2, duration=900.0, config=str(config),
                          extra_gcs=("--mqtt", f"{b.host}:{b.port}"))
    port = _free_udp_port()
    status = tmp_path / "status.json"
    seen: dict[str, dict[str, Any]] = {}

    def counters() -> dict[str, Any]:
        return dict(_status(status).get("counters", {}))

    async def main() -> None:
        programs = Programs(tmp_path)
        try:
            await programs.start_gcs("gcs", gcs_command(
                spec, mavlink=f"udpin:127.0.0.1:{port}", tlog=tmp_path / "g.tlog",
                status=status, record=write_scenario_record(spec, tmp_path / "record.json")))
            await programs.start("sim", sim_command(spec, mavlink=f"udpout:127.0.0.1:{port}",
                                                    truth_log=tmp_path / "truth.csv"))
            await _until(lambda: counters().get("mqtt_connects", 0) >= 1
                         and counters().get("steps", 0) >= 10, "MQTT and 10 steps")
            b.stop()
            await _until(lambda: "retry in" in programs.log("gcs"), "the loss noticed")
            seen["down"] = counters()
            await asyncio.sleep(3.0)
            seen["still_down"] = counters()
            b.start()
            await _until(lambda: counters().get("mqtt_connects", 0) >= 2, "the reconnect")
            seen["back"] = counters()
        finally:
            await programs.stop_all()

    asyncio.run(main())
    down, still_down, back = seen["down"], seen["still_down"], seen["back"]
    # While the broker was away the loop went on, fed by CAMERA_TRACKING_GEO_STATUS.
    assert still_down["steps"] > down["steps"]
    assert still_down["detections_mavlink"] > down["detections_mavlink"]
    assert back["mqtt_connects"] == 2
    delays = [float(d) for d in re.findall(r"retry in ([0-9.]+) s",
                                           (tmp_path / "gcs.log").read_text())]
    assert len(delays) >= 2 and max(delays) <= 1.0  # capped at reconnect_max
    assert len(set(delays)) > 1  # jittered, never in lockstep with other clients


def test_the_simulator_restarts_and_the_daemon_flies_the_new_run(tmp_path: Path) -> None:
    seed, duration = 5, 60.0
    spec = ClosedLoopSpec(seed=seed, duration=duration)
    port = _free_udp_port()
    status = tmp_path / "status.json"
    tlog = tmp_path / "gcs.tlog"

    async def main() -> None:
        programs = Programs(tmp_path)
        try:
            await programs.start_gcs("gcs", gcs_command(
                spec, mavlink=f"udpin:127.0.0.1:{port}", tlog=tlog, status=status,
                record=write_scenario_record(spec, tmp_path / "record.json")))
            first = await programs.start("sim1", sim_command(
                dataclasses.replace(spec, duration=600.0), mavlink=f"udpout:127.0.0.1:{port}",
                truth_log=tmp_path / "truth1.csv"))
            await _until(lambda: _steps(status) >= 25, "25 steps of the first run")
            first.kill()
            await first.wait()
            second = await programs.start("sim2", sim_command(
                spec, mavlink=f"udpout:127.0.0.1:{port}", truth_log=tmp_path / "truth2.csv"))
            async with asyncio.timeout(60.0):
                assert await second.wait() == 0
            await asyncio.sleep(1.2)  # one more status
        finally:
            await programs.stop_all()

    asyncio.run(main())
    assert "; 0 lockstep timeouts" in (tmp_path / "sim2.log").read_text()
    assert _status(status)["counters"]["clock_resets"] == 1
    # The daemon started planning afresh on the new clock: the second run is the campaign's
    # run of that seed, bit for bit, as if the daemon had just started.
    truth = read_truth_log(tmp_path / "truth2.csv")
    inproc = _in_process(seed, duration)
    for column in trace_columns(2):
        np.testing.assert_array_equal(truth[column], inproc[column], err_msg=column)


def test_a_30_s_camera_outage_is_bridged_by_the_lost_target_prediction(tmp_path: Path) -> None:
    faults = tmp_path / "faults.yaml"
    faults.write_text("faults:\n"
                      "  - {start: 60, duration: 30, uav: 0, fault: camera_off}\n"
                      "  - {start: 60, duration: 30, uav: 1, fault: camera_off}\n",
                      encoding="utf-8")
    # Without camera reports each step waits gcs.step_grace, well inside the lockstep
    # timeout, so the run stays deterministic.
    config = tmp_path / "camera.yaml"
    config.write_text("gcs:\n  step_grace: 0.1\n", encoding="utf-8")
    # Seed 13: the target leaves every UAV's line of sight during the outage (in view 6 of
    # its 30 s), so it has to be found again from the prediction.
    spec = ClosedLoopSpec(seed=13, duration=150.0, faults=str(faults), config=str(config))
    result = asyncio.run(run_closed_loop(spec, tmp_path / "out", timeout_s=120.0))
    assert result.steps == 150
    seen_at = sorted({r.message.get_srcSystem() for r in read_tlog(result.tlog)
                      if r.message.get_type() == "CAMERA_TRACKING_GEO_STATUS"})
    assert seen_at == [1, 2]
    truth = read_truth_log(result.truth_log)
    t, visible = truth["t"], truth["visible"].astype(bool)
    # Guidance went on through the outage, on the predicted target: a setpoint for every
    # step and both UAVs, and not one held bank.
    banks: dict[int, list[float]] = {1: [], 2: []}
    for r in read_tlog(result.tlog):
        m = r.message
        if m.get_type() == "SET_ATTITUDE_TARGET" and 60_000 <= m.time_boot_ms < 90_000:
            banks[m.target_system].append(2 * float(np.arcsin(m.q[1])))
    assert len(banks[1]) >= 30 and len(banks[2]) >= 30
    assert len({round(b, 3) for b in banks[1] + banks[2]}) > 2
    # Re-acquired: in view again within 10 s of the cameras' return, and held.
    assert visible[(t >= 60) & (t < 90)].mean() <= 0.2
    again = t[(t >= 90) & visible]
    assert len(again) and again[0] < 100.0
    assert visible[(t >= 90) & (t < 150)].mean() > 0.4
    assert result.final_status["counters"]["steps"] == 150


def test_a_status_file_that_cannot_be_written_does_not_stop_the_daemon(tmp_path: Path) -> None:
    # The status path taken by a directory mid-run: each write fails (the rename onto a
    # directory), the daemon logs it once, counts it and guides on; freed, it is written again.
    tlog, status = tmp_path / "gcs.tlog", tmp_path / "status.json"

    async def main() -> None:
        programs = Programs(tmp_path)
        try:
            gcs = await programs.start_long_pair(5)
            status.unlink()
            status.mkdir()
            await _until(lambda: "cannot write it" in programs.log("gcs"), "the warning")
            steps_before = len([r for r in read_tlog(tlog)
                                if r.message.get_type() == "SET_ATTITUDE_TARGET"])
            await asyncio.sleep(2.0)  # at least two more status periods, all failing
            assert gcs.returncode is None
            steps_after = len([r for r in read_tlog(tlog)
                               if r.message.get_type() == "SET_ATTITUDE_TARGET"])
            assert steps_after > steps_before  # still guiding, setpoints still logged
            status.rmdir()
            await _until(lambda: _status(status).get("counters", {}).get(
                "status_write_errors", 0) >= 2, "the status file written again")
            await programs.sigterm(gcs)
        finally:
            await programs.stop_all()

    asyncio.run(main())
    log = (tmp_path / "gcs.log").read_text()
    assert log.count("cannot write it") == 1 and "written again" in log


def test_an_operator_level_and_planner_outlive_the_simulator_restart(tmp_path: Path) -> None:
    # In process, one vehicle over loopback UDP: its clock going back (the simulator
    # restarted) makes a new planner session, which keeps what the operator chose.
    settings = load_settings(None)
    gcs = dataclasses.replace(gcs_settings(settings), mavlink=("udpin:127.0.0.1:0",),
                              vehicles=(1,), wait_for_camera=False)
    city = load_map(settings.map)
    x0, y0, x1, y1 = city.extent
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    start = settings.planner
    level = "none" if start.prediction.level != "none" else "road"
    planner = "cooperative" if start.guidance.planner == "paper" else "paper"

    async def run() -> None:
        async with GcsDaemon(city, start, gcs, tlog_path=tmp_path / "g.tlog") as daemon:
            c = daemon.station.counters
            vehicle = _Vehicle(daemon)
            serving = asyncio.create_task(vehicle.serve())
            try:
                for k in (1, 2, 3):
                    vehicle.state(float(k), cx, cy, 100.0)
                    await _until(lambda: c.steps == k, f"step {k}")  # noqa: B023
                daemon.operator(json.dumps({"cmd": "level", "level": level}))
                daemon.operator(json.dumps({"cmd": "planner", "planner": planner}))
                before = daemon.station.session
                # A new boot: the clock back to 1 s.
                vehicle.state(1.0, cx, cy, 100.0)
                await _until(lambda: c.clock_resets == 1, "the clock reset")
                vehicle.state(2.0, cx, cy, 100.0)
                await _until(lambda: c.steps >= 4, "a step on the new clock")
            finally:
                serving.cancel()
                vehicle.sock.close()
            assert daemon.station.session is not before  # planning started afresh
            config = daemon.station.session.config
            assert (config.prediction.level, config.guidance.planner) == (level, planner)
            assert (daemon.status()["level"], daemon.status()["planner"]) == (level, planner)
            # Nothing else of the start-up configuration changed.
            assert config == start.with_level(level).with_planner(planner)

    asyncio.run(run())
