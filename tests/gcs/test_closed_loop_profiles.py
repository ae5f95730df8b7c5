"""The MAVLink closed loop for the ``px4`` and ``position`` output profiles.

``persense sim`` (as PX4 or ArduPlane) and ``persense gcs`` run as separate processes over
loopback UDP, three of the runs in lockstep, one in real time for the OFFBOARD handshake.
What the daemon sent is read back from its tlog with pymavlink's own reader.

Seed 7 is one where guidance matters: the target drives away from the UAVs' start, and
UAVs left loitering where they start see it in 15 % of the first 60 s (measured here, with
the simulator alone), against 60-90 % when the daemon guides them.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from gcs.guidance_out import (
    ARDUPLANE_GUIDED,
    POSITION_ALT_ONLY,
    POSITION_LATLON_ALT,
    PX4_HOLD,
    PX4_OFFBOARD,
)
from gcs.mavlink import dialect
from gcs.resolution import position_from_wire
from gcs.settings import load_map, load_settings
from sim_bridge.closed_loop_run import (
    ClosedLoopResult,
    ClosedLoopSpec,
    read_truth_log,
    run_closed_loop,
)
from sim_bridge.simulator import SimConfig, Simulator

M = dialect
SEED = 7
DURATION = 60.0
STEPS = 60
GCS_SYSID = 255
ALTITUDES = {1: 100.0, 2: 110.0}  # planner.uav.altitudes, in --vehicles order


def _run(spec: ClosedLoopSpec, out: Path) -> ClosedLoopResult:
    return asyncio.run(run_closed_loop(spec, out, timeout_s=120.0))


@pytest.fixture(scope="module")
def px4_auto(tmp_path_factory: pytest.TempPathFactory) -> ClosedLoopResult:
    spec = ClosedLoopSpec(seed=SEED, duration=DURATION, autopilot="px4")
    return _run(spec, tmp_path_factory.mktemp("px4_auto"))


@pytest.fixture(scope="module")
def position(tmp_path_factory: pytest.TempPathFactory) -> ClosedLoopResult:
    spec = ClosedLoopSpec(seed=SEED, duration=DURATION, profile="position")
    return _run(spec, tmp_path_factory.mktemp("position"))


@pytest.fixture(scope="module")
def loiter_visibility() -> float:
    """Visibility with the UAVs left loitering where they start (no ground station)."""
    s = load_settings(None)
    sim = Simulator(load_map(s.map), s.planner, s.vehicle, s.scenario,
                    SimConfig(n_uavs=2, seed=SEED, lockstep=True))
    for _ in range(STEPS):
        sim.step_begin()
        sim.step_end()
    return float(np.mean([row[-1] for row in sim.truth]))


def _messages(tlog: Path) -> list[Any]:
    log = mavutil.mavlink_connection(str(tlog))
    try:
        return list(iter(log.recv_match, None))
    finally:
        log.close()


def _sent(msgs: list[Any], name: str) -> list[Any]:
    return [m for m in msgs if m.get_srcSystem() == GCS_SYSID and m.get_type() == name]


def _failures_before_exit(out: Path) -> list[str]:
    """The daemon's failed commands other than those to LOITER at exit (the simulator has
    ended by then, so those are never acknowledged)."""
    log = (out / "gcs.log").read_text(encoding="utf-8")
    failed = re.findall(r"vehicle \d+, ([\w ]+): MAV_CMD_", log)
    return [reason for reason in failed if reason != "exit"]


def _assert_completed(result: ClosedLoopResult, profile: str, mode: int) -> None:
    assert result.steps == STEPS
    status = result.final_status
    counters = status["counters"]
    assert counters["steps"] == STEPS and counters["steps_short"] == 0
    assert counters["replacements"] == 0 and counters["packets_rejected"] == 0
    assert [(u["sysid"], u["profile"], u["mode"]) for u in status["uavs"]] == [
        (1, profile, mode), (2, profile, mode)]
    name = "OFFBOARD" if profile == "px4" else "GUIDED"
    assert {u["mode_name"] for u in status["uavs"]} == {f"{name} ({mode})"}
    assert _failures_before_exit(result.tlog.parent) == []


def test_px4_sim_and_auto_profile_fly_offboard_position_setpoints(
        px4_auto: ClosedLoopResult, loiter_visibility: float) -> None:
    _assert_completed(px4_auto, "px4", PX4_OFFBOARD)
    msgs = _messages(px4_auto.tlog)
    heartbeats = [m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcSystem() in (1, 2)]
    # auto picked px4 from HEARTBEAT.autopilot; OFFBOARD is main mode 6 in custom_mode's
    # third byte (px4_custom_mode.h), and no step fell out of it (offboard loss -> Hold).
    assert {m.autopilot for m in heartbeats} == {M.MAV_AUTOPILOT_PX4}
    assert {(m.custom_mode >> 16) & 0xFF for m in heartbeats} == {6}
    assert "profile px4" in (px4_auto.tlog.parent / "gcs.log").read_text(encoding="utf-8")
    assert not _sent(msgs, "SET_ATTITUDE_TARGET")
    setpoints = _sent(msgs, "SET_POSITION_TARGET_GLOBAL_INT")
    planned = [m for m in setpoints if m.type_mask == POSITION_LATLON_ALT]
    # Before the first plan only the altitude can be held; after it, lat/lon/alt only.
    assert {m.type_mask for m in setpoints} == {POSITION_LATLON_ALT, POSITION_ALT_ONLY}
    assert setpoints.index(planned[0]) == len(setpoints) - len(planned)
    assert {m.coordinate_frame for m in setpoints} == {M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
    for sysid, alt in ALTITUDES.items():
        mine = [m for m in planned if m.target_system == sysid]
        assert {m.alt for m in mine} == {alt}
        # Every step was answered (the lockstep clock waited for it), and streamed between.
        assert {m.time_boot_ms for m in mine} == set(range(0, STEPS * 1000, 1000))
        assert len(mine) > STEPS
    # Each step's setpoint is the planned path's point at least 2·R_min ahead of the UAV.
    s = load_settings(None)
    origin, lookahead = load_map(s.map).origin, 2.0 * s.planner.uav.r_min
    where: dict[tuple[int, int], tuple[float, float]] = {}
    for m in msgs:
        if m.get_type() == "GLOBAL_POSITION_INT":
            x, y, _ = position_from_wire(origin, m.lat, m.lon, 0)
            where[(m.get_srcSystem(), m.time_boot_ms)] = (x, y)
    for m in planned:
        x, y, _ = position_from_wire(origin, m.lat_int, m.lon_int, 0)
        assert math.dist((x, y), where[(m.target_system, m.time_boot_ms)]) >= lookahead - 1.0
    # Guided, the UAVs follow the target the loitering UAVs lose.
    assert px4_auto.visibility > loiter_visibility + 0.3


def test_px4_profile_configured_flies_exactly_as_auto(px4_auto: ClosedLoopResult,
                                                      tmp_path: Path) -> None:
    spec = ClosedLoopSpec(seed=SEED, duration=DURATION, autopilot="px4", profile="px4")
    px4 = _run(spec, tmp_path)
    _assert_completed(px4, "px4", PX4_OFFBOARD)
    # Lockstep is deterministic: the same profile gives the same flight, bit for bit.
    auto_truth, px4_truth = read_truth_log(px4_auto.truth_log), read_truth_log(px4.truth_log)
    assert auto_truth.keys() == px4_truth.keys()
    for column, values in auto_truth.items():
        np.testing.assert_array_equal(px4_truth[column], values, err_msg=column)


def test_position_profile_repositions_arduplane_every_step(
        position: ClosedLoopResult, loiter_visibility: float) -> None:
    _assert_completed(position, "position", ARDUPLANE_GUIDED)
    msgs = _messages(position.tlog)
    heartbeats = [m for m in msgs if m.get_type() == "HEARTBEAT" and m.get_srcSystem() in (1, 2)]
    assert {(m.autopilot, m.custom_mode) for m in heartbeats} == {
        (M.MAV_AUTOPILOT_ARDUPILOTMEGA, ARDUPLANE_GUIDED)}
    assert not _sent(msgs, "SET_ATTITUDE_TARGET")
    repositions = [m for m in _sent(msgs, "COMMAND_INT") if m.command == M.MAV_CMD_DO_REPOSITION]
    assert len(repositions) == 2 * STEPS  # every step, both UAVs, none dropped or resent
    assert {m.frame for m in repositions} == {M.MAV_FRAME_GLOBAL_RELATIVE_ALT}
    assert {(m.target_system, m.z) for m in repositions} == set(ALTITUDES.items())
    acks = [m for m in msgs if m.get_type() == "COMMAND_ACK"
            and m.command == M.MAV_CMD_DO_REPOSITION]
    assert len(acks) == 2 * STEPS and {m.result for m in acks} == {M.MAV_RESULT_ACCEPTED}
    markers = _sent(msgs, "SET_POSITION_TARGET_GLOBAL_INT")
    assert {m.type_mask for m in markers} == {POSITION_ALT_ONLY}
    # The altitude-only setpoint that lets the lockstep simulator advance comes after the
    # step's DO_REPOSITION to the same UAV, so that the step flies towards the new point.
    for sysid in ALTITUDES:
        to_uav = [m for m in msgs if m.get_srcSystem() == GCS_SYSID
                  and getattr(m, "target_system", 0) == sysid
                  and m.get_type() in ("COMMAND_INT", "SET_POSITION_TARGET_GLOBAL_INT")]
        # The camera's DO_SET_ROI_LOCATION (gcs.point_camera) goes before a step's marker
        # too, and only on some steps: it is left out here.
        steps = [m for m in to_uav if m.get_type() != "COMMAND_INT"
                 or m.command == M.MAV_CMD_DO_REPOSITION]
        kinds = [m.get_type() for m in steps]
        assert kinds == ["COMMAND_INT", "SET_POSITION_TARGET_GLOBAL_INT"] * STEPS
        assert [m.time_boot_ms for m in steps[1::2]] == list(range(0, STEPS * 1000, 1000))
        # ... and its DO_SET_ROI_NONE at the daemon's exit.
        assert {m.command for m in to_uav if m.get_type() == "COMMAND_INT"} == {
            M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_DO_SET_ROI_NONE}
    assert position.visibility > loiter_visibility + 0.3


def test_px4_offboard_handshake_from_hold_in_real_time(tmp_path: Path) -> None:
    spec = ClosedLoopSpec(seed=SEED, duration=6.0, autopilot="px4", start_in_guidance=False,
                          lockstep=False, speed=1.0)
    result = _run(spec, tmp_path)
    msgs = _messages(result.tlog)
    assert result.final_status["counters"]["steps"] > 0
    for sysid in ALTITUDES:
        clock = 0  # the vehicle's time_boot_ms, as the daemon last heard it
        stream_ms = offboard_i = None
        requests_ms = []
        for i, m in enumerate(msgs):
            src, kind = m.get_srcSystem(), m.get_type()
            if src == sysid and kind in ("GLOBAL_POSITION_INT", "ATTITUDE"):
                clock = m.time_boot_ms
            elif src == sysid and kind == "HEARTBEAT":
                if offboard_i is None and m.custom_mode == PX4_OFFBOARD:
                    offboard_i = i
                elif stream_ms is None:
                    assert m.custom_mode == PX4_HOLD  # where PX4 starts
            elif src == GCS_SYSID and getattr(m, "target_system", 0) == sysid:
                if kind == "SET_POSITION_TARGET_GLOBAL_INT" and stream_ms is None:
                    stream_ms = clock
                elif (kind == "COMMAND_LONG" and m.command == M.MAV_CMD_DO_SET_MODE
                      and m.param2 == 6):
                    requests_ms.append(clock)
        assert stream_ms is not None and requests_ms and offboard_i is not None
        # PX4 refuses OFFBOARD before setpoints have streamed for 1 s: the daemon waits;
        # and asks again only a HEARTBEAT period later, not at every setpoint.
        assert requests_ms[0] - stream_ms >= 1000
        assert all(b - a >= 1000 for a, b in itertools.pairwise(requests_ms))
        after = [m for m in msgs[offboard_i:] if m.get_srcSystem() == GCS_SYSID
                 and m.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"
                 and m.target_system == sysid]
        assert any(m.type_mask == POSITION_LATLON_ALT for m in after)  # guided in OFFBOARD
