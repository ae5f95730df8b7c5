"""Sans-I/O autopilot of one simulated vehicle: ArduPlane in GUIDED, or PX4 in OFFBOARD.

Messages in, messages out, time passed in. :class:`SimVehicle` owns a
:class:`~sim_bridge.vehicle.FixedWing` and decides, every physics tick, the bank and the
altitude it flies, as the emulated autopilot would. It never touches a socket or a clock;
:mod:`sim_bridge.simulator` feeds it and :mod:`sim_bridge.sim_shell` carries the bytes.

The emulated ArduPlane is 4.5 (see docs/simulator.md for the sources read). Comments cite
the ArduPilot function that each behaviour follows:
``ArduPlane/GCS_Mavlink.cpp`` (Plane's message and command handlers),
``ArduPlane/mode_guided.cpp`` (GUIDED's update loop) and
``libraries/GCS_MAVLink/GCS_Common.cpp`` (the handlers every vehicle shares).

All times are simulated seconds since boot (``t``); ``time_boot_ms`` is ``t`` in ms.
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Collection
from dataclasses import dataclass, field, replace
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as dialect

from planner.geodesy import GeodeticOrigin

from .vehicle import FixedWing

__all__ = [
    "ARDUPLANE_VERSION",
    "PLANE_MODES",
    "PX4_MODES",
    "Autopilot",
    "SimVehicle",
    "StreamRates",
    "centidegrees",
    "euler_from_quaternion",
    "px4_custom_mode",
    "roll_from_attitude_target",
]

M = dialect

ARDUPLANE_VERSION = (4, 5, 7)
"""The ArduPlane release whose MAVLink behaviour is emulated (reported in AUTOPILOT_VERSION)."""
PX4_VERSION = (1, 15, 4)

MAGIC_FORCE_DISARM = 21196.0
"""param2 of COMPONENT_ARM_DISARM that forces a disarm in flight (GCS_Common.cpp)."""

OVERRIDE_TIMEOUT_S = 3.0
"""ModeGuided::update(): a forced roll/pitch/throttle is used for 3000 ms after its message."""

PLANE_MODES: dict[int, str] = {
    0: "MANUAL", 1: "CIRCLE", 2: "STABILIZE", 3: "TRAINING", 4: "ACRO", 5: "FBWA",
    6: "FBWB", 7: "CRUISE", 8: "AUTOTUNE", 10: "AUTO", 11: "RTL", 12: "LOITER",
    13: "TAKEOFF", 14: "AVOID_ADSB", 15: "GUIDED", 16: "INITIALISING", 17: "QSTABILIZE",
    18: "QHOVER", 19: "QLOITER", 20: "QLAND", 21: "QRTL", 22: "QAUTOTUNE", 23: "QACRO",
    24: "THERMAL", 25: "LOITER_ALT_QLAND",
}  # fmt: skip
"""Plane's mode numbers (ArduPlane/mode.h ``Mode::Number``)."""
_PLANE_SETTABLE = frozenset({0, 1, 2, 3, 4, 5, 6, 7, 8, 10, 11, 12, 13, 15})
"""Modes a GCS can enter on a plane without a quadplane, soaring or ADS-B avoidance
(Plane::set_mode refuses Q modes without Q_ENABLE, THERMAL without SOAR_ENABLE, and
AVOID_ADSB and INITIALISING are entered only by the vehicle itself)."""
GUIDED, LOITER, RTL, AUTO, CIRCLE = 15, 12, 11, 10, 1
_PLANE_GUIDED_FLAG = frozenset({AUTO, RTL, LOITER, 24, 14, GUIDED, CIRCLE, 13})
"""GCS_MAVLINK_Plane::base_mode(): AUTO, RTL, LOITER, THERMAL, AVOID_ADSB, GUIDED, CIRCLE and
TAKEOFF report MAV_MODE_FLAG_GUIDED_ENABLED."""


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's custom_mode: main mode in bits 16-23, sub mode in bits 24-31 (px4_custom_mode.h)."""
    return (main << 16) | (sub << 24)


PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 4, 6
PX4_SUB_LOITER, PX4_SUB_MISSION, PX4_SUB_RTL = 3, 4, 5
PX4_MODES: dict[int, str] = {
    px4_custom_mode(1): "MANUAL", px4_custom_mode(2): "ALTCTL", px4_custom_mode(3): "POSCTL",
    px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER): "AUTO.LOITER",
    px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_MISSION): "AUTO.MISSION",
    px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_RTL): "AUTO.RTL",
    px4_custom_mode(5): "ACRO", px4_custom_mode(PX4_MAIN_OFFBOARD): "OFFBOARD",
    px4_custom_mode(7): "STABILIZED",
}  # fmt: skip
PX4_HOLD = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_LOITER)
PX4_OFFBOARD = px4_custom_mode(PX4_MAIN_OFFBOARD)
PX4_OFFBOARD_MIN_STREAM_S = 1.0
"""A switch to OFFBOARD needs setpoints streaming for at least this long."""
PX4_OFFBOARD_LOSS_S = 0.5
"""Setpoints must come faster than 2 Hz; a longer gap is offboard loss (failsafe: Hold)."""



def _flyable(alt: float) -> float | None:
    """An altitude target above home a vehicle of this model can fly to, m, or None.

    A target that is not a finite number, or not above home, is refused (DENIED, or the
    setpoint's altitude ignored): the model has no terrain to fly into, and one NaN from
    any ground station on an unsigned output once ended the whole simulator.
    """
    return alt if math.isfinite(alt) and alt > 0.0 else None

class Autopilot(enum.StrEnum):
    ARDUPILOT = "ardupilot"
    PX4 = "px4"


_STREAMABLE = {
    "HEARTBEAT": M.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": M.MAVLINK_MSG_ID_SYS_STATUS,
    "SYSTEM_TIME": M.MAVLINK_MSG_ID_SYSTEM_TIME,
    "GPS_RAW_INT": M.MAVLINK_MSG_ID_GPS_RAW_INT,
    "ATTITUDE": M.MAVLINK_MSG_ID_ATTITUDE,
    "EXTENDED_SYS_STATE": M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "GLOBAL_POSITION_INT": M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "VFR_HUD": M.MAVLINK_MSG_ID_VFR_HUD,
    "HOME_POSITION": M.MAVLINK_MSG_ID_HOME_POSITION,
    "GIMBAL_DEVICE_ATTITUDE_STATUS": M.MAVLINK_MSG_ID_GIMBAL_DEVICE_ATTITUDE_STATUS,
}
_NAME_OF_ID = {v: k for k, v in _STREAMABLE.items()}
_REQUESTABLE = {**_NAME_OF_ID, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: "AUTOPILOT_VERSION"}

_LOCATION_COMMANDS = frozenset({
    M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_SET_ROI, M.MAV_CMD_DO_SET_ROI_LOCATION,
    M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_EXTERNAL_POSITION_ESTIMATE})
"""GCS_MAVLINK::command_long_stores_location(): param5/param6 are a latitude/longitude."""
_COMMAND_LONG_FRAMES = {
    M.MAV_CMD_DO_SET_ROI: M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    M.MAV_CMD_DO_SET_ROI_LOCATION: M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    M.MAV_CMD_DO_SET_HOME: M.MAV_FRAME_GLOBAL,
}
"""GCS_MAVLINK::mav_frame_for_command_long(): the frame assumed for a location."""
_LOCATION_FRAMES = frozenset({
    M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
    M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT})
"""GCS_MAVLINK::mavlink_coordinate_frame_to_location_alt_frame(): frames with a Location."""
LOCATION_ALT_MAX_M = 83000.0
"""AP_Common/Location.h: the largest |altitude| a Location holds (int32 cm, margin)."""

# MAVLink FTP (FILE_TRANSFER_PROTOCOL payload) opcodes and error codes, MAVLink FTP spec.
_FTP_PAYLOAD_LEN = 251
_FTP_ACK, _FTP_NAK = 128, 129
_FTP_RESET_SESSIONS = 2
_FTP_FAIL, _FTP_INVALID_SESSION, _FTP_UNKNOWN_COMMAND, _FTP_FILE_NOT_FOUND = 1, 4, 7, 10
_FTP_ERROR_OF = {
    1: _FTP_INVALID_SESSION,  # TerminateSession
    3: _FTP_FILE_NOT_FOUND,  # ListDirectory
    4: _FTP_FILE_NOT_FOUND,  # OpenFileRO
    5: _FTP_INVALID_SESSION,  # ReadFile
    6: _FTP_FAIL,  # CreateFile
    7: _FTP_INVALID_SESSION,  # WriteFile
    8: _FTP_FILE_NOT_FOUND,  # RemoveFile
    9: _FTP_FAIL,  # CreateDirectory
    10: _FTP_FILE_NOT_FOUND,  # RemoveDirectory
    11: _FTP_FAIL,  # OpenFileWO
    12: _FTP_FILE_NOT_FOUND,  # TruncateFile
    13: _FTP_FILE_NOT_FOUND,  # Rename
    14: _FTP_FILE_NOT_FOUND,  # CalcFileCRC32
    15: _FTP_INVALID_SESSION,  # BurstReadFile
}

# REQUEST_DATA_STREAM groups (GCS_Common.cpp handle_request_data_stream / SRn_ parameters).
_DATA_STREAMS: dict[int, tuple[str, ...]] = {
    M.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    M.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT",),
    M.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    M.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    M.MAV_DATA_STREAM_EXTRA3: ("SYSTEM_TIME", "GIMBAL_DEVICE_ATTITUDE_STATUS"),
}
_ROI_COMMANDS = frozenset({M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_DO_SET_ROI_NONE})
GIMBAL_DEVICE_ID = 1
"""The camera's gimbal: AP_Mount instance 0, reported as gimbal_device_id 1 (_instance + 1)."""


@dataclass(frozen=True, kw_only=True)
class StreamRates:
    """Default telemetry rates, Hz (0 disables); ArduPlane-like SRn_ stream rates."""

    HEARTBEAT: float = 1.0
    SYS_STATUS: float = 1.0
    SYSTEM_TIME: float = 1.0
    GPS_RAW_INT: float = 2.0
    ATTITUDE: float = 4.0
    GLOBAL_POSITION_INT: float = 4.0
    VFR_HUD: float = 2.0
    HOME_POSITION: float = 0.2
    EXTENDED_SYS_STATE: float = 1.0
    GIMBAL_DEVICE_ATTITUDE_STATUS: float = 1.0  # the camera mount (SR_EXTRA3's rate)

    def intervals(self) -> dict[str, float]:
        """Message name -> interval, s (inf when disabled)."""
        out = {}
        for name in _STREAMABLE:
            hz = float(getattr(self, name))
            out[name] = 1.0 / hz if hz > 0 else math.inf
        return out


def _f32(x: float) -> float:
    """x rounded to float32, as a C float field holds it."""
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


def euler_from_quaternion(q: Any) -> tuple[float, float, float]:
    """(roll, pitch, yaw), rad, from q = (w, x, y, z), as ArduPilot's Quaternion::to_euler.

    Args:
        q: SET_ATTITUDE_TARGET.q (four floats, w first).

    Returns:
        (roll, pitch, yaw), rad; pitch is clamped to ±π/2.
    """
    w, x, y, z = (float(v) for v in q)
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def _quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    """(w, x, y, z) of the ZYX Euler angles, rad (Quaternion::from_euler)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def centidegrees(angle: float) -> int:
    """``degrees(a) * 100.0f`` stored in an int32 (C truncation toward zero), as Plane stores
    ``guided_state.forced_rpy_cd``.

    Args:
        angle: rad.

    Returns:
        centidegrees, truncated toward zero.
    """
    return int(_f32(math.degrees(angle) * 100.0))


def roll_from_attitude_target(q: Any) -> float:
    """The bank ArduPlane flies for a SET_ATTITUDE_TARGET whose type_mask selects the roll.

    GCS_MAVLINK_Plane::handleMessage(SET_ATTITUDE_TARGET) stores
    ``degrees(q.get_euler_roll()) * 100.0f`` in an int32; ModeGuided::update() flies that
    ``nav_roll_cd`` (then constrained to ROLL_LIMIT_DEG by the airframe).

    Args:
        q: SET_ATTITUDE_TARGET.q (w, x, y, z), as carried on the wire (float32).

    Returns:
        roll, rad, at Plane's centidegree resolution.
    """
    return math.radians(centidegrees(euler_from_quaternion(q)[0]) / 100.0)


@dataclass
class _Param:
    value: float
    ptype: int = M.MAV_PARAM_TYPE_REAL32


@dataclass
class _Guidance:
    """The GUIDED (or OFFBOARD) state: Plane's ``guided_state`` plus the guided waypoint."""

    forced_roll_cd: int = 0
    forced_pitch_cd: int = 0
    forced_throttle: float = 0.0
    roll_t: float | None = None
    pitch_t: float | None = None
    throttle_t: float | None = None
    heading: float | None = None  # rad, from north
    heading_accel: float = 0.05  # m/s², MAV_CMD_GUIDED_CHANGE_HEADING param3
    wp_xy: tuple[float, float] = (0.0, 0.0)
    wp_radius: float | None = None  # None: WP_LOITER_RAD
    wp_ccw: bool = False
    alt: float = 100.0  # target height above home, m
    alt_rate: float | None = None  # m/s, None: TECS climb limit


@dataclass
class _Offboard:
    """PX4 offboard setpoint stream state."""

    first_t: float | None = None
    last_t: float | None = None
    roll: float | None = None  # from SET_ATTITUDE_TARGET q
    target_xy: tuple[float, float] | None = None
    alt: float | None = None


@dataclass
class _Intervals:
    interval: dict[str, float] = field(default_factory=dict)
    next_t: dict[str, float] = field(default_factory=dict)


class SimVehicle:
    """One simulated vehicle's autopilot and its MAVLink protocol.

    Args:
        system_id: MAVLink system id (1..N); the component id is 1 (MAV_COMP_ID_AUTOPILOT1).
        airframe: the flight model; it starts airborne at its state's altitude.
        origin: the map's geodetic origin; home is the origin, so z = relative_alt.
        autopilot: which autopilot's protocol and modes to emulate.
        rates: default telemetry rates.
        boot_unix_us: Unix time of boot, µs (SYSTEM_TIME's ``time_unix_usec`` base).
        loiter_xy: the point the vehicle loiters about at start, map frame, m.
        lockstep: GLOBAL_POSITION_INT and ATTITUDE are sent by the simulator once per step
            (the lockstep handshake) instead of as periodic streams.
        offboard_loss_s: PX4: a setpoint gap longer than this is offboard loss, s
            (``PX4_OFFBOARD_LOSS_S``; the lockstep simulator lengthens it by one step).
        channels: the MAVLink channels (the simulator's outputs) that carry this vehicle.
            Each has its own stream rates, as ArduPilot keeps them per channel (each
            GCS_MAVLINK's stream rates and SRn_ parameters; MAV_CMD_SET_MESSAGE_INTERVAL
            and REQUEST_DATA_STREAM change only the channel they came in on), so an observer
            on one output cannot change what another receives.
    """

    def __init__(
        self,
        *,
        system_id: int,
        airframe: FixedWing,
        origin: GeodeticOrigin,
        autopilot: Autopilot = Autopilot.ARDUPILOT,
        rates: StreamRates | None = None,
        boot_unix_us: int = 0,
        loiter_xy: tuple[float, float] | None = None,
        lockstep: bool = False,
        offboard_loss_s: float = PX4_OFFBOARD_LOSS_S,
        channels: Collection[int] = (0,),
    ) -> None:
        self.system_id = system_id
        self.component_id = int(M.MAV_COMP_ID_AUTOPILOT1)
        self.airframe = airframe
        self.origin = origin
        self.autopilot = autopilot
        self.boot_unix_us = boot_unix_us
        self.armed = True
        self.landed = False
        s = airframe.state
        self.loiter_xy = loiter_xy if loiter_xy is not None else (s.x, s.y)
        self.guided = _Guidance(alt=s.z)
        self.offboard = _Offboard()
        self.last_setpoint_ms: int | None = None
        """time_boot_ms of the newest SET_ATTITUDE_TARGET / SET_POSITION_TARGET_GLOBAL_INT."""
        self.roi: tuple[float, float, float] | None = None
        """The camera mount's region of interest (MAV_CMD_DO_SET_ROI_LOCATION): map frame x,
        y and height above home, m; None: the mount's default, straight down."""
        self.throttle = 50.0
        self._queued: list[Any] = []
        self._lockstep = lockstep
        self.offboard_loss_s = offboard_loss_s
        intervals = (rates or StreamRates()).intervals()
        self._streams = {channel: _Intervals() for channel in channels}
        for channel in self._streams:
            for name, dt in intervals.items():
                self._set_interval(name, dt, t=0.0, channel=channel)
        self._defaults = dict(intervals)
        p = airframe.params
        self.params: dict[str, _Param] = {
            "SYSID_THISMAV": _Param(float(system_id), M.MAV_PARAM_TYPE_INT16),
            "ROLL_LIMIT_DEG": _Param(p.bank_limit_deg),
            "AIRSPEED_CRUISE": _Param(p.airspeed),
            "WP_LOITER_RAD": _Param(p.loiter_radius, M.MAV_PARAM_TYPE_INT16),
            "RTL_RADIUS": _Param(0.0, M.MAV_PARAM_TYPE_INT16),
            "RTL_ALTITUDE": _Param(100.0),
            "TECS_CLMB_MAX": _Param(p.climb_rate),
            "TECS_SINK_MAX": _Param(p.climb_rate),
        }
        if autopilot is Autopilot.PX4:
            self.custom_mode = PX4_HOLD
        else:
            self.custom_mode = LOITER

    # -- state -----------------------------------------------------------------------------

    @property
    def mode_name(self) -> str:
        names = PX4_MODES if self.autopilot is Autopilot.PX4 else PLANE_MODES
        return names.get(self.custom_mode, str(self.custom_mode))

    @property
    def holds_lockstep(self) -> bool:
        """True in GUIDED (ArduPilot) or OFFBOARD (PX4): the lockstep clock waits for us.
        A disarmed vehicle (gliding down, or on the ground) holds no one: nothing it is
        sent changes its flight."""
        if not self.armed or self.landed:
            return False
        if self.autopilot is Autopilot.PX4:
            return self.custom_mode == PX4_OFFBOARD
        return self.custom_mode == GUIDED

    def boresight(self) -> tuple[float, float, float]:
        """The camera's line of sight, a unit vector in the map frame (x east, y north, z up).

        With a region of interest, the mount points at it (AP_Mount GPS_POINT: the angles to
        the ROI, applied at once: the model has no gimbal slew); without one, straight down,
        the mount's neutral with MNTx_NEUTRAL_P = -90 (a surveillance camera's stowed view,
        and the centre of the paper's all-round camera). A ROI at the camera itself gives no
        direction: straight down too.
        """
        if self.roi is not None:
            s = self.airframe.state
            d = (self.roi[0] - s.x, self.roi[1] - s.y, self.roi[2] - s.z)
            norm = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            if norm > 1e-6:
                return d[0] / norm, d[1] / norm, d[2] / norm
        return 0.0, 0.0, -1.0

    def _set_roi(self, msg: Any) -> int:
        """MAV_CMD_DO_SET_ROI_LOCATION and MAV_CMD_DO_SET_ROI_NONE (COMMAND_INT, or a
        COMMAND_LONG converted), as GCS_MAVLINK::handle_command_do_set_roi_location().

        param1 is the gimbal device id: infinite is DENIED; 0 or NaN is every mount, 1 ours;
        any other names no gimbal of this vehicle: FAILED. ROI_LOCATION: lat/lon out of
        range, a frame without a Location, or z NaN or beyond LOCATION_ALT_MAX_M is DENIED
        (location_from_command_t); a location with lat, lon and alt all 0 is no location
        (Location::initialised()) and clears the ROI, as ROI_NONE does (clear_roi_target():
        the mount back to its default mode). ArduPlane takes z by the frame (GLOBAL above
        mean sea level; relative and terrain frames above home, the terrain flat at home's
        height). PX4's navigator takes param7 as the altitude above mean sea level whatever
        the frame, and does not check lat/lon; the simulated PX4 denies what ArduPilot
        denies (a NaN would otherwise reach the camera model).
        """
        gimbal = float(msg.param1)
        if math.isinf(gimbal):
            return int(M.MAV_RESULT_DENIED)
        if not (math.isnan(gimbal) or gimbal == 0.0 or gimbal == GIMBAL_DEVICE_ID):
            return int(M.MAV_RESULT_FAILED)
        if int(msg.command) == M.MAV_CMD_DO_SET_ROI_NONE:
            self.roi = None
            return int(M.MAV_RESULT_ACCEPTED)
        if not (-900_000_000 <= msg.x <= 900_000_000 and -1_800_000_000 <= msg.y <= 1_800_000_000):
            return int(M.MAV_RESULT_DENIED)
        z = float(msg.z)
        if msg.frame not in _LOCATION_FRAMES or not math.isfinite(z) or abs(z) > LOCATION_ALT_MAX_M:
            return int(M.MAV_RESULT_DENIED)
        if msg.x == 0 and msg.y == 0 and z == 0.0:
            self.roi = None
            return int(M.MAV_RESULT_ACCEPTED)
        amsl = self.autopilot is Autopilot.PX4 or msg.frame in (M.MAV_FRAME_GLOBAL,
                                                                 M.MAV_FRAME_GLOBAL_INT)
        x, y = self._xy_of(msg.x, msg.y)
        self.roi = (x, y, z - self.origin.alt_m if amsl else z)
        return int(M.MAV_RESULT_ACCEPTED)

    def _enter_mode(self, mode: int, t: float) -> None:
        s = self.airframe.state
        if self.autopilot is Autopilot.ARDUPILOT:
            if mode == AUTO:
                # AUTO with only home in the mission ends at once; Plane's
                # exit_mission_callback() then changes to RTL.
                mode = RTL
            if mode == GUIDED and self.custom_mode != GUIDED:
                # ModeGuided::_enter(): the guided target is the current location, radius
                # WP_LOITER_RAD; the altitude is held.
                radius = float(self.params["WP_LOITER_RAD"].value)
                self.guided = _Guidance(wp_xy=(s.x, s.y), alt=s.z, wp_ccw=radius < 0)
            if mode in (LOITER, 13) and self.custom_mode != mode:
                # ModeLoiter::_enter(): loiter at the current location.
                self.loiter_xy = (s.x, s.y)
                self.guided.alt = s.z
            if mode == RTL:
                self.guided.alt = float(self.params["RTL_ALTITUDE"].value)
        else:
            if mode == PX4_HOLD and self.custom_mode != PX4_HOLD:
                self.loiter_xy = (s.x, s.y)
                self.guided.alt = s.z
            if mode == PX4_OFFBOARD:
                self.offboard.alt = self.offboard.alt if self.offboard.alt is not None else s.z
        self.custom_mode = mode

    # -- control: called every physics tick before the airframe advances ------------------

    def control(self, t: float) -> None:
        """Set the airframe's bank and altitude commands for the next physics tick at ``t``."""
        af = self.airframe
        s = af.state
        if self.landed:
            af.set_bank(0.0)
            return
        if not self.armed:
            # Engine off: a glide down, wings level (no flight model beyond that).
            af.set_bank(0.0)
            af.set_altitude(0.0)
            return
        radius = float(self.params["WP_LOITER_RAD"].value)
        if self.autopilot is Autopilot.PX4:
            self._px4_control(t, radius)
            return
        mode = self.custom_mode
        if mode == GUIDED:
            g = self.guided
            if g.roll_t is not None and t - g.roll_t < OVERRIDE_TIMEOUT_S:
                # ModeGuided::update(): nav_roll_cd = forced roll, constrained to the limit.
                af.set_bank(math.radians(g.forced_roll_cd / 100.0))
            elif g.heading is not None:
                # ModeGuided::update(), GUIDED_CHANGE_HEADING: a heading controller whose
                # bank is limited to atan(accel_limit / g) and ROLL_LIMIT_DEG.
                limit = min(math.atan(g.heading_accel / 9.80665), af.params.bank_limit)
                af.set_bank(max(-limit, min(limit, af.heading_bank(g.heading))))
            else:
                # ModeGuided::navigate(): update_loiter() about the guided waypoint.
                r = g.wp_radius if g.wp_radius else abs(radius)
                af.set_bank(af.loiter_bank(*g.wp_xy, r, clockwise=not g.wp_ccw))
            if g.pitch_t is not None and t - g.pitch_t < OVERRIDE_TIMEOUT_S:
                # Forced pitch replaces TECS: climb at v·sin(θ), within the climb limit.
                vz = af.params.airspeed * math.sin(math.radians(g.forced_pitch_cd / 100.0))
                vz = max(-af.params.climb_rate, min(af.params.climb_rate, vz))
                af.set_altitude(s.z + vz / af.params.physics_hz)
            else:
                af.set_altitude(g.alt)
            return
        if mode in (LOITER, 13):
            af.set_bank(af.loiter_bank(*self.loiter_xy, abs(radius), clockwise=radius >= 0))
            af.set_altitude(self.guided.alt)
        elif mode == RTL:
            # RTL loiters about home (the origin) at RTL_RADIUS, or WP_LOITER_RAD when 0.
            rtl_r = float(self.params["RTL_RADIUS"].value) or radius
            af.set_bank(af.loiter_bank(0.0, 0.0, abs(rtl_r), clockwise=rtl_r >= 0))
            af.set_altitude(self.guided.alt)
        elif mode == CIRCLE:
            # ModeCircle: a gentle turn at a third of the roll limit, no fixed centre.
            af.set_bank(af.params.bank_limit / 3.0)
        else:
            # Pilot modes with centred sticks: wings level, height held.
            af.set_bank(0.0)

    def _px4_control(self, t: float, radius: float) -> None:
        af = self.airframe
        ob = self.offboard
        if self.custom_mode == PX4_OFFBOARD:
            if ob.last_t is None or t - ob.last_t > self.offboard_loss_s:
                # Offboard loss (setpoints slower than 2 Hz): failsafe Hold (AUTO.LOITER).
                self._enter_mode(PX4_HOLD, t)
            else:
                if ob.roll is not None:
                    af.set_bank(ob.roll)
                elif ob.target_xy is not None:
                    af.set_bank(af.loiter_bank(*ob.target_xy, abs(radius)))
                if ob.alt is not None:
                    af.set_altitude(ob.alt)
                return
        if self.custom_mode == px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_RTL):
            af.set_bank(af.loiter_bank(0.0, 0.0, abs(radius)))
        else:
            af.set_bank(af.loiter_bank(*self.loiter_xy, abs(radius)))
        af.set_altitude(self.guided.alt)

    def after_advance(self) -> None:
        """Call after the airframe advanced: a glide that reached the ground stops there."""
        s = self.airframe.state
        if not self.armed and s.z <= 0.05:
            self.landed = True

    # -- incoming messages -----------------------------------------------------------------

    def handle(self, msg: Any, *, t: float, channel: int = 0) -> list[Any]:
        """Act on one message addressed to us; return the replies (in order).

        Args:
            msg: a decoded pymavlink message whose target is this vehicle (or broadcast).
            t: simulated time since boot, s.
            channel: the channel it came in on (stream-rate requests change that one).
        """
        match msg.get_type():
            case "COMMAND_LONG":
                return [self._ack(msg, self._command_long(msg, t, channel)),
                        *self._after_command(msg)]
            case "COMMAND_INT":
                return [self._ack(msg, self._command_int(msg, t, channel)),
                        *self._after_command(msg)]
            case "SET_MODE":
                # GCS_MAVLINK::handle_set_mode(): _set_mode_common(), result discarded. 4.5
                # sends no COMMAND_ACK for the message (older releases acked it with
                # command 11); the mode is seen in the next HEARTBEAT.
                self._set_mode(msg.base_mode, msg.custom_mode, 0, t)
            case "SET_ATTITUDE_TARGET":
                self._set_attitude_target(msg, t)
            case "SET_POSITION_TARGET_GLOBAL_INT":
                self._set_position_target_global_int(msg, t)
            case "PARAM_REQUEST_LIST":
                return [self._param_value(i) for i in range(len(self.params))]
            case "PARAM_REQUEST_READ":
                index = self._param_index(msg.param_id, msg.param_index)
                return [] if index is None else [self._param_value(index)]
            case "PARAM_SET":
                return self._param_set(msg)
            case "MISSION_REQUEST_LIST":
                # An empty mission still holds home as item 0 (AP_Mission); fence and
                # rally lists are empty.
                count = 1 if msg.mission_type == M.MAV_MISSION_TYPE_MISSION else 0
                return [M.MAVLink_mission_count_message(
                    msg.get_srcSystem(), msg.get_srcComponent(), count, msg.mission_type)]
            case "MISSION_REQUEST_INT" | "MISSION_REQUEST":
                return [self._mission_item(msg)]
            case "TIMESYNC":
                # GCS_MAVLINK::handle_timesync(): answer a request (tc1 == 0) with our
                # time in ns in tc1 and the request's ts1.
                if msg.tc1 == 0:
                    return [M.MAVLink_timesync_message(int(t * 1e9), msg.ts1)]
            case "REQUEST_DATA_STREAM":
                self._request_data_stream(msg, t, channel)
            case "FILE_TRANSFER_PROTOCOL":
                return [self._ftp_reply(msg)]
        return []

    def _ftp_reply(self, msg: Any) -> Any:
        """MAVLink FTP with no file system: every request answered at once, as a server
        whose storage is empty (MAVLink FTP spec): ResetSessions is ACKed (no session to
        reset); requests that name a path are NAKed FileNotFound, those that write Fail,
        those on a session InvalidSession (none is ever open), any other UnknownCommand.

        The payload: seq_number (uint16), session, opcode, size, req_opcode, burst_complete,
        padding, offset (uint32), data[239]. The reply carries seq_number + 1, the request's
        session and, as req_opcode, its opcode.
        """
        payload = bytes(msg.payload)
        seq, session, opcode = struct.unpack_from("<HBB", payload)
        if opcode == _FTP_RESET_SESSIONS:
            reply_opcode, data = _FTP_ACK, b""
        else:
            reply_opcode, data = _FTP_NAK, bytes((_FTP_ERROR_OF.get(opcode, _FTP_UNKNOWN_COMMAND),))
        head = struct.pack("<HBBBBBBI", (seq + 1) % 65536, session, reply_opcode, len(data),
                           opcode, 0, 0, 0)
        body = (head + data).ljust(_FTP_PAYLOAD_LEN, b"\x00")
        return M.MAVLink_file_transfer_protocol_message(
            0, msg.get_srcSystem(), msg.get_srcComponent(), list(body))

    def _after_command(self, _msg: Any) -> list[Any]:
        """Messages queued by a command, sent after its ACK (GCS_Common's send_message)."""
        out, self._queued = self._queued, []
        return out

    def _ack(self, cmd: Any, result: int) -> Any:
        return M.MAVLink_command_ack_message(
            cmd.command, result, 0, 0, cmd.get_srcSystem(), cmd.get_srcComponent())

    # -- commands --------------------------------------------------------------------------

    def _command_long(self, msg: Any, t: float, channel: int = 0) -> int:
        """COMMAND_LONG: run as COMMAND_INT, as GCS_MAVLINK::try_command_long_as_command_int.

        The frame is MAV_FRAME_GLOBAL_RELATIVE_ALT. A command whose param5/param6 carry a
        location (command_long_stores_location) takes its frame from
        mav_frame_for_command_long (DO_SET_HOME: GLOBAL; DO_SET_ROI, DO_SET_ROI_LOCATION:
        GLOBAL_RELATIVE_ALT) and x, y = param5, param6 · 1e7; one with no frame there
        (DO_REPOSITION, EXTERNAL_POSITION_ESTIMATE) is UNSUPPORTED. Other commands get
        x = (int)param5, y = (int)param6 (NaN: 0), z = param7.
        """
        command = int(msg.command)
        stores_location = command in _LOCATION_COMMANDS
        frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT
        if stores_location:
            if command not in _COMMAND_LONG_FRAMES:
                return int(M.MAV_RESULT_UNSUPPORTED)
            frame = _COMMAND_LONG_FRAMES[command]

        def as_int(v: float) -> int:
            # convert_COMMAND_LONG_loc_param(): float to int32 truncates toward zero.
            if math.isnan(v):
                return 0
            if math.isinf(v):
                return 2**31 - 1 if v > 0 else -(2**31)  # saturated, never a Python error
            return int(v * 1e7) if stores_location else int(v)

        converted = M.MAVLink_command_int_message(
            msg.target_system, msg.target_component, frame, command, 0, 0,
            msg.param1, msg.param2, msg.param3, msg.param4, as_int(msg.param5),
            as_int(msg.param6), msg.param7)
        converted._header = msg._header
        return self._command_int(converted, t, channel)

    def _command_int(self, msg: Any, t: float, channel: int = 0) -> int:
        c = int(msg.command)
        px4 = self.autopilot is Autopilot.PX4
        if c == M.MAV_CMD_DO_SET_MODE:
            # GCS_MAVLINK::handle_command_do_set_mode(): param1 base mode, param2 custom mode.
            return self._set_mode(int(msg.param1), int(msg.param2), int(msg.param3), t)
        if c == M.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_disarm(msg)
        if c in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            if c == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES and msg.param1 != 1.0:
                # handle_command_request_autopilot_capabilities(): param1 must be 1.
                return int(M.MAV_RESULT_FAILED)
            msg_id = (int(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
                      if c == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES else int(msg.param1))
            if msg_id not in _REQUESTABLE:
                # handle_command_request_message(): try_send_message_by_id() failed.
                return int(M.MAV_RESULT_FAILED)
            self._queued.append(self._build(_REQUESTABLE[msg_id], t))
            return int(M.MAV_RESULT_ACCEPTED)
        if c == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(int(msg.param1), float(msg.param2), t, channel)
        if c == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            # handle_command_get_message_interval(): an unknown id is answered with
            # MESSAGE_INTERVAL(id, 0) "not available" and FAILED; a disabled one with -1.
            name = _NAME_OF_ID.get(int(msg.param1))
            if name is None:
                self._queued.append(M.MAVLink_message_interval_message(int(msg.param1), 0))
                return int(M.MAV_RESULT_FAILED)
            dt = self._streams[self._known_channel(channel)].interval[name]
            us = -1 if math.isinf(dt) else round(dt * 1e6)
            self._queued.append(M.MAVLink_message_interval_message(int(msg.param1), us))
            return int(M.MAV_RESULT_ACCEPTED)
        if c in _ROI_COMMANDS:
            # ArduPlane: GCS_MAVLINK::handle_command_int_packet() in any mode; PX4: the
            # navigator's handle_vehicle_command (Commander leaves them to it), any mode.
            return self._set_roi(msg)
        if px4:
            if c == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                self._enter_mode(px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_RTL), t)
                return int(M.MAV_RESULT_ACCEPTED)
            if c == M.MAV_CMD_NAV_LOITER_UNLIM:
                self._enter_mode(PX4_HOLD, t)
                return int(M.MAV_RESULT_ACCEPTED)
            return int(M.MAV_RESULT_UNSUPPORTED)
        # ArduPlane: GCS_MAVLINK_Plane::handle_command_int_packet().
        if c == M.MAV_CMD_DO_REPOSITION:
            return self._do_reposition(msg, t)
        if c == M.MAV_CMD_GUIDED_CHANGE_HEADING:
            return self._guided_change_heading(msg)
        if c == M.MAV_CMD_GUIDED_CHANGE_ALTITUDE:
            return self._guided_change_altitude(msg)
        if c == M.MAV_CMD_NAV_LOITER_UNLIM:
            self._enter_mode(LOITER, t)
            return int(M.MAV_RESULT_ACCEPTED)
        if c == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            self._enter_mode(RTL, t)
            return int(M.MAV_RESULT_ACCEPTED)
        if c == M.MAV_CMD_MISSION_START:
            self._enter_mode(AUTO, t)
            return int(M.MAV_RESULT_ACCEPTED)
        # Anything else falls to GCS_MAVLINK::handle_command_int_packet(), whose default
        # is MAV_RESULT_UNSUPPORTED. (DO_CHANGE_SPEED and GUIDED_CHANGE_SPEED are not
        # emulated: the airspeed of this model is constant.)
        return int(M.MAV_RESULT_UNSUPPORTED)

    def _set_mode(self, base_mode: int, custom_mode: int, sub_mode: int, t: float) -> int:
        """GCS_MAVLINK::_set_mode_common(): only custom modes; a refused mode is FAILED."""
        if not base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return int(M.MAV_RESULT_DENIED)
        if self.autopilot is Autopilot.PX4:
            # PX4 Commander: param2 is the main mode, param3 the sub mode (COMMAND_LONG);
            # SET_MODE carries the packed custom_mode.
            mode = custom_mode if custom_mode > 0xFFFF else px4_custom_mode(custom_mode, sub_mode)
            if mode not in PX4_MODES:
                return int(M.MAV_RESULT_FAILED)
            if mode == PX4_OFFBOARD:
                ob = self.offboard
                streaming = (ob.first_t is not None and ob.last_t is not None
                             and t - ob.last_t <= self.offboard_loss_s
                             and ob.last_t - ob.first_t >= PX4_OFFBOARD_MIN_STREAM_S)
                if not streaming:
                    return int(M.MAV_RESULT_TEMPORARILY_REJECTED)
            self._enter_mode(mode, t)
            return int(M.MAV_RESULT_ACCEPTED)
        if custom_mode not in _PLANE_SETTABLE:
            return int(M.MAV_RESULT_FAILED)
        self._enter_mode(custom_mode, t)
        return int(M.MAV_RESULT_ACCEPTED)

    def _arm_disarm(self, msg: Any) -> int:
        """GCS_MAVLINK::handle_command_component_arm_disarm().

        param1 1 arms (already armed: ACCEPTED); param1 0 disarms, which AP_Arming_Plane
        refuses while flying unless param2 is the magic 21196; anything else UNSUPPORTED.
        """
        if msg.param1 == 1.0:
            if self.landed:
                return int(M.MAV_RESULT_FAILED)  # arming does not relaunch an aircraft
            self.armed = True
            return int(M.MAV_RESULT_ACCEPTED)
        if msg.param1 == 0.0:
            if not self.armed:
                return int(M.MAV_RESULT_ACCEPTED)
            if msg.param2 != MAGIC_FORCE_DISARM and not self.landed:
                return int(M.MAV_RESULT_FAILED)
            self.armed = False
            return int(M.MAV_RESULT_ACCEPTED)
        return int(M.MAV_RESULT_UNSUPPORTED)

    def _xy_of(self, lat_e7: int, lon_e7: int) -> tuple[float, float]:
        x, y, _ = self.origin.to_enu(lat_e7 * 1e-7, lon_e7 * 1e-7, self.origin.alt_m)
        return float(x), float(y)

    def _do_reposition(self, msg: Any, t: float) -> int:
        """GCS_MAVLINK_Plane::handle_command_int_do_reposition().

        DENIED, in this order: lat/lon out of range (check_latlng); no Location from the
        command (location_from_command_t: a frame without one, z NaN or beyond
        LOCATION_ALT_MAX_M); a location Location::sanitize() would change (lat = lon = 0,
        or altitude 0 in a relative or terrain frame). Then accepted in GUIDED, or in any
        mode with MAV_DO_REPOSITION_FLAGS_CHANGE_MODE in param2 (the vehicle enters
        GUIDED); otherwise FAILED. The vehicle flies to the point and loiters there:
        radius param3 when positive (set_radius_and_direction; otherwise the radius stays
        as it was, WP_LOITER_RAD after entering GUIDED), counter-clockwise when param4 is
        non-zero or WP_LOITER_RAD is negative (set_guided_WP).
        """
        if not (-900_000_000 <= msg.x <= 900_000_000 and -1_800_000_000 <= msg.y <= 1_800_000_000):
            return int(M.MAV_RESULT_DENIED)
        if (msg.frame not in _LOCATION_FRAMES or math.isnan(msg.z)
                or abs(msg.z) > LOCATION_ALT_MAX_M):
            return int(M.MAV_RESULT_DENIED)
        relative = msg.frame not in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
        if (msg.x == 0 and msg.y == 0) or (relative and int(msg.z * 100) == 0):
            return int(M.MAV_RESULT_DENIED)
        change_mode = int(msg.param2) & M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if not change_mode and self.custom_mode != GUIDED:
            return int(M.MAV_RESULT_FAILED)
        self._enter_mode(GUIDED, t)
        g = self.guided
        g.wp_xy = self._xy_of(msg.x, msg.y)
        loiter_rad = float(self.params["WP_LOITER_RAD"].value)
        g.wp_ccw = not (math.isnan(msg.param4) or msg.param4 == 0.0) or loiter_rad < 0
        if not math.isnan(msg.param3) and msg.param3 > 0:
            g.wp_radius = float(msg.param3)
        # Relative and terrain frames are above home (the terrain is flat at home's height).
        g.alt = float(msg.z) - (0.0 if relative else self.origin.alt_m)
        g.heading = None
        g.roll_t = g.pitch_t = None
        return int(M.MAV_RESULT_ACCEPTED)

    def _guided_change_heading(self, msg: Any) -> int:
        """handle_command_int_guided_slew_commands(), MAV_CMD_GUIDED_CHANGE_HEADING.

        Outside GUIDED: FAILED. param2 outside [0, 360): DENIED. param1 must be
        HEADING_TYPE_COURSE_OVER_GROUND (0) or HEADING_TYPE_HEADING (1), else DENIED.
        param3 is the lateral acceleration limit, at least 0.05 m/s².
        """
        if self.custom_mode != GUIDED:
            return int(M.MAV_RESULT_FAILED)
        if not 0.0 <= msg.param2 < 360.0:
            return int(M.MAV_RESULT_DENIED)
        if int(msg.param1) not in (0, 1):
            return int(M.MAV_RESULT_DENIED)
        # With constant airspeed and no wind, course over ground and heading coincide.
        self.guided.heading = math.radians(msg.param2)
        self.guided.heading_accel = max(float(msg.param3), 0.05)
        return int(M.MAV_RESULT_ACCEPTED)

    def _guided_change_altitude(self, msg: Any) -> int:
        """handle_command_int_guided_slew_commands(), MAV_CMD_GUIDED_CHANGE_ALTITUDE.

        Outside GUIDED: FAILED. z of -1 or 0: DENIED. Frames GLOBAL_RELATIVE_ALT (z above
        home) and GLOBAL (z above mean sea level) are accepted, any other is DENIED.
        param3 is the climb rate, 0 for the fastest.
        """
        if self.custom_mode != GUIDED:
            return int(M.MAV_RESULT_FAILED)
        if msg.z in (-1.0, 0.0):
            return int(M.MAV_RESULT_DENIED)
        if msg.frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT:
            alt = _flyable(float(msg.z))
        elif msg.frame == M.MAV_FRAME_GLOBAL:
            alt = _flyable(float(msg.z) - self.origin.alt_m)
        else:
            return int(M.MAV_RESULT_DENIED)
        if alt is None:
            return int(M.MAV_RESULT_DENIED)
        self.guided.alt = alt
        return int(M.MAV_RESULT_ACCEPTED)

    def _set_message_interval(self, msg_id: int, interval_us: float, t: float,
                              channel: int = 0) -> int:
        """GCS_MAVLINK::set_message_interval(): param2 as int32 µs; -1 off, 0 default.

        A message id with no ap_message (here: one the simulator does not stream) is
        DENIED. Other intervals below 1000 µs, negative ones included, become 1 ms (as fast
        as the loop runs); above 60 s, 60 s.
        """
        name = _NAME_OF_ID.get(msg_id)
        if name is None:
            return int(M.MAV_RESULT_DENIED)
        us = int(interval_us) if math.isfinite(interval_us) else 0
        if us == -1:
            dt = math.inf
        elif us == 0:
            dt = self._defaults[name]
        else:
            dt = min(max(us // 1000, 1), 60_000) * 1e-3
        self._set_interval(name, dt, t=t, channel=channel)
        return int(M.MAV_RESULT_ACCEPTED)

    def _request_data_stream(self, msg: Any, t: float, channel: int = 0) -> None:
        """REQUEST_DATA_STREAM (deprecated, still used by MAVProxy): a group's rate, Hz, on
        the channel it came in on (GCS_MAVLINK::handle_request_data_stream sets that
        channel's stream rate)."""
        groups = _DATA_STREAMS if msg.req_stream_id == M.MAV_DATA_STREAM_ALL else {
            msg.req_stream_id: _DATA_STREAMS.get(msg.req_stream_id, ())}
        for names in groups.values():
            for name in names:
                on = msg.start_stop and msg.req_message_rate > 0
                self._set_interval(name, 1.0 / msg.req_message_rate if on else math.inf, t=t,
                                   channel=channel)

    @property
    def channels(self) -> list[int]:
        """The channels that carry this vehicle."""
        return list(self._streams)

    def _known_channel(self, channel: int) -> int:
        """``channel`` if it carries this vehicle, else the first that does (a request
        heard on a channel the vehicle is not on has nowhere else to apply)."""
        return channel if channel in self._streams else next(iter(self._streams))

    def _set_interval(self, name: str, dt: float, *, t: float, channel: int = 0) -> None:
        streams = self._streams[self._known_channel(channel)]
        streams.interval[name] = dt
        streams.next_t[name] = t

    # -- setpoints ---------------------------------------------------------------------------

    def _set_attitude_target(self, msg: Any, t: float) -> None:
        """SET_ATTITUDE_TARGET, decoded as GCS_MAVLINK_Plane::handleMessage() does.

        Only in GUIDED. type_mask is inverted (``^ 0xFF``): with the attitude-ignore bit
        (128) clear, roll, pitch and yaw all come from q; with it set, a clear rate-ignore
        bit (1 roll, 2 pitch, 4 yaw) selects that axis from q. Body rates are never read.
        A clear throttle-ignore bit (64) forces throttle = thrust·100. Angles are stored in
        int32 centidegrees.
        """
        if self.autopilot is Autopilot.PX4:
            self._px4_setpoint(msg, t)
            if not msg.type_mask & M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
                self.offboard.roll = euler_from_quaternion(msg.q)[0]
                self.offboard.target_xy = None
            return
        if self.custom_mode != GUIDED:
            return
        self.last_setpoint_ms = int(msg.time_boot_ms)
        inv = (msg.type_mask ^ 0xFF) & 0xFF
        attitude_mask = inv & 0b10000111
        roll, pitch, _yaw = euler_from_quaternion(msg.q)
        g = self.guided
        if attitude_mask & 0b10000001 or attitude_mask == 0b10000000:
            g.forced_roll_cd = centidegrees(roll)
            g.roll_t = t
        if attitude_mask & 0b10000010 or attitude_mask == 0b10000000:
            g.forced_pitch_cd = centidegrees(pitch)
            g.pitch_t = t
        # Forced yaw only feeds Plane's rudder; a coordinated-turn model has none.
        if inv & 0b01000000:
            g.forced_throttle = _f32(float(msg.thrust) * 100.0)
            g.throttle_t = t
            self.throttle = g.forced_throttle

    def _set_position_target_global_int(self, msg: Any, t: float) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT, as GCS_MAVLINK_Plane::handleMessage() does.

        Only in GUIDED, and only the altitude: Plane ignores lat_int and lon_int. The
        altitude is used when ``type_mask & 0b1111111111111011`` is non-zero (Plane's test,
        quirk included); frames GLOBAL and GLOBAL_INT are above mean sea level,
        GLOBAL_RELATIVE_ALT_INT and GLOBAL_TERRAIN_ALT_INT above home (the terrain here is
        flat at home's height); Plane's switch has no case for the other frames.
        """
        if self.autopilot is Autopilot.PX4:
            self._px4_setpoint(msg, t)
            ob = self.offboard
            ob.roll = None
            if not msg.type_mask & 0b111:
                ob.target_xy = self._xy_of(msg.lat_int, msg.lon_int)
            if not msg.type_mask & 0b100:
                alt = self._alt_of(msg)
                ob.alt = _flyable(alt) if alt is not None else None
            return
        if self.custom_mode != GUIDED:
            return
        self.last_setpoint_ms = int(msg.time_boot_ms)
        if msg.type_mask & 0b1111111111111011:
            f = msg.coordinate_frame
            if f in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
                alt = _flyable(float(msg.alt) - self.origin.alt_m)
            elif f in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
                alt = _flyable(float(msg.alt))
            else:
                alt = None
            if alt is not None:
                self.guided.alt = alt
            # Any other frame, GLOBAL_RELATIVE_ALT (3) and GLOBAL_TERRAIN_ALT (10) included:
            # "Invalid coord frame in SET_POSTION_TARGET_GLOBAL_INT", nothing changes.

    def _alt_of(self, msg: Any) -> float | None:
        """PX4: the setpoint's altitude above home, m (None: a frame without one)."""
        f = msg.coordinate_frame
        if f in (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT):
            return float(msg.alt) - self.origin.alt_m
        if f in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                 M.MAV_FRAME_GLOBAL_TERRAIN_ALT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT):
            return float(msg.alt)
        return None  # "Invalid coord frame in SET_POSTION_TARGET_GLOBAL_INT"

    def _px4_setpoint(self, msg: Any, t: float) -> None:
        """PX4 counts any setpoint as offboard proof of life, in any mode."""
        ob = self.offboard
        if ob.last_t is None or t - ob.last_t > self.offboard_loss_s:
            ob.first_t = t
        ob.last_t = t
        self.last_setpoint_ms = int(msg.time_boot_ms)

    # -- parameters and mission ------------------------------------------------------------

    def _param_index(self, param_id: str, index: int) -> int | None:
        names = list(self.params)
        if index >= 0:
            return index if index < len(names) else None
        name = param_id.rstrip("\x00")
        return names.index(name) if name in self.params else None

    def _param_value(self, index: int) -> Any:
        name = list(self.params)[index]
        p = self.params[name]
        return M.MAVLink_param_value_message(
            name.encode(), p.value, p.ptype, len(self.params), index)

    def _param_set(self, msg: Any) -> list[Any]:
        """PARAM_SET: store, apply to the model where it maps, echo PARAM_VALUE."""
        name = msg.param_id.rstrip("\x00")
        if name not in self.params or name == "SYSID_THISMAV":
            return []  # AP ignores unknown names; the sysid is fixed by the simulator
        value = float(msg.param_value)
        self.params[name].value = value
        af = self.airframe
        match name:
            case "ROLL_LIMIT_DEG":
                af.params = replace(af.params, bank_limit_deg=value)
            case "AIRSPEED_CRUISE":
                af.params = replace(af.params, airspeed=value)
            case "WP_LOITER_RAD":
                af.params = replace(af.params, loiter_radius=abs(value))
            case "TECS_CLMB_MAX":
                af.params = replace(af.params, climb_rate=value)
        index = list(self.params).index(name)
        return [self._param_value(index)]

    def _mission_item(self, msg: Any) -> Any:
        if msg.seq != 0 or msg.mission_type != M.MAV_MISSION_TYPE_MISSION:
            return M.MAVLink_mission_ack_message(
                msg.get_srcSystem(), msg.get_srcComponent(), M.MAV_MISSION_INVALID_SEQUENCE,
                msg.mission_type)
        lat, lon = self.origin.lat_deg, self.origin.lon_deg
        common = (msg.get_srcSystem(), msg.get_srcComponent(), 0, M.MAV_FRAME_GLOBAL,
                  M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0)
        if msg.get_type() == "MISSION_REQUEST_INT":
            return M.MAVLink_mission_item_int_message(
                *common, round(lat * 1e7), round(lon * 1e7), float(self.origin.alt_m),
                msg.mission_type)
        return M.MAVLink_mission_item_message(
            *common, float(lat), float(lon), float(self.origin.alt_m), msg.mission_type)

    # -- outgoing telemetry -------------------------------------------------------------------

    def telemetry_due(self, t: float) -> list[tuple[int, Any]]:
        """The periodic messages due at ``t`` on each channel, as ``(channel, message)``
        (at most one of each per channel per call; a message due on several channels is
        built once)."""
        out = []
        built: dict[str, Any] = {}
        for channel, st in self._streams.items():
            for name, dt in st.interval.items():
                if math.isinf(dt) or t + 1e-9 < st.next_t[name]:
                    continue
                if self._lockstep and name in ("GLOBAL_POSITION_INT", "ATTITUDE"):
                    continue
                # Next due time on the stream's own grid, never bunching after a stall.
                st.next_t[name] = max(st.next_t[name] + dt, t + 0.5 * dt)
                if name not in built:
                    built[name] = self._build(name, t)
                out.append((channel, built[name]))
        return out

    def step_telemetry(self, t: float) -> list[Any]:
        """GLOBAL_POSITION_INT then ATTITUDE, the lockstep step's state report."""
        return [self._build("GLOBAL_POSITION_INT", t), self._build("ATTITUDE", t)]

    def _build(self, name: str, t: float) -> Any:
        af = self.airframe
        s = af.state
        v = 0.0 if self.landed else af.params.airspeed
        ms = round(t * 1000) & 0xFFFFFFFF
        lat, lon, _ = self.origin.to_geodetic(s.x, s.y, s.z)
        lat_e7, lon_e7 = round(float(lat) * 1e7), round(float(lon) * 1e7)
        amsl = float(self.origin.alt_m) + s.z
        vz_up = (s.target_z - s.z) if s.target_z is not None else 0.0
        vz_up = max(-af.params.climb_rate, min(af.params.climb_rate, vz_up * af.params.physics_hz))
        hdg_deg = math.degrees(s.psi) % 360.0
        match name:
            case "HEARTBEAT":
                base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                if self.armed:
                    base |= M.MAV_MODE_FLAG_SAFETY_ARMED
                if self.autopilot is Autopilot.ARDUPILOT and self.custom_mode in _PLANE_GUIDED_FLAG:
                    # GCS_MAVLINK_Plane::base_mode(): the navigating modes.
                    base |= M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
                ap = (M.MAV_AUTOPILOT_PX4 if self.autopilot is Autopilot.PX4
                      else M.MAV_AUTOPILOT_ARDUPILOTMEGA)
                # GCS_MAVLINK_Plane::vehicle_system_status(): a crashed plane is
                # EMERGENCY. Disarmed in flight, the aircraft glides to the ground: "in
                # mayday and going down" (MAV_STATE), and on it, crashed.
                status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_EMERGENCY
                return M.MAVLink_heartbeat_message(
                    M.MAV_TYPE_FIXED_WING, ap, base, self.custom_mode, status, 3)
            case "SYS_STATUS":
                sensors = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                           | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
                           | M.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE)
                # GCS_MAVLINK::update_sensor_status_flags(): with no fence configured the
                # GEOFENCE bit is neither present nor enabled, but healthy (the fence has not
                # failed); a ground station reads a clear health bit as a breach.
                health = sensors | M.MAV_SYS_STATUS_GEOFENCE
                return M.MAVLink_sys_status_message(
                    sensors, sensors, health, 200, 12600, 1000, 90, 0, 0, 0, 0, 0, 0)
            case "SYSTEM_TIME":
                return M.MAVLink_system_time_message(self.boot_unix_us + round(t * 1e6), ms)
            case "GPS_RAW_INT":
                return M.MAVLink_gps_raw_int_message(
                    round(t * 1e6), M.GPS_FIX_TYPE_3D_FIX, lat_e7, lon_e7, round(amsl * 1000),
                    70, 110, round(v * 100), round(hdg_deg * 100) % 36000, 14)
            case "GLOBAL_POSITION_INT":
                return M.MAVLink_global_position_int_message(
                    ms, lat_e7, lon_e7, round(amsl * 1000), round(s.z * 1000),
                    round(v * math.cos(s.psi) * 100), round(v * math.sin(s.psi) * 100),
                    round(-vz_up * 100), round(hdg_deg * 100) % 36000)
            case "ATTITUDE":
                yaw = (s.psi + math.pi) % (2 * math.pi) - math.pi
                pitch = math.atan2(vz_up, v) if v > 0 else 0.0
                return M.MAVLink_attitude_message(
                    ms, s.phi, pitch, yaw, 0.0, 0.0, af.turn_rate if v > 0 else 0.0)
            case "VFR_HUD":
                return M.MAVLink_vfr_hud_message(
                    v, v, round(hdg_deg) % 360, round(self.throttle) if self.armed else 0,
                    amsl, vz_up)
            case "EXTENDED_SYS_STATE":
                # GCS_MAVLINK_Plane::landed_state(): IN_AIR while flying, else ON_GROUND;
                # vtol_state UNDEFINED for a plane that is not a QuadPlane.
                landed = (M.MAV_LANDED_STATE_ON_GROUND if self.landed
                          else M.MAV_LANDED_STATE_IN_AIR)
                return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, landed)
            case "HOME_POSITION":
                o = self.origin
                return M.MAVLink_home_position_message(
                    round(o.lat_deg * 1e7), round(o.lon_deg * 1e7), round(o.alt_m * 1000),
                    0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self.boot_unix_us)
            case "GIMBAL_DEVICE_ATTITUDE_STATUS":
                # AP_Mount_Backend::send_gimbal_device_attitude_status(): the mount's
                # attitude, roll and pitch in the earth frame; here yaw too
                # (YAW_IN_EARTH_FRAME, from north), with delta_yaw the yaw relative to the
                # vehicle's heading. No roll axis: the camera is level.
                e, n, u = self.boresight()
                pitch = math.atan2(u, math.hypot(e, n))
                yaw = math.atan2(e, n) if math.hypot(e, n) > 1e-9 else s.psi
                flags = (M.GIMBAL_DEVICE_FLAGS_ROLL_LOCK | M.GIMBAL_DEVICE_FLAGS_PITCH_LOCK
                         | M.GIMBAL_DEVICE_FLAGS_YAW_LOCK
                         | M.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME)
                delta = (yaw - s.psi + math.pi) % (2 * math.pi) - math.pi
                return M.MAVLink_gimbal_device_attitude_status_message(
                    0, 0, ms, flags, _quaternion(0.0, pitch, yaw), math.nan, math.nan,
                    math.nan, 0, delta, math.nan, GIMBAL_DEVICE_ID)
            case "AUTOPILOT_VERSION":
                caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                        | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                        | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                        | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                        | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
                        | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
                        | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
                major, minor, patch = (PX4_VERSION if self.autopilot is Autopilot.PX4
                                       else ARDUPLANE_VERSION)
                sw = (major << 24) | (minor << 16) | (patch << 8) | M.FIRMWARE_VERSION_TYPE_OFFICIAL
                return M.MAVLink_autopilot_version_message(
                    caps, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.system_id)
        raise KeyError(name)
