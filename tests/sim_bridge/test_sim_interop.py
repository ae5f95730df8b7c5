"""``persense sim`` as a separate process over loopback UDP: its sockets, and interop with
clients written independently of this project (MAVSDK, pymavlink mavutil, MAVProxy).
"""

from __future__ import annotations

import contextlib
import json
import re
import selectors
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from gcs.mavlink import MavlinkCodec, MessageReceived
from gcs.mavlink import dialect as M

from .conftest import WAIT_S, free_udp_port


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


def _free_port_pair(step: int = 10) -> int:
    """A port BASE with BASE and BASE + step both free on 127.0.0.1 (UDP)."""
    for _ in range(50):
        base = free_udp_port()
        if base + step > 65535:
            continue
        with contextlib.ExitStack() as stack:
            try:
                for port in (base, base + step):
                    s = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
                    s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return base
    raise RuntimeError("no free UDP port pair")


def test_port_per_vehicle_gives_each_vehicle_its_own_socket() -> None:
    base = _free_port_pair()
    codec = MavlinkCodec(system_id=255, component_id=190)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    heard: list[tuple[int, Any]] = []  # (source port, message)

    def send(port: int, msg: Any) -> None:
        sock.sendto(codec.encode(msg, now_us=time.time_ns() // 1000), ("127.0.0.1", port))

    def wait_for(pred: Callable[[int, Any], bool], timeout: float = WAIT_S) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with contextlib.suppress(TimeoutError):
                data, (_, port) = sock.recvfrom(65536)
                codec.receive_datagram(data, now_us=time.time_ns() // 1000)
                for ev in codec.events_received():
                    if isinstance(ev, MessageReceived):
                        heard.append((port, ev.msg))
                        if pred(port, ev.msg):
                            return ev.msg
        raise AssertionError("timed out")

    def command(port: int, sysid: int, cmd: int, *params: float) -> Any:
        p = [*params, *[0.0] * (7 - len(params))]
        send(port, M.MAVLink_command_long_message(sysid, 1, cmd, 0, *p))
        return wait_for(lambda _, m: m.get_type() == "COMMAND_ACK" and m.command == cmd
                        and m.get_srcSystem() == sysid)

    guided = (M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15)
    hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
    with sock, sim_process("--uavs", "2", "--mavlink", "udpin:127.0.0.1:0",
                           "--port-per-vehicle", str(base), "--speed", "5"):
        deadline = time.monotonic() + 20.0
        while not {p for p, _ in heard} >= {base, base + 10}:  # udpin: heard once, then fed
            assert time.monotonic() < deadline, "no telemetry from the simulator"
            for port in (base, base + 10):
                send(port, hb)
            with contextlib.suppress(AssertionError):
                wait_for(lambda _p, m: m.get_type() == "HEARTBEAT", timeout=0.5)
        # A command for sysid 2 sent to sysid 1's port is not heard there (separate
        # instances); the ACK of the next command on that same port proves it was read.
        send(base, M.MAVLink_command_long_message(2, 1, guided[0], 0, *guided[1:], 0, 0, 0, 0, 0))
        ack = command(base, 1, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        hb2 = wait_for(lambda p, m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 2)
        assert hb2.custom_mode == 12
        # On its own port, sysid 2 obeys, and the ACK comes back from that socket.
        assert command(base + 10, 2, *guided).result == M.MAV_RESULT_ACCEPTED
        wait_for(lambda p, m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 2
                 and m.custom_mode == 15)
    by_port = {p: {m.get_srcSystem() for q, m in heard if q == p} for p, _ in heard}
    assert by_port == {base: {1}, base + 10: {2}}
    assert not [m for p, m in heard if m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == 2
                and p != base + 10]


def _read_lines(proc: subprocess.Popen[str], seen: list[str], deadline: float,
                done: Callable[[], bool], on_line: Callable[[str], None] = lambda _: None
                ) -> None:
    """MAVProxy's output lines into ``seen`` until ``done()``, the ``deadline``
    (time.monotonic) or the end of its output; ``on_line`` sees each as it comes."""
    assert proc.stdout is not None
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        while time.monotonic() < deadline and not done():
            if not sel.select(0.2):
                continue
            line = proc.stdout.readline()
            if not line:
                break
            seen.append(line.strip())
            on_line(line)


def test_mavproxy_attaches_sees_mode_and_altitude_and_switches_to_guided(
        tmp_path: Path) -> None:
    pytest.importorskip("MAVProxy")
    mavproxy = Path(sys.executable).parent / "mavproxy.py"
    port = free_udp_port()
    seen: list[str] = []
    # MAVProxy interactive (stdin a pipe), so that a command can follow the discovery;
    # cwd tmp_path takes its mav.tlog and mav.parm.
    mavproxy_args = [str(mavproxy), "--master", f"udp:127.0.0.1:{port}", "--target-system", "2"]
    with (sim_process("--uavs", "2", "--mavlink", f"udpout:127.0.0.1:{port}", "--speed", "2"),
          subprocess.Popen(mavproxy_args, cwd=tmp_path, stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           bufsize=1) as proc):
        assert proc.stdin is not None and proc.stdout is not None
        stdin = proc.stdin

        def discovered(line: str) -> None:
            if line.startswith("Detected vehicle 2:1"):
                stdin.write("mode GUIDED\n")
                stdin.flush()

        try:
            _read_lines(proc, seen, time.monotonic() + 20.0,
                        lambda: any("Mode GUIDED" in s for s in seen), discovered)
        finally:
            proc.kill()  # MAVProxy does not exit promptly on SIGTERM; nothing left to save
    text = "\n".join(seen)
    assert "Detected vehicle 2:1" in text, text[-2000:]
    assert "Mode LOITER" in text  # Plane's mode 12, by MAVProxy's own ArduPlane mode map
    lock = re.search(r"GPS lock at (\d+) meters", text)
    assert lock and abs(int(lock.group(1)) - 110) <= 2  # sysid 2 flies at 110 m
    assert "Got COMMAND_ACK: DO_SET_MODE: ACCEPTED" in text
    assert "Mode GUIDED" in text


class _Listener:
    """A ground station's socket receiving one simulator output (unsigned)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = int(self.sock.getsockname()[1])
        self.codec = MavlinkCodec(system_id=255, component_id=190)
        self.peer: Any = None

    def attitude_rate(self, after_ms: int, span_ms: int = 10_000) -> tuple[float, int]:
        """ATTITUDE of sysid 1 per simulated second, over ``span_ms`` of its time_boot_ms
        from the first one later than ``after_ms``; and the last time_boot_ms read."""
        times: list[int] = []
        deadline = time.monotonic() + 60.0
        while not times or times[-1] - times[0] < span_ms:
            assert time.monotonic() < deadline, "no ATTITUDE stream"
            with contextlib.suppress(TimeoutError):
                data, self.peer = self.sock.recvfrom(65536)
                self.codec.receive_datagram(data, now_us=time.time_ns() // 1000)
                for ev in self.codec.events_received():
                    m = getattr(ev, "msg", None)
                    if (m is not None and m.get_type() == "ATTITUDE" and m.get_srcSystem() == 1
                            and m.time_boot_ms > after_ms):
                        times.append(int(m.time_boot_ms))
        return 1000.0 * (len(times) - 1) / (times[-1] - times[0]), times[-1]

    def send(self, msg: Any) -> None:
        self.sock.sendto(self.codec.encode(msg, now_us=time.time_ns() // 1000), self.peer)


def test_a_stream_request_on_one_output_leaves_the_others_rates_alone() -> None:
    """As ArduPilot keeps stream rates per channel (SRn_): REQUEST_DATA_STREAM (what MAVProxy
    sends on connect) for EXTRA1 at 1 Hz on output A cuts ATTITUDE there, not on output B."""
    a, b = _Listener(), _Listener()
    with a.sock, b.sock, sim_process("--uavs", "1", "--speed", "4", "--duration", "400",
                                     "--mavlink", f"udpout:127.0.0.1:{a.port}",
                                     "--mavlink", f"udpout:127.0.0.1:{b.port}"):
        a_before, _ = a.attitude_rate(0)
        b_before, now_ms = b.attitude_rate(0)  # b read after a: close to the present
        a.send(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_EXTRA1, 1, 1))
        later = now_ms + 2000  # past the request, on the vehicle's clock
        a_after, _ = a.attitude_rate(later)
        b_after, _ = b.attitude_rate(later)
    # The request took effect where it was sent: 4 Hz down to the 1 Hz stream, plus the
    # state report before each camera frame that sees the target (real time, docs/simulator.md).
    assert a_after / a_before < 0.75
    assert 0.8 < b_after / b_before < 1.25


def test_mavproxy_fetches_the_parameters_without_a_fence_or_ftp_alarm(tmp_path: Path) -> None:
    """MAVProxy asks for the parameters over MAVLink FTP first: the NAK (no file) sends it to
    PARAM_REQUEST_LIST at once, with no "FTP: request timed out"; and SYS_STATUS has the
    absent fence healthy, so no "fence breach"."""
    pytest.importorskip("MAVProxy")
    mavproxy = Path(sys.executable).parent / "mavproxy.py"
    port = free_udp_port()
    seen: list[str] = []
    with (sim_process("--uavs", "1", "--mavlink", f"udpout:127.0.0.1:{port}", "--speed", "2"),
          subprocess.Popen([str(mavproxy), "--master", f"udp:127.0.0.1:{port}"], cwd=tmp_path,
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True, bufsize=1) as proc):
        assert proc.stdout is not None
        received: float | None = None

        def parameters(line: str) -> None:
            nonlocal received
            if received is None and re.match(r"Received \d+ parameters", line):
                received = time.monotonic()

        try:
            # Until five seconds (ten of SYS_STATUS at speed 2) after the parameters.
            _read_lines(proc, seen, time.monotonic() + 40.0,
                        lambda: received is not None and time.monotonic() - received >= 5.0,
                        parameters)
        finally:
            proc.kill()
    text = "\n".join(seen)
    assert received is not None, text[-2000:]
    assert "fence breach" not in text
    assert "FTP: request timed out" not in text
