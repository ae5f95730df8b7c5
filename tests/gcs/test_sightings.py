"""A sighting heard both ways (a camera's CAMERA_TRACKING_GEO_STATUS and an MQTT copy) is
fused once, and the camera's own report is the one: a vision account that publishes each
camera's frame times first, with a phantom position, must not silence the cameras.

The daemon runs in this process with two stand-in planes on real loopback UDP; the MQTT
payloads go through the daemon's MQTT entry point for one message (``_on_mqtt``), so that
each phantom arrives before its camera frame, which two channels through a broker cannot
promise.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as M

from gcs.daemon import GcsDaemon
from gcs.gcs_config import gcs_settings
from gcs.resolution import position_to_wire
from gcs.settings import load_map, load_settings
from tests.gcs.plane import LoopbackPlane
from tests.gcs.waiting import until

EPOCH_US = 1_700_000_000_000_000
STEPS = 30


async def _run(tmp_path: Path, offset_ms: int) -> dict[str, object]:
    """30 steps of two planes whose cameras see the target at the fence's centroid, and a
    phantom 600 m east published before every camera frame, ``offset_ms`` off its time."""
    settings = load_settings(None)
    gcs = dataclasses.replace(gcs_settings(settings), mavlink=("udpin:127.0.0.1:0",),
                              vehicles=(1, 2), wait_for_camera=False,
                              detection_sources=("mavlink", "mqtt"))
    city = load_map(settings.map)
    async with GcsDaemon(city, settings.planner, gcs,
                         tlog_path=tmp_path / f"gcs-{offset_ms}.tlog") as daemon:
        planes = [LoopbackPlane(daemon, sysid) for sysid in (1, 2)]
        serving = [asyncio.create_task(p.serve()) for p in planes]
        try:
            cx, cy = daemon.station.fence.centroid
            lat, lon, _ = city.origin.to_geodetic(cx, cy, 0.0)
            daemon.operator(json.dumps({"cmd": "cue", "lat": lat, "lon": lon}))
            plat, plon, _ = city.origin.to_geodetic(cx + 600.0, cy, 0.0)
            target = position_to_wire(city.origin, cx, cy, 0.0)
            nan = float("nan")
            for k in range(1, STEPS + 1):
                for p in planes:
                    sysid = p.mav.srcSystem
                    if k > 1:
                        phantom = {"target_id": 1, "lat": plat, "lon": plon, "h_acc": 3.0,
                                   "time_unix_us": EPOCH_US + k * 1_000_000 + offset_ms * 1000,
                                   "source": {"sysid": sysid}}
                        daemon._on_mqtt("persense/detections/1", json.dumps(phantom).encode())
                    p.send(M.MAVLink_system_time_message(EPOCH_US + k * 1_000_000, k * 1000))
                    p.state(float(k), cx + (sysid - 1.5) * 300.0, cy - 200.0,
                            100.0 + 10.0 * (sysid - 1))
                    p.send(M.MAVLink_camera_tracking_geo_status_message(
                        M.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, target.lat_e7, target.lon_e7,
                        0.0, 3.0, *([nan] * 8), 0))
                await until(lambda k=k: daemon.station.counters.steps >= k, f"step {k}", timeout=10)
            await until(lambda: daemon.status()["track"] is not None, "a track")
            status = daemon.status()
        finally:
            for task in serving:
                task.cancel()
            for p in planes:
                p.sock.close()
    track = status["track"]
    assert isinstance(track, dict)
    return {"dx": track["x"] - cx, "dy": track["y"] - cy, "counters": status["counters"]}


def test_a_phantom_on_the_camera_s_frame_times_does_not_silence_the_cameras(
        tmp_path: Path) -> None:
    attack = asyncio.run(_run(tmp_path, 0))
    counters = attack["counters"]
    assert isinstance(counters, dict)
    # Every phantom named a camera's frame: each is a duplicate, and the camera's own wins.
    assert counters["detections_duplicate"] >= (STEPS - 1) * 2 - 2
    assert abs(float(attack["dx"])) < 50.0 and abs(float(attack["dy"])) < 50.0, attack
    # The same phantom off the frame times is an MQTT detection of its own, gated away.
    control = asyncio.run(_run(tmp_path, 50))
    assert abs(float(control["dx"])) < 50.0, control
