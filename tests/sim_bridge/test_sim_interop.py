"""Interop with clients written independently of this project: MAVSDK and pymavlink mavutil.

Both talk to ``persense sim`` run as a separate process over loopback UDP.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from .conftest import free_udp_port


@contextlib.contextmanager
def sim_process(*args: str) -> Iterator[subprocess.Popen[bytes]]:
    proc = subprocess.Popen([sys.executable, "-m", "gcs.cli", "sim", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        yield proc
    finally:
        proc.terminate()
        proc.wait(10)


MAVSDK_CLIENT = textwrap.dedent("""
    import json, os, sys, time
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.telemetry import Telemetry

    port, n = int(sys.argv[1]), int(sys.argv[2])
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    m.add_any_connection(f"udpin://127.0.0.1:{port}")
    deadline = time.time() + 30
    telemetry = {}  # one Telemetry plugin per system, kept: it caches the last position
    while time.time() < deadline and len(telemetry) < n:
        for s in m.get_systems():
            if s.is_connected() and s.get_system_id() not in telemetry:
                telemetry[s.get_system_id()] = (s, Telemetry(s))
        time.sleep(0.1)
    out = []
    for sysid, (s, tel) in sorted(telemetry.items()):
        pos = tel.position()
        while time.time() < deadline and not abs(pos.relative_altitude_m) > 1.0:
            time.sleep(0.1)
            pos = tel.position()
        out.append({"sysid": sysid, "autopilot": s.autopilot_type().name,
                    "vehicle": s.vehicle_type().name, "lat": pos.latitude_deg,
                    "lon": pos.longitude_deg, "rel_alt": pos.relative_altitude_m})
    print(json.dumps(out), flush=True)
    os._exit(0)  # skip MAVSDK's teardown at interpreter exit
""")


def test_mavsdk_discovers_each_vehicle_as_fixed_wing_ardupilot(tmp_path: Path) -> None:
    pytest.importorskip("mavsdk")
    port = free_udp_port()
    client = tmp_path / "client.py"
    client.write_text(MAVSDK_CLIENT)
    with sim_process("--uavs", "2", "--mavlink", f"udpout:127.0.0.1:{port}", "--speed", "1"):
        try:
            done = subprocess.run([sys.executable, str(client), str(port), "2"], timeout=45,
                                  capture_output=True, text=True)
        except subprocess.TimeoutExpired:
            pytest.fail("the MAVSDK client did not finish within 45 s")
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("[")]
    assert lines, done.stderr[-2000:]
    systems = sorted(json.loads(lines[-1]), key=lambda s: s["sysid"])
    assert [s["sysid"] for s in systems] == [1, 2]
    for s, alt in zip(systems, (100.0, 110.0), strict=True):
        assert (s["autopilot"], s["vehicle"]) == ("ARDUPILOT", "FIXED_WING")
        assert abs(s["rel_alt"] - alt) < 2.0
        assert abs(s["lat"]) > 1e-3 or abs(s["lon"]) > 1e-3


MAVUTIL_CLIENT = textwrap.dedent("""
    import sys, time
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sys.argv[1]}", source_system=255)
    assert m.wait_heartbeat(timeout=15) is not None
    m.target_system, m.target_component = 2, 1
    m.set_mode(15)
    deadline = time.time() + 15
    while time.time() < deadline:
        msg = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
        if msg is not None and msg.get_srcSystem() == 2 and msg.custom_mode == 15:
            print("GUIDED", flush=True)
            break
""")


def test_mavutil_switches_a_vehicle_to_guided(tmp_path: Path) -> None:
    port = free_udp_port()
    client = tmp_path / "client.py"
    client.write_text(MAVUTIL_CLIENT)
    with sim_process("--uavs", "2", "--mavlink", f"udpout:127.0.0.1:{port}", "--speed", "1"):
        done = subprocess.run([sys.executable, str(client), str(port)], timeout=40,
                              capture_output=True, text=True)
    assert done.stdout.startswith("GUIDED"), done.stderr[-2000:]
