"""A UAV that comes down in flight: the simulator reports it and flies the others on, the
daemon drops it from planning and says so.

``persense sim`` (2 UAVs, lockstep) and ``persense gcs`` run as separate processes over
loopback UDP; a third party, an operator's ground station on a second simulator link, force-
disarms UAV 2 in flight (MAV_CMD_COMPONENT_ARM_DISARM, param2 21196, which ArduPlane accepts
from anyone on an unsigned link). Its motor stops and it glides to the ground.
"""

from __future__ import annotations

import asyncio
import json
import socket
from pathlib import Path

import jsonschema
import numpy as np

from gcs.mavlink import MavlinkCodec, MessageReceived, dialect, wall_clock_us
from sim_bridge.closed_loop_run import ClosedLoopSpec, read_truth_log, run_closed_loop
from tests.gcs.waiting import sim_link_open

M = dialect
DURATION = 60.0
DISARM_AT_MS = 5_000  # the operator waits until the vehicles' clock shows 5 s
MAGIC_FORCE_DISARM = 21196.0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _force_disarm(port: int) -> list[tuple[str, int]]:
    """The operator: heartbeat to the simulator's udpin link until UAV 2 reports 5 s, then
    the forced disarm, until its COMMAND_ACK. Returns what the vehicle answered and said."""
    codec = MavlinkCodec(system_id=250, component_id=190)
    heard: list[tuple[str, int]] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(0.1)
        disarm_sent = False
        for _ in range(600):  # at most 60 s of 0.1 s waits
            now = wall_clock_us()
            if not disarm_sent:
                hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                                 M.MAV_STATE_ACTIVE, 3)
                sock.sendto(codec.encode(hb, now_us=now), ("127.0.0.1", port))
            try:
                data = sock.recv(65536)
            except TimeoutError:
                continue
            codec.receive_datagram(data, now_us=now)
            for event in codec.events_received():
                if not isinstance(event, MessageReceived) or event.msg.get_srcSystem() != 2:
                    continue
                msg = event.msg
                if msg.get_type() == "COMMAND_ACK":
                    heard.append(("COMMAND_ACK", int(msg.result)))
                    return heard
                if (not disarm_sent and msg.get_type() == "GLOBAL_POSITION_INT"
                        and msg.time_boot_ms >= DISARM_AT_MS):
                    cmd = M.MAVLink_command_long_message(
                        2, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0.0, MAGIC_FORCE_DISARM,
                        0.0, 0.0, 0.0, 0.0, 0.0)
                    sock.sendto(codec.encode(cmd, now_us=now), ("127.0.0.1", port))
                    heard.append(("disarm at", int(msg.time_boot_ms)))
                    disarm_sent = True
    return heard


def test_a_uav_forced_down_in_flight_is_dropped_while_the_other_flies_on(
        tmp_path: Path) -> None:
    port = _free_udp_port()
    out = tmp_path / "run"
    spec = ClosedLoopSpec(seed=3, duration=DURATION,
                          extra_sim=("--mavlink", f"udpin:127.0.0.1:{port}"))
    answers: list[tuple[str, int]] = []

    async def operator(_gcs_port: int) -> None:
        await sim_link_open(out / "sim.log", port)
        answers.extend(await asyncio.to_thread(_force_disarm, port))

    # The simulator must run to its end (exit status 0, or this raises) and the daemon too.
    result = asyncio.run(run_closed_loop(spec, out, timeout_s=180.0, during=operator))
    assert answers[-1] == ("COMMAND_ACK", M.MAV_RESULT_ACCEPTED), answers
    sim_log = (out / "sim.log").read_text(encoding="utf-8")
    assert "Traceback" not in sim_log
    truth = read_truth_log(result.truth_log)
    assert result.steps == round(DURATION)  # every step of the world, after the crash too
    # UAV 2 glided to the ground (5 m/s from 110 m) and stays where it came down.
    z2 = truth["uav1_z"]
    down = int(np.argmax(z2 <= 0.05))
    assert z2[0] > 100.0 and down > 0 and (z2[down:] <= 0.05).all()
    tail = np.column_stack([truth["uav1_x"], truth["uav1_y"]])[down:]
    assert np.ptp(tail, axis=0).max() == 0.0 and not truth["uav1_visible"][down:].any()
    # UAV 1 flies on at its altitude, guided: 29 m a step to the end.
    assert (truth["uav0_z"] == 100.0).all()
    steps = np.hypot(np.diff(truth["uav0_x"]), np.diff(truth["uav0_y"]))
    assert np.allclose(steps, 29.0, atol=0.5)
    status = result.final_status
    schema = Path(__file__).parents[2] / "docs" / "schemas" / "status.schema.json"
    jsonschema.validate(status, json.loads(schema.read_text(encoding="utf-8")))
    uavs = {u["sysid"]: u for u in status["uavs"]}
    assert uavs[1]["planned"] and uavs[1]["dropped"] is None and uavs[1]["armed"]
    two = uavs[2]
    assert two["live"] and not two["planned"] and not two["armed"]
    assert two["dropped"] == "disarmed, on the ground, emergency"
    assert (two["landed_state"], two["system_status"]) == (M.MAV_LANDED_STATE_ON_GROUND,
                                                           M.MAV_STATE_EMERGENCY)
    counters = status["counters"]
    assert counters["vehicles_dropped"] == 1
    # Planning went on for UAV 1 alone: every step planned, none short or failed.
    assert counters["steps"] == round(DURATION) and counters["plan_errors"] == 0
    gcs_log = (out / "gcs.log").read_text(encoding="utf-8")
    assert gcs_log.count("vehicle 2 dropped from planning: disarmed") == 1
    assert "vehicle 2 still out of planning: disarmed, on the ground" in gcs_log
    assert "vehicle 1 dropped" not in gcs_log
