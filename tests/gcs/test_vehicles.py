"""Vehicle sessions, fed with bytes: vehicle codecs encode, the GCS codec decodes."""

from __future__ import annotations

import math
from typing import Any

import pytest

from gcs.mavlink import MavlinkCodec, MessageReceived, dialect
from gcs.resolution import position_to_wire
from gcs.vehicles import (
    CameraReport,
    CueReceived,
    Fleet,
    ModeChanged,
    VehicleDiscovered,
    VehicleLost,
    VehicleReturned,
    mode_name,
)
from planner.geodesy import GeodeticOrigin

M = dialect
ORIGIN = GeodeticOrigin(40.7484, -73.9857, 10.0)
NOW_US = 1_700_000_000_000_000


def over_the_wire(msg: Any, sysid: int, compid: int = 1) -> Any:
    raw = MavlinkCodec(system_id=sysid, component_id=compid).encode(msg, now_us=NOW_US)
    gcs = MavlinkCodec()
    gcs.receive_datagram(raw, now_us=NOW_US)
    (event,) = gcs.events_received()
    assert isinstance(event, MessageReceived)
    return event.msg


def heartbeat(mode: int = 15, *, armed: bool = True, mav_type: int = M.MAV_TYPE_FIXED_WING,
              autopilot: int = M.MAV_AUTOPILOT_ARDUPILOTMEGA) -> Any:
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return M.MAVLink_heartbeat_message(mav_type, autopilot, base, mode, M.MAV_STATE_ACTIVE, 3)


def gpi(x: float, y: float, z: float, ms: int) -> Any:
    w = position_to_wire(ORIGIN, x, y, z)
    return M.MAVLink_global_position_int_message(ms, w.lat_e7, w.lon_e7, w.alt_mm,
                                                 w.relative_alt_mm, 0, 0, 0, 0)


def feed(fleet: Fleet, msg: Any, sysid: int = 1, *, now: float = 0.0,
         compid: int = 1) -> list[Any]:
    return fleet.receive(over_the_wire(msg, sysid, compid), now=now)


def test_a_vehicle_is_discovered_by_its_heartbeat_only() -> None:
    fleet = Fleet(ORIGIN)
    assert feed(fleet, gpi(0, 0, 100, 0)) == []  # before its HEARTBEAT: unknown
    assert fleet.vehicles == {}
    events = feed(fleet, heartbeat(12))
    assert events == [VehicleDiscovered(1, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 12)]
    assert fleet.vehicles[1].armed and fleet.vehicles[1].custom_mode == 12


def test_ground_stations_and_payloads_are_not_vehicles() -> None:
    fleet = Fleet(ORIGIN)
    feed(fleet, heartbeat(mav_type=M.MAV_TYPE_GCS, autopilot=M.MAV_AUTOPILOT_INVALID), 255)
    feed(fleet, heartbeat(mav_type=M.MAV_TYPE_CAMERA), 7, compid=100)
    assert fleet.vehicles == {}


def test_state_is_in_the_map_frame_within_wire_resolution() -> None:
    fleet = Fleet(ORIGIN)
    feed(fleet, heartbeat())
    feed(fleet, gpi(350.25, -120.5, 110.0, 4000))
    feed(fleet, M.MAVLink_attitude_message(4000, 0.1, 0.0, -math.pi / 2, 0, 0, 0))
    feed(fleet, M.MAVLink_vfr_hud_message(29.0, 29.0, 270, 50, 120.0, 0.0))
    v = fleet.vehicles[1]
    assert v.x == pytest.approx(350.25, abs=0.02) and v.y == pytest.approx(-120.5, abs=0.02)
    assert v.z == 110.0 and v.state_t == 4.0
    assert v.psi == pytest.approx(1.5 * math.pi)  # yaw -90° is heading west, 270°
    u = v.uav_state(default_speed=20.0)
    assert (u.uav_id, u.speed) == (1, 29.0)


def test_mode_change_is_reported() -> None:
    fleet = Fleet(ORIGIN)
    feed(fleet, heartbeat(12))
    assert feed(fleet, heartbeat(15)) == [ModeChanged(1, 12, 15)]
    assert feed(fleet, heartbeat(15)) == []


def test_link_loss_takes_the_vehicle_out_and_its_return_back_in() -> None:
    fleet = Fleet(ORIGIN, link_timeout_s=3.0)
    feed(fleet, heartbeat(), now=10.0)
    assert fleet.check_links(now=12.9) == []
    assert fleet.check_links(now=13.5) == [VehicleLost(1, 3.5)]
    assert fleet.live() == [] and fleet.check_links(now=20.0) == []
    assert feed(fleet, heartbeat(), now=21.0) == [VehicleReturned(1, 11.0)]
    assert [v.system_id for v in fleet.live()] == [1]


def test_camera_active_is_a_detection_at_the_vehicles_time_idle_is_none() -> None:
    fleet = Fleet(ORIGIN)
    feed(fleet, heartbeat())
    feed(fleet, gpi(0, 0, 100, 7000))
    w = position_to_wire(ORIGIN, 40.0, 60.0, 0.0)
    active = M.MAVLink_camera_tracking_geo_status_message(
        M.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, w.lat_e7, w.lon_e7, 10.0, 3.0, 2.0, 1.0, -2.0,
        0.0, 0.5, 120.0, 0.0, math.nan, 0)
    (report,) = feed(fleet, active)
    assert isinstance(report, CameraReport) and report.detection is not None
    d = report.detection
    assert (d.t, d.sigma, d.source, d.vx, d.vy) == (7.0, 3.0, 1, -2.0, 1.0)
    assert d.x == pytest.approx(40.0, abs=0.02) and d.y == pytest.approx(60.0, abs=0.02)
    nan = math.nan
    idle = M.MAVLink_camera_tracking_geo_status_message(
        M.CAMERA_TRACKING_STATUS_FLAGS_IDLE, 0, 0, nan, nan, nan, nan, nan, nan, nan, nan, nan,
        nan, 0)
    assert feed(fleet, idle) == [CameraReport(1, 7.0, None)]


def test_follow_target_is_a_cue_with_velocity_and_sigma() -> None:
    fleet = Fleet(ORIGIN)
    w = position_to_wire(ORIGIN, -200.0, 500.0, 0.0)
    cue = M.MAVLink_follow_target_message(0, 0b11, w.lat_e7, w.lon_e7, 10.0, [4.0, -3.0, 0.0],
                                          [0.0] * 3, [1.0, 0, 0, 0], [0.0] * 3,
                                          [9.0, 9.0, 0.0], 0)
    (event,) = feed(fleet, cue, 9)  # a cue needs no HEARTBEAT: any sensor may send it
    assert isinstance(event, CueReceived)
    c = event.cue
    assert (c.t, c.vx, c.vy, c.sigma) == (0.0, -3.0, 4.0, 3.0)
    assert c.x == pytest.approx(-200.0, abs=0.02) and c.y == pytest.approx(500.0, abs=0.02)


def test_modes_are_named_as_the_autopilot_names_them() -> None:
    ardupilot, px4 = dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, dialect.MAV_AUTOPILOT_PX4
    assert mode_name(ardupilot, 15) == "GUIDED (15)"  # ArduPlane/mode.h
    assert mode_name(ardupilot, 12) == "LOITER (12)"
    assert mode_name(px4, 6 << 16) == "OFFBOARD (393216)"  # px4_custom_mode.h: main mode 6
    assert mode_name(px4, (4 << 16) | (3 << 24)) == "LOITER (50593792)"  # AUTO, sub LOITER
    # A number neither table knows, or another autopilot's: the number alone.
    assert mode_name(ardupilot, 99) == "99"
    assert mode_name(px4, 12345) == "12345"
    assert mode_name(dialect.MAV_AUTOPILOT_GENERIC, 15) == "15"
