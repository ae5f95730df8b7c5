"""The simulated autopilots' answers, exactly, on bytes alone and the simulated clock.

Each test names the ArduPlane 4.5 (or PX4) handler whose answer it checks; the simulator's
comments cite the same functions. ``SimWorld`` runs the sans-I/O world, so simulated time
passes only when a test says so and every expectation is exact.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Any

import pytest

from gcs.mavlink import dialect as M
from gcs.resolution import roll_quaternion
from sim_bridge.mavlink_vehicle import (
    PX4_HOLD,
    PX4_OFFBOARD,
    Autopilot,
    px4_custom_mode,
    roll_from_attitude_target,
)
from sim_bridge.simulator import SimConfig

from .conftest import SimWorld

GUIDED, LOITER, RTL, AUTO = 15, 12, 11, 10
World = Callable[..., SimWorld]


def _q(roll: float, pitch: float = 0.0) -> list[float]:
    """(w, x, y, z) of roll then pitch (yaw 0)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    return [cr * cp, sr * cp, cr * sp, -sr * sp]


def _last(w: SimWorld, got: list[Any], name: str, sysid: int = 1) -> Any:
    return [m for m in got if w.of(name, sysid)(m)][-1]


def _alt(w: SimWorld, got: list[Any]) -> float:
    return float(_last(w, got, "GLOBAL_POSITION_INT").relative_alt) / 1000.0


def _latlon(w: SimWorld, x: float, y: float) -> tuple[int, int]:
    lat, lon, _ = w.sim.city.origin.to_geodetic(x, y, 0.0)
    return round(float(lat) * 1e7), round(float(lon) * 1e7)


def test_roll_from_attitude_target_is_plane_int32_centidegrees() -> None:
    # 0.1 rad = 5.7295779...° -> 572.957... cd, stored as int32 572 (C truncation).
    assert roll_from_attitude_target(roll_quaternion(0.1)) == pytest.approx(
        math.radians(5.72), abs=1e-12)
    # Toward zero, not floor: -572, not -573.
    assert roll_from_attitude_target(roll_quaternion(-0.1)) == pytest.approx(
        math.radians(-5.72), abs=1e-12)


# -- modes and arming ----------------------------------------------------------------------


def test_set_mode_message_is_obeyed_and_not_acknowledged(world: World) -> None:
    w = world()
    # GCS_MAVLINK::handle_set_mode() discards _set_mode_common()'s result: no COMMAND_ACK.
    assert w.send(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                             GUIDED)) == []
    hb = _last(w, w.run(1.0), "HEARTBEAT")
    assert hb.custom_mode == GUIDED and hb.base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED
    # Without CUSTOM_MODE_ENABLED the mode is left alone (_set_mode_common: DENIED, unsent).
    assert w.send(M.MAVLink_set_mode_message(1, 0, LOITER)) == []
    assert _last(w, w.run(1.0), "HEARTBEAT").custom_mode == GUIDED


def test_do_set_mode_as_command_int_and_auto_with_an_empty_mission(world: World) -> None:
    w = world()
    assert w.command_int(M.MAV_CMD_DO_SET_MODE, frame=0,
                         params=(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)) == \
        M.MAV_RESULT_ACCEPTED
    assert _last(w, w.run(1.0), "HEARTBEAT").custom_mode == GUIDED
    # AUTO is entered, the mission (home only) ends at once, and Plane goes to RTL.
    assert w.set_mode(AUTO) == M.MAV_RESULT_ACCEPTED
    assert _last(w, w.run(1.0), "HEARTBEAT").custom_mode == RTL


def test_forced_disarm_in_flight_and_rearm(world: World) -> None:
    w = world()
    assert w.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_FAILED
    # handle_command_component_arm_disarm(): param2 21196 skips the disarm checks.
    assert w.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == M.MAV_RESULT_ACCEPTED
    hb = _last(w, w.run(1.0), "HEARTBEAT")
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.system_status == M.MAV_STATE_EMERGENCY  # motor stopped, going down
    assert w.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_ACCEPTED
    assert w.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert _last(w, w.run(1.0), "HEARTBEAT").base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


# -- SET_ATTITUDE_TARGET -------------------------------------------------------------------

ROLL, PITCH = math.radians(-20.0), math.radians(10.0)


@pytest.mark.parametrize(("type_mask", "roll", "pitch", "throttle"), [
    # Attitude bit (128) clear: roll, pitch and yaw all from q, whatever the rate bits say.
    (0b00000111, True, True, True),
    # Roll alone: attitude and throttle ignored, roll-rate bit clear.
    (0b11000110, True, False, False),
    # Attitude ignored, pitch-rate bit clear: pitch alone; throttle bit clear: thrust.
    (0b10000101, False, True, True),
    # Attitude ignored and every rate bit set: nothing from q, only the throttle.
    (0b10000111, False, False, True),
])
def test_attitude_target_type_mask_as_plane_decodes_it(
        world: World, type_mask: int, roll: bool, pitch: bool, throttle: bool) -> None:
    w = world()
    assert w.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    before = w.run(1.0)
    got = []
    for _ in range(4):  # one a second, as a ground station streams them
        # Body rates are never read: large ones change nothing.
        w.send(M.MAVLink_set_attitude_target_message(
            0, 1, 1, type_mask, _q(ROLL, PITCH), 1.0, 1.0, 1.0, 0.7))
        got += w.run(1.0)
    att = _last(w, got, "ATTITUDE")
    assert (abs(att.roll - ROLL) < math.radians(0.5)) is roll
    climbed = _alt(w, got) - _alt(w, before)
    # Forced pitch: climb at v·sin(10°) = 5.0 m/s, the climb limit; else the height is held.
    assert (climbed > 15.0) is pitch
    if not pitch:
        assert abs(climbed) < 0.5
    assert (_last(w, got, "VFR_HUD").throttle == 70) is throttle


def test_attitude_target_outside_guided_is_ignored(world: World) -> None:
    w = world()
    w.run(1.0)
    w.attitude_target(_q(ROLL), type_mask=0b11000110)
    att = [m for m in w.run(2.0) if w.of("ATTITUDE")(m)]
    assert all(m.roll > 0.1 for m in att[-4:])  # still banked right, loitering clockwise


# -- guided commands -------------------------------------------------------------------------


def test_change_altitude_frames(world: World) -> None:
    w = world(home_alt=50.0)
    assert w.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    cmd = M.MAV_CMD_GUIDED_CHANGE_ALTITUDE
    for frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_FRAME_GLOBAL_INT,
                  M.MAV_FRAME_GLOBAL_TERRAIN_ALT, M.MAV_FRAME_LOCAL_NED):
        assert w.command_int(cmd, frame=frame, z=130.0) == M.MAV_RESULT_DENIED
    assert w.command_int(cmd, z=-1.0) == M.MAV_RESULT_DENIED
    # MAV_FRAME_GLOBAL: above mean sea level.
    amsl = float(w.sim.city.origin.alt_m) + 130.0
    assert w.command_int(cmd, frame=M.MAV_FRAME_GLOBAL, z=amsl) == M.MAV_RESULT_ACCEPTED
    assert abs(_alt(w, w.run(12.0)) - 130.0) < 0.5
    # COMMAND_LONG runs as COMMAND_INT with frame GLOBAL_RELATIVE_ALT
    # (try_command_long_as_command_int): param7 is above home.
    assert w.command_long(cmd, 0, 0, 0, 0, 0, 0, 110.0) == M.MAV_RESULT_ACCEPTED
    assert abs(_alt(w, w.run(8.0)) - 110.0) < 0.5


def test_change_heading_rejections(world: World) -> None:
    w = world()
    cmd = M.MAV_CMD_GUIDED_CHANGE_HEADING
    assert w.command_int(cmd, params=(1, 90)) == M.MAV_RESULT_FAILED  # not in GUIDED
    assert w.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    assert w.command_int(cmd, params=(1, -1.0)) == M.MAV_RESULT_DENIED
    assert w.command_int(cmd, params=(2, 90)) == M.MAV_RESULT_DENIED  # no heading type 2
    assert w.command_int(cmd, params=(0, 90)) == M.MAV_RESULT_ACCEPTED  # course over ground
    assert w.command_long(cmd, 1, 90) == M.MAV_RESULT_ACCEPTED


def test_do_reposition_sanitize_and_radius(world: World) -> None:
    w = world(home_alt=50.0)
    cmd = M.MAV_CMD_DO_REPOSITION
    lat, lon = _latlon(w, 400.0, -300.0)
    change = float(M.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
    # Location::sanitize() would change these, so Plane refuses them: DENIED.
    assert w.command_int(cmd, params=(-1, change), x=0, y=0, z=100.0) == M.MAV_RESULT_DENIED
    assert w.command_int(cmd, params=(-1, change), x=lat, y=lon, z=0.0) == M.MAV_RESULT_DENIED
    assert w.command_int(cmd, params=(-1, change), x=lat, y=lon, z=math.nan) == \
        M.MAV_RESULT_DENIED
    assert w.command_int(cmd, frame=M.MAV_FRAME_LOCAL_NED, params=(-1, change), x=lat, y=lon,
                         z=100.0) == M.MAV_RESULT_DENIED
    assert _last(w, w.run(1.0), "HEARTBEAT").custom_mode == LOITER
    assert w.command_int(cmd, params=(-1, change, 150.0), x=lat, y=lon, z=100.0) == \
        M.MAV_RESULT_ACCEPTED
    # A later reposition with no radius (param3 0) keeps the 150 m one.
    lat, lon = _latlon(w, 500.0, -300.0)
    assert w.command_int(cmd, params=(-1, 0, 0.0), x=lat, y=lon, z=100.0) == \
        M.MAV_RESULT_ACCEPTED
    tail = [m for m in w.run(90.0) if w.of("GLOBAL_POSITION_INT")(m)][-40:]
    origin = w.sim.city.origin
    for m in tail:
        x, y, _ = origin.to_enu(m.lat * 1e-7, m.lon * 1e-7, origin.alt_m)
        assert abs(math.dist((float(x), float(y)), (500.0, -300.0)) - 150.0) < 10.0


def test_set_position_target_frames(world: World) -> None:
    w = world(home_alt=50.0)
    assert w.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    start = _alt(w, w.run(1.0))

    def target(frame: int, alt: float) -> None:
        w.send(M.MAVLink_set_position_target_global_int_message(
            0, 1, 1, frame, 0b110111111000, 0, 0, alt, 0, 0, 0, 0, 0, 0, 0, 0))

    # Plane's switch has GLOBAL, GLOBAL_INT, GLOBAL_RELATIVE_ALT_INT, GLOBAL_TERRAIN_ALT_INT;
    # GLOBAL_RELATIVE_ALT (3) is an "Invalid coord frame": nothing changes.
    target(M.MAV_FRAME_GLOBAL_RELATIVE_ALT, start + 30.0)
    assert abs(_alt(w, w.run(6.0)) - start) < 0.5
    target(M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, start + 20.0)
    assert abs(_alt(w, w.run(6.0)) - (start + 20.0)) < 0.5
    target(M.MAV_FRAME_GLOBAL_INT, float(w.sim.city.origin.alt_m) + start)
    assert abs(_alt(w, w.run(6.0)) - start) < 0.5


# -- parameters, mission, time, streams ----------------------------------------------------


def test_param_read_by_index_and_unknown_name(world: World) -> None:
    w = world()
    (pv,) = w.send(M.MAVLink_param_request_read_message(1, 1, b"", 1))
    assert (pv.param_id, pv.param_index) == ("ROLL_LIMIT_DEG", 1)
    assert pv.param_count == len(w.send(M.MAVLink_param_request_list_message(1, 1)))
    assert w.send(M.MAVLink_param_request_read_message(1, 1, b"NO_SUCH_PARAM", -1)) == []


def test_mission_lists_for_an_empty_mission(world: World) -> None:
    w = world()
    (count,) = w.send(M.MAVLink_mission_request_list_message(1, 1, M.MAV_MISSION_TYPE_MISSION))
    assert count.count == 1
    (item,) = w.send(M.MAVLink_mission_request_int_message(1, 1, 0, M.MAV_MISSION_TYPE_MISSION))
    o = w.sim.city.origin
    assert (item.seq, item.command) == (0, M.MAV_CMD_NAV_WAYPOINT)
    assert (item.x, item.y) == (round(o.lat_deg * 1e7), round(o.lon_deg * 1e7))
    (fence,) = w.send(M.MAVLink_mission_request_list_message(1, 1, M.MAV_MISSION_TYPE_FENCE))
    assert fence.count == 0
    (ack,) = w.send(M.MAVLink_mission_request_int_message(1, 1, 1, M.MAV_MISSION_TYPE_MISSION))
    assert ack.get_type() == "MISSION_ACK"


def test_system_time_and_timesync_follow_the_simulated_clock(world: World) -> None:
    w = world()
    times = [m for m in w.run(3.0) if w.of("SYSTEM_TIME")(m)]
    assert len(times) >= 2
    for m in times:  # boot_unix_us = 0 in this world
        assert m.time_unix_usec == m.time_boot_ms * 1000
    (ts,) = w.send(M.MAVLink_timesync_message(0, 42))
    assert (ts.tc1, ts.ts1) == (round(w.t * 1e9), 42)
    assert w.send(M.MAVLink_timesync_message(5, 42)) == []  # a response is not answered


def test_message_interval_answers(world: World) -> None:
    w = world()
    set_iv, get_iv = M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_GET_MESSAGE_INTERVAL
    hud = M.MAVLINK_MSG_ID_VFR_HUD
    # set_message_interval(): an id with no ap_message is DENIED.
    assert w.command_long(set_iv, 60000, 100_000) == M.MAV_RESULT_DENIED
    assert w.command_long(set_iv, hud, 200_000) == M.MAV_RESULT_ACCEPTED
    assert len([m for m in w.run(2.0) if w.of("VFR_HUD")(m)]) == 10
    replies = w.send(M.MAVLink_command_long_message(1, 1, get_iv, 0, hud, 0, 0, 0, 0, 0, 0))
    assert [(m.get_type(), getattr(m, "interval_us", None)) for m in replies] == \
        [("COMMAND_ACK", None), ("MESSAGE_INTERVAL", 200_000)]
    # Below 1000 µs, negative values too, is 1 ms: once per physics tick here.
    assert w.command_long(set_iv, hud, -5) == M.MAV_RESULT_ACCEPTED
    assert len([m for m in w.run(1.0) if w.of("VFR_HUD")(m)]) == 50
    assert w.command_long(set_iv, hud, 0) == M.MAV_RESULT_ACCEPTED  # back to the default
    assert len([m for m in w.run(2.0) if w.of("VFR_HUD")(m)]) == 4
    # An unknown id: MESSAGE_INTERVAL(id, 0) "not available", then FAILED.
    replies = w.send(M.MAVLink_command_long_message(1, 1, get_iv, 0, 60000, 0, 0, 0, 0, 0, 0))
    assert replies[0].result == M.MAV_RESULT_FAILED
    assert (replies[1].message_id, replies[1].interval_us) == (60000, 0)


def test_autopilot_version_requests(world: World) -> None:
    w = world()
    caps = M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
    assert w.command_long(caps, 0) == M.MAV_RESULT_FAILED  # param1 must be 1
    replies = w.send(M.MAVLink_command_long_message(1, 1, caps, 0, 1, 0, 0, 0, 0, 0, 0))
    assert [m.get_type() for m in replies] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]
    sw = replies[1].flight_sw_version
    assert (sw >> 24, (sw >> 16) & 0xFF) == (4, 5)
    replies = w.send(M.MAVLink_command_long_message(
        1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
    assert [m.get_type() for m in replies] == ["COMMAND_ACK", "AUTOPILOT_VERSION"]


# -- PX4 -------------------------------------------------------------------------------------


def test_px4_custom_mode_bytes() -> None:
    # px4_custom_mode.h: union { struct { uint16 reserved; uint8 main_mode; uint8 sub_mode; };
    # uint32 data; }, little-endian on the wire.
    assert struct.pack("<I", PX4_HOLD) == bytes([0, 0, 4, 3])  # AUTO, AUTO_LOITER
    assert struct.pack("<I", PX4_OFFBOARD) == bytes([0, 0, 6, 0])
    assert struct.pack("<I", px4_custom_mode(4, 5)) == bytes([0, 0, 4, 5])  # AUTO.RTL


def test_px4_attitude_target_stream_enters_and_leaves_offboard(world: World) -> None:
    w = world(SimConfig(n_uavs=1, autopilot=Autopilot.PX4))
    assert _last(w, w.run(1.0), "HEARTBEAT").custom_mode == PX4_HOLD
    # HEARTBEAT every 100 ms, to see the mode change when it happens.
    assert w.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT,
                          100_000) == M.MAV_RESULT_ACCEPTED
    offboard = (M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
    phi = math.radians(-15.0)

    def stream(seconds: float, period: float) -> list[Any]:
        got = []
        for _ in range(round(seconds / period)):
            w.attitude_target(_q(phi), type_mask=0b00000111, thrust=0.6)
            got += w.run(period)
        return got

    # Commander: no offboard signal for 1 s yet -> TEMPORARILY_REJECTED.
    stream(0.8, 0.1)
    assert w.command_long(*offboard) == M.MAV_RESULT_TEMPORARILY_REJECTED
    # Slower than 2 Hz is no signal at all, however long it lasts.
    stream(3.0, 0.6)
    assert w.command_long(*offboard) == M.MAV_RESULT_TEMPORARILY_REJECTED
    stream(1.2, 0.1)
    assert w.command_long(*offboard) == M.MAV_RESULT_ACCEPTED
    got = stream(4.0, 0.1)
    assert abs(_last(w, got, "ATTITUDE").roll - phi) < math.radians(0.5)  # q flies
    # Setpoints stop: OFFBOARD for 0.5 s more, then offboard loss -> Hold.
    modes = []  # (s since the last setpoint, mode reported by the HEARTBEATs meanwhile)
    for k in range(1, 11):
        modes += [(0.1 * k, m.custom_mode) for m in w.run(0.1) if w.of("HEARTBEAT")(m)]
    assert all(mode == PX4_OFFBOARD for dt, mode in modes if dt < 0.45)
    assert all(mode == PX4_HOLD for dt, mode in modes if dt > 0.65)
    assert {mode for _, mode in modes} == {PX4_OFFBOARD, PX4_HOLD}


def test_px4_lockstep_step_answers_are_the_offboard_stream(world: World) -> None:
    # In lockstep the ground station answers once per step (ΔT = 1 s, slower than PX4's
    # 2 Hz): each answer stands for the stream through its step, so OFFBOARD holds while
    # every step is answered, and a step left unanswered is offboard loss 0.5 s after it.
    w = world(SimConfig(n_uavs=1, autopilot=Autopilot.PX4, lockstep=True,
                        initial_mode=PX4_OFFBOARD))
    v, phi = w.sim.vehicles[0], math.radians(-15.0)
    for _ in range(5):
        w.sim.step_begin()
        w.attitude_target(_q(phi), type_mask=0b00000111, thrust=0.6)
        assert w.sim.lockstep_ready()
        w.sim.step_end()
        assert v.custom_mode == PX4_OFFBOARD
    assert abs(v.airframe.state.phi - phi) < math.radians(0.5)
    w.sim.step_begin()  # nobody answers step 5 (a lockstep timeout)
    for _ in range(round(0.5 * w.sim.physics_hz)):
        w.sim.tick()
    assert v.custom_mode == PX4_OFFBOARD
    w.sim.step_end()
    assert v.custom_mode == PX4_HOLD


def _ftp(opcode: int, *, seq: int = 7, session: int = 0, data: bytes = b"") -> Any:
    """A MAVLink FTP request to vehicle 1, built with pymavlink's own message class."""
    head = struct.pack("<HBBBBBBI", seq, session, opcode, len(data), 0, 0, 0, 0)
    return M.MAVLink_file_transfer_protocol_message(0, 1, 1, list((head + data).ljust(251, b"\0")))


@pytest.mark.parametrize(("opcode", "data", "reply", "error"), [
    (4, b"@PARAM/param.pck", 129, 10),  # OpenFileRO: NAK FileNotFound
    (3, b"/", 129, 10),  # ListDirectory: NAK FileNotFound
    (15, b"", 129, 4),  # BurstReadFile: NAK InvalidSession
    (6, b"/x", 129, 1),  # CreateFile: NAK Fail
    (99, b"", 129, 7),  # not an opcode: NAK UnknownCommand
    (2, b"", 128, None),  # ResetSessions: ACK
])
def test_ftp_requests_are_answered_as_by_a_server_without_files(
        world: World, opcode: int, data: bytes, reply: int, error: int | None) -> None:
    w = world()
    got = w.send(_ftp(opcode, seq=7, session=3, data=data))
    [msg] = [m for m in got if m.get_type() == "FILE_TRANSFER_PROTOCOL"]
    assert (msg.target_system, msg.target_component) == (255, 190)
    payload = bytes(msg.payload)
    seq, session, op, size, req_opcode = struct.unpack_from("<HBBBB", payload)
    assert (seq, session, op, req_opcode) == (8, 3, reply, opcode)
    if error is None:
        assert size == 0
    else:
        assert (size, payload[12]) == (1, error)


def test_sys_status_reports_the_absent_fence_healthy(world: World) -> None:
    """GCS_MAVLINK::update_sensor_status_flags(): no fence, so GEOFENCE is neither present
    nor enabled, and healthy (MAVProxy announces "fence breach" on a clear health bit)."""
    w = world()
    status = _last(w, w.run(2.0), "SYS_STATUS")
    fence = M.MAV_SYS_STATUS_GEOFENCE
    assert status.onboard_control_sensors_health & fence
    assert not status.onboard_control_sensors_present & fence
    assert not status.onboard_control_sensors_enabled & fence
