"""What the daemon tests share: a bounded wait on the event loop, stopping the processes a
test started, and the daemon's default settings pointed at a loopback MAVLink listener and
the test's broker."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import signal
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from gcs.gcs_config import GcsSettings, gcs_settings
from gcs.settings import Settings, load_settings


async def until(pred: Callable[[], bool], what: str = "the condition", *,
                timeout: float = 20.0, poll: float = 0.02) -> None:
    """Poll ``pred`` until it holds; AssertionError naming ``what`` after ``timeout`` s."""
    try:
        async with asyncio.timeout(timeout):
            while not pred():
                await asyncio.sleep(poll)
    except TimeoutError:
        raise AssertionError(f"timed out waiting for {what}") from None


async def stop_processes(*procs: asyncio.subprocess.Process, grace: float = 10.0) -> None:
    """SIGTERM every process still running, then wait up to ``grace`` s for each to exit,
    killing the ones that do not."""
    for proc in procs:
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGTERM)
    for proc in procs:
        try:
            async with asyncio.timeout(grace):
                await proc.wait()
        except TimeoutError:
            proc.kill()
            await proc.wait()


async def status_file_until(path: Path, pred: Callable[[dict[str, Any]], bool], *,
                            timeout: float = 20.0) -> dict[str, Any]:
    """Read the daemon's ``--status-file`` until its document satisfies ``pred`` (a file
    caught half-written is read again); AssertionError after ``timeout`` s."""
    try:
        async with asyncio.timeout(timeout):
            while True:
                if path.exists():
                    with contextlib.suppress(ValueError):
                        doc: dict[str, Any] = json.loads(path.read_text())
                        if pred(doc):
                            return doc
                await asyncio.sleep(0.1)
    except TimeoutError:
        raise AssertionError(f"timed out waiting for the status in {path}") from None


async def sim_link_open(sim_log: Path, port: int, *, timeout: float = 30.0) -> None:
    """Until ``persense sim`` logs that its ``udpin:127.0.0.1:PORT`` link is open (its log
    line "udpin:127.0.0.1:PORT carries ..."), so that what is sent to it is heard."""
    try:
        async with asyncio.timeout(timeout):
            while f"udpin:127.0.0.1:{port} carries" not in (
                    sim_log.read_text() if sim_log.exists() else ""):
                await asyncio.sleep(0.02)
    except TimeoutError:
        raise AssertionError(f"the simulator's udpin port {port} did not open") from None


def terminate(proc: subprocess.Popen[bytes], *, grace: float = 10.0) -> None:
    """SIGTERM a process started with ``subprocess.Popen`` and wait up to ``grace`` s for it
    to exit, killing it if it does not (the synchronous :func:`stop_processes`)."""
    proc.terminate()
    try:
        proc.wait(timeout=grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


@contextlib.contextmanager
def running(argv: list[str], log: Path, *,
            env: dict[str, str] | None = None) -> Iterator[subprocess.Popen[bytes]]:
    """A program started with its output (stdout and stderr) in ``log`` and no stdin,
    stopped with :func:`terminate` (15 s of grace) when the block ends."""
    with log.open("wb") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=env)
        try:
            yield proc
        finally:
            terminate(proc, grace=15.0)


def broker_settings(host: str, port: int) -> tuple[Settings, GcsSettings]:
    """The embedded defaults, and their ``gcs`` section listening for MAVLink on a free
    loopback port and using the MQTT broker at ``host:port``."""
    settings = load_settings(None)
    base = gcs_settings(settings)
    gcs = dataclasses.replace(base, mavlink=("udpin:127.0.0.1:0",),
                              mqtt=dataclasses.replace(base.mqtt, host=host, port=port))
    return settings, gcs
