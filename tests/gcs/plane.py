"""A stand-in ArduPlane for the daemon tests: real MAVLink 2 frames over loopback UDP."""

from __future__ import annotations

import asyncio
import socket
from typing import Any

from gcs.daemon import GcsDaemon
from gcs.mavlink import dialect
from gcs.resolution import position_to_wire

M = dialect
GUIDED = 15


class LoopbackPlane:
    """An ArduPlane on a loopback UDP socket: real MAVLink 2 frames to the daemon; every
    command it gets is acknowledged (MAV_RESULT_ACCEPTED) and every frame kept."""

    def __init__(self, daemon: GcsDaemon, sysid: int = 1) -> None:
        self.daemon_address = tuple(daemon.local_addresses[0])[:2]
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = M.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = M.MAVLink(None)
        self.received: list[Any] = []
        self.origin = daemon.station.city.origin

    def send(self, msg: Any) -> None:
        self.sock.sendto(msg.pack(self.mav), self.daemon_address)

    def state(self, t: float, x: float, y: float, z: float) -> None:
        """HEARTBEAT in GUIDED, then GLOBAL_POSITION_INT and ATTITUDE of time ``t``."""
        ms = round(t * 1000)
        w = position_to_wire(self.origin, x, y, z)
        self.send(M.MAVLink_heartbeat_message(
            M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED, GUIDED,
            M.MAV_STATE_ACTIVE, 3))
        self.send(M.MAVLink_global_position_int_message(ms, w.lat_e7, w.lon_e7, w.alt_mm,
                                                        w.relative_alt_mm, 0, 0, 0, 0))
        self.send(M.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def times(self, message: str) -> set[int]:
        """time_boot_ms of every ``message`` (a setpoint type) received."""
        return {m.time_boot_ms for m in self.received if m.get_type() == message}

    async def serve(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            data = await loop.sock_recv(self.sock, 65536)
            for msg in self.parser.parse_buffer(data) or []:
                self.received.append(msg)
                if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
                    self.send(M.MAVLink_command_ack_message(msg.command,
                                                           M.MAV_RESULT_ACCEPTED))
