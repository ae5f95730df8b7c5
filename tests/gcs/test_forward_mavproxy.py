"""``persense gcs --forward``: MAVProxy on the daemon's forward, the only way it hears the
vehicles (one telemetry radio), sees both, and a pilot's mode change made there reaches the
vehicle; the daemon notices it and holds that vehicle, the other still guided. The
simulator, the daemon and MAVProxy are three processes on loopback UDP."""

from __future__ import annotations

import contextlib
import json
import selectors
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from gcs.mavlink import dialect as M
from gcs.mavlink import read_tlog
from tests.gcs.waiting import running
from tests.sim_bridge.conftest import free_udp_port

PERSENSE = [sys.executable, "-m", "gcs.cli"]
GUIDED, FBWA = 15, 5
DO_SET_MODE = int(M.MAV_CMD_DO_SET_MODE)
WAIT_S = 60.0


def _status(path: Path) -> dict[str, Any] | None:
    with contextlib.suppress(OSError, ValueError):
        doc: dict[str, Any] = json.loads(path.read_text())
        return doc
    return None


def test_a_pilot_on_mavproxy_through_the_forward_takes_one_vehicle_the_daemon_holds_it(
        tmp_path: Path) -> None:
    pytest.importorskip("MAVProxy")
    mavproxy = Path(sys.executable).parent / "mavproxy.py"
    daemon_port, forward_port = free_udp_port(), free_udp_port()
    status, ready = tmp_path / "status.json", tmp_path / "ready.json"
    gcs_log = tmp_path / "gcs.log"
    seen: list[str] = []
    with running([*PERSENSE, "gcs", "--no-cache", "--vehicles", "1,2",
                   "--mavlink", f"udpin:127.0.0.1:{daemon_port}",
                   "--forward", f"udpout:127.0.0.1:{forward_port}",
                   "--tlog", str(tmp_path / "gcs.tlog"), "--status-file", str(status),
                   "--ready-file", str(ready)], gcs_log):
        deadline = time.monotonic() + WAIT_S
        while not ready.exists():
            assert time.monotonic() < deadline, gcs_log.read_text()
            time.sleep(0.05)
        # MAVProxy interactive (stdin a pipe) so that the pilot's command follows the
        # discovery; its own id 254, not the daemon's 255; cwd takes its mav.tlog.
        with (running([*PERSENSE, "sim", "--uavs", "2", "--duration", "300", "--speed", "2",
                        "--initial-mode", str(GUIDED), "--cue",
                        "--mavlink", f"udpout:127.0.0.1:{daemon_port}",
                        "--truth-log", str(tmp_path / "truth.csv")], tmp_path / "sim.log"),
              subprocess.Popen([str(mavproxy), "--master", f"udpin:127.0.0.1:{forward_port}",
                                "--source-system", "254", "--target-system", "2"],
                               cwd=tmp_path, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True, bufsize=1) as proc):
            assert proc.stdin is not None and proc.stdout is not None
            commanded = False
            doc: dict[str, Any] | None = None

            def taken(doc: dict[str, Any] | None) -> bool:
                uavs = {u["sysid"]: u for u in doc["uavs"]} if doc else {}
                return (set(uavs) == {1, 2} and uavs[2]["held"] == "pilot"
                        and uavs[2]["mode"] == FBWA)

            try:
                with selectors.DefaultSelector() as sel:
                    sel.register(proc.stdout, selectors.EVENT_READ)
                    while time.monotonic() < deadline and not taken(doc):
                        if sel.select(0.2):
                            line = proc.stdout.readline()
                            if not line:
                                break
                            seen.append(line.strip())
                        doc = _status(status)
                        guided = {u["sysid"]: u["mode"] for u in doc["uavs"]} if doc else {}
                        heard = "\n".join(seen)
                        if (not commanded and guided == {1: GUIDED, 2: GUIDED}
                                and doc is not None and doc["counters"]["steps"] >= 3
                                and "Detected vehicle 1:1" in heard
                                and "Detected vehicle 2:1" in heard):
                            proc.stdin.write("mode FBWA\n")  # to --target-system 2
                            proc.stdin.flush()
                            commanded = True
                    # The daemon guides vehicle 1 on: its steps go on after the take-over.
                    steps = doc["counters"]["steps"] if doc else 0
                    while time.monotonic() < deadline:
                        later = _status(status)
                        if later is not None and later["counters"]["steps"] >= steps + 3:
                            doc = later
                            break
                        time.sleep(0.1)
            finally:
                proc.kill()  # MAVProxy does not exit promptly on SIGTERM; nothing to save
                proc.wait()
    text = "\n".join(seen)
    log = gcs_log.read_text()
    assert "Detected vehicle 1:1" in text and "Detected vehicle 2:1" in text, text[-2000:]
    assert commanded, log[-3000:]
    assert "Got COMMAND_ACK: DO_SET_MODE: ACCEPTED" in text, text[-2000:]
    assert doc is not None and taken(doc), log[-3000:]
    uavs = {u["sysid"]: u for u in doc["uavs"]}
    assert uavs[1]["mode"] == GUIDED and uavs[1]["held"] is None and uavs[1]["planned"]
    assert not uavs[2]["planned"]
    counters = doc["counters"]
    assert counters["vehicles_taken"] == 1
    assert counters["forward_packets_out"] > 0 and counters["forward_packets_in"] > 0
    # MAVProxy's own heartbeat is not a vehicle; no frame of it was refused for its id.
    assert "own_system_id" not in counters["forward_refused_by_reason"]
    assert "vehicle 2 taken out of GUIDED (15) by another controller" in log
    # The flight record shows what the other ground station commanded.
    mode_commands = [r.message for r in read_tlog(tmp_path / "gcs.tlog")
                     if r.message.get_type() == "COMMAND_LONG"
                     and r.message.get_srcSystem() == 254 and r.message.command == DO_SET_MODE]
    assert mode_commands and {(m.target_system, m.param2) for m in mode_commands} == {
        (2, FBWA)}
