"""``persense cmd``: operator commands to a running daemon (a real ``persense gcs`` and
``persense sim``) through a real mosquitto with accounts and the ACL of ``persense keys``, and
what it says when the command is refused, nobody answers, or the broker keeps it out."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import io
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import aiomqtt

from gcs.cli import main as persense_main
from gcs.commands.cmd import EXIT_NO_DAEMON, EXIT_NOT_AUTHORISED, EXIT_REFUSED
from gcs.commands.keys import ACL
from gcs.daemon import GcsDaemon
from gcs.settings import load_map
from sim_bridge.closed_loop_run import ClosedLoopSpec
from tests.conftest import Broker
from tests.gcs.test_mqtt import _daemon_and_simulator, _status_until
from tests.gcs.waiting import broker_settings, until

PASSWORDS = {"persense-gcs": "gcs-secret", "operator": "op-secret", "vision": "vision-secret"}


def _accounts(tmp_path: Path) -> dict[str, Path]:
    files = {}
    for user, password in PASSWORDS.items():
        files[user] = tmp_path / f"{user}.pass"
        files[user].write_text(password + "\n")
    return files


def _cmd(*args: str) -> tuple[int, str, str]:
    """``persense cmd ARGS`` in this process (its imports cost seconds per process): exit
    status, stdout, stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = persense_main(["cmd", *args])
        except SystemExit as exc:  # argparse's errors
            code = int(exc.code or 0)
    return code, out.getvalue(), err.getvalue()


async def _persense_cmd(*args: str) -> tuple[int, str, str]:
    """:func:`_cmd` in a thread: the test's event loop (its watcher, the daemon's processes)
    goes on meanwhile."""
    return await asyncio.to_thread(_cmd, *args)


async def _persense_cmd_process(*args: str, timeout: float = 30.0) -> tuple[int, str, str]:
    """``persense cmd ARGS`` as its own process: exit status, stdout, stderr."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "gcs.cli", "cmd", *args, stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    async with asyncio.timeout(timeout):
        out, err = await proc.communicate()
    assert proc.returncode is not None
    return proc.returncode, out.decode(), err.decode()


def test_each_command_takes_effect_and_a_refusal_says_why(
        tmp_path: Path, broker: Callable[..., Broker]) -> None:
    b = broker(passwords=PASSWORDS, acl=ACL)
    secrets = _accounts(tmp_path)
    config = tmp_path / "gcs.yaml"
    config.write_text(
        "gcs:\n  wait_for_camera: false\n  mqtt:\n    client_id: persense-gcs\n"
        f"    username: persense-gcs\n    password_file: {secrets['persense-gcs']}\n",
        encoding="utf-8")
    spec = ClosedLoopSpec(seed=2, duration=200.0, config=str(config), lockstep=False,
                          speed=4.0)
    where = f"{b.host}:{b.port}"
    operator = ("--config", str(config), "--mqtt", where, "--username", "operator",
                "--password-file", str(secrets["operator"]))

    async def main() -> None:
        async with (_daemon_and_simulator(tmp_path, spec, where),
                    aiomqtt.Client(hostname=b.host, port=b.port, username="operator",
                                   password=PASSWORDS["operator"]) as watcher):
            await watcher.subscribe("persense/status")
            doc = await _status_until(watcher, lambda d: len(d["uavs"]) == 2 and all(
                u["mode"] == 15 for u in d["uavs"]) and d["track"] is not None)
            code, out, err = await _persense_cmd_process(*operator, "pause")
            assert (code, err) == (0, ""), err
            assert out.startswith("paused every vehicle: 1 LOITER (12), 2 LOITER (12)"), out
            code, out, err = await _persense_cmd("resume", *operator)  # options after, too
            assert code == 0 and out.startswith("resumed: vehicles 1 "), err
            code, out, err = await _persense_cmd(*operator, "pause", "--vehicle", "2")
            assert code == 0 and out.startswith("paused vehicle 2: 2 LOITER (12)"), err
            code, out, err = await _persense_cmd(*operator, "resume", "--vehicle", "2")
            assert code == 0, err
            code, out, err = await _persense_cmd(*operator, "level", "road")
            assert (code, out) == (0, "level road\n"), err
            code, out, err = await _persense_cmd(*operator, "planner", "cooperative")
            assert (code, out) == (0, "planner cooperative\n"), err
            code, out, err = await _persense_cmd(*operator, "planner", "paper")
            assert code == 0, err
            track = (await _status_until(watcher, lambda d: d["track"] is not None))["track"]
            code, out, err = await _persense_cmd(*operator, "cue", str(track["lat"]),
                                                 str(track["lon"]), "--sigma", "30")
            assert code == 0 and out.startswith("cued"), err
            assert " m from the cue, σ " in out
            # A degree north of the town: outside the operating area, refused with why.
            code, out, err = await _persense_cmd(*operator, "cue", str(track["lat"] + 1.0),
                                                 str(track["lon"]))
            assert code == EXIT_REFUSED and out == ""
            assert err.startswith("refused: cue: (") and "outside the operating area" in err
            # The daemon counted it as refused, and kept guiding.
            doc = await _status_until(watcher, lambda d: d["counters"]["operator_rejected"]
                                      == 1 and not d["paused"])
            assert doc["level"] == "road" and doc["planner"] == "paper"

    asyncio.run(main())


def test_without_a_daemon_it_says_so_and_how_old_the_last_status_is(
        tmp_path: Path, mosquitto: tuple[str, int]) -> None:
    host, port = mosquitto

    async def main() -> None:
        # A daemon that stopped leaves its retained status behind.
        async with aiomqtt.Client(hostname=host, port=port) as old:
            await old.publish("persense/status", json.dumps({"time_unix": time.time() - 600}),
                              qos=1, retain=True)
        code, out, err = await _persense_cmd("--mqtt", f"{host}:{port}", "--timeout", "1.5",
                                             "level", "road")
        assert (code, out) == (EXIT_NO_DAEMON, "")
        assert err.startswith("no daemon: no status on persense/status at ")
        assert "its last status, retained, is 60" in err  # 600 s, and the run's second

    asyncio.run(main())


def test_a_wrong_password_is_refused_by_the_broker(
        tmp_path: Path, broker: Callable[..., Broker]) -> None:
    b = broker(passwords=PASSWORDS, acl=ACL)
    wrong = tmp_path / "wrong.pass"
    wrong.write_text("not-the-password\n")
    where = f"{b.host}:{b.port}"

    async def main() -> None:
        code, out, err = await _persense_cmd("--mqtt", where, "--username", "operator",
                                             "--password-file", str(wrong), "pause")
        assert (code, out) == (EXIT_NOT_AUTHORISED, "")
        assert err.startswith(f"not authorised: the broker at {where} refused the account")
        assert "op-secret" not in err and "not-the-password" not in err

    asyncio.run(main())


def test_bad_arguments_are_refused_before_anything_is_sent(tmp_path: Path) -> None:
    config = tmp_path / "gcs.yaml"
    config.write_text("gcs:\n  mqtt:\n    host: 127.0.0.1\n    client_id: persense-gcs\n"
                      "    username: persense-gcs\n", encoding="utf-8")

    answers = [_cmd("--config", str(config), "pause"),
               _cmd("--mqtt", "127.0.0.1:1", "cue", "91", "0"),
               _cmd("--mqtt", "127.0.0.1:1", "cue", "40", "0", "--sigma", "0"),
               _cmd("--mqtt", "127.0.0.1:1", "resume", "--vehicle", "256"),
               _cmd("pause")]
    assert [code for code, _, _ in answers] == [2] * 5
    errors = [err for _, _, err in answers]
    assert "--username: 'persense-gcs' is the daemon's own client id" in errors[0]
    assert "LAT: 91 outside [-90, 90]" in errors[1]
    assert "--sigma: 0 m outside (0, 100000]" in errors[2]
    assert "--vehicle: 256 is not a MAVLink system id" in errors[3]
    assert "--mqtt: no broker" in errors[4]


def test_the_daemon_publishes_the_outcome_at_once_not_at_its_status_period(
        tmp_path: Path, mosquitto: tuple[str, int]) -> None:
    """A status every 20 s: the answers within the 3 s timeout are the ones the command
    brought forward (an in-process daemon without vehicles)."""
    host, port = mosquitto
    settings, gcs = broker_settings(host, port)
    gcs = dataclasses.replace(gcs, mqtt=dataclasses.replace(gcs.mqtt, status_hz=0.05))
    where = ("--mqtt", f"{host}:{port}", "--timeout", "3")

    async def main() -> None:
        async with GcsDaemon(load_map(settings.map), settings.planner, gcs,
                             tlog_path=tmp_path / "g.tlog") as daemon:
            await until(lambda: daemon.station.counters.mqtt_connects == 1, "MQTT")
            code, out, err = await _persense_cmd(*where, "level", "road")
            assert (code, out, err) == (0, "level road\n", "")
            code, out, err = await _persense_cmd(*where, "planner", "greedy")
            assert (code, out) == (EXIT_REFUSED, "")
            assert err.startswith("refused: ") and "planner" in err
            code, out, err = await _persense_cmd(*where, "cue", "0", "0")
            assert code == EXIT_REFUSED and "outside the operating area" in err

    asyncio.run(main())
