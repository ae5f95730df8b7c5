"""Lockstep handshake, camera reports, truth log and the in-process campaign's truth."""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from gcs.mavlink import dialect as M
from gcs.settings import load_settings
from planner.citymap import CityMap
from planner.visibility import VisibilityModel
from sim_bridge.closed_loop import ScenarioSpec, initial_uav_states, trace_columns
from sim_bridge.simulator import SimConfig, Simulator
from sim_bridge.target import TargetSimulator
from sim_bridge.vehicle import FixedWing

from .conftest import SimHarness

Make = Callable[..., SimHarness]
GUIDED = 15


def test_lockstep_waits_for_every_guided_vehicle(harness: Make, tmp_path: Path) -> None:
    truth = tmp_path / "truth.csv"
    h = harness(SimConfig(n_uavs=2, lockstep=True, initial_mode=GUIDED), duration=6.0,
                truth_log=truth)
    for k in range(6):
        # Step k: GLOBAL_POSITION_INT and ATTITUDE first, then the camera status.
        for sysid in (1, 2):
            gpi = h.wait_for(h.of("GLOBAL_POSITION_INT", sysid))
            assert gpi.time_boot_ms == k * 1000
            nxt = h.wait_for(h.of("ATTITUDE", sysid))
            assert nxt.time_boot_ms == k * 1000
            cam = h.wait_for(h.of("CAMERA_TRACKING_GEO_STATUS", sysid))
            assert cam.tracking_status in (M.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE,
                                           M.CAMERA_TRACKING_STATUS_FLAGS_IDLE)
        assert h.sim.k == k  # held: nobody answered yet
        h.bank(0.1, sysid=1, time_boot_ms=k * 1000)
        h.collect(lambda m: False, 0.05)
        assert h.sim.k == k  # still held by sysid 2
        h.bank(-0.1, sysid=2, time_boot_ms=k * 1000)
    assert h.done.wait(5.0)
    assert h.result.lockstep_timeouts == 0 and h.result.steps == 6
    rows = truth.read_text().splitlines()
    assert rows[0].split(",") == list(trace_columns(2))
    assert len(rows) == 7


def test_lockstep_timeout_advances_and_counts(harness: Make) -> None:
    h = harness(SimConfig(n_uavs=1, lockstep=True, initial_mode=GUIDED), duration=2.0)
    assert h.done.wait(8.0)  # nobody answers: two steps of 2 s timeout each
    assert h.result.lockstep_timeouts == 2 and h.result.steps == 2


def test_active_camera_reports_the_target_with_noise(city: CityMap) -> None:
    s = load_settings(None)
    sim = Simulator(city, s.planner, s.vehicle, s.scenario, SimConfig(n_uavs=2, lockstep=True))
    errors, active = [], 0
    for _ in range(60):
        out = sim.step_begin()
        row = sim.truth[-1]
        for _i, m, _ch in out:
            if m.get_type() == "CAMERA_TRACKING_GEO_STATUS" and m.tracking_status == 1:
                x, y, _ = city.origin.to_enu(m.lat * 1e-7, m.lon * 1e-7, city.origin.alt_m)
                errors.append(math.dist((float(x), float(y)), (row[1], row[2])))
                active += 1
        n_visible = int(row[7]) + int(row[12])
        assert sum(1 for _i, m, _ch in out if m.get_type() == "CAMERA_TRACKING_GEO_STATUS"
                   and m.tracking_status == 1) == n_visible
        sim.step_end()
    assert active > 10
    sigma = s.planner.sensor.sigma
    assert 0.5 * sigma < float(np.mean(errors)) < 2.5 * sigma  # Rayleigh mean ≈ 1.25 σ


def test_truth_matches_the_in_process_loop_for_the_same_commands(city: CityMap) -> None:
    """Same seed, map, behaviour and bank commands: the campaign's truth, bit for bit."""
    s = load_settings(None)
    cfg = s.planner
    sim = Simulator(city, cfg, s.vehicle, s.scenario,
                    SimConfig(n_uavs=2, seed=7, lockstep=True, initial_mode=GUIDED))
    banks = [(math.radians(10.0), math.radians(-20.0)), (0.0, math.radians(30.0))] * 10
    for k, (b0, b1) in enumerate(banks):
        sim.step_begin()
        for v, b in zip(sim.vehicles, (b0, b1), strict=True):
            q = [math.cos(b / 2), math.sin(b / 2), 0.0, 0.0]
            msg = M.MAVLink_set_attitude_target_message(k * 1000, v.system_id, 1, 0b11000110,
                                                        q, 0, 0, 0, 0)
            v.handle(msg, t=sim.t)
        sim.step_end()
    # The in-process loop of closed_loop.run_scenario, fed the banks Plane actually flies
    # (q in float32, then int32 centidegrees).
    target_ss, uav_ss, noise_ss, _p, _r = np.random.SeedSequence(7).spawn(5)
    target = TargetSimulator(city, "traffic_rules", np.random.default_rng(target_ss), t0=0.0)
    t0 = target.state
    spec = ScenarioSpec(n_uavs=2)
    airframes = [FixedWing(st, s.vehicle) for st in initial_uav_states(
        np.array([t0.x, t0.y]), spec, cfg, np.random.default_rng(uav_ss))]
    vis = VisibilityModel.for_map(city, sensor_range=cfg.sensor.range)
    noise = np.random.default_rng(noise_ss)
    rows = []
    for k, pair in enumerate(banks):
        ts = target.state
        xyz = np.array([[a.state.x, a.state.y, a.state.z] for a in airframes])
        seen = vis.visible(xyz, np.broadcast_to([ts.x, ts.y], (2, 2)))
        noise.normal(0.0, cfg.sensor.sigma, size=(2, 2))
        row = [k * cfg.dt, ts.x, ts.y]
        for i, a in enumerate(airframes):
            row += [a.state.x, a.state.y, a.state.z, a.state.psi, float(seen[i])]
        rows.append([*row, float(seen.any())])
        for a, b in zip(airframes, pair, strict=True):
            q1 = float(np.float32(math.sin(b / 2)))
            q0 = float(np.float32(math.cos(b / 2)))
            roll = math.atan2(2 * q0 * q1, 1 - 2 * q1 * q1)
            a.set_bank(math.radians(int(np.float32(math.degrees(roll) * 100.0)) / 100.0))
            a.advance(cfg.dt)
        target.step(cfg.dt)
    assert sim.truth == rows


def test_two_lockstep_runs_give_identical_truth_logs(tmp_path: Path) -> None:
    logs = []
    for run in range(2):
        path = tmp_path / f"truth{run}.csv"
        subprocess.run(
            [sys.executable, "-m", "gcs.cli", "sim", "--lockstep", "--duration", "60",
             "--uavs", "3", "--seed", "11", "--behaviour", "random",
             "--mavlink", "udpout:127.0.0.1:9", "--truth-log", str(path)],
            check=True, timeout=60, capture_output=True)
        logs.append(path.read_text())
    assert logs[0] == logs[1]
    assert len(logs[0].splitlines()) == 61
