"""Guidance out, per autopilot profile, sans-I/O: planner commands in, MAVLink messages out.

Three profiles (``gcs.profile`` in the configuration, or ``auto`` from HEARTBEAT.autopilot):

- ``ardupilot`` -- ArduPlane in GUIDED. Each step's turn rate becomes the coordinated-turn
  bank φ = atan(v·ψ̇/g) (the planner's ``UavCommand.bank_angle``), sent as SET_ATTITUDE_TARGET
  with the roll in ``q`` and ``type_mask = 0b11000110``. Plane inverts the mask
  (GCS_MAVLINK_Plane::handleMessage, SET_ATTITUDE_TARGET): the attitude-ignore bit (128) set
  plus a clear roll-rate bit (1) select roll alone from q; pitch and yaw rate bits (2, 4) set
  leave pitch and yaw to Plane; the throttle-ignore bit (64) set leaves throttle to TECS -- a
  clear bit with thrust 0 would force the throttle to 0 % and cut the motor. Body rates are
  never read. ModeGuided::update() drops a forced roll 3 s after its message, so the last
  setpoint is re-sent every ``resend_s`` (1.5 s) of the vehicles' clock without a new plan.
  The altitude is held with MAV_CMD_GUIDED_CHANGE_ALTITUDE (COMMAND_INT, frame
  GLOBAL_RELATIVE_ALT), which Plane accepts in GUIDED only.
- ``px4`` -- PX4 fixed-wing OFFBOARD. SET_POSITION_TARGET_GLOBAL_INT (lat/lon of the planned
  path at least 2·R_min ahead, the configured altitude) streamed at ``stream_hz`` (>= 5 Hz)
  of the vehicles' clock. PX4 refuses OFFBOARD unless setpoints have streamed for a while
  (PX4 docs, "Offboard Mode": "the vehicle must be already receiving a stream of MAVLink
  setpoint messages before this mode can be engaged"), so the switch is requested only after
  ``px4_prestream_s`` (1.5 s) of streaming, and again at most once a HEARTBEAT period until
  the switch shows; a stream slower than 2 Hz makes PX4 leave OFFBOARD.
- ``position`` -- for autopilots that refuse attitude targets: MAV_CMD_DO_REPOSITION
  (COMMAND_INT) to the point of the planned path at least 2·R_min ahead. A nearer point lies
  inside the waypoint acceptance radius, and the aircraft would loiter at once. The altitude
  rides in the same command; a SET_POSITION_TARGET_GLOBAL_INT with the altitude alone (Plane
  uses only its altitude) marks each step for a lockstep simulator.

Every position setpoint of the ``px4`` and ``position`` profiles is checked against the
operating area on its own, whatever the command it comes from: a point outside it, or nearer
its boundary than the envelope's buffer, is moved inside (:meth:`gcs.safety.Geofence.
setpoint_inside`), so that an autopilot flying to it and loitering about it stays inside.

On exit or pause each UAV is put in a safe mode, LOITER by default (:func:`safe_mode`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as dialect

from planner.geodesy import GeodeticOrigin

from .mavlink.commands import command_params
from .resolution import f32, position_to_wire, roll_quaternion
from .safety import Geofence

__all__ = [
    "ARDUPLANE_GUIDED",
    "ARDUPLANE_LOITER",
    "ATTITUDE_ROLL_ONLY",
    "POSITION_ALT_ONLY",
    "POSITION_LATLON_ALT",
    "PX4_HOLD",
    "PX4_OFFBOARD",
    "CommandRequest",
    "GuidanceOutput",
    "Profile",
    "command_message",
    "point_ahead",
    "profile_for",
    "safe_mode",
    "set_mode_request",
]

M = dialect

ATTITUDE_ROLL_ONLY = 0b11000110
"""SET_ATTITUDE_TARGET.type_mask for ArduPlane roll alone (see the module docstring)."""
POSITION_ALT_ONLY = 0b0000_1101_1111_1011
"""SET_POSITION_TARGET_GLOBAL_INT.type_mask: only the altitude (bit 2 clear)."""
POSITION_LATLON_ALT = 0b0000_1101_1111_1000
"""SET_POSITION_TARGET_GLOBAL_INT.type_mask: position (lat, lon, alt) only."""

ARDUPLANE_GUIDED = 15
ARDUPLANE_LOITER = 12
"""ArduPlane ``Mode::Number`` (ArduPlane/mode.h)."""
PX4_MAIN_AUTO, PX4_SUB_LOITER, PX4_MAIN_OFFBOARD = 4, 3, 6
PX4_OFFBOARD = PX4_MAIN_OFFBOARD << 16
PX4_HOLD = (PX4_MAIN_AUTO << 16) | (PX4_SUB_LOITER << 24)
"""PX4 custom_mode: main mode in bits 16-23, sub mode in bits 24-31 (px4_custom_mode.h)."""


class Profile(enum.StrEnum):
    ARDUPILOT = "ardupilot"
    PX4 = "px4"
    POSITION = "position"


def profile_for(configured: str, autopilot: int) -> Profile:
    """The profile to use: the configured one, or for ``auto`` the HEARTBEAT's autopilot.

    ArduPilot (MAV_AUTOPILOT_ARDUPILOTMEGA) gets attitude targets, PX4 OFFBOARD; any other
    autopilot the position mode, which needs only MAV_CMD_DO_REPOSITION.
    """
    if configured != "auto":
        return Profile(configured)
    if autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return Profile.ARDUPILOT
    if autopilot == M.MAV_AUTOPILOT_PX4:
        return Profile.PX4
    return Profile.POSITION


@dataclass(frozen=True, slots=True)
class CommandRequest:
    """A command to send and match to its COMMAND_ACK (the shell runs it with retries).

    Attributes:
        command: MAV_CMD. params: param1.. (7 for COMMAND_LONG, 4 for COMMAND_INT).
        as_int: send as COMMAND_INT with ``frame``, ``x``/``y`` (degE7) and ``z``.
        reason: why, for the log.
    """

    command: int
    params: tuple[float, ...]
    as_int: bool = False
    frame: int = 0
    x: int = 0
    y: int = 0
    z: float = 0.0
    reason: str = ""


def command_message(request: CommandRequest, target_system: int, target_component: int,
                    confirmation: int = 0) -> Any:
    """``request`` as the COMMAND_LONG (or COMMAND_INT) message to ``target_system``'s
    ``target_component``; missing parameters are 0, ``confirmation`` counts the resends
    (MAVLink "Command Protocol"; COMMAND_INT has none)."""
    if request.as_int:
        params = command_params(request.params, 4)
        return M.MAVLink_command_int_message(target_system, target_component, request.frame,
                                             request.command, 0, 0, *params, request.x,
                                             request.y, request.z)
    return M.MAVLink_command_long_message(target_system, target_component, request.command,
                                          confirmation, *command_params(request.params, 7))


def set_mode_request(profile: Profile, custom_mode: int, reason: str) -> CommandRequest:
    """MAV_CMD_DO_SET_MODE: param1 MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 the mode.

    ArduPilot takes its mode number in param2 (GCS_MAVLINK::handle_command_do_set_mode);
    PX4 takes the main mode in param2 and the sub mode in param3 (Commander).
    """
    base = float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if profile is Profile.PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return CommandRequest(int(M.MAV_CMD_DO_SET_MODE), (base, float(main), float(sub)),
                              reason=reason)
    return CommandRequest(int(M.MAV_CMD_DO_SET_MODE), (base, float(custom_mode)), reason=reason)


def safe_mode(profile: Profile) -> int:
    """The mode a UAV is left in on exit or pause: LOITER (PX4: Hold, AUTO.LOITER)."""
    return PX4_HOLD if profile is Profile.PX4 else ARDUPLANE_LOITER


def guidance_mode(profile: Profile) -> int:
    return PX4_OFFBOARD if profile is Profile.PX4 else ARDUPLANE_GUIDED


def point_ahead(
    position: tuple[float, float], path: NDArray[np.float64], distance: float
) -> tuple[float, float]:
    """The first point of ``path`` at least ``distance`` from ``position`` (map frame, m).

    Args:
        position: the UAV's (x, y).
        path: (k, 2+) the planned positions, in order.
        distance: the minimum look-ahead, m (2·R_min for DO_REPOSITION).

    Returns:
        That point; when the whole path is nearer, the path's last direction extended to
        ``distance`` (straight ahead of the UAV without a path).
    """
    p = np.asarray(position, dtype=float)
    pts = np.asarray(path, dtype=float)[:, :2] if len(path) else np.zeros((0, 2))
    if len(pts):
        d = np.hypot(pts[:, 0] - p[0], pts[:, 1] - p[1])
        far = np.nonzero(d >= distance)[0]
        if len(far):
            return float(pts[far[0], 0]), float(pts[far[0], 1])
        direction = pts[-1] - (pts[-2] if len(pts) > 1 else p)
    else:
        direction = np.array([0.0, 1.0])
    norm = float(np.hypot(*direction))
    unit = direction / norm if norm > 0 else np.array([0.0, 1.0])
    end = p + unit * distance
    return float(end[0]), float(end[1])


@dataclass
class GuidanceOutput:
    """The setpoint stream of one vehicle (sans-I/O).

    Args:
        system_id, component_id: the vehicle.
        profile: how to guide it.
        origin: the map's geodetic origin.
        altitude: commanded height above home, m.
        r_min: the UAV's minimum turn radius R_min, m (look-ahead 2·R_min).
        resend_s: re-send the last setpoint after this much vehicles' time without one, s
            (ArduPlane: well inside the 3 s override timeout).
        stream_hz: PX4 setpoint rate on the vehicles' clock, Hz (>= 5).
        px4_prestream_s: stream this long before requesting OFFBOARD, s. PX4 "enables
            offboard control only after receiving the signal for more than a second" (PX4
            docs, "Offboard Mode"); half a second more keeps a request sent after 1 s of the
            vehicles' clock, which reaches PX4 late by the link's latency, from being refused.
        px4_mode_retry_s: ask for OFFBOARD again only this long after the last request, s
            (a HEARTBEAT period: the accepted switch shows in the next HEARTBEAT).
        fence: the operating area every position setpoint is kept inside (None: unchecked).
        dt: the planner's ΔT, s. ArduPlane's bank is re-sent (``hold``, ``keepalive``) only
            over the horizon of the plan that chose it (its path's steps · ΔT), the stretch
            the envelope checked; later, only the altitude-only marker goes, so ArduPlane
            drops the roll override 3 s on and flies to its GUIDED point (where it entered
            GUIDED, inside the fence) instead of circling on an old bank for ever.
        setpoint_moved: the last plan's position setpoint was moved inside the area.
    """

    system_id: int
    component_id: int
    profile: Profile
    origin: GeodeticOrigin
    altitude: float
    r_min: float
    resend_s: float = 1.5
    stream_hz: float = 10.0
    px4_prestream_s: float = 1.5
    px4_mode_retry_s: float = 1.0
    fence: Geofence | None = None
    dt: float = 1.0
    setpoint_moved: bool = False
    _bank: float | None = None
    _bank_until: float = math.inf
    _point: tuple[float, float] | None = None
    _sent_t: float = -math.inf
    _sent_ms: int = 0
    _stream_started: float | None = None
    _mode_asked: float | None = None
    _altitude_sent: float | None = field(default=None)

    def plan(
        self, t: float, time_boot_ms: int, *, bank: float, position: tuple[float, float],
        path: NDArray[np.float64],
    ) -> tuple[list[Any], list[CommandRequest]]:
        """This step's setpoint (messages) and commands (to be acknowledged).

        Args:
            t: the step's time on the vehicles' clock, s.
            time_boot_ms: the step's time_boot_ms (a lockstep simulator matches it).
            bank: φ, rad (right turn positive). position: the UAV's (x, y), m.
            path: (k*, 3) the path under ``bank``, map frame, m (the envelope's
                replacement path when it replaced the command).
        """
        self._bank = bank
        self._bank_until = t + len(path) * self.dt
        x, y = point_ahead(position, path, 2.0 * self.r_min)
        self.setpoint_moved = False
        if self.fence is not None and self.profile is not Profile.ARDUPILOT:
            x, y, self.setpoint_moved = self.fence.setpoint_inside(x, y)
        self._point = (x, y)
        self._sent_ms = time_boot_ms
        commands: list[CommandRequest] = []
        if self.profile is Profile.POSITION:
            commands.append(self._reposition(self._point))
        return self._setpoint(t), commands

    def hold(self, t: float, time_boot_ms: int) -> list[Any]:
        """Answer a step without a new plan: the last setpoint again, or the altitude alone."""
        self._sent_ms = time_boot_ms
        if self.profile is not Profile.PX4 and (self._bank is None or self._bank_stale(t)):
            self._sent_t = t
            return [self._altitude_only()]
        return self._setpoint(t)

    def _bank_stale(self, t: float) -> bool:
        """ArduPlane's last bank is past the horizon of the plan that chose it."""
        return self.profile is Profile.ARDUPILOT and t > self._bank_until + 1e-9

    def keepalive(self, t: float) -> list[Any]:
        """Messages due at vehicles' time ``t`` between plans (re-send, PX4 stream)."""
        interval = 1.0 / self.stream_hz if self.profile is Profile.PX4 else self.resend_s
        if t - self._sent_t < interval - 1e-9:
            return []
        if self.profile is not Profile.PX4 and (self._bank is None or self._bank_stale(t)):
            return []
        return self._setpoint(t)

    def mode_request(self, t: float, custom_mode: int) -> CommandRequest | None:
        """The mode change guidance needs now, if any (PX4: only after the pre-stream)."""
        wanted = guidance_mode(self.profile)
        if custom_mode == wanted:
            return None
        if self.profile is Profile.PX4:
            started, asked = self._stream_started, self._mode_asked
            if started is None or t - started < self.px4_prestream_s:
                return None
            # Asked for at every setpoint of the stream until HEARTBEAT (1 Hz) shows the
            # switch, PX4 would get ten DO_SET_MODE a second: once per HEARTBEAT period.
            if asked is not None and 0.0 <= t - asked < self.px4_mode_retry_s:
                return None
            self._mode_asked = t
        return set_mode_request(self.profile, wanted, "guidance")

    def altitude_request(self) -> CommandRequest | None:
        """MAV_CMD_GUIDED_CHANGE_ALTITUDE when the commanded altitude was not yet sent."""
        if self.profile is not Profile.ARDUPILOT or self._altitude_sent == self.altitude:
            return None
        self._altitude_sent = self.altitude
        return CommandRequest(int(M.MAV_CMD_GUIDED_CHANGE_ALTITUDE), (0.0, 0.0, 0.0, 0.0),
                              as_int=True, frame=int(M.MAV_FRAME_GLOBAL_RELATIVE_ALT),
                              z=self.altitude, reason="altitude hold")

    def altitude_lost(self) -> None:
        """The altitude command must be sent again (it failed, or the mode changed)."""
        self._altitude_sent = None

    def _setpoint(self, t: float) -> list[Any]:
        self._sent_t = t
        match self.profile:
            case Profile.ARDUPILOT:
                assert self._bank is not None
                return [M.MAVLink_set_attitude_target_message(
                    self._sent_ms, self.system_id, self.component_id, ATTITUDE_ROLL_ONLY,
                    roll_quaternion(self._bank), 0.0, 0.0, 0.0, 0.0)]
            case Profile.PX4:
                if self._stream_started is None:
                    self._stream_started = t
                if self._point is None:
                    return [self._altitude_only()]
                return [self._position_target(self._point, POSITION_LATLON_ALT)]
            case Profile.POSITION:
                return [self._altitude_only()]
        raise AssertionError(self.profile)

    def _position_target(self, point: tuple[float, float], type_mask: int) -> Any:
        wire = position_to_wire(self.origin, point[0], point[1], self.altitude)
        return M.MAVLink_set_position_target_global_int_message(
            self._sent_ms, self.system_id, self.component_id,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, type_mask, wire.lat_e7, wire.lon_e7,
            f32(self.altitude), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def _altitude_only(self) -> Any:
        return M.MAVLink_set_position_target_global_int_message(
            self._sent_ms, self.system_id, self.component_id,
            M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, POSITION_ALT_ONLY, 0, 0, f32(self.altitude),
            0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def _reposition(self, point: tuple[float, float]) -> CommandRequest:
        wire = position_to_wire(self.origin, point[0], point[1], self.altitude)
        # param1 ground speed (-1: default), param2 flags (0: stay in the current mode),
        # param3 loiter radius (0: WP_LOITER_RAD), param4 yaw (NaN: unchanged).
        return CommandRequest(int(M.MAV_CMD_DO_REPOSITION), (-1.0, 0.0, 0.0, math.nan),
                              as_int=True, frame=int(M.MAV_FRAME_GLOBAL_RELATIVE_ALT),
                              x=wire.lat_e7, y=wire.lon_e7, z=self.altitude,
                              reason="reposition")
