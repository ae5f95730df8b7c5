"""Vehicle sessions, sans-I/O: decoded MAVLink messages in, vehicle state and events out.

A :class:`Fleet` discovers a vehicle by its HEARTBEAT and keeps, per system id, what the
planner needs: the map-frame position (GLOBAL_POSITION_INT through the map's geodetic
origin), the heading (ATTITUDE.yaw), the airspeed (VFR_HUD), the mode, armed state and
system status (HEARTBEAT), the landed state (EXTENDED_SYS_STATE), the boot epoch
(SYSTEM_TIME) and when it was last heard. The vehicles' clock is
``time_boot_ms``; the shell's monotonic clock (``now``, s) judges link loss. Nothing here
reads a clock or touches a socket.

Events (:data:`FleetEvent`) tell the shell what changed: a vehicle discovered, lost, back, a
mode change, a camera report (CAMERA_TRACKING_GEO_STATUS, ACTIVE or IDLE) and a target cue
(FOLLOW_TARGET).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any, TypeAlias

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as dialect

from planner.geodesy import GeodeticOrigin
from planner.kinematics import UavState
from planner.tracking import Detection

from .resolution import (
    TargetCue,
    heading_from_attitude_yaw,
    position_from_wire,
    seconds_from_ms,
)

__all__ = [
    "CameraReport",
    "CueReceived",
    "Fleet",
    "FleetEvent",
    "ModeChanged",
    "VehicleDiscovered",
    "VehicleLost",
    "VehicleRebooted",
    "VehicleReturned",
    "VehicleSession",
    "mode_name",
]

M = dialect

_NOT_VEHICLES = frozenset({
    int(M.MAV_TYPE_GCS), int(M.MAV_TYPE_ONBOARD_CONTROLLER), int(M.MAV_TYPE_GIMBAL),
    int(M.MAV_TYPE_ADSB), int(M.MAV_TYPE_CAMERA), int(M.MAV_TYPE_ANTENNA_TRACKER),
})  # fmt: skip
"""HEARTBEAT types that are not aircraft: other ground stations, companions, payloads."""


def mode_name(autopilot: int, custom_mode: int) -> str:
    """An operator's name for HEARTBEAT.custom_mode, with the number: ``GUIDED (15)``.

    ArduPilot: Plane's ``Mode::Number`` (ArduPlane/mode.h); PX4: the main and sub mode of
    ``px4_custom_mode.h`` (bits 16-23, 24-31). The tables are pymavlink's, the ones
    MAVProxy shows. Any other autopilot, or a number neither knows, is the number alone.
    """
    name: str | None = None
    if autopilot == dialect.MAV_AUTOPILOT_ARDUPILOTMEGA:
        name = mavutil.mode_mapping_bynumber(dialect.MAV_TYPE_FIXED_WING).get(custom_mode)
    elif autopilot == dialect.MAV_AUTOPILOT_PX4:
        px4 = mavutil.interpret_px4_mode(dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                         custom_mode)
        name = None if px4 == "UNKNOWN" else px4
    return f"{name} ({custom_mode})" if name else str(custom_mode)


@dataclass
class VehicleSession:
    """What the daemon knows about one vehicle (all fields as last reported).

    Attributes:
        system_id, component_id: the autopilot's MAVLink address.
        autopilot: HEARTBEAT.autopilot (MAV_AUTOPILOT_ARDUPILOTMEGA = 3, MAV_AUTOPILOT_PX4 = 12).
        vehicle_type: HEARTBEAT.type (MAV_TYPE_FIXED_WING = 1).
        custom_mode: the autopilot's mode number; armed: HEARTBEAT base_mode SAFETY_ARMED.
        system_status: HEARTBEAT.system_status (MAV_STATE; None until heard).
        landed_state: EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE; None until heard).
        x, y, z: map frame, m (z = relative_alt); position_t: its time_boot_ms in s.
        psi: heading from north, clockwise, rad; attitude_t: its time_boot_ms in s.
        airspeed: VFR_HUD.airspeed, m/s (None until heard).
        boot_unix_us: Unix µs at time_boot_ms = 0, from SYSTEM_TIME (None until heard).
        last_seen: shell clock of the last message, s. live: in planning (not lost).
        camera_t: vehicles' time of the last CAMERA_TRACKING_GEO_STATUS, s.
        camera_every_frame: its camera reports every frame, IDLE when it sees nothing, so a
            step may wait for its frame; False once a step's state came without the frame
            (a camera that reports sightings only), True again at its next IDLE frame.
    """

    system_id: int
    component_id: int
    autopilot: int
    vehicle_type: int
    custom_mode: int = 0
    armed: bool = False
    system_status: int | None = None
    landed_state: int | None = None
    x: float = math.nan
    y: float = math.nan
    z: float = math.nan
    position_t: float = -math.inf
    psi: float = math.nan
    attitude_t: float = -math.inf
    airspeed: float | None = None
    boot_unix_us: int | None = None
    last_seen: float = -math.inf
    live: bool = True
    camera_t: float = -math.inf
    camera_every_frame: bool = True

    @property
    def down(self) -> str | None:
        """Why this vehicle cannot be guided, or None: disarmed (its motor stopped: it
        glides down, or stands on the ground), on the ground (EXTENDED_SYS_STATE), in
        emergency (HEARTBEAT system_status MAV_STATE_EMERGENCY: "lost control ... and going
        down"; ArduPlane's crash detection reports it)."""
        reasons = []
        if not self.armed:
            reasons.append("disarmed")
        if self.landed_state == M.MAV_LANDED_STATE_ON_GROUND:
            reasons.append("on the ground")
        if self.system_status == M.MAV_STATE_EMERGENCY:
            reasons.append("emergency")
        return ", ".join(reasons) or None

    @property
    def has_state(self) -> bool:
        return self.position_t > -math.inf and self.attitude_t > -math.inf

    @property
    def state_t(self) -> float:
        """Vehicles' time up to which position and heading are both known, s."""
        return min(self.position_t, self.attitude_t)

    @property
    def clock_t(self) -> float:
        """The newest vehicles' time this vehicle reported, s."""
        return max(self.position_t, self.attitude_t)

    def uav_state(self, *, default_speed: float) -> UavState:
        """The planner's view of this vehicle; ``default_speed`` until VFR_HUD is heard."""
        speed = self.airspeed if self.airspeed is not None and self.airspeed > 0 else default_speed
        return UavState(uav_id=self.system_id, x=self.x, y=self.y, z=self.z, psi=self.psi,
                        speed=speed)


@dataclass(frozen=True, slots=True)
class VehicleDiscovered:
    system_id: int
    autopilot: int
    custom_mode: int


@dataclass(frozen=True, slots=True)
class VehicleLost:
    """No message for ``silent_s`` (shell clock): out of planning."""

    system_id: int
    silent_s: float


@dataclass(frozen=True, slots=True)
class VehicleReturned:
    system_id: int
    lost_s: float


@dataclass(frozen=True, slots=True)
class VehicleRebooted:
    """The vehicle's clock went back by more than :data:`REBOOT_S`: a new boot (an
    autopilot reset, a restarted simulator). Its times and boot epoch start afresh."""

    system_id: int
    old_t: float
    new_t: float


REBOOT_S = 1.0
"""How far time_boot_ms may go back before it is a reboot rather than reordering, s."""


@dataclass(frozen=True, slots=True)
class ModeChanged:
    system_id: int
    old: int
    new: int


@dataclass(frozen=True, slots=True)
class CameraReport:
    """A CAMERA_TRACKING_GEO_STATUS: ``detection`` when ACTIVE, None when IDLE (no target)."""

    system_id: int
    t: float
    detection: Detection | None


@dataclass(frozen=True, slots=True)
class CueReceived:
    """A FOLLOW_TARGET: the target's state from a sensor other than our cameras."""

    system_id: int
    cue: TargetCue


FleetEvent: TypeAlias = (
    VehicleDiscovered | VehicleLost | VehicleReturned | VehicleRebooted | ModeChanged
    | CameraReport | CueReceived
)


@dataclass
class Fleet:
    """Every vehicle heard on the links.

    Args:
        origin: the map's geodetic origin (home is taken to be there: z = relative_alt).
        link_timeout_s: silence (shell clock) after which a vehicle leaves planning.
    """

    origin: GeodeticOrigin
    link_timeout_s: float = 3.0
    vehicles: dict[int, VehicleSession] = field(default_factory=dict)

    def live(self) -> list[VehicleSession]:
        """Vehicles in planning, by system id."""
        return [v for _, v in sorted(self.vehicles.items()) if v.live]

    def clock_t(self) -> float:
        """The vehicles' clock: the newest time any live vehicle reported, s."""
        return max((v.clock_t for v in self.live()), default=-math.inf)

    def receive(self, msg: Any, *, now: float) -> list[FleetEvent]:
        """Account for one decoded message received at shell time ``now`` (s)."""
        sysid = int(msg.get_srcSystem())
        events: list[FleetEvent] = []
        name = msg.get_type()
        v = self.vehicles.get(sysid)
        if name == "HEARTBEAT":
            if int(msg.type) in _NOT_VEHICLES or int(msg.autopilot) == M.MAV_AUTOPILOT_INVALID:
                return events
            if v is None:
                v = VehicleSession(system_id=sysid, component_id=int(msg.get_srcComponent()),
                                   autopilot=int(msg.autopilot), vehicle_type=int(msg.type),
                                   custom_mode=int(msg.custom_mode))
                self.vehicles[sysid] = v
                events.append(VehicleDiscovered(sysid, v.autopilot, v.custom_mode))
            elif msg.get_srcComponent() != v.component_id:
                return events  # another component's heartbeat (camera, companion)
            elif int(msg.custom_mode) != v.custom_mode:
                events.append(ModeChanged(sysid, v.custom_mode, int(msg.custom_mode)))
                v.custom_mode = int(msg.custom_mode)
            v.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
            v.system_status = int(msg.system_status)
        if v is None:
            if name == "FOLLOW_TARGET":
                return [*events, *self._cue(sysid, msg)]
            return events  # a system not yet discovered by its HEARTBEAT
        events += self._returned(v, now)
        v.last_seen = now
        match name:
            case "GLOBAL_POSITION_INT":
                if not _lat_lon_ok(msg.lat, msg.lon):
                    return events  # not a WGS-84 position: never planned with
                events += self._rebooted(v, seconds_from_ms(msg.time_boot_ms))
                v.x, v.y, v.z = position_from_wire(self.origin, msg.lat, msg.lon,
                                                   msg.relative_alt)
                v.position_t = seconds_from_ms(msg.time_boot_ms)
            case "ATTITUDE":
                if not math.isfinite(msg.yaw):
                    return events
                events += self._rebooted(v, seconds_from_ms(msg.time_boot_ms))
                v.psi = heading_from_attitude_yaw(msg.yaw)
                v.attitude_t = seconds_from_ms(msg.time_boot_ms)
            case "VFR_HUD":
                if math.isfinite(msg.airspeed) and 0.0 <= msg.airspeed < 1000.0:
                    v.airspeed = float(msg.airspeed)
            case "EXTENDED_SYS_STATE":
                if 0 <= msg.landed_state <= M.MAV_LANDED_STATE_LANDING:  # MAV_LANDED_STATE
                    v.landed_state = int(msg.landed_state)
            case "SYSTEM_TIME":
                if msg.time_unix_usec > 0:
                    v.boot_unix_us = int(msg.time_unix_usec) - int(msg.time_boot_ms) * 1000
            case "CAMERA_TRACKING_GEO_STATUS":
                events += self._camera(v, msg)
            case "FOLLOW_TARGET":
                events += self._cue(sysid, msg)
        return events

    def _rebooted(self, v: VehicleSession, t: float) -> list[FleetEvent]:
        old = v.clock_t
        if old == -math.inf or t >= old - REBOOT_S:
            return []
        v.position_t = v.attitude_t = v.camera_t = -math.inf
        v.camera_every_frame = True
        v.boot_unix_us = None
        return [VehicleRebooted(v.system_id, old, t)]

    def _returned(self, v: VehicleSession, now: float) -> list[FleetEvent]:
        if v.live:
            return []
        fleet_t = self.clock_t()
        v.live = True
        events: list[FleetEvent] = [VehicleReturned(v.system_id, now - v.last_seen)]
        if v.clock_t > fleet_t + REBOOT_S > -math.inf:
            # Back from a silence with a clock ahead of everyone else's: the others have
            # rebooted meanwhile (a restarted simulator), so its times are of the old boot.
            old = v.clock_t
            v.position_t = v.attitude_t = v.camera_t = -math.inf
            v.camera_every_frame = True
            v.boot_unix_us = None
            events.append(VehicleRebooted(v.system_id, old, fleet_t))
        return events

    def _camera(self, v: VehicleSession, msg: Any) -> list[FleetEvent]:
        # CAMERA_TRACKING_GEO_STATUS has no timestamp: the frame belongs to the vehicle's
        # newest state report (the simulator sends it right after them, lockstep or not).
        t = v.clock_t if v.clock_t > -math.inf else 0.0
        v.camera_t = t
        if not msg.tracking_status & M.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE:
            v.camera_every_frame = True  # an IDLE frame: this camera reports every frame
            return [CameraReport(v.system_id, t, None)]
        if not _lat_lon_ok(msg.lat, msg.lon):
            return []  # an ACTIVE report without a WGS-84 position is no detection
        x, y, _ = position_from_wire(self.origin, msg.lat, msg.lon, 0)  # a ground target
        sigma = float(msg.h_acc) if math.isfinite(msg.h_acc) and msg.h_acc > 0 else 3.0
        vx = float(msg.vel_e) if math.isfinite(msg.vel_e) else None
        vy = float(msg.vel_n) if math.isfinite(msg.vel_n) else None
        det = Detection(t=t, x=x, y=y, sigma=sigma, vx=vx, vy=vy, source=v.system_id)
        return [CameraReport(v.system_id, t, det)]

    def _cue(self, sysid: int, msg: Any) -> list[FleetEvent]:
        if not _lat_lon_ok(msg.lat, msg.lon):
            return []
        x, y, _ = position_from_wire(self.origin, msg.lat, msg.lon, 0)
        vn, ve = (float(msg.vel[0]), float(msg.vel[1]))
        if not msg.est_capabilities & 0b10 or not (math.isfinite(vn) and math.isfinite(ve)):
            vn = ve = 0.0  # bit 1: velocity valid (FOLLOW_TARGET)
        cov = float(msg.position_cov[0])
        sigma = math.sqrt(cov) if math.isfinite(cov) and cov > 0 else 3.0
        t = seconds_from_ms(int(msg.timestamp))
        return [CueReceived(sysid, TargetCue(t=t, x=x, y=y, vx=ve, vy=vn, sigma=sigma))]

    def check_links(self, *, now: float) -> list[FleetEvent]:
        """Vehicles silent for ``link_timeout_s`` leave planning (call from a timer)."""
        events: list[FleetEvent] = []
        for v in self.vehicles.values():
            if v.live and now - v.last_seen > self.link_timeout_s:
                v.live = False
                events.append(VehicleLost(v.system_id, now - v.last_seen))
        return events

    def snapshot(self) -> dict[int, VehicleSession]:
        """Copies of the sessions (for status reports)."""
        return {k: replace(v) for k, v in self.vehicles.items()}


def _lat_lon_ok(lat_e7: int, lon_e7: int) -> bool:
    """A degE7 latitude/longitude pair within WGS-84's ranges."""
    return abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000
