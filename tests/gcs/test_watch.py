"""The default ports: `persense sim` and `persense gcs` started with no link option find each
other, and a ground station listening where QGroundControl and MAVProxy listen (UDP 14550)
sees every vehicle beside the daemon."""

from __future__ import annotations

import contextlib
import json
import socket
import sys
import time
from pathlib import Path

import pytest
from pymavlink import mavutil

from gcs.gcs_config import GcsSettings
from sim_bridge.commands.sim import SimSection
from tests.gcs.waiting import running

PERSENSE = [sys.executable, "-m", "gcs.cli"]
QGC_PORT, DAEMON_PORT = 14550, 14551
WAIT_S = 30.0


def test_the_defaults_keep_the_daemon_off_the_observers_port() -> None:
    assert GcsSettings().mavlink == (f"udpin:127.0.0.1:{DAEMON_PORT}",)
    assert SimSection().mavlink == (f"udpout:127.0.0.1:{DAEMON_PORT}",
                                    f"udpout:127.0.0.1:{QGC_PORT}")


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_qgroundcontrol_s_port_sees_every_vehicle_the_daemon_guides(tmp_path: Path) -> None:
    if not (_port_free(QGC_PORT) and _port_free(DAEMON_PORT)):
        pytest.skip(f"UDP {QGC_PORT} or {DAEMON_PORT} is taken on this machine")
    watcher = mavutil.mavlink_connection(f"udpin:127.0.0.1:{QGC_PORT}", source_system=254)
    status = tmp_path / "status.json"
    ready = tmp_path / "ready.json"
    try:
        with running([*PERSENSE, "gcs", "--tlog", str(tmp_path / "gcs.tlog"),
                       "--status-file", str(status), "--ready-file", str(ready)],
                      tmp_path / "gcs.log"):
            deadline = time.monotonic() + WAIT_S
            while not ready.exists():
                assert time.monotonic() < deadline, (tmp_path / "gcs.log").read_text()
                time.sleep(0.05)
            with running([*PERSENSE, "sim", "--duration", "120", "--speed", "2",
                           "--initial-mode", "15", "--cue",
                           "--truth-log", str(tmp_path / "truth.csv")], tmp_path / "sim.log"):
                seen: set[int] = set()
                guided: dict[int, int] = {}
                steps = 0
                while time.monotonic() < deadline and (seen != {1, 2} or steps < 5
                                                       or set(guided.values()) != {15}):
                    msg = watcher.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
                    if msg is not None:
                        seen.add(msg.get_srcSystem())
                    if status.exists():
                        with contextlib.suppress(ValueError):
                            doc = json.loads(status.read_text())
                            guided = {u["sysid"]: u["mode"] for u in doc["uavs"]}
                            steps = doc["counters"]["steps"]
                assert seen == {1, 2}, "the observer's port saw no vehicle"
                assert guided == {1: 15, 2: 15} and steps >= 5, (
                    (tmp_path / "gcs.log").read_text())
    finally:
        watcher.close()
