"""The ArduPlane profile over real loopback UDP: streams, commands, rejections, guidance."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from gcs.mavlink import dialect as M
from planner.geodesy import GeodeticOrigin
from sim_bridge.simulator import SimConfig
from sim_bridge.vehicle import GRAVITY

from .conftest import SimHarness, angle_diff

GUIDED, LOITER, RTL = 15, 12, 11
Make = Callable[..., SimHarness]


def test_heartbeat_identifies_armed_fixed_wing_ardupilot_in_loiter(harness: Make) -> None:
    h = harness(SimConfig(n_uavs=3))
    for sysid in (1, 2, 3):
        hb = h.wait_for(h.of("HEARTBEAT", sysid))
        assert hb.type == M.MAV_TYPE_FIXED_WING
        assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.custom_mode == LOITER
        assert hb.get_srcComponent() == 1


def test_streams_arrive_with_the_simulated_clock(harness: Make) -> None:
    h = harness()
    names = {"SYS_STATUS", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD",
             "HOME_POSITION", "SYSTEM_TIME"}
    seen = {m.get_type() for m in h.collect(lambda m: m.get_srcSystem() == 1, 1.5)}
    assert names <= seen
    gpi = [m for m in h.received if h.of("GLOBAL_POSITION_INT")(m)]
    # At --speed 10, 1.5 s of wall clock is ~15 s of simulated time.
    assert gpi[-1].time_boot_ms - gpi[0].time_boot_ms > 8000
    assert abs(gpi[-1].relative_alt - 100_000) < 1000  # UAV 0 flies at 100 m


@pytest.mark.parametrize("via", ["COMMAND_LONG", "SET_MODE"])
def test_switch_to_guided_is_heard_in_heartbeat(harness: Make, via: str) -> None:
    h = harness()
    if via == "COMMAND_LONG":
        assert h.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    else:
        h.send(M.MAVLink_set_mode_message(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED))
        # ArduPlane 4.5 sends no COMMAND_ACK for SET_MODE: by the ACK of the command sent
        # after it (same socket, same order), none for command 11 has come.
        assert h.command_long(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == \
            M.MAV_RESULT_ACCEPTED
        assert not [m for m in h.received if m.get_type() == "COMMAND_ACK" and m.command == 11]
    hb = h.wait_mode(GUIDED)
    assert hb.base_mode & M.MAV_MODE_FLAG_GUIDED_ENABLED
    other = h.wait_for(h.of("HEARTBEAT", 2))
    assert other.custom_mode == LOITER


def test_mode_rejections(harness: Make) -> None:
    h = harness()
    assert h.set_mode(9) == M.MAV_RESULT_FAILED  # no mode 9 in Plane
    assert h.set_mode(19) == M.MAV_RESULT_FAILED  # QLOITER without a quadplane
    assert h.command_long(M.MAV_CMD_DO_SET_MODE, 0, GUIDED) == M.MAV_RESULT_DENIED
    assert h.wait_for(h.of("HEARTBEAT")).custom_mode == LOITER


def test_rtl_and_loiter_commands(harness: Make) -> None:
    h = harness()
    assert h.command_long(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == M.MAV_RESULT_ACCEPTED
    h.wait_mode(RTL)
    assert h.command_int(M.MAV_CMD_NAV_LOITER_UNLIM) == M.MAV_RESULT_ACCEPTED
    h.wait_mode(LOITER)


def test_unknown_command_is_unsupported(harness: Make) -> None:
    h = harness()
    assert h.command_long(M.MAV_CMD_DO_SET_SERVO, 9, 1500) == M.MAV_RESULT_UNSUPPORTED
    assert h.command_int(M.MAV_CMD_DO_SET_SERVO, params=(9, 1500)) == M.MAV_RESULT_UNSUPPORTED


def test_arm_accepted_and_disarm_in_flight_refused(harness: Make) -> None:
    h = harness()
    assert h.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert h.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_FAILED
    assert h.command_long(M.MAV_CMD_COMPONENT_ARM_DISARM, 2) == M.MAV_RESULT_UNSUPPORTED
    assert h.wait_for(h.of("HEARTBEAT")).base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED


def test_guided_only_commands_fail_outside_guided(harness: Make) -> None:
    h = harness()
    assert h.command_int(M.MAV_CMD_GUIDED_CHANGE_HEADING, params=(1, 90)) == \
        M.MAV_RESULT_FAILED
    assert h.command_int(M.MAV_CMD_GUIDED_CHANGE_ALTITUDE, z=150) == M.MAV_RESULT_FAILED
    lat, lon = _latlon(h, 0.0, 0.0)
    assert h.command_int(M.MAV_CMD_DO_REPOSITION, x=lat, y=lon, z=100) == M.MAV_RESULT_FAILED


def test_out_of_range_parameters_are_denied(harness: Make) -> None:
    h = harness()
    assert h.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    assert h.command_int(M.MAV_CMD_GUIDED_CHANGE_HEADING, params=(1, 360)) == \
        M.MAV_RESULT_DENIED
    assert h.command_int(M.MAV_CMD_GUIDED_CHANGE_HEADING, params=(7, 90)) == \
        M.MAV_RESULT_DENIED
    assert h.command_int(M.MAV_CMD_GUIDED_CHANGE_ALTITUDE, z=0.0) == M.MAV_RESULT_DENIED
    assert h.command_int(M.MAV_CMD_GUIDED_CHANGE_ALTITUDE, frame=M.MAV_FRAME_LOCAL_NED,
                         z=150) == M.MAV_RESULT_DENIED
    assert h.command_int(M.MAV_CMD_DO_REPOSITION, x=950_000_000, y=0, z=100) == \
        M.MAV_RESULT_DENIED
    # Plane has no COMMAND_LONG form of DO_REPOSITION (it carries a location).
    assert h.command_long(M.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 40.0, -74.0, 100) == \
        M.MAV_RESULT_UNSUPPORTED


def _latlon(h: SimHarness, x: float, y: float) -> tuple[int, int]:
    o: GeodeticOrigin = h.sim.city.origin
    lat, lon, _ = o.to_geodetic(x, y, 0.0)
    return round(float(lat) * 1e7), round(float(lon) * 1e7)


def _xy(h: SimHarness, msg: object) -> tuple[float, float]:
    x, y, _ = h.sim.city.origin.to_enu(msg.lat * 1e-7, msg.lon * 1e-7,  # type: ignore[attr-defined]
                                       h.sim.city.origin.alt_m)
    return float(x), float(y)


def test_bank_command_gives_coordinated_turn_rate(harness: Make) -> None:
    h = harness(speed=5.0)
    assert h.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    phi = math.radians(25.0)
    samples = []
    for _ in range(12):  # a SET_ATTITUDE_TARGET per ~1 s of simulated time
        h.bank(phi)
        samples += h.collect(h.of("ATTITUDE"), 0.2)
    settled = [m for m in samples if abs(m.roll - phi) < 1e-3]
    assert len(settled) >= 4
    a, b = settled[0], settled[-1]
    rate = angle_diff(b.yaw, a.yaw) / ((b.time_boot_ms - a.time_boot_ms) / 1000.0)
    expected = GRAVITY * math.tan(phi) / 29.0
    assert rate == pytest.approx(expected, rel=0.05)


def test_attitude_override_times_out_after_3_s(harness: Make) -> None:
    h = harness(speed=4.0)
    assert h.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    before_ms = h.wait_for(h.of("ATTITUDE")).time_boot_ms
    h.bank(math.radians(-30.0))
    after_ms = h.wait_for(h.of("ATTITUDE")).time_boot_ms  # the command came in between
    held, released = [], []
    for m in h.collect(h.of("ATTITUDE"), 2.0):  # ~8 s simulated
        if m.time_boot_ms - after_ms >= 2200 and m.time_boot_ms - before_ms < 2950:
            held.append(m.roll)
        elif m.time_boot_ms - after_ms > 4500:
            released.append(m.roll)
    assert held and released
    assert all(abs(r - math.radians(-30.0)) < 0.03 for r in held)
    # After 3 s GUIDED loiters again about its point, clockwise: the bank turns positive.
    assert max(released) > 0.1


def test_do_reposition_ends_in_loiter_about_the_point(harness: Make) -> None:
    h = harness(speed=25.0)
    lat, lon = _latlon(h, 300.0, 300.0)
    # With MAV_DO_REPOSITION_FLAGS_CHANGE_MODE the vehicle enters GUIDED from LOITER.
    assert h.command_int(M.MAV_CMD_DO_REPOSITION, params=(-1, 1, 150.0, 0), x=lat, y=lon,
                         z=120.0) == M.MAV_RESULT_ACCEPTED
    h.wait_mode(GUIDED)
    tail = [m for m in h.collect(h.of("GLOBAL_POSITION_INT"), 3.0)][-20:]  # after ~75 s
    dists = [math.dist(_xy(h, m), (300.0, 300.0)) for m in tail]
    assert all(abs(d - 150.0) < 15.0 for d in dists)
    assert abs(tail[-1].relative_alt / 1000.0 - 120.0) < 2.0


def test_guided_change_heading_flies_the_heading(harness: Make) -> None:
    h = harness(speed=20.0)
    assert h.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    assert h.command_int(M.MAV_CMD_GUIDED_CHANGE_HEADING, params=(1, 270.0, 5.0)) == \
        M.MAV_RESULT_ACCEPTED
    tail = h.collect(h.of("VFR_HUD"), 2.0)[-5:]
    assert all(abs(m.heading - 270) <= 2 for m in tail)


def test_guided_change_altitude_climbs(harness: Make) -> None:
    h = harness(speed=20.0)
    assert h.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    assert h.command_int(M.MAV_CMD_GUIDED_CHANGE_ALTITUDE, z=140.0) == M.MAV_RESULT_ACCEPTED
    tail = h.collect(h.of("GLOBAL_POSITION_INT"), 1.5)[-3:]
    assert all(abs(m.relative_alt - 140_000) < 500 for m in tail)


def test_set_position_target_changes_altitude_only(harness: Make) -> None:
    h = harness(speed=20.0)
    assert h.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    lat, lon = _latlon(h, 5000.0, -5000.0)
    for _ in range(5):
        h.send(M.MAVLink_set_position_target_global_int_message(
            0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, lat, lon, 130.0,
            0, 0, 0, 0, 0, 0, 0, 0))
        h.collect(lambda m: False, 0.1)
    tail = h.collect(h.of("GLOBAL_POSITION_INT"), 1.5)[-12:]
    # Still circling its GUIDED point (not heading for the far-away lat/lon) ...
    start = h.sim.vehicles[0].guided.wp_xy
    assert all(math.dist(_xy(h, m), start) < 200.0 for m in tail)
    # ... at the new altitude.
    assert all(abs(m.relative_alt - 130_000) < 500 for m in tail)


def test_params_read_list_and_set(harness: Make) -> None:
    h = harness()
    h.send(M.MAVLink_param_request_read_message(1, 1, b"ROLL_LIMIT_DEG", -1))
    pv = h.wait_for(h.of("PARAM_VALUE"))
    assert pv.param_id == "ROLL_LIMIT_DEG" and pv.param_value == 45.0
    h.send(M.MAVLink_param_request_list_message(1, 1))
    names = {m.param_id for m in h.collect(h.of("PARAM_VALUE"), 0.5)}
    assert {"AIRSPEED_CRUISE", "WP_LOITER_RAD", "ROLL_LIMIT_DEG"} <= names
    h.send(M.MAVLink_param_set_message(1, 1, b"WP_LOITER_RAD", 150.0,
                                       M.MAV_PARAM_TYPE_INT16))
    assert h.wait_for(h.of("PARAM_VALUE")).param_value == 150.0


def test_mission_list_is_home_only(harness: Make) -> None:
    h = harness()
    h.send(M.MAVLink_mission_request_list_message(1, 1, M.MAV_MISSION_TYPE_MISSION))
    assert h.wait_for(h.of("MISSION_COUNT")).count == 1
    h.send(M.MAVLink_mission_request_int_message(1, 1, 0, M.MAV_MISSION_TYPE_MISSION))
    item = h.wait_for(h.of("MISSION_ITEM_INT"))
    home = h.wait_for(h.of("HOME_POSITION"))
    assert (item.seq, item.x, item.y) == (0, home.latitude, home.longitude)


def test_timesync_autopilot_version_and_message_interval(harness: Make) -> None:
    h = harness()
    h.send(M.MAVLink_timesync_message(0, 123456789))
    ts = h.wait_for(h.of("TIMESYNC"))
    assert ts.ts1 == 123456789 and ts.tc1 > 0
    assert h.command_long(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == \
        M.MAV_RESULT_ACCEPTED
    av = h.wait_for(h.of("AUTOPILOT_VERSION"))
    assert av.flight_sw_version >> 24 == 4
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    assert h.command_long(M.MAV_CMD_REQUEST_MESSAGE, 9999) == M.MAV_RESULT_FAILED
    # VFR_HUD at 10 Hz of simulated time instead of 2 Hz.
    assert h.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD,
                          100_000) == M.MAV_RESULT_ACCEPTED
    h.collect(lambda m: False, 0.2)
    huds = h.collect(h.of("VFR_HUD"), 1.0)
    gpis = [m for m in h.received[-2000:] if h.of("GLOBAL_POSITION_INT")(m)]
    assert len(huds) >= 80  # ~10 simulated seconds at 10 Hz
    assert len(gpis) < len(h.received)
    assert h.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_VFR_HUD, -1) == \
        M.MAV_RESULT_ACCEPTED
    h.collect(lambda m: False, 0.2)
    assert not h.collect(h.of("VFR_HUD"), 0.5)


def test_an_altitude_that_cannot_be_flown_is_refused_and_the_simulator_flies_on(
        harness: Make) -> None:
    # One NaN from any ground station on an unsigned output used to end the simulator
    # ("cannot convert float NaN to integer" when the next GLOBAL_POSITION_INT was built).
    h = harness(speed=20.0)
    assert h.set_mode(GUIDED) == M.MAV_RESULT_ACCEPTED
    for z in (math.nan, math.inf, -100.0):
        assert h.command_int(M.MAV_CMD_GUIDED_CHANGE_ALTITUDE, z=z) == M.MAV_RESULT_DENIED
    lat, lon = _latlon(h, 0.0, 0.0)
    for alt in (math.nan, -100.0):
        h.send(M.MAVLink_set_position_target_global_int_message(
            0, 1, 1, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0b110111111000, lat, lon, alt,
            0, 0, 0, 0, 0, 0, 0, 0))
    tail = h.collect(h.of("GLOBAL_POSITION_INT"), 1.0)[-3:]
    assert tail and all(m.relative_alt > 50_000 for m in tail)  # still at its altitude
    assert h.sim.vehicles[0].guided.alt > 0.0
