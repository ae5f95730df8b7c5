"""MAVLink 2 signing end to end: ``persense sim`` and ``persense gcs`` share a key, and a
third process without it (tests/gcs/forger.py) forges commands to the vehicles and camera
reports to the daemon during a lockstep run.

Nothing forged may change anything: the simulator's truth must equal the in-process campaign
bit for bit (as tests/gcs/test_closed_loop.py checks for an unforged run), and every forged
packet must be counted as rejected, under the right reason, by the program it was sent to.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import os
import re
import socket
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.daemon import GcsDaemon
from gcs.gcs_config import SigningSettings, gcs_settings
from gcs.mavlink import MavlinkCodec, SigningConfig, dialect, key_from_passphrase, wall_clock_us
from gcs.settings import load_map, load_settings
from sim_bridge.closed_loop import trace_columns
from sim_bridge.closed_loop_run import (
    ClosedLoopResult,
    ClosedLoopSpec,
    gcs_command,
    read_truth_log,
    run_closed_loop,
    sim_command,
    write_scenario_record,
)
from tests.gcs.waiting import sim_link_open, until

from .in_memory import in_memory_run

M = dialect
SEED = 4
DURATION = 120.0
PASSPHRASE = "persense test signing passphrase"
FORGER = Path(__file__).with_name("forger.py")
REPEAT = 10
REPLAY_AGE_US = 120_000_000  # a capture two minutes old


def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _codecs(system_id: int, component_id: int) -> dict[str, tuple[MavlinkCodec, int]]:
    """How the forger's frames are made: unsigned, with a wrong key, and a stale capture of
    correctly signed traffic (the only way to hold a valid signature without the key)."""
    return {
        "unsigned": (MavlinkCodec(system_id=system_id, component_id=component_id), 0),
        "bad_signature": (MavlinkCodec(system_id=system_id, component_id=component_id,
                                       signing=SigningConfig(key_from_passphrase("guess"))), 0),
        "replayed": (MavlinkCodec(system_id=system_id, component_id=component_id,
                                  signing=SigningConfig(key_from_passphrase(PASSPHRASE))),
                     REPLAY_AGE_US),
    }


def _vehicle_bound() -> list[tuple[str, bytes]]:
    """As the ground station (255/190): vehicle 1 to RTL (DO_SET_MODE), and a 45° bank."""
    rtl = M.MAVLink_command_long_message(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                         M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 11, 0, 0, 0, 0, 0)
    phi = math.radians(45.0)
    bank = M.MAVLink_set_attitude_target_message(
        0, 1, 1, 0b11000110, [math.cos(phi / 2), math.sin(phi / 2), 0.0, 0.0], 0, 0, 0, 0)
    now = wall_clock_us()
    return [(reason, codec.encode(msg, now_us=now - age))
            for reason, (codec, age) in _codecs(255, 190).items() for msg in (rtl, bank)]


def _daemon_bound(lat: float, lon: float) -> list[tuple[str, bytes]]:
    """As vehicle 1's camera (1/1): the target seen at (lat, lon); and a vehicle 7."""
    report = M.MAVLink_camera_tracking_geo_status_message(
        M.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, round(lat * 1e7), round(lon * 1e7), 10.0, 1.0,
        1.0, 0.0, 0.0, 0.0, 0.5, 100.0, 0.0, math.nan, 0)
    now = wall_clock_us()
    frames = [(reason, codec.encode(report, now_us=now - age))
              for reason, (codec, age) in _codecs(1, 1).items()]
    intruder = M.MAVLink_heartbeat_message(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                           M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 15, 4, 3)
    frames += [(reason, codec.encode(intruder, now_us=now - age))
               for reason, (codec, age) in _codecs(7, 1).items() if reason != "replayed"]
    return frames


@dataclasses.dataclass
class ForgedRun:
    result: ClosedLoopResult
    sent_to_sim: dict[str, int]
    sent_to_gcs: dict[str, int]
    sim_log: str


@pytest.fixture(scope="module")
def forged_run(tmp_path_factory: pytest.TempPathFactory) -> ForgedRun:
    out = tmp_path_factory.mktemp("signed")
    key_file = out / "signing.key"
    key_file.write_text(PASSPHRASE + "\n", encoding="utf-8")
    sim_port = _free_udp_port()
    spec = ClosedLoopSpec(seed=SEED, duration=DURATION,
                          extra_gcs=("--signing-key", str(key_file)),
                          extra_sim=("--signing-key", str(key_file),
                                     "--mavlink", f"udpin:127.0.0.1:{sim_port}"))
    origin = load_map(load_settings(None).map).origin
    lat, lon, _ = origin.to_geodetic(300.0, -250.0, 0.0)  # inside the area, not the target
    to_sim, to_gcs = _vehicle_bound(), _daemon_bound(float(lat), float(lon))
    sent_to_sim = {r: REPEAT * sum(1 for q, _ in to_sim if q == r) for r, _ in to_sim}
    sent_to_gcs = {r: REPEAT * sum(1 for q, _ in to_gcs if q == r) for r, _ in to_gcs}

    async def forge(gcs_port: int) -> None:
        await sim_link_open(out / "sim.log", sim_port)
        frames = ([["127.0.0.1", sim_port, f.hex()] for _, f in to_sim]
                  + [["127.0.0.1", gcs_port, f.hex()] for _, f in to_gcs])
        plan = out / "frames.json"
        plan.write_text(json.dumps({"frames": frames, "repeat": REPEAT, "interval_s": 0.05}))
        proc = await asyncio.create_subprocess_exec(sys.executable, str(FORGER), str(plan),
                                                    stdout=asyncio.subprocess.PIPE)
        stdout, _ = await proc.communicate()
        assert proc.returncode == 0
        sent = json.loads(stdout)["sent"]
        assert sent == {f"127.0.0.1:{sim_port}": len(to_sim) * REPEAT,
                        f"127.0.0.1:{gcs_port}": len(to_gcs) * REPEAT}

    result = asyncio.run(run_closed_loop(spec, out, timeout_s=120.0, during=forge))
    return ForgedRun(result, sent_to_sim, sent_to_gcs, (out / "sim.log").read_text())


def _in_process_truth(duration: float) -> Any:
    return in_memory_run(SEED, duration).truth


def test_forged_mode_and_attitude_commands_to_the_vehicles_change_nothing(
        forged_run: ForgedRun) -> None:
    # Every forged DO_SET_MODE and SET_ATTITUDE_TARGET was refused by the simulator...
    rejected = re.search(r"(\d+) packets rejected", forged_run.sim_log)
    assert rejected is not None
    assert int(rejected.group(1)) == sum(forged_run.sent_to_sim.values()) == 60
    # ... and the vehicles flew exactly as in the unforged in-process loop: no RTL, no bank
    # other than the daemon's, no step answered by anyone else.
    truth = read_truth_log(forged_run.result.truth_log)
    inproc = _in_process_truth(DURATION)
    for column in trace_columns(2):
        np.testing.assert_array_equal(truth[column], inproc[column], err_msg=column)
    assert "lockstep timeouts" in forged_run.sim_log
    assert "; 0 lockstep timeouts" in forged_run.sim_log


def test_forged_camera_reports_to_the_daemon_do_not_move_the_track(
        forged_run: ForgedRun) -> None:
    counters = forged_run.result.final_status["counters"]
    assert counters["packets_rejected_by_reason"] == forged_run.sent_to_gcs
    assert counters["packets_rejected"] == sum(forged_run.sent_to_gcs.values()) == 50
    status = forged_run.result.final_status
    assert [u["sysid"] for u in status["uavs"]] == [1, 2]  # no vehicle 7
    # Exactly the genuine camera reports were taken: one per step per UAV that saw the target.
    truth = read_truth_log(forged_run.result.truth_log)
    genuine = int(truth["uav0_visible"].sum() + truth["uav1_visible"].sum())
    assert counters["detections_mavlink"] == genuine > 0
    # The track, and with it every plan, is the unforged one: the same trajectories.
    inproc = _in_process_truth(DURATION)
    for column in ("uav0_x", "uav0_y", "uav1_x", "uav1_y"):
        np.testing.assert_array_equal(truth[column], inproc[column], err_msg=column)
    assert counters["steps"] == int(DURATION) and counters["replacements"] == 0


def _signed_vehicle(key: bytes) -> tuple[MavlinkCodec, socket.socket]:
    """Vehicle 1's autopilot (1/1) on a loopback UDP socket, signing with ``key``."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return MavlinkCodec(system_id=1, component_id=1, signing=SigningConfig(key)), sock


def _plane_heartbeat(mode: int) -> Any:
    return M.MAVLink_heartbeat_message(
        M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
        M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED, mode,
        M.MAV_STATE_ACTIVE, 3)


def test_a_frame_accepted_on_one_daemon_link_is_refused_on_the_other(tmp_path: Path) -> None:
    """Two udpin links of one daemon: vehicle 1's LOITER heartbeat, captured on link A, is
    replayed on link B seconds later, after the vehicle reported GUIDED. It must be refused
    as a replay (one signing state for every link) and the daemon must keep GUIDED."""
    key_file = tmp_path / "signing.key"
    key_file.write_text(PASSPHRASE + "\n", encoding="utf-8")
    settings = load_settings(None)
    gcs = dataclasses.replace(
        gcs_settings(settings), mavlink=("udpin:127.0.0.1:0", "udpin:127.0.0.1:0"),
        vehicles=(1,), signing=SigningSettings(key_file=str(key_file)))
    codec, sock = _signed_vehicle(key_from_passphrase(PASSPHRASE))

    async def run() -> None:
        async with GcsDaemon(load_map(settings.map), settings.planner, gcs,
                             tlog_path=tmp_path / "g.tlog") as daemon:
            link_a, link_b = (tuple(a)[:2] for a in daemon.local_addresses)
            captured = codec.encode(_plane_heartbeat(12), now_us=wall_clock_us())  # LOITER
            sock.sendto(captured, link_a)
            await until(lambda: 1 in daemon.station.fleet.vehicles, "vehicle 1 discovered")
            for _ in range(3):
                sock.sendto(codec.encode(_plane_heartbeat(15), now_us=wall_clock_us()), link_a)
                await asyncio.sleep(0.05)
            await until(lambda: daemon.station.fleet.vehicles[1].custom_mode == 15,
                        "GUIDED reported")
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
                attacker.sendto(captured, link_b)
            stats_b = daemon._links[1]
            await until(lambda: stats_b.stats.codec.bytes_received == len(captured),
                        "the replay read on link B")
            counters = daemon.status()["counters"]
            assert counters["packets_rejected_by_reason"] == {"replayed": 1}
            assert stats_b.stats.codec.messages_received == 0
            assert daemon.station.fleet.vehicles[1].custom_mode == 15  # still GUIDED

    with sock:
        asyncio.run(run())


FUTURE_US = 86_400_000_000  # one day ahead
LOCKOUT_DURATION = 30.0


def test_one_future_stamped_frame_with_the_daemons_ids_does_not_lock_it_out(
        tmp_path: Path) -> None:
    """The simulator listens (udpin) and the daemon sends to it (udpout). A correctly signed
    frame from 255/190, link id 0 (the daemon's ids, and QGroundControl's default) stamped
    one day ahead reaches the simulator's socket in the middle of the run. The vehicles then
    sign from that stamp on (as ArduPilot does) and the daemon's timestamp follows theirs:
    at most the frames already on their way are refused, and guidance goes on."""
    key_file = tmp_path / "signing.key"
    key_file.write_text(PASSPHRASE + "\n", encoding="utf-8")
    port = _free_udp_port()
    spec = ClosedLoopSpec(seed=SEED, duration=LOCKOUT_DURATION, lockstep=False, speed=2.0,
                          extra_gcs=("--signing-key", str(key_file)),
                          extra_sim=("--signing-key", str(key_file)))
    status = tmp_path / "status.json"
    other_gcs = MavlinkCodec(system_id=255, component_id=190,
                             signing=SigningConfig(key_from_passphrase(PASSPHRASE)))
    hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                     M.MAV_STATE_ACTIVE, 3)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def counters() -> dict[str, Any]:
        with contextlib.suppress(OSError, ValueError):
            return dict(json.loads(status.read_text())["counters"])
        return {}

    async def run() -> tuple[str, dict[str, Any]]:
        with (tmp_path / "sim.log").open("wb") as sim_log, \
                (tmp_path / "gcs.log").open("wb") as gcs_log:
            sim = await asyncio.create_subprocess_exec(
                *sim_command(spec, mavlink=f"udpin:127.0.0.1:{port}",
                             truth_log=tmp_path / "truth.csv"),
                stdout=sim_log, stderr=asyncio.subprocess.STDOUT, env=env)
            gcs = await asyncio.create_subprocess_exec(
                *gcs_command(spec, mavlink=f"udpout:127.0.0.1:{port}",
                             tlog=tmp_path / "gcs.tlog", status=status,
                             record=write_scenario_record(spec, tmp_path / "record.json")),
                stdout=gcs_log, stderr=asyncio.subprocess.STDOUT, env=env)
            try:
                await until(lambda: counters().get("steps", 0) >= 5, "five planned steps",
                            timeout=60.0)
                frame = other_gcs.encode(hb, now_us=wall_clock_us() + FUTURE_US)
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                    sock.sendto(frame, ("127.0.0.1", port))
                async with asyncio.timeout(60.0):
                    assert await sim.wait() == 0  # its duration is over
                await asyncio.sleep(1.5)  # the daemon's next status document
                return (tmp_path / "sim.log").read_text(), json.loads(status.read_text())
            finally:
                for proc in (gcs, sim):
                    if proc.returncode is None:
                        proc.terminate()
                        await proc.wait()

    sim_log, final = asyncio.run(run())
    rejected = re.search(r"(\d+) packets rejected", sim_log)
    assert rejected is not None, sim_log[-2000:]
    # The frames in flight when the future stamp came (a few); locked out, it was every
    # setpoint and heartbeat of the rest of the run.
    assert int(rejected.group(1)) <= 10
    assert final["counters"]["commands_failed"] == 0
    assert final["counters"]["uplinks_refused"] == 0


def test_the_daemon_says_loudly_that_the_vehicles_refuse_its_frames(tmp_path: Path) -> None:
    """The simulator requires signed frames, the daemon has no key: telemetry comes, but
    every setpoint and command is dropped. The status and the log must say so."""
    key_file = tmp_path / "signing.key"
    key_file.write_text(PASSPHRASE + "\n", encoding="utf-8")
    spec = ClosedLoopSpec(seed=SEED, duration=15.0, lockstep=False, speed=1.0,
                          extra_sim=("--signing-key", str(key_file)))
    result = asyncio.run(run_closed_loop(spec, tmp_path, timeout_s=120.0))
    assert [u["uplink"] for u in result.final_status["uavs"]] == ["refused", "refused"]
    assert result.final_status["counters"]["uplinks_refused"] == 2
    gcs_log = (tmp_path / "gcs.log").read_text()
    assert gcs_log.count("REFUSES OUR FRAMES") == 2, gcs_log[-3000:]
