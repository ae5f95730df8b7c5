"""Guidance output per autopilot profile, checked on the bytes that leave."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from gcs.guidance_out import (
    ATTITUDE_ROLL_ONLY,
    PX4_HOLD,
    PX4_OFFBOARD,
    GuidanceOutput,
    Profile,
    point_ahead,
    profile_for,
    safe_mode,
    set_mode_request,
)
from gcs.mavlink import MavlinkCodec, MessageReceived, dialect
from gcs.resolution import position_from_wire
from planner.geodesy import GeodeticOrigin
from planner.session import GRAVITY

M = dialect
ORIGIN = GeodeticOrigin(40.7484, -73.9857, 10.0)
STRAIGHT = np.array([[0.0, 29.0 * (k + 1), 100.0] for k in range(15)])


def wire(msg: Any) -> Any:
    gcs = MavlinkCodec()
    raw = gcs.encode(msg, now_us=1_700_000_000_000_000)
    rx = MavlinkCodec(system_id=1, component_id=1)
    rx.receive_datagram(raw, now_us=1_700_000_000_000_000)
    (event,) = rx.events_received()
    assert isinstance(event, MessageReceived)
    return event.msg


def output(profile: Profile) -> GuidanceOutput:
    return GuidanceOutput(system_id=1, component_id=1, profile=profile, origin=ORIGIN,
                          altitude=100.0, r_min=100.0)


def test_profile_from_heartbeat_autopilot() -> None:
    assert profile_for("auto", M.MAV_AUTOPILOT_ARDUPILOTMEGA) is Profile.ARDUPILOT
    assert profile_for("auto", M.MAV_AUTOPILOT_PX4) is Profile.PX4
    assert profile_for("auto", M.MAV_AUTOPILOT_GENERIC) is Profile.POSITION
    assert profile_for("position", M.MAV_AUTOPILOT_ARDUPILOTMEGA) is Profile.POSITION


def test_ardupilot_sends_roll_only_attitude_target_with_phi_in_q() -> None:
    # ψ̇ = 0.15 rad/s at 29 m/s: φ = atan(v·ψ̇/g).
    phi = math.atan(29.0 * 0.15 / GRAVITY)
    messages, commands = output(Profile.ARDUPILOT).plan(
        3.0, 3000, bank=phi, position=(0.0, 0.0), path=STRAIGHT)
    assert commands == []
    (msg,) = [wire(m) for m in messages]
    assert msg.get_type() == "SET_ATTITUDE_TARGET"
    assert msg.type_mask == 0b11000110 == ATTITUDE_ROLL_ONLY
    assert msg.type_mask & M.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE  # 128 set
    assert msg.type_mask & M.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE  # 64 set: TECS throttle
    assert not msg.type_mask & M.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE  # roll from q
    w, x, y, z = msg.q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    assert roll == pytest.approx(phi, abs=1e-6)
    assert (msg.time_boot_ms, msg.target_system, msg.target_component) == (3000, 1, 1)


def test_ardupilot_resends_inside_the_3_s_override_timeout() -> None:
    out = output(Profile.ARDUPILOT)
    assert out.keepalive(0.0) == []  # nothing planned yet: nothing to repeat
    out.plan(10.0, 10_000, bank=0.2, position=(0.0, 0.0), path=STRAIGHT)
    assert out.keepalive(11.0) == []
    again = out.keepalive(11.5)
    assert len(again) == 1 and again[0].time_boot_ms == 10_000  # the same setpoint
    assert out.resend_s < 3.0


def test_ardupilot_altitude_by_guided_change_altitude_once() -> None:
    out = output(Profile.ARDUPILOT)
    request = out.altitude_request()
    assert request is not None and request.command == M.MAV_CMD_GUIDED_CHANGE_ALTITUDE
    assert request.as_int and request.frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT
    assert request.z == 100.0
    assert out.altitude_request() is None
    out.altitude_lost()
    assert out.altitude_request() is not None


def test_px4_streams_before_it_asks_for_offboard() -> None:
    out = output(Profile.PX4)
    assert out.mode_request(0.0, PX4_HOLD) is None  # not streaming yet
    t = 0.0
    sent = []
    # PX4 engages OFFBOARD after more than a second of stream; asked at 1.5 s, not before.
    while t < 1.5:
        sent += out.keepalive(t)
        assert out.mode_request(t, PX4_HOLD) is None
        t = round(t + 0.1, 6)
    assert len(sent) >= 7  # >= 5 Hz
    request = out.mode_request(1.5, PX4_HOLD)
    assert request is not None and request.command == M.MAV_CMD_DO_SET_MODE
    assert request.params == (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6.0, 0.0)  # OFFBOARD
    assert out.mode_request(2.0, PX4_OFFBOARD) is None


def test_px4_position_target_lies_2_rmin_ahead_on_the_path() -> None:
    out = output(Profile.PX4)
    messages, _ = out.plan(5.0, 5000, bank=0.0, position=(0.0, 0.0), path=STRAIGHT)
    (msg,) = [wire(m) for m in messages]
    assert msg.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"
    assert msg.coordinate_frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT and msg.alt == 100.0
    x, y, _ = position_from_wire(ORIGIN, msg.lat_int, msg.lon_int, 0)
    assert math.hypot(x, y) >= 200.0 - 0.02


def test_position_mode_repositions_at_least_2_rmin_ahead() -> None:
    out = output(Profile.POSITION)
    messages, (request,) = out.plan(5.0, 5000, bank=0.0, position=(0.0, 0.0), path=STRAIGHT)
    assert request.command == M.MAV_CMD_DO_REPOSITION and request.as_int
    x, y, _ = position_from_wire(ORIGIN, request.x, request.y, 0)
    assert math.hypot(x, y) >= 200.0 - 0.02
    (marker,) = [wire(m) for m in messages]  # altitude-only target: marks the step
    assert marker.get_type() == "SET_POSITION_TARGET_GLOBAL_INT" and marker.type_mask & 0b11


@given(st.floats(0.0, 2 * math.pi), st.floats(-0.05, 0.05), st.floats(50.0, 400.0))
def test_point_ahead_is_never_nearer_than_asked(psi: float, rate: float, dist: float) -> None:
    headings = psi + rate * np.arange(15)
    path = np.cumsum(np.stack([29 * np.sin(headings), 29 * np.cos(headings)], axis=1), axis=0)
    px, py = point_ahead((0.0, 0.0), path, dist)
    assert math.hypot(px, py) >= dist - 1e-6


def test_safe_mode_is_loiter() -> None:
    assert safe_mode(Profile.ARDUPILOT) == 12
    assert safe_mode(Profile.PX4) == PX4_HOLD
    req = set_mode_request(Profile.ARDUPILOT, 12, "exit")
    assert req.params == (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 12.0)


def test_ardupilot_holds_a_bank_only_over_the_horizon_the_envelope_checked() -> None:
    # Re-sent for ever, a shallow bank is a wide circle the envelope never saw: past the
    # plan's horizon (its path's steps · ΔT) only the altitude-only marker goes, and
    # ArduPlane drops the roll override 3 s later for its GUIDED point.
    out = output(Profile.ARDUPILOT)
    horizon = len(STRAIGHT) * out.dt
    out.plan(10.0, 10_000, bank=0.1, position=(0.0, 0.0), path=STRAIGHT)
    resent = [t for t in np.arange(11.5, 10.0 + horizon + 0.01, 0.5) if out.keepalive(float(t))]
    assert resent  # within the horizon the bank is kept alive
    late = 10.0 + horizon + 0.5
    assert out.keepalive(late) == [] and out.keepalive(late + 5.0) == []
    (marker,) = [wire(m) for m in out.hold(late, round(late * 1000))]
    assert marker.get_type() == "SET_POSITION_TARGET_GLOBAL_INT"  # the altitude alone
    # A new plan brings the bank back.
    out.plan(late + 1.0, round((late + 1.0) * 1000), bank=0.1, position=(0.0, 0.0),
             path=STRAIGHT)
    assert [wire(m).get_type() for m in out.hold(late + 1.5, 0)] == ["SET_ATTITUDE_TARGET"]
