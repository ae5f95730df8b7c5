"""The operating area holds in the MAVLink closed loop, for each output profile.

``persense sim`` (ArduPlane, or PX4 for the ``px4`` profile) and ``persense gcs`` run as two
processes over loopback UDP, in lockstep, with a fence only 300 m beyond the city and the
target starting near its south-west corner (seed 1), so that the envelope must act. Checked
are the setpoints the daemon sent, read back from its tlog (every PX4 position target, every
DO_REPOSITION), and the flown track, from the simulator's truth log.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.guidance_out import POSITION_LATLON_ALT
from gcs.mavlink import dialect
from gcs.mavlink.tlog import read_tlog, tlog_segments
from gcs.resolution import position_from_wire
from gcs.safety import Geofence
from gcs.settings import load_map, load_settings
from sim_bridge.closed_loop_run import ClosedLoopSpec, read_truth_log, run_closed_loop

M = dialect
SEED = 1  # the target starts at (100, 0) m, 120 m from the city's corner
DURATION = 120.0
MARGIN = 300.0
GCS_SYSID = 255
WIRE_M = 0.02  # degE7 rounding of a setpoint's latitude and longitude, m


def _fence() -> tuple[Geofence, Any]:
    s = load_settings(None)
    city = load_map(s.map)
    x0, y0, x1, y1 = city.extent
    m = MARGIN
    polygon = np.array([[x0 - m, y0 - m], [x1 + m, y0 - m], [x1 + m, y1 + m], [x0 - m, y1 + m]])
    return Geofence(polygon, buffer=2.0 * s.planner.uav.r_min), city.origin


def _position_setpoints(tlog: Path, origin: Any) -> dict[str, list[tuple[float, float]]]:
    """Every position the daemon sent, by kind, map frame, m."""
    out: dict[str, list[tuple[float, float]]] = {"SET_POSITION_TARGET_GLOBAL_INT": [],
                                                 "DO_REPOSITION": []}
    for segment in tlog_segments(tlog):
        for record in read_tlog(segment):
            msg = record.message
            if msg.get_srcSystem() != GCS_SYSID:
                continue
            match msg.get_type():
                case "SET_POSITION_TARGET_GLOBAL_INT" if msg.type_mask == POSITION_LATLON_ALT:
                    x, y, _ = position_from_wire(origin, msg.lat_int, msg.lon_int, 0)
                    out["SET_POSITION_TARGET_GLOBAL_INT"].append((x, y))
                case "COMMAND_INT" if msg.command == M.MAV_CMD_DO_REPOSITION:
                    x, y, _ = position_from_wire(origin, msg.x, msg.y, 0)
                    out["DO_REPOSITION"].append((x, y))
    return out


@pytest.mark.parametrize(("profile", "autopilot", "kind"), [
    ("ardupilot", "ardupilot", None),
    ("px4", "px4", "SET_POSITION_TARGET_GLOBAL_INT"),
    ("position", "ardupilot", "DO_REPOSITION"),
])
def test_every_profile_keeps_its_setpoints_and_uavs_inside_the_fence(
        tmp_path: Path, profile: Any, autopilot: Any, kind: str | None) -> None:
    config = tmp_path / "fence.yaml"
    config.write_text(f"gcs:\n  geofence: {{margin: {MARGIN}}}\n", encoding="utf-8")
    spec = ClosedLoopSpec(seed=SEED, duration=DURATION, config=str(config), profile=profile,
                          autopilot=autopilot)
    result = asyncio.run(run_closed_loop(spec, tmp_path / "run", timeout_s=240.0))
    fence, origin = _fence()
    counters = result.final_status["counters"]
    assert result.steps == round(DURATION) and counters["steps"] == round(DURATION)
    assert counters["replacements"] > 0  # the envelope had to act
    sent = _position_setpoints(result.tlog, origin)
    if kind is None:
        assert sent == {"SET_POSITION_TARGET_GLOBAL_INT": [], "DO_REPOSITION": []}
    else:
        points = np.array(sent[kind])
        assert len(points) >= 2 * DURATION  # every step of both UAVs
        # Inside, and the buffer inside: the autopilot loiters about the point it reaches.
        assert fence.contains(points).all()
        assert fence.boundary_distance(points).min() >= fence.buffer - WIRE_M
    truth = read_truth_log(result.truth_log)
    for j in range(spec.n_uavs):
        flown = np.column_stack([truth[f"uav{j}_x"], truth[f"uav{j}_y"]])
        assert fence.contains(flown).all(), f"UAV {j + 1} left the operating area"
