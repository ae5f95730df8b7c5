"""The MAVLink closed loop: ``persense sim`` and ``persense gcs`` as two processes over UDP.

``persense demo``, the closed-loop tests, the latency benchmark and the docker compose file
all start the two programs with the command lines built here (:func:`gcs_command`,
:func:`sim_command`), so that what is tested is what is shipped. The demo and the tests add
the simulator's ``--done-file``/``--hold`` and stop the daemon first, so that its exit
sequence is acknowledged; the compose file does not (``docker compose down`` stops the
simulator, which depends on the daemon, before the daemon in any case). The daemon listens on a
loopback port the OS picks and reports it in its ``--ready-file``; the simulator then sends
to it, in lockstep: the clock advances when every GUIDED (PX4: OFFBOARD) vehicle has
answered the step.

Visibility is measured from the simulator's truth log, never from what the daemon believed.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import dataclasses
import json
import os
import signal
import sys
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from gcs.guidance_out import ARDUPLANE_GUIDED, PX4_OFFBOARD
from gcs.settings import load_map, load_settings, read_map_file
from planner.behaviour import passages_to_json

from .closed_loop import scenario_record

__all__ = [
    "ClosedLoopResult",
    "ClosedLoopSpec",
    "gcs_command",
    "read_truth_log",
    "run_closed_loop",
    "sim_command",
    "write_scenario_record",
]


def _guidance_mode(autopilot: str | None) -> int:
    """The mode the simulated UAVs start in, ArduPlane GUIDED or PX4 OFFBOARD, so that the
    lockstep clock waits for the daemon from step 0 (vehicles in other modes do not hold it).
    """
    return PX4_OFFBOARD if autopilot == "px4" else ARDUPLANE_GUIDED


@dataclass(frozen=True, kw_only=True)
class ClosedLoopSpec:
    """One closed-loop run.

    Attributes:
        seed: the scenario seed (target, UAV starts, noise; the daemon's planner seed and
            behavioural record through ``--evaluation-seed``).
        behaviour: the target's behaviour. n_uavs: vehicles. duration: simulated s.
        config: a configuration file both programs read (None: embedded defaults).
        map: a persense map JSON both programs fly (their ``--map``; None: the
            configuration's map).
        faults: a simulator fault schedule (YAML), or None.
        lockstep: lockstep clock, else real time at ``speed``.
        autopilot: the simulator's ``--autopilot`` (``ardupilot`` or ``px4``); None: the
            configuration's ``sim.autopilot`` (ArduPlane by default).
        profile: the daemon's ``--profile`` (``auto``, ``ardupilot``, ``px4``, ``position``);
            None: the configuration's ``gcs.profile`` (``auto`` by default).
        start_in_guidance: the vehicles start in their guidance mode (ArduPlane GUIDED, PX4
            OFFBOARD), which the lockstep clock needs; False leaves them in the autopilot's
            own start mode (LOITER, PX4 Hold) for the daemon to switch, in real time.
        extra_gcs, extra_sim: further command-line arguments.
    """

    seed: int = 1
    behaviour: str = "traffic_rules"
    n_uavs: int = 2
    duration: float = 300.0
    config: str | None = None
    map: str | None = None
    faults: str | None = None
    lockstep: bool = True
    speed: float = 1.0
    autopilot: Literal["ardupilot", "px4"] | None = None
    profile: Literal["auto", "ardupilot", "px4", "position"] | None = None
    start_in_guidance: bool = True
    extra_gcs: tuple[str, ...] = ()
    extra_sim: tuple[str, ...] = ()


@dataclass(frozen=True)
class ClosedLoopResult:
    """What a run left behind.

    Attributes:
        visibility: fraction of truth-log steps in which some UAV saw the target.
        steps: truth-log rows. wall_s: wall time from the daemon's start to the end.
        tlog, truth_log, status: the files. sim_rc, gcs_rc: exit statuses.
        final_status: the daemon's last status document.
    """

    visibility: float
    steps: int
    wall_s: float
    tlog: Path
    truth_log: Path
    status: Path
    sim_rc: int
    gcs_rc: int
    final_status: dict[str, Any] = field(repr=False)


def _persense() -> list[str]:
    return [sys.executable, "-m", "gcs.cli"]


def gcs_command(
    spec: ClosedLoopSpec, *, mavlink: str, tlog: Path | str, status: Path | str | None = None,
    ready: Path | str | None = None, program: Sequence[str] | None = None,
    record: Path | str | None = None, evaluation: bool = True,
) -> list[str]:
    """The daemon's command line for ``spec``: with ``evaluation``, the planner seeded as
    the in-process campaign seeds scenario ``spec.seed``; with ``record``, the initial
    behavioural record file :func:`write_scenario_record` wrote."""
    cmd = [*(program if program is not None else _persense()), "gcs"]
    if spec.config:
        cmd += ["--config", spec.config]
    if spec.map:
        cmd += ["--map", spec.map]
    cmd += ["--mavlink", mavlink, "--tlog", str(tlog),
            "--vehicles", ",".join(str(i + 1) for i in range(spec.n_uavs))]
    if evaluation:
        cmd += ["--evaluation-seed", str(spec.seed)]
    if record is not None:
        cmd += ["--initial-record", str(record)]
    if status is not None:
        cmd += ["--status-file", str(status)]
    if ready is not None:
        cmd += ["--ready-file", str(ready)]
    if spec.profile is not None:
        cmd += ["--profile", spec.profile]
    return [*cmd, *spec.extra_gcs]


def _number(x: float) -> str:
    """``x`` for a command line, exactly (the shortest repr; 300, not 300.0): ``:g`` kept 6
    digits, so a 1234567 s run was asked for 1.23457e+06 s."""
    text = repr(float(x))
    return text[:-2] if text.endswith(".0") else text


def sim_command(
    spec: ClosedLoopSpec, *, mavlink: str, truth_log: Path | str,
    done: Path | str | None = None, program: Sequence[str] | None = None,
) -> list[str]:
    """The simulator's command line for ``spec``; with ``done``, it writes that file when
    the duration is over and holds its links open, answering, until it is stopped."""
    cmd = [*(program if program is not None else _persense()), "sim"]
    if spec.config:
        cmd += ["--config", spec.config]
    if spec.map:
        cmd += ["--map", spec.map]
    cmd += ["--uavs", str(spec.n_uavs), "--behaviour", spec.behaviour, "--seed", str(spec.seed),
            "--duration", _number(spec.duration), "--mavlink", mavlink,
            "--truth-log", str(truth_log)]
    if spec.start_in_guidance:
        cmd += ["--initial-mode", str(_guidance_mode(spec.autopilot))]
    cmd += ["--cue"]
    if spec.autopilot is not None:
        cmd += ["--autopilot", spec.autopilot]
    cmd += ["--lockstep"] if spec.lockstep else ["--speed", _number(spec.speed)]
    if spec.faults:
        cmd += ["--faults", spec.faults]
    if done is not None:
        cmd += ["--done-file", str(done), "--hold"]
    return [*cmd, *spec.extra_sim]


def write_scenario_record(spec: ClosedLoopSpec, path: Path) -> Path:
    """Write the initial behavioural record the in-process campaign gives the planner for
    ``spec`` (its map, behaviour and seed: ``sim_bridge.closed_loop.scenario_record``) to
    ``path``, for the daemon's ``--initial-record``; returns ``path``."""
    settings = load_settings(spec.config)
    scenario = dataclasses.replace(settings.scenario, behaviour=spec.behaviour,
                                   n_uavs=spec.n_uavs)
    city = read_map_file(spec.map) if spec.map else load_map(settings.map)
    passages = scenario_record(city, scenario, spec.seed)
    path.write_text(json.dumps(passages_to_json(passages), indent=1) + "\n", encoding="utf-8")
    return path


def read_truth_log(path: Path | str) -> dict[str, NDArray[np.float64]]:
    """The simulator's truth CSV as columns (``closed_loop.trace_columns``)."""
    with Path(path).open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], np.array(rows[1:], dtype=float).reshape(-1, len(rows[0]))
    return {name: body[:, j] for j, name in enumerate(header)}


async def _wait_for_file(path: Path, proc: asyncio.subprocess.Process, timeout: float) -> None:
    async with asyncio.timeout(timeout):
        while not path.exists():
            if proc.returncode is not None:
                raise RuntimeError(f"persense gcs exited ({proc.returncode}) before it was ready")
            await asyncio.sleep(0.05)


async def _wait_for_end(done: Path, sim: asyncio.subprocess.Process) -> None:
    """Until the simulator's duration is over (its ``--done-file``) or it exits."""
    while not done.exists() and sim.returncode is None:
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(0.02):
                await sim.wait()


async def _stop(proc: asyncio.subprocess.Process, timeout: float) -> int:
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            async with asyncio.timeout(timeout):
                await proc.wait()
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()
    assert proc.returncode is not None
    return proc.returncode


async def run_closed_loop(
    spec: ClosedLoopSpec, out: Path, *, timeout_s: float = 900.0,
    env: dict[str, str] | None = None,
    during: Callable[[int], Awaitable[None]] | None = None,
) -> ClosedLoopResult:
    """Run the daemon, then the simulator against it, until the simulator's duration ends.

    The simulator then holds its links open (``--hold``) and the daemon is stopped first,
    so that its exit sequence (every UAV to LOITER) is acknowledged; then the simulator.
    Both processes' stderr go to ``out/gcs.log`` and ``out/sim.log``. Both are always
    stopped (SIGTERM, then SIGKILL) before this returns or raises.

    Args:
        during: awaited alongside the simulator once it has started, with the daemon's
            UDP port (a third party on the link); the run waits for it to finish.

    Raises:
        TimeoutError: the run took longer than ``timeout_s`` of wall clock.
        RuntimeError: a process failed.
    """
    out.mkdir(parents=True, exist_ok=True)
    tlog, truth, status, ready, done = (out / "gcs.tlog", out / "truth.csv",
                                        out / "status.json", out / "ready.json",
                                        out / "sim-done.json")
    record = write_scenario_record(spec, out / "record.json")
    for stale in (ready, status, done):
        stale.unlink(missing_ok=True)
    environment = {**os.environ, **(env or {}), "PYTHONUNBUFFERED": "1"}
    started = time.perf_counter()
    with (out / "gcs.log").open("wb") as gcs_log, (out / "sim.log").open("wb") as sim_log:
        gcs = await asyncio.create_subprocess_exec(
            *gcs_command(spec, mavlink="udpin:127.0.0.1:0", tlog=tlog, status=status,
                         ready=ready, record=record),
            stdout=gcs_log, stderr=asyncio.subprocess.STDOUT, env=environment)
        sim: asyncio.subprocess.Process | None = None
        try:
            await _wait_for_file(ready, gcs, 60.0)
            port = json.loads(ready.read_text(encoding="utf-8"))["mavlink"][0][1]
            sim = await asyncio.create_subprocess_exec(
                *sim_command(spec, mavlink=f"udpout:127.0.0.1:{port}", truth_log=truth,
                             done=done),
                stdout=sim_log, stderr=asyncio.subprocess.STDOUT, env=environment)
            async with asyncio.timeout(timeout_s):
                if during is not None:
                    await during(port)
                await _wait_for_end(done, sim)
        finally:
            # The daemon first: its exit sequence asks every UAV for LOITER, which a held
            # simulator still acknowledges. Then the simulator, which ends with status 0.
            gcs_rc = await _stop(gcs, 15.0)
            if sim is not None:
                sim_rc = await _stop(sim, 5.0)
    wall = time.perf_counter() - started
    if sim_rc != 0:
        raise RuntimeError(f"persense sim failed ({sim_rc}); see {out / 'sim.log'}")
    if gcs_rc != 0:
        raise RuntimeError(f"persense gcs failed ({gcs_rc}); see {out / 'gcs.log'}")
    trace = read_truth_log(truth)
    visible = trace["visible"]
    final = json.loads(status.read_text(encoding="utf-8")) if status.exists() else {}
    return ClosedLoopResult(
        visibility=float(visible.mean()) if len(visible) else 0.0, steps=len(visible),
        wall_s=wall, tlog=tlog, truth_log=truth, status=status, sim_rc=sim_rc, gcs_rc=gcs_rc,
        final_status=final)
