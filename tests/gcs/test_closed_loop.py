"""The MAVLink closed loop: ``persense sim`` and ``persense gcs`` as separate processes.

Both run over real loopback UDP in lockstep; each test's processes are stopped by
``run_closed_loop`` before it returns (SIGTERM, then SIGKILL), whatever happens.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from gcs.cli import main
from gcs.flight_files import load_flight_record
from gcs.mavlink import read_tlog
from gcs.settings import load_map, load_settings
from sim_bridge.closed_loop import run_scenario, trace_columns
from sim_bridge.closed_loop_run import (
    ClosedLoopResult,
    ClosedLoopSpec,
    read_truth_log,
    run_closed_loop,
    sim_command,
)

from .in_memory import in_memory_run

SEED = 3
PLAN_VIEW_STEPS = (20, 59)  # steps whose plan view the in-memory loop keeps


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> ClosedLoopResult:
    out = tmp_path_factory.mktemp("closed_loop")
    spec = ClosedLoopSpec(seed=SEED, duration=60.0)
    return asyncio.run(run_closed_loop(spec, out, timeout_s=120.0))


def test_lockstep_closed_loop_equals_the_in_memory_loop(short_run: ClosedLoopResult) -> None:
    inproc = in_memory_run(SEED, 60.0, PLAN_VIEW_STEPS)
    truth = read_truth_log(short_run.truth_log)
    assert short_run.steps == inproc.steps == 60 and inproc.lockstep_timeouts == 0
    # Same seed, map and target, the same two cores (the simulator's and the ground
    # station's), the same wire frames between them: the same trajectory, bit for bit.
    for column in trace_columns(2):
        np.testing.assert_array_equal(truth[column], inproc.truth[column], err_msg=column)
    assert short_run.visibility == inproc.visibility_ratio
    # The same policy decided the same: every counter but the transport's.
    mine, theirs = inproc.status["counters"], short_run.final_status["counters"]
    for name in ("steps", "steps_short", "detections_mavlink", "replacements",
                 "detections_accepted", "track_resets", "vehicles_taken", "plan_errors"):
        assert mine[name] == theirs[name], name
    assert theirs["steps"] == 60 and theirs["replacements"] == 0
    assert short_run.final_status["latency_ms"]["samples"] == 60


def test_the_in_memory_loop_flies_the_in_process_campaign_s_trajectory() -> None:
    # The campaign's fast path (no MAVLink, no ground-station policy) on the same scenario
    # draws from the same seed streams: the same target throughout, the UAVs starting alike
    # (the wire's rounding then lets the two trajectories part).
    s = load_settings(None)
    city = load_map(s.map)
    spec = dataclasses.replace(s.scenario, duration=60.0)
    fast = run_scenario(city, s.planner, spec, np.random.SeedSequence(SEED), vehicle=s.vehicle,
                        record_trace=True)
    wire = in_memory_run(SEED, 60.0)
    assert fast.trace is not None
    for column in ("target_x", "target_y"):
        np.testing.assert_array_equal(fast.trace[column], wire.truth[column], err_msg=column)
    for column in ("uav0_x", "uav0_y", "uav1_x", "uav1_y"):
        np.testing.assert_allclose(fast.trace[column][:3], wire.truth[column][:3], atol=0.05)



def test_a_run_ends_clean_with_every_uav_left_in_loiter(short_run: ClosedLoopResult) -> None:
    # The simulator holds its links open after its duration and the daemon is stopped
    # first: its exit sequence is acknowledged, no command fails, both programs exit 0.
    log = (short_run.tlog.parent / "gcs.log").read_text()
    assert "exit: 2 of 2 UAVs left in LOITER" in log and "no COMMAND_ACK" not in log
    assert short_run.final_status["counters"]["commands_failed"] == 0
    assert (short_run.sim_rc, short_run.gcs_rc) == (0, 0)
    acks = {r.message.get_srcSystem() for r in read_tlog(short_run.tlog)
            if r.message.get_type() == "COMMAND_ACK" and r.message.command == M.MAV_CMD_DO_SET_MODE
            and r.message.result == M.MAV_RESULT_ACCEPTED}
    assert acks == {1, 2}


def test_tlog_holds_both_directions_and_mavutil_reads_it(short_run: ClosedLoopResult) -> None:
    log = mavutil.mavlink_connection(str(short_run.tlog))
    seen: dict[tuple[int, str], int] = {}
    try:
        while (msg := log.recv_match()) is not None:
            key = (msg.get_srcSystem(), msg.get_type())
            seen[key] = seen.get(key, 0) + 1
    finally:
        log.close()  # else the file is closed by the garbage collector, in another test
    assert seen[(1, "GLOBAL_POSITION_INT")] == 60 and seen[(2, "GLOBAL_POSITION_INT")] == 60
    assert seen[(255, "SET_ATTITUDE_TARGET")] >= 120  # every step, both UAVs
    assert seen[(255, "HEARTBEAT")] >= 1 and (1, "COMMAND_ACK") in seen
    # Our own reader agrees on the setpoints' roll-only mask.
    masks = {r.message.type_mask for r in read_tlog(short_run.tlog)
             if r.message.get_type() == "SET_ATTITUDE_TARGET"}
    assert masks == {0b11000110}


def test_link_loss_and_return_of_one_uav_during_a_demo_length_run(tmp_path: Path) -> None:
    config = tmp_path / "loss.yaml"
    config.write_text("sim:\n  lockstep_timeout: 0.4\ngcs:\n  link_timeout: 1.0\n"
                      "  step_grace: 0.1\n", encoding="utf-8")
    faults = tmp_path / "faults.yaml"
    faults.write_text("faults:\n  - {start: 100, duration: 12, uav: 0, fault: link_down}\n",
                      encoding="utf-8")
    spec = ClosedLoopSpec(seed=SEED, duration=300.0, config=str(config), faults=str(faults))
    result = asyncio.run(run_closed_loop(spec, tmp_path / "out", timeout_s=240.0))
    assert result.steps == 300
    counters = result.final_status["counters"]
    assert counters["vehicles_lost"] == 1 and counters["vehicles_returned"] == 1
    log = (tmp_path / "out" / "gcs.log").read_text()
    assert "vehicle 1 lost" in log and "vehicle 1 back" in log
    to_uav1 = [r.message.time_boot_ms for r in read_tlog(result.tlog)
               if r.message.get_type() == "SET_ATTITUDE_TARGET" and r.message.target_system == 1]
    # Guided before the loss, none reaches it while the link is down, and guided again after.
    assert min(to_uav1) == 0 and max(to_uav1) == 299_000
    assert not [ms for ms in to_uav1 if 101_000 <= ms < 112_000]
    assert len([ms for ms in to_uav1 if ms >= 113_000]) > 150
    to_uav2 = {r.message.time_boot_ms for r in read_tlog(result.tlog)
               if r.message.get_type() == "SET_ATTITUDE_TARGET" and r.message.target_system == 2}
    assert set(range(0, 300_000, 1000)) <= to_uav2  # the other UAV was planned throughout
    assert 0.0 < result.visibility <= 1.0


def test_the_daemon_keeps_its_visibility_tables_across_runs(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    spec = ClosedLoopSpec(seed=SEED, duration=20.0, extra_gcs=("--cache", str(cache)))
    cold = asyncio.run(run_closed_loop(spec, tmp_path / "cold", timeout_s=120.0))
    assert cold.gcs_rc == 0
    assert len(list(cache.glob("shadow-*.npz"))) == 2  # one table per flight altitude
    assert "visibility cache" in (tmp_path / "cold" / "gcs.log").read_text()
    warm = asyncio.run(run_closed_loop(spec, tmp_path / "warm", timeout_s=120.0))
    log = (tmp_path / "warm" / "gcs.log").read_text()
    loaded = [line for line in log.splitlines() if "table rows loaded" in line]
    assert loaded and " 0 table rows" not in loaded[0]
    cold_truth, warm_truth = read_truth_log(cold.truth_log), read_truth_log(warm.truth_log)
    assert cold_truth.keys() == warm_truth.keys()
    for column, values in cold_truth.items():
        np.testing.assert_array_equal(warm_truth[column], values, err_msg=column)


def test_real_time_steps_do_not_wait_for_a_camera_that_reports_sightings_only(
        tmp_path: Path) -> None:
    # In real time the simulator's camera, like a real one, sends CAMERA_TRACKING_GEO_STATUS
    # only while it sees the target. With the embedded defaults (wait_for_camera) a step
    # waits out its grace for a missing frame once per vehicle, not every step; and each
    # frame follows the state report of its own time, so detections carry the step's time.
    spec = ClosedLoopSpec(seed=2, duration=16.0, lockstep=False, speed=2.0,
                          extra_sim=("--cue",))
    result = asyncio.run(run_closed_loop(spec, tmp_path / "out", timeout_s=120.0))
    counters = result.final_status["counters"]
    assert counters["steps"] >= 14
    assert counters["steps_short"] <= 2  # the first step a vehicle's frame did not come
    assert counters["detections_accepted"] >= 10
    log = (tmp_path / "out" / "gcs.log").read_text()
    assert "steps no longer wait for its frames" in log
    frames = [(r.message.get_srcSystem(), r.message.get_type(), getattr(r.message,
              "time_boot_ms", None)) for r in read_tlog(result.tlog)
              if r.message.get_type() in ("GLOBAL_POSITION_INT", "CAMERA_TRACKING_GEO_STATUS")]
    # Every frame of a vehicle comes right after a position report of a whole second.
    last_ms: dict[int, int] = {}
    for sysid, kind, ms in frames:
        if kind == "GLOBAL_POSITION_INT":
            last_ms[sysid] = ms
        else:
            assert last_ms[sysid] % 1000 == 0


def test_the_simulator_is_asked_for_exactly_the_spec_s_duration_and_speed() -> None:
    # ``:g`` kept 6 significant digits: a 1234567 s run was asked for 1.23457e+06 s.
    spec = ClosedLoopSpec(duration=1234567.0, lockstep=False, speed=2.5)
    cmd = sim_command(spec, mavlink="udpout:127.0.0.1:9", truth_log="t.csv", program=())
    assert cmd[cmd.index("--duration") + 1] == "1234567"
    assert cmd[cmd.index("--speed") + 1] == "2.5"


def test_replay_gives_back_the_flight_the_daemon_flew_and_what_it_planned(
        short_run: ClosedLoopResult) -> None:
    record = load_flight_record(short_run.tlog)
    assert record.has_plan and record.notes == [] and record.skipped == 0
    truth = read_truth_log(short_run.truth_log)
    # The UAVs where the simulator put them (its truth log), at every step's report.
    for i, sysid in enumerate(record.vehicles):
        by_t = {s.t_vehicle: s for s in record.samples_between(sysid, -math.inf, math.inf)}
        for k, t in enumerate(truth["t"]):
            s = by_t[t]
            assert s.x is not None and s.y is not None and s.live
            assert math.hypot(s.x - truth[f"uav{i}_x"][k], s.y - truth[f"uav{i}_y"][k]) < 0.05
    assert record.vehicles == [1, 2]
    # The commands the daemon sent and the detections its cameras reported.
    sent = {r.t_us / 1e6 for r in read_tlog(short_run.tlog)
            if r.message.get_type() == "SET_ATTITUDE_TARGET"}
    assert {c.t for c in record.commands if c.type == "SET_ATTITUDE_TARGET"} == sent
    counters = short_run.final_status["counters"]
    assert len(record.detections) == counters["detections_mavlink"] > 0
    # What the daemon planned: the plan view of the same step of the in-memory loop, which
    # flies the same trajectory bit for bit (above).
    inproc = in_memory_run(SEED, 60.0, PLAN_VIEW_STEPS)
    assert len(record.steps) == counters["steps"] == 60
    for k in PLAN_VIEW_STEPS:
        step = next(s for s in record.steps if s.plan is not None and s.plan["t"] == k)
        assert step.plan == inproc.plan_views[k]
        assert record.plan_at(step.t) == step.plan
        assert record.status_at(step.t)["track"] == step.status["track"]
    assert record.header is not None and record.header["vehicles"] == [1, 2]


def test_persense_replay_prints_the_summary_and_the_state_at_a_time(
        short_run: ClosedLoopResult, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["replay", str(short_run.tlog), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["steps"] == 60 and doc["commands"]["SET_ATTITUDE_TARGET"] == 120
    assert [m["mode_name"] for m in doc["mode_changes"]][:2] == ["GUIDED (15)"] * 2
    assert 0.0 < doc["measured_visibility"] <= 1.0
    assert main(["replay", str(short_run.tlog)]) == 0
    text = capsys.readouterr().out
    assert "planning steps: 60" in text and "120  SET_ATTITUDE_TARGET" in text
    half = doc["duration_s"] / 2
    assert main(["replay", str(short_run.tlog), "--at", f"{half}"]) == 0
    state = json.loads(capsys.readouterr().out)
    assert {u["sysid"] for u in state["status"]["uavs"]} == {1, 2}
    assert state["plan"] is not None and state["plan"]["version"] == 1
    assert main(["replay", str(short_run.tlog), "--at", "-1"]) == 2
    assert "--at: -1 s is not within the log's" in capsys.readouterr().err
