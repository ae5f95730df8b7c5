"""The ground station's policy, fed events alone (no socket, no clock, no asyncio).

Each test drives :class:`gcs.station.GroundStation` with decoded MAVLink messages (real
frames: encoded by a vehicle's codec, decoded by the station's), MQTT payloads, operator
commands and ``tick(now)``, and checks the actions it asks for and its status.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np
import pytest

from gcs.gcs_config import gcs_settings
from gcs.guidance_out import ARDUPLANE_GUIDED
from gcs.mavlink import MavlinkCodec, MessageReceived, dialect
from gcs.resolution import position_to_wire
from gcs.settings import load_map, load_settings
from gcs.station import (
    GroundStation,
    LeaveSafe,
    OperatorCommandError,
    RunCommands,
    SendMessages,
    StepPlanned,
)

M = dialect
LOITER = 12
EPOCH_US = 1_700_000_000_000_000


@pytest.fixture(scope="module")
def world() -> tuple[Any, Any, Any]:
    s = load_settings(None)
    return s, load_map(s.map), gcs_settings(s)


def _station(world: tuple[Any, Any, Any], **gcs: Any) -> GroundStation:
    s, city, settings = world
    settings = dataclasses.replace(settings, vehicles=(1, 2), wait_for_camera=False, **gcs)
    return GroundStation(city, s.planner, settings)


class _Plane:
    """A vehicle's side of the wire: its messages as real frames, decoded by the station's
    own codec, so that source ids and wire types are what a link delivers."""

    def __init__(self, station: GroundStation, sysid: int) -> None:
        self.station, self.sysid = station, sysid
        self.tx = MavlinkCodec(system_id=sysid, component_id=1)
        self.rx = MavlinkCodec(system_id=255, component_id=0)
        cx, cy = station.fence.centroid
        self.x, self.y = cx + 150.0 * sysid, cy

    def send(self, msg: Any, now: float) -> None:
        self.rx.receive_datagram(self.tx.encode(msg, now_us=0), now_us=0)
        for event in self.rx.events_received():
            assert isinstance(event, MessageReceived)
            self.station.receive(event.msg, link=0, now=now)

    def report(self, t: float, *, mode: int = ARDUPLANE_GUIDED, z: float = 100.0,
               now: float | None = None) -> None:
        """HEARTBEAT in ``mode``, SYSTEM_TIME, GLOBAL_POSITION_INT and ATTITUDE of time t."""
        now = t if now is None else now
        ms = round(t * 1000)
        w = position_to_wire(self.station.city.origin, self.x, self.y, z)
        self.send(M.MAVLink_heartbeat_message(
            M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED, mode,
            M.MAV_STATE_ACTIVE, 3), now)
        self.send(M.MAVLink_system_time_message(EPOCH_US + ms * 1000, ms), now)
        self.send(M.MAVLink_global_position_int_message(ms, w.lat_e7, w.lon_e7, w.alt_mm,
                                                        w.relative_alt_mm, 0, 0, 0, 0), now)
        self.send(M.MAVLink_attitude_message(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), now)


def _fly(station: GroundStation, planes: list[_Plane], t: float, **kw: Any) -> list[Any]:
    for p in planes:
        p.report(t, **kw)
    return station.actions_to_do()


def _cue(station: GroundStation) -> None:
    cx, cy = station.fence.centroid
    lat, lon, _ = station.city.origin.to_geodetic(cx, cy, 0.0)
    station.operator(json.dumps({"cmd": "cue", "lat": lat, "lon": lon}))


def _two_flying(world: tuple[Any, Any, Any]) -> tuple[GroundStation, _Plane, _Plane]:
    """A station with a cue and vehicles 1 and 2 heard in GUIDED at t = 1 s."""
    station = _station(world)
    a, b = _Plane(station, 1), _Plane(station, 2)
    _cue(station)
    _fly(station, [a, b], 1.0)
    return station, a, b


def _setpoints(actions: list[Any], sysid: int) -> list[Any]:
    return [m for a in actions if isinstance(a, SendMessages) and a.system_id == sysid
            for m in a.messages if m.get_type() == "SET_ATTITUDE_TARGET"]


def test_a_new_vehicle_is_greeted_and_set_up(world: tuple[Any, Any, Any]) -> None:
    station = _station(world)
    actions = _fly(station, [_Plane(station, 1)], 1.0)
    greet = actions[0]
    assert isinstance(greet, SendMessages) and greet.messages[0].get_type() == "HEARTBEAT"
    commands = [r.command for a in actions if isinstance(a, RunCommands) for r in a.requests]
    assert M.MAV_CMD_SET_MESSAGE_INTERVAL in commands  # the streams it needs
    assert M.MAV_CMD_GUIDED_CHANGE_ALTITUDE in commands  # its own altitude, in GUIDED


def test_a_step_waits_for_every_vehicle_then_answers_both(world: tuple[Any, Any, Any]) -> None:
    station, a, b = _two_flying(world)
    a.report(2.0)
    assert not any(isinstance(x, StepPlanned) for x in station.actions_to_do())
    b.report(2.0)
    actions = station.actions_to_do()
    assert [x.t for x in actions if isinstance(x, StepPlanned)] == [2.0]
    # Each answered with the step's time_boot_ms, which a lockstep simulator matches.
    for sysid in (1, 2):
        assert [m.time_boot_ms for m in _setpoints(actions, sysid)] == [2000]
    assert station.status()["counters"]["steps_short"] == 0


def test_a_missing_vehicle_is_waited_for_only_the_step_grace(
        world: tuple[Any, Any, Any]) -> None:
    station = _station(world)  # vehicles 1 and 2 expected; 2 is never heard
    a = _Plane(station, 1)
    _cue(station)
    _fly(station, [a], 1.0)
    station.tick(1.0 + station.gcs.step_grace / 2)
    assert not any(isinstance(x, StepPlanned) for x in station.actions_to_do())
    station.tick(1.0 + station.gcs.step_grace + 0.01)
    actions = station.actions_to_do()
    assert [x.t for x in actions if isinstance(x, StepPlanned)] == [1.0]
    assert [m.time_boot_ms for m in _setpoints(actions, 1)] == [1000]
    assert station.status()["counters"]["steps_short"] == 1


def test_a_mode_change_nobody_asked_for_is_a_take_over(world: tuple[Any, Any, Any]) -> None:
    station, a, b = _two_flying(world)
    _fly(station, [a, b], 2.0)
    a.report(3.0, mode=LOITER)  # a pilot, a second ground station
    b.report(3.0)
    actions = station.actions_to_do()
    assert not _setpoints(actions, 1) and _setpoints(actions, 2)
    # Nothing that flies it: its camera mount is only let go of (DO_SET_ROI_NONE, so that
    # the pilot's gimbal sticks work again).
    assert [r.command for x in actions if isinstance(x, RunCommands) and x.system_id == 1
            for r in x.requests] == [M.MAV_CMD_DO_SET_ROI_NONE]
    uav = station.status()["uavs"][0]
    assert (uav["held"], uav["planned"]) == ("pilot", False)
    assert station.counters.vehicles_taken == 1
    # Only an operator's resume hands it back: GUIDED is asked for again.
    station.resume()
    again = [r for x in station.actions_to_do() if isinstance(x, RunCommands)
             for r in x.requests if x.system_id == 1]
    assert [r.command for r in again] == [M.MAV_CMD_DO_SET_MODE]
    assert again[0].params[1] == ARDUPLANE_GUIDED


def test_pause_asks_every_vehicle_for_loiter_and_stops_planning(
        world: tuple[Any, Any, Any]) -> None:
    station, a, b = _two_flying(world)
    station.operator(json.dumps({"cmd": "pause"}))
    (leave,) = [x for x in station.actions_to_do() if isinstance(x, LeaveSafe)]
    assert sorted(sysid for sysid, _, _ in leave.requests) == [1, 2]
    assert {r.params[1] for _, _, r in leave.requests} == {LOITER}
    actions = _fly(station, [a, b], 2.0, mode=LOITER)
    assert not any(isinstance(x, StepPlanned) for x in actions)
    assert station.counters.vehicles_taken == 0  # its own LOITER is no take-over
    with pytest.raises(OperatorCommandError, match="every vehicle is paused"):
        station.resume(1)


def test_a_vehicle_on_the_ground_is_held_and_the_other_planned(
        world: tuple[Any, Any, Any]) -> None:
    station, a, b = _two_flying(world)
    a.report(2.0, z=0.0)
    b.report(2.0)
    actions = station.actions_to_do()
    assert any(isinstance(x, StepPlanned) for x in actions)
    assert station.last_plan is not None and len(station.last_plan.commands) == 1
    assert station.counters.vehicles_grounded == 1
    assert station.status()["uavs"][0]["planned"] is False


def test_a_silent_vehicle_is_lost_and_the_other_flies_on(world: tuple[Any, Any, Any]) -> None:
    station, _, b = _two_flying(world)
    t = 1.0
    for _ in range(6):  # vehicle 1 silent from t = 1
        t += 1.0
        b.report(t)
        station.tick(t)
        station.actions_to_do()
    assert station.counters.vehicles_lost == 1
    assert station.status()["uavs"][0]["live"] is False
    assert station.last_plan is not None and station.last_plan.t == t
    assert len(station.last_plan.commands) == 1


def test_a_retained_command_is_not_obeyed(world: tuple[Any, Any, Any]) -> None:
    station = _station(world)
    _fly(station, [_Plane(station, 1)], 1.0)
    station.mqtt_received("persense/cmd", b'{"cmd": "pause"}', retained=True, now=1.0)
    assert not station.paused and station.counters.operator_retained == 1
    station.mqtt_received("persense/cmd", b'{"cmd": "pause"}', now=1.0)
    assert station.paused


def test_each_operator_command_s_outcome_is_in_the_status_under_its_id(
        world: tuple[Any, Any, Any]) -> None:
    """Accepted, refused by the schema (its id still read), refused for the station's state,
    and a retained one ignored: each under the id its client chose, with why."""
    station = _station(world)
    _fly(station, [_Plane(station, 1)], 1.0)
    cmd = "persense/cmd"
    station.mqtt_received(cmd, b'{"cmd": "level", "level": "road", "id": "a1"}', now=1.0)
    station.mqtt_received(cmd, b'{"cmd": "level", "level": "most", "id": "a2"}', now=1.0)
    station.mqtt_received(cmd, b'{"cmd": "cue", "lat": 0, "lon": 0, "id": "a3"}', now=1.0)
    station.mqtt_received(cmd, b'{"cmd": "pause", "id": "a4"}', retained=True, now=1.0)
    station.mqtt_received(cmd, b'{"cmd": "pause", "id": "bad id"}', now=1.0)
    outcomes = {o["id"]: o for o in station.status()["last_commands"]}
    assert outcomes["a1"] == {"id": "a1", "cmd": "level", "ok": True, "reason": None,
                              "t": 1.0}
    assert not outcomes["a2"]["ok"] and "level must be one of" in outcomes["a2"]["reason"]
    assert outcomes["a3"]["cmd"] == "cue" and not outcomes["a3"]["ok"]
    assert "outside the operating area" in outcomes["a3"]["reason"]
    assert not outcomes["a4"]["ok"] and outcomes["a4"]["reason"].startswith("retained")
    assert not outcomes[None]["ok"] and "id must be" in outcomes[None]["reason"]
    assert station.session.config.prediction.level == "road" and not station.paused
    for i in range(20):
        station.operator(json.dumps({"cmd": "resume", "id": f"r{i}"}))
    assert [o["id"] for o in station.status()["last_commands"]] == [f"r{i}" for i in
                                                                   range(12, 20)]


def test_an_mqtt_copy_of_a_camera_sighting_is_fused_once(world: tuple[Any, Any, Any]) -> None:
    station = _station(world, detection_sources=("mavlink", "mqtt"))
    a = _Plane(station, 1)
    _fly(station, [a], 1.0)
    cx, cy = station.fence.centroid
    lat, lon, _ = station.city.origin.to_geodetic(cx, cy, 0.0)
    doc = {"target_id": 1, "lat": lat, "lon": lon, "h_acc": 3.0,
           "time_unix_us": EPOCH_US + 1_000_000, "source": {"sysid": 1}}
    station.mqtt_received("persense/detections/1", json.dumps(doc).encode(), now=1.0)
    a.send(M.MAVLink_camera_tracking_geo_status_message(
        M.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, round(lat * 1e7), round(lon * 1e7), 0.0, 3.0,
        1.0, 0.0, 0.0, 0.0, 1.0, 100.0, 0.0, float("nan"), 0), 1.0)
    counters = station.status()["counters"]
    assert counters["detections_duplicate"] == 1
    assert counters["detections_mqtt"] == counters["detections_mavlink"] == 1
    # The camera's own report won: only it waits to be fused.
    assert [d.source for d in station._pending] == [1]


def test_a_failed_altitude_command_is_asked_again(world: tuple[Any, Any, Any]) -> None:
    station = _station(world)
    a = _Plane(station, 1)
    actions = _fly(station, [a], 1.0)
    (alt,) = [r for x in actions if isinstance(x, RunCommands) for r in x.requests
              if r.command == M.MAV_CMD_GUIDED_CHANGE_ALTITUDE]
    station.command_finished(1, alt, error="no COMMAND_ACK")
    assert station.counters.commands_failed == 1
    # Re-entering GUIDED asks again, and so does nothing else: a command in flight is not
    # asked twice.
    a.report(2.0, mode=LOITER)
    station.resume()
    station.actions_to_do()
    a.report(3.0)
    again = [r for x in station.actions_to_do() if isinstance(x, RunCommands)
             for r in x.requests if r.command == M.MAV_CMD_GUIDED_CHANGE_ALTITUDE]
    assert len(again) == 1


def test_the_plan_view_shows_the_step_the_station_just_planned(
        world: tuple[Any, Any, Any]) -> None:
    station, a, b = _two_flying(world)
    cx, cy = station.fence.centroid
    lat, lon, _ = station.city.origin.to_geodetic(cx + 5.0, cy, 0.0)
    a.report(2.0)
    a.send(M.MAVLink_camera_tracking_geo_status_message(  # vehicle 1 sees the target
        M.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, round(lat * 1e7), round(lon * 1e7), 0.0, 3.0,
        1.0, 0.0, 0.0, 0.0, 1.0, 100.0, 0.0, float("nan"), 0), 2.0)
    b.report(2.0)
    station.actions_to_do()
    view = station.plan_view()
    assert view is not None and view["t"] == 2.0
    # Round-trips as JSON with nothing lost: no NaN, no numpy types.
    assert json.loads(json.dumps(view, allow_nan=False)) == view
    sxx, sxy, syy = view["estimate"]["cov"]
    assert sxx > 0 and syy > 0 and sxx * syy - sxy * sxy > 0  # positive definite
    assert [(d["source"], d["accepted"]) for d in view["detections"]] == [(1, True)]
    assert view["detections"][0]["x"] == pytest.approx(cx + 5.0, abs=0.5)
    assert sorted(view["paths"]) == ["1", "2"]
    horizon = len(view["prediction"]["steps"])
    assert horizon > 1 and all(len(p) == horizon for p in view["paths"].values())
    # The cells left out hold little: each step keeps nearly all of its probability.
    assert all(0.9 <= sum(c[2] for c in step) <= 1.0 + 1e-3
               for step in view["prediction"]["steps"])
    assert station.last_plan is not None and station.last_plan.guidance is not None
    assert view["predicted_visibility"] == pytest.approx(
        station.last_plan.guidance.predicted_visibility, abs=1e-4)


# -- camera pointing (MAV_CMD_DO_SET_ROI_LOCATION) --------------------------------------------

PX4_OFFBOARD = 6 << 16


def _requests(actions: list[Any], command: int) -> list[tuple[int, Any]]:
    return [(x.system_id, r) for x in actions if isinstance(x, RunCommands)
            for r in x.requests if r.command == command]


def _guided_pair(world: tuple[Any, Any, Any], profile: str = "ardupilot",
                 **gcs: Any) -> tuple[GroundStation, list[_Plane], int]:
    station = _station(world, profile=profile, **gcs)
    planes = [_Plane(station, 1), _Plane(station, 2)]
    _cue(station)
    mode = PX4_OFFBOARD if profile == "px4" else ARDUPLANE_GUIDED
    return station, planes, mode


@pytest.mark.parametrize("profile", ["ardupilot", "position", "px4"])
def test_each_guided_camera_is_pointed_at_the_estimate(world: tuple[Any, Any, Any],
                                                       profile: str) -> None:
    station, planes, mode = _guided_pair(world, profile)
    actions = _fly(station, planes, 1.0, mode=mode)
    assert station.last_plan is not None and station.last_plan.estimate is not None
    ex, ey = station.last_plan.estimate.position
    wire = position_to_wire(station.city.origin, float(ex), float(ey), 0.0)
    rois = _requests(actions, M.MAV_CMD_DO_SET_ROI_LOCATION)
    assert sorted(sysid for sysid, _ in rois) == [1, 2]
    for sysid, r in rois:
        # COMMAND_INT, degE7 in x/y, the ground at home's height above mean sea level.
        assert (r.as_int, r.frame, r.x, r.y) == (True, M.MAV_FRAME_GLOBAL, wire.lat_e7,
                                                 wire.lon_e7)
        assert r.z == pytest.approx(station.city.origin.alt_m) and r.params[0] == 0.0
        # The step's setpoint goes after it: a lockstep simulator points first.
        (send,) = [x for x in actions if isinstance(x, SendMessages) and x.system_id == sysid
                   and x.after_commands]
        assert send.messages


def test_the_roi_is_asked_again_only_when_the_estimate_moves(
        world: tuple[Any, Any, Any]) -> None:
    station, planes, _ = _guided_pair(world)
    rois = _requests(_fly(station, planes, 1.0), M.MAV_CMD_DO_SET_ROI_LOCATION)
    # In flight: not asked again, whatever the estimate does.
    assert not _requests(_fly(station, planes, 2.0), M.MAV_CMD_DO_SET_ROI_LOCATION)
    for sysid, r in rois:
        station.command_finished(sysid, r)
    assert station.counters.roi_ok == 2 and station.counters.commands_ok == 0
    # A target standing still (the cue's velocity is 0): the estimate stays, no request.
    assert not _requests(_fly(station, planes, 3.0), M.MAV_CMD_DO_SET_ROI_LOCATION)
    # A sighting 40 m east moves the estimate: both cameras follow it.
    assert station.last_plan is not None and station.last_plan.estimate is not None
    before = station.last_plan.estimate.position.copy()
    cx, cy = station.fence.centroid
    lat, lon, _ = station.city.origin.to_geodetic(cx + 40.0, cy, 0.0)
    planes[0].send(M.MAVLink_camera_tracking_geo_status_message(
        M.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, round(lat * 1e7), round(lon * 1e7), 0.0, 3.0,
        1.0, 0.0, 0.0, 0.0, 1.0, 100.0, 0.0, float("nan"), 0), 3.5)
    again = _requests(_fly(station, planes, 4.0), M.MAV_CMD_DO_SET_ROI_LOCATION)
    after = station.last_plan.estimate.position
    assert float(np.hypot(*(after - before))) > 10.0
    assert sorted(sysid for sysid, _ in again) == [1, 2]
    assert again[0][1].x != rois[0][1].x or again[0][1].y != rois[0][1].y


def test_pause_and_exit_let_the_camera_go(world: tuple[Any, Any, Any]) -> None:
    station, planes, _ = _guided_pair(world)
    for sysid, r in _requests(_fly(station, planes, 1.0), M.MAV_CMD_DO_SET_ROI_LOCATION):
        station.command_finished(sysid, r)
    cleared = []
    station.pause(1)
    cleared += _requests(station.actions_to_do(), M.MAV_CMD_DO_SET_ROI_NONE)
    assert [s for s, _ in cleared] == [1]
    station.pause()
    cleared += _requests(station.actions_to_do(), M.MAV_CMD_DO_SET_ROI_NONE)
    assert [s for s, _ in cleared] == [1, 2]
    for sysid, r in cleared:
        station.command_finished(sysid, r)
    station.resume()
    actions = _fly(station, planes, 2.0)
    assert sorted(s for s, _ in _requests(actions, M.MAV_CMD_DO_SET_ROI_LOCATION)) == [1, 2]
    station.exit()
    assert sorted(s for s, _ in _requests(station.actions_to_do(),
                                          M.MAV_CMD_DO_SET_ROI_NONE)) == [1, 2]


def test_a_refused_roi_is_counted_logged_once_and_guidance_goes_on(
        world: tuple[Any, Any, Any], caplog: pytest.LogCaptureFixture) -> None:
    from gcs.station import ROI_REFRESH_S

    station, planes, _ = _guided_pair(world)
    (_, first), _ = _requests(_fly(station, planes, 1.0), M.MAV_CMD_DO_SET_ROI_LOCATION)
    station.command_finished(1, first, error="refused with MAV_RESULT 3")
    t, asked = 1.0, []
    while t < 1.0 + ROI_REFRESH_S + 1.0:
        t += 1.0
        actions = _fly(station, planes, t)
        assert [m.time_boot_ms for m in _setpoints(actions, 1)] == [round(t * 1000)]
        for sysid, r in _requests(actions, M.MAV_CMD_DO_SET_ROI_LOCATION):
            if sysid == 1:
                asked.append(t)
                station.command_finished(1, r, error="no COMMAND_ACK")
    # Asked again only after ROI_REFRESH_S; each refusal counted, the first one logged.
    assert asked == [1.0 + ROI_REFRESH_S]
    assert station.counters.roi_refused == 2 and station.counters.commands_failed == 0
    assert sum("camera at the target estimate" in r.message for r in caplog.records) == 1
    assert station.status()["counters"]["roi_refused"] == 2


def test_pointing_off_sends_no_roi(world: tuple[Any, Any, Any]) -> None:
    station, planes, _ = _guided_pair(world, point_camera=False)
    actions = _fly(station, planes, 1.0) + _fly(station, planes, 2.0)
    assert any(isinstance(x, StepPlanned) for x in actions)
    assert not _requests(actions, M.MAV_CMD_DO_SET_ROI_LOCATION)
    station.pause()
    assert not _requests(station.actions_to_do(), M.MAV_CMD_DO_SET_ROI_NONE)
