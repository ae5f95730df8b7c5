"""What the daemon sends a vehicle it does not hold, and how it tells a vehicle that refuses
its frames, on a stand-in vehicle over real loopback UDP (the daemon in this process)."""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as M

from gcs.daemon import GcsDaemon
from gcs.gcs_config import gcs_settings
from gcs.resolution import position_to_wire
from gcs.settings import load_map, load_settings
from tests.gcs.plane import LoopbackPlane

PX4_POSCTL, PX4_MANUAL, PX4_ALTCTL = 3 << 16, 1 << 16, 2 << 16
ARDUPLANE_GUIDED = 15


def _daemon(tmp_path: Path, name: str) -> GcsDaemon:
    settings = load_settings(None)
    gcs = dataclasses.replace(gcs_settings(settings), mavlink=("udpin:127.0.0.1:0",),
                              vehicles=(1,), wait_for_camera=False)
    return GcsDaemon(load_map(settings.map), settings.planner, gcs,
                     tlog_path=tmp_path / f"{name}.tlog")


async def _fly(daemon: GcsDaemon, plane: LoopbackPlane, *, autopilot: int,
               modes: list[tuple[float, int]], seconds: float) -> None:
    """HEARTBEAT, GLOBAL_POSITION_INT and ATTITUDE at 10 Hz of real time from t = 1 s, in
    the mode of ``modes`` ((from t, custom_mode), in order) at each time."""
    cx, cy = daemon.station.fence.centroid
    w = position_to_wire(daemon.station.city.origin, cx, cy, 100.0)
    for i in range(round(seconds * 10)):
        t = 1.0 + 0.1 * i
        mode = [m for start, m in modes if start <= t][-1]
        ms = round(t * 1000)
        plane.send(M.MAVLink_heartbeat_message(
            M.MAV_TYPE_FIXED_WING, autopilot,
            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED, mode,
            M.MAV_STATE_ACTIVE, 3))
        plane.send(M.MAVLink_global_position_int_message(ms, w.lat_e7, w.lon_e7, w.alt_mm,
                                                         w.relative_alt_mm, 0, 0, 0, 0))
        plane.send(M.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(0.1)


def test_a_px4_pilot_who_never_gave_the_daemon_offboard_is_left_alone(tmp_path: Path) -> None:
    # The pilot flies POSCTL, then MANUAL, then ALTCTL: any mode change the daemon did not
    # ask for is a take-over, not only one out of OFFBOARD. Before that rule the vehicle got
    # the setpoint stream and a DO_SET_MODE OFFBOARD every second, for ever.
    async def main() -> tuple[int, int, str | None]:
        async with _daemon(tmp_path, "px4") as daemon:
            plane = LoopbackPlane(daemon, 1)
            serving = asyncio.create_task(plane.serve())
            try:
                await _fly(daemon, plane, autopilot=M.MAV_AUTOPILOT_PX4,
                           modes=[(0.0, PX4_POSCTL), (4.0, PX4_MANUAL), (6.0, PX4_ALTCTL)],
                           seconds=9.0)
                held = daemon.status()["uavs"][0]["held"]
                # What it got after the pilot's first change (at t = 4 s, on the shell clock
                # about 3 s in): nothing.
                offboard = [m for m in plane.received
                            if m.get_type() in ("COMMAND_LONG", "COMMAND_INT")
                            and m.command == M.MAV_CMD_DO_SET_MODE]
                return len(offboard), daemon.station.counters.vehicles_taken, held
            finally:
                serving.cancel()
                plane.sock.close()

    requests, taken, held = asyncio.run(main())
    assert held == "pilot" and taken == 1
    assert requests <= 3  # at most the requests of the first 3 s, in POSCTL, before the take-over


def test_a_companion_s_timesync_answer_does_not_hide_an_autopilot_that_refuses(
        tmp_path: Path) -> None:
    # A companion computer of the same system (MAVSDK, mavros) answers TIMESYNC; the
    # autopilot, which refuses every frame of the daemon, answers nothing.
    async def main() -> tuple[str, int]:
        async with _daemon(tmp_path, "companion") as daemon:
            plane = LoopbackPlane(daemon, 1)
            companion = M.MAVLink(None, srcSystem=1, srcComponent=191)
            loop = asyncio.get_running_loop()

            async def answer() -> None:
                while True:
                    data = await loop.sock_recv(plane.sock, 65536)
                    for msg in plane.parser.parse_buffer(data) or []:
                        if msg.get_type() == "TIMESYNC" and msg.tc1 == 0:
                            plane.sock.sendto(
                                M.MAVLink_timesync_message(1, msg.ts1).pack(companion),
                                plane.daemon_address)

            answering = asyncio.create_task(answer())
            try:
                await _fly(daemon, plane, autopilot=M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                           modes=[(0.0, ARDUPLANE_GUIDED)], seconds=8.0)
                return daemon.status()["uavs"][0]["uplink"], daemon.station.counters.uplinks_refused
            finally:
                answering.cancel()
                plane.sock.close()

    uplink, refused = asyncio.run(main())
    assert (uplink, refused) == ("refused", 1)
