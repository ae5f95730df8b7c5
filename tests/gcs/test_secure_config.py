"""configs/gcs-secure.yaml and ``persense keys``: a real mosquitto started from the generated
broker files, the daemon started from the shipped configuration; the demo configuration's
start-up warnings."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import aiomqtt
import pytest

from gcs.gcs_config import gcs_settings, unprotected_inputs
from gcs.settings import load_settings
from tests.conftest import PAHO_REFUSED_TLS
from tests.gcs.waiting import status_file_until, stop_processes, terminate

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 20.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _keys(directory: Path, port: int, *extra: str) -> Path:
    """``persense keys`` into ``directory/keys`` for a broker on 127.0.0.1:``port``."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    out = directory / "keys"
    user = ("--broker-user", "root") if os.geteuid() == 0 else ()
    done = subprocess.run([sys.executable, "-m", "gcs.cli", "keys", "--out", str(out),
                           "--port", str(port), *user, *extra], capture_output=True,
                          text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    return out


@contextlib.contextmanager
def _mosquitto(conf: Path, port: int) -> Iterator[subprocess.Popen[bytes]]:
    """mosquitto started from ``conf`` as it is, until the block ends."""
    exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    if not Path(exe).exists():
        pytest.skip("mosquitto is not installed")
    log = conf.parent / "mosquitto.log"
    with log.open("wb") as out:
        proc = subprocess.Popen([exe, "-c", str(conf), "-v"], stdout=out,
                                stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 10.0
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert proc.poll() is None, log.read_text()
            assert time.monotonic() < deadline, "mosquitto did not start"
            time.sleep(0.05)
        yield proc
    finally:
        terminate(proc, grace=5.0)


def _client(keys: Path, port: int, user: str | None, *, identifier: str | None = None,
            ) -> aiomqtt.Client:
    password = (keys / f"{user}.pass").read_text().strip() if user else None
    return aiomqtt.Client(hostname="127.0.0.1", port=port, username=user, password=password,
                          identifier=identifier, timeout=5.0,
                          tls_params=aiomqtt.TLSParameters(ca_certs=str(keys / "ca.crt")))


@PAHO_REFUSED_TLS
def test_the_secure_configuration_starts_unwarned_and_no_account_can_take_its_client_id(
        tmp_path: Path) -> None:
    port = _free_port()
    keys = _keys(tmp_path, port)
    assert all((keys / name).stat().st_mode & 0o077 == 0
               for name in ("persense-gcs.pass", "vision.pass", "operator.pass",
                            "console.token"))
    status = tmp_path / "status.json"
    log = tmp_path / "gcs.log"

    async def main() -> None:
        with log.open("wb") as err:
            daemon = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "gcs.cli", "gcs", "--config",
                str(ROOT / "configs" / "gcs-secure.yaml"), "--mavlink", "udpin:127.0.0.1:0",
                "--mqtt", f"127.0.0.1:{port}", "--tlog", str(tmp_path / "g.tlog"),
                "--status-file", str(status), "--no-cache", "--http", "127.0.0.1:0",
                stderr=err, cwd=tmp_path,
                env={**os.environ, "PYTHONUNBUFFERED": "1",
                     "PYTHONPATH": str(ROOT)})
        try:
            await status_file_until(status, lambda d: d["counters"]["mqtt_connects"] >= 1)
            with pytest.raises(aiomqtt.MqttError):
                async with _client(keys, port, None):
                    pass
            # The vision account connects with the daemon's client id: without
            # use_username_as_clientid the broker hands the id over and drops the daemon.
            async with _client(keys, port, "vision", identifier="persense-gcs") as vision:
                await vision.publish("persense/cmd", json.dumps({"cmd": "pause"}), qos=1)
                await asyncio.sleep(1.0)
            async with _client(keys, port, "operator") as operator:
                await operator.publish("persense/cmd", json.dumps({"cmd": "level",
                                                                   "level": "road"}), qos=1)
            doc = await status_file_until(status, lambda d: d["level"] == "road")
            assert doc["counters"]["mqtt_connects"] == 1  # never disconnected
            assert not doc["paused"]  # the vision account cannot write commands
        finally:
            await stop_processes(daemon)
        assert daemon.returncode == 0

    with _mosquitto(keys / "mosquitto.conf", port):
        asyncio.run(main())
    text = log.read_text()
    assert "MQTT 127.0.0.1" in text and "signed" in text
    # The console takes its token from keys/console.token, which is then not logged.
    assert "(token from gcs.http.token_file)" in text and "#token=" not in text
    assert "UNPROTECTED" not in text, text


def test_the_demo_configuration_says_what_is_unprotected(
        tmp_path: Path, mosquitto: tuple[str, int]) -> None:
    shipped = gcs_settings(load_settings(ROOT / "configs" / "gcs.yaml"))
    warnings = unprotected_inputs(shipped)
    assert len(warnings) == 1, warnings  # MQTT is off as shipped; the link is loopback
    assert "not signed" in warnings[0]
    # A link on every interface is one more.
    wide = dataclasses.replace(shipped, mavlink=("udpin:0.0.0.0:14551",))
    assert [w for w in unprotected_inputs(wide) if "udpin:0.0.0.0:14551" in w]
    # The daemon says so at start-up, one line each; with a broker, two more lines.
    host, port = mosquitto
    ready = tmp_path / "ready.json"
    log = tmp_path / "gcs.log"

    async def main() -> None:
        with log.open("wb") as err:
            daemon = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "gcs.cli", "gcs", "--config",
                str(ROOT / "configs" / "gcs.yaml"), "--mavlink", "udpin:127.0.0.1:0",
                "--mqtt", f"{host}:{port}", "--tlog", str(tmp_path / "g.tlog"),
                "--ready-file", str(ready), "--no-cache", stderr=err,
                env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            async with asyncio.timeout(WAIT_S):
                while not ready.exists():
                    await asyncio.sleep(0.05)
        finally:
            await stop_processes(daemon)

    asyncio.run(main())
    lines = [line for line in log.read_text().splitlines() if "UNPROTECTED" in line]
    assert len(lines) == 3, lines
    assert "not signed" in lines[0]
    assert "anonymous" in lines[1] and "not encrypted" in lines[2]


@pytest.mark.parametrize(("argv", "field"), [
    (["--host", "127.0.0.1\nallow_anonymous true\nlistener 1883 0.0.0.0"], "--host"),
    (["--host", "bad_host!"], "--host"),
    (["--broker-user", "no-such-user-persense"], "--broker-user"),
])
def test_keys_refuses_bad_input_before_writing_anything(
        tmp_path: Path, argv: list[str], field: str) -> None:
    out = tmp_path / "keys"
    ran = subprocess.run([sys.executable, "-m", "gcs.cli", "keys", "--out", str(out), *argv],
                         capture_output=True, text=True, timeout=120, check=False)
    assert ran.returncode == 2, ran.stderr
    lines = ran.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0], ran.stderr
    assert not out.exists() or list(out.iterdir()) == []


def test_keys_leaves_nothing_behind_when_openssl_fails(tmp_path: Path) -> None:
    # No openssl on the PATH: the TLS files cannot be made, and no other file stays.
    out = tmp_path / "keys"
    ran = subprocess.run([sys.executable, "-m", "gcs.cli", "keys", "--out", str(out)],
                         capture_output=True, text=True, timeout=120, check=False,
                         env={**os.environ, "PATH": str(tmp_path)})
    assert ran.returncode == 2 and "openssl" in ran.stderr, ran.stderr
    assert list(out.iterdir()) == []
