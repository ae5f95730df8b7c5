"""The simulated camera mount: MAV_CMD_DO_SET_ROI_LOCATION / _NONE as ArduPlane and PX4 take
them, the pointing reported in GIMBAL_DEVICE_ATTITUDE_STATUS, and the field of view that
makes the camera see only where it points (``sim.camera.fov_deg``). Bytes alone, on the
simulated clock (:class:`SimWorld`)."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from gcs.mavlink import dialect as M
from sim_bridge.mavlink_vehicle import Autopilot, euler_from_quaternion
from sim_bridge.simulator import CameraParams, SimConfig

from .conftest import SimWorld

Make = Callable[..., SimWorld]
SEED = 3  # at step 0 the target is in sight, 59 degrees off the vertical below the UAV


def _target_e7(w: SimWorld) -> tuple[int, int]:
    ts = w.sim.target.state
    lat, lon, _ = w.sim.city.origin.to_geodetic(ts.x, ts.y, 0.0)
    return round(float(lat) * 1e7), round(float(lon) * 1e7)


@pytest.mark.parametrize("autopilot", [Autopilot.ARDUPILOT, Autopilot.PX4])
def test_roi_location_is_acked_and_points_the_mount(world: Make, autopilot: Autopilot) -> None:
    w = world(SimConfig(n_uavs=1, autopilot=autopilot), home_alt=50.0)
    v = w.sim.vehicles[0]
    assert v.boresight() == (0.0, 0.0, -1.0)  # no ROI: straight down
    lat, lon = _target_e7(w)
    ts = w.sim.target.state
    assert w.command_int(M.MAV_CMD_DO_SET_ROI_LOCATION, frame=M.MAV_FRAME_GLOBAL, x=lat,
                         y=lon, z=50.0) == M.MAV_RESULT_ACCEPTED
    assert v.roi is not None
    assert v.roi == pytest.approx((ts.x, ts.y, 0.0), abs=0.02)  # GLOBAL: above sea level
    # The mount's attitude, as a ground station (QGroundControl's gimbal view) reads it.
    (status,) = [m for m in w.run(1.0 / w.sim.physics_hz)  # one tick: due at once
                 if m.get_type() == "GIMBAL_DEVICE_ATTITUDE_STATUS"]
    _, pitch, yaw = euler_from_quaternion(status.q)
    s = v.airframe.state
    dx, dy = ts.x - s.x, ts.y - s.y
    assert pitch == pytest.approx(math.atan2(-s.z, math.hypot(dx, dy)), abs=0.02)
    assert yaw == pytest.approx(math.atan2(dx, dy), abs=0.02)
    assert status.flags & M.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
    assert status.gimbal_device_id == 1
    assert w.command_int(M.MAV_CMD_DO_SET_ROI_NONE) == M.MAV_RESULT_ACCEPTED
    assert v.roi is None and v.boresight() == (0.0, 0.0, -1.0)


def test_roi_as_command_long_takes_arduplane_s_frame(world: Make) -> None:
    w = world(home_alt=50.0)
    v = w.sim.vehicles[0]
    lat, lon = _target_e7(w)
    # mav_frame_for_command_long: DO_SET_ROI_LOCATION's altitude is above home.
    assert w.command_long(M.MAV_CMD_DO_SET_ROI_LOCATION, 0, 0, 0, 0, lat * 1e-7, lon * 1e-7,
                          20.0) == M.MAV_RESULT_ACCEPTED
    assert v.roi is not None and v.roi[2] == pytest.approx(20.0)
    assert w.command_long(M.MAV_CMD_DO_SET_ROI_NONE) == M.MAV_RESULT_ACCEPTED
    assert v.roi is None


def test_bad_rois_are_refused_and_change_nothing(world: Make) -> None:
    w = world()
    v = w.sim.vehicles[0]
    lat, lon = _target_e7(w)
    roi = M.MAV_CMD_DO_SET_ROI_LOCATION
    assert w.command_int(roi, x=lat, y=lon) == M.MAV_RESULT_ACCEPTED
    kept = v.roi
    for x, y in ((950_000_000, lon), (lat, -1_850_000_000)):
        assert w.command_int(roi, x=x, y=y) == M.MAV_RESULT_DENIED
    assert w.command_int(roi, x=lat, y=lon, z=math.nan) == M.MAV_RESULT_DENIED
    assert w.command_int(roi, frame=M.MAV_FRAME_LOCAL_NED, x=lat, y=lon) == M.MAV_RESULT_DENIED
    assert w.command_int(roi, params=(math.inf,), x=lat, y=lon) == M.MAV_RESULT_DENIED
    assert w.command_int(roi, params=(7,), x=lat, y=lon) == M.MAV_RESULT_FAILED  # no gimbal 7
    # An infinite latitude in COMMAND_LONG saturates, as a C cast would, and is denied.
    assert w.command_long(roi, 0, 0, 0, 0, math.inf, 10.0, 0.0) == M.MAV_RESULT_DENIED
    assert v.roi == kept
    # Lat, lon and alt all 0 is no location: the ROI is cleared (Location::initialised()).
    assert w.command_int(roi, x=0, y=0, z=0.0) == M.MAV_RESULT_ACCEPTED and v.roi is None


def _seen_at_step_0(w: SimWorld) -> bool:
    w.sim.step_begin()
    return bool(w.sim.truth[-1][7])  # uav0_seen


@pytest.mark.parametrize("fov", [30.0, 60.0])
def test_a_narrow_camera_sees_only_where_it_points(world: Make, fov: float) -> None:
    # All around (the paper's camera) the target is in sight; looking straight down with
    # a cone of 30 or 60 degrees it is not, 59 degrees off the vertical.
    assert _seen_at_step_0(world(SimConfig(n_uavs=1, seed=SEED)))
    config = SimConfig(n_uavs=1, seed=SEED, camera=CameraParams(fov_deg=fov))
    assert not _seen_at_step_0(world(config))
    pointed = world(config)
    lat, lon = _target_e7(pointed)
    assert pointed.command_int(M.MAV_CMD_DO_SET_ROI_LOCATION, x=lat, y=lon) == \
        M.MAV_RESULT_ACCEPTED
    assert _seen_at_step_0(pointed)
    # Pointed as far from the UAV the other way, the target is out of the cone again.
    aside = world(config)
    ts, s = aside.sim.target.state, aside.sim.vehicles[0].airframe.state
    alat, alon, _ = aside.sim.city.origin.to_geodetic(2 * s.x - ts.x, 2 * s.y - ts.y, 0.0)
    assert aside.command_int(M.MAV_CMD_DO_SET_ROI_LOCATION, x=round(float(alat) * 1e7),
                             y=round(float(alon) * 1e7)) == M.MAV_RESULT_ACCEPTED
    assert not _seen_at_step_0(aside)
