"""The simulated world behind ``persense sim``: vehicles, target, cameras, clock and truth.

Synchronous and free of I/O: :mod:`sim_bridge.sim_shell` gives it messages and asks it to
step; time only moves when the shell says so. One world step is ΔT (the camera frame,
``PlannerConfig.dt`` by default) and runs exactly as ``closed_loop.run_scenario`` does:

1. :meth:`Simulator.step_begin` at t_k = k·ΔT: true visibility (the planner's Eq. 45 model
   on the true positions), the detection noise ``normal(0, σ, (n, 2))`` drawn for every UAV,
   the truth row, then each vehicle's GLOBAL_POSITION_INT, ATTITUDE and
   CAMERA_TRACKING_GEO_STATUS (lockstep), or the camera report alone (real time);
2. :meth:`Simulator.tick` ΔT·physics_hz times: each autopilot sets its bank and altitude,
   the airframe advances one physics step, periodic telemetry falls due;
3. after the step's last tick the target advances ΔT.

The seed streams are those of ``run_scenario`` (:class:`planner.seeds.ScenarioStreams`:
target, UAV initial states, detection noise; the sixth child for the camera's altitude and
velocity noise), so the truth matches the in-process campaign for the same seed, map,
behaviour and commands.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.gcs_config import vehicle_altitude
from planner.citymap import CityMap
from planner.config import PlannerConfig
from planner.errors import ConfigError
from planner.seeds import ScenarioStreams
from planner.visibility import VisibilityModel

from .closed_loop import ScenarioSpec, initial_uav_states, trace_columns
from .faults import FaultSchedule, LinkDirection
from .mavlink_vehicle import PX4_OFFBOARD_LOSS_S, Autopilot, SimVehicle, StreamRates
from .target import TargetSimulator
from .vehicle import FixedWing, VehicleParams

__all__ = ["CameraParams", "CameraReport", "SimConfig", "SimStats", "Simulator"]


@dataclass(frozen=True, kw_only=True)
class CameraParams:
    """The line-of-sight camera.

    Attributes:
        rate_hz: frames per simulated second; None: one per ΔT (``PlannerConfig.dt``), the
            campaign's rate. The world step is one frame.
        sigma: horizontal position noise, 1σ per axis, m; None: ``planner.sensor.sigma``.
        sigma_alt: altitude noise, 1σ, m.
        sigma_vel: velocity noise, 1σ per axis, m/s.
        range: sensing range R_C, m; None: ``planner.sensor.range``.
        fov_deg: the field of view, the full angle of a cone about the mount's line of
            sight (``SimVehicle.boresight``: at the region of interest a ground station set,
            else straight down), degrees, in (0, 360]; None: all around, the paper's camera
            (Eq. 45: line of sight within R_C, whatever the direction).
    """

    rate_hz: float | None = None
    sigma: float | None = None
    sigma_alt: float = 2.0
    sigma_vel: float = 0.5
    range: float | None = None
    fov_deg: float | None = None

    def __post_init__(self) -> None:
        # A zero noise is a perfect camera; a zero rate or range is no camera at all.
        for name, low_ok in (("rate_hz", False), ("sigma", True), ("sigma_alt", True),
                             ("sigma_vel", True), ("range", False)):
            value = getattr(self, name)
            if value is None:
                continue
            if not (math.isfinite(value) and (value >= 0 if low_ok else value > 0)):
                raise ConfigError(f"sim.camera.{name}",
                                  f"must be a finite number {'>=' if low_ok else '>'} 0, "
                                  f"not {value}")
        fov = self.fov_deg
        if fov is not None and (isinstance(fov, bool) or not (math.isfinite(fov)
                                                               and 0.0 < fov <= 360.0)):
            raise ConfigError("sim.camera.fov_deg",
                              f"must be a full cone angle in (0, 360] degrees, or null for "
                              f"all around, not {fov}")


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """One simulator run (the ``sim:`` section of the configuration plus the command line).

    Attributes:
        n_uavs: vehicles, sysid 1..N.
        behaviour: the target's behaviour set (``sim_bridge.target.BEHAVIOURS``).
        seed: root of the seed streams.
        autopilot: ``ardupilot`` (ArduPlane) or ``px4``.
        lockstep: run the lockstep handshake instead of streaming GLOBAL_POSITION_INT and
            ATTITUDE.
        initial_mode: Plane mode number (or PX4 custom_mode) the vehicles start in; None is
            LOITER (PX4: Hold).
        target_id: the target id reported in detections.
        cue: at t = 0, send the target's true state as FOLLOW_TARGET (from sysid 1), the
            "initially detected by other means" of paper 3.1 that starts the daemon's track.
        camera: the camera model.
        rates: default telemetry rates.
    """

    n_uavs: int = 2
    behaviour: str = "traffic_rules"
    seed: int | np.random.SeedSequence = 1
    autopilot: Autopilot = Autopilot.ARDUPILOT
    lockstep: bool = False
    initial_mode: int | None = None
    target_id: int = 1
    cue: bool = False
    camera: CameraParams = field(default_factory=CameraParams)
    rates: StreamRates = field(default_factory=StreamRates)


@dataclass(frozen=True)
class CameraReport:
    """A detection, as the camera sends it (and MQTT carries it). Geodetic, WGS-84.

    Attributes:
        uav: the source UAV index (sysid = uav + 1).
        time_boot_ms: the frame's simulated time, ms.
        lat, lon: degrees; alt: m above mean sea level.
        vel_n, vel_e, vel_d: m/s, NED.
        h_acc, v_acc, vel_acc: 1σ accuracies, m and m/s.
        dist: UAV to target, m.
        hdg: target course, rad from north.
    """

    uav: int
    time_boot_ms: int
    lat: float
    lon: float
    alt: float
    vel_n: float
    vel_e: float
    vel_d: float
    h_acc: float
    v_acc: float
    vel_acc: float
    dist: float
    hdg: float


@dataclass
class SimStats:
    steps: int = 0
    lockstep_timeouts: int = 0
    dropped_unresponsive: int = 0
    dropped_link: int = 0


Outgoing = tuple[int, Any, int | None]
"""(UAV index, message, channel): a message the shell sends from that vehicle on that
output channel, or on every output that carries the vehicle when the channel is None."""


class Simulator:
    """The world of ``persense sim`` (see the module docstring for the order of a step).

    Args:
        city: the map.
        planner: ΔT, UAV altitudes and speed, the sensor's range and σ.
        vehicle: the airframe constants.
        scenario: start distances and the target's dynamics (``n_uavs`` and ``behaviour``
            come from ``config``).
        config: this run.
        faults: the fault schedule.
        boot_unix_us: Unix time at simulated t = 0, µs.
        channels: per vehicle, the output channels that carry it (each keeps its own
            stream rates, ``SimVehicle``); None: every vehicle on channel 0 alone.
    """

    def __init__(
        self,
        city: CityMap,
        planner: PlannerConfig,
        vehicle: VehicleParams,
        scenario: ScenarioSpec,
        config: SimConfig,
        *,
        faults: FaultSchedule | None = None,
        boot_unix_us: int = 0,
        channels: Sequence[Collection[int]] | None = None,
    ) -> None:
        self.city = city
        self.config = config
        self.faults = faults or FaultSchedule()
        cam = config.camera
        self.dt = 1.0 / cam.rate_hz if cam.rate_hz else planner.dt
        self.physics_hz = vehicle.physics_hz
        self.ticks_per_step = max(1, round(self.dt * vehicle.physics_hz))
        self.sigma = cam.sigma if cam.sigma is not None else planner.sensor.sigma
        sensor_range = cam.range if cam.range is not None else planner.sensor.range
        self.visibility = VisibilityModel.for_map(city, sensor_range=sensor_range)
        streams = ScenarioStreams.of(config.seed)
        target_ss, uav_ss, noise_ss = streams.target, streams.uavs, streams.noise
        camera_ss = streams.sixth
        self.target = TargetSimulator(city, config.behaviour, np.random.default_rng(target_ss),
                                      t0=0.0, dynamics=scenario.target)
        spec = ScenarioSpec(behaviour=config.behaviour, n_uavs=config.n_uavs,
                            start_distance=scenario.start_distance, target=scenario.target)
        t0 = self.target.state
        starts = initial_uav_states(np.array([t0.x, t0.y]), spec, planner,
                                    np.random.default_rng(uav_ss))
        # Each vehicle starts at the altitude the daemon assigns it and climbs it to
        # (gcs_config.vehicle_altitude, which is planner.uav.altitude(i), the campaign's
        # start too: planner.uav.altitudes, further repetitions stacked above).
        starts = [dataclasses.replace(s, z=vehicle_altitude(planner, i))
                  for i, s in enumerate(starts)]
        self._noise = np.random.default_rng(noise_ss)
        self._camera_noise = np.random.default_rng(camera_ss)
        # PX4 leaves OFFBOARD when setpoints come slower than 2 Hz (PX4 user guide,
        # "Offboard Mode"; here a 0.5 s gap). In lockstep the ground station answers only
        # once per step, at t_k, so its answer stands for the stream through the step it
        # answers: the loss timer runs from the step's end, and a step left unanswered
        # (lockstep timeout) is still offboard loss.
        loss_s = PX4_OFFBOARD_LOSS_S + (self.dt if config.lockstep else 0.0)
        self.vehicles = [
            SimVehicle(system_id=i + 1, airframe=FixedWing(s, vehicle), origin=city.origin,
                       autopilot=config.autopilot, rates=config.rates,
                       boot_unix_us=boot_unix_us, lockstep=config.lockstep,
                       offboard_loss_s=loss_s,
                       channels=channels[i] if channels is not None else (0,))
            for i, s in enumerate(starts)
        ]
        if config.initial_mode is not None:
            for v in self.vehicles:
                v._enter_mode(config.initial_mode, 0.0)
        self.columns = trace_columns(config.n_uavs)
        self.stats = SimStats()
        self._tick = 0  # physics ticks since boot
        self.k = 0  # world steps begun
        self._begun = False
        self.truth: list[list[float]] = []
        """Truth rows (``columns``) since the shell last took them."""
        self.reports: list[CameraReport] = []
        """Detections since the shell last took them."""

    # -- time ------------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Simulated seconds since boot."""
        return self._tick / self.physics_hz

    @property
    def step_time_ms(self) -> int:
        """time_boot_ms of the current step, k·ΔT·1000."""
        return round(self.k * self.dt * 1000)

    # -- messages in -------------------------------------------------------------------------

    def deliver(self, msg: Any, *, uavs: Collection[int] | None = None,
                channel: int = 0) -> list[Outgoing]:
        """A message from the ground: route by target_system, return the replies.

        Args:
            msg: the decoded message.
            uavs: the vehicles that can hear it (those on the socket it came in on, as
                separate SITL instances each hear only their own port); None: all.
            channel: the output it came in on; the replies go back on it.

        Messages with no target, or target 0, go to every vehicle that hears them. Faults
        (uplink down, unresponsive) drop the message for that vehicle.
        """
        target = int(getattr(msg, "target_system", 0) or 0)
        out: list[Outgoing] = []
        t = self.t
        for i, v in enumerate(self.vehicles):
            if target not in (0, v.system_id) or (uavs is not None and i not in uavs):
                continue
            if self.faults.link_down(i, LinkDirection.UPLINK, t):
                self.stats.dropped_link += 1
                continue
            if self.faults.unresponsive(i, t):
                self.stats.dropped_unresponsive += 1
                continue
            out += [(i, reply, channel) for reply in v.handle(msg, t=t, channel=channel)]
        return out

    def sends(self, uav: int) -> bool:
        """False while ``uav``'s downlink is down (the shell then drops its messages)."""
        return not self.faults.link_down(uav, LinkDirection.DOWNLINK, self.t)

    # -- the lockstep handshake ----------------------------------------------------------------

    def lockstep_ready(self) -> bool:
        """Every vehicle in GUIDED (OFFBOARD) answered step k with its time_boot_ms."""
        ms = self.step_time_ms
        return all(v.last_setpoint_ms == ms for v in self.vehicles if v.holds_lockstep)

    # -- stepping ----------------------------------------------------------------------------

    def step_begin(self) -> list[Outgoing]:
        """Step k's truth, camera frame and (lockstep) state reports, at t_k = k·ΔT."""
        assert not self._begun, "step_begin twice without finishing the step"
        self._begun = True
        n = len(self.vehicles)
        t_k = self.k * self.dt  # as run_scenario: t = k * config.dt
        ts = self.target.state
        states = [v.airframe.state for v in self.vehicles]
        uav_xyz = np.array([[s.x, s.y, s.z] for s in states])
        # A camera on the ground (a UAV that came down) sees nothing; Eq. 45 is for UAVs
        # above it.
        up = (uav_xyz[:, 2] > 0.0) & np.array([not v.landed for v in self.vehicles])
        seen = np.zeros(n, dtype=bool)
        if up.any():
            seen[up] = self.visibility.visible(uav_xyz[up],
                                               np.broadcast_to([ts.x, ts.y], (int(up.sum()), 2)))
        if self.config.camera.fov_deg is not None:
            seen &= self._in_view(uav_xyz, ts.x, ts.y)
        # Drawn for every UAV at every step, seen or not, as run_scenario does.
        eps = self._noise.normal(0.0, self.sigma, size=(n, 2))
        cam = self.config.camera
        alt_eps = self._camera_noise.normal(0.0, cam.sigma_alt, size=n)
        vel_eps = self._camera_noise.normal(0.0, cam.sigma_vel, size=(n, 2))
        row = [t_k, ts.x, ts.y]
        for i, s in enumerate(states):
            row += [s.x, s.y, s.z, s.psi, float(seen[i])]
        self.truth.append([*row, float(seen.any())])
        out: list[Outgoing] = []
        ms = self.step_time_ms
        origin = self.city.origin
        if self.config.cue and self.k == 0:
            out.append((0, _target_cue(origin, ts.x, ts.y, ts.vx, ts.vy, self.sigma, ms), None))
        for i, v in enumerate(self.vehicles):
            # Periodic messages due now (HEARTBEAT first) go before the step's camera frame,
            # so that a ground station discovers every vehicle within step 0 (the first
            # tick at t_k then finds them sent).
            due = v.telemetry_due(self.t)
            out += [(i, m, channel) for channel, m in due]
            if self.config.lockstep:
                out += [(i, m, None) for m in v.step_telemetry(self.t)]
            if self.faults.camera_off(i, self.t):
                continue
            if not seen[i]:
                if self.config.lockstep:
                    out.append((i, _camera_idle(), None))
                continue
            if not self.config.lockstep:
                # CAMERA_TRACKING_GEO_STATUS has no time field: a ground station stamps a
                # frame with the state report before it. In real time the requested streams
                # need not fall on t_k, so a frame comes after the state of its own time, as
                # in lockstep, not after a report up to a stream period older (on each
                # channel whose streams did not just send it).
                for channel in v.channels:
                    if not {"GLOBAL_POSITION_INT", "ATTITUDE"} <= {
                            m.get_type() for c, m in due if c == channel}:
                        out += [(i, m, channel) for m in v.step_telemetry(self.t)]
            x, y = ts.x + eps[i, 0], ts.y + eps[i, 1]
            lat, lon, _ = origin.to_geodetic(x, y, 0.0)
            s = states[i]
            report = CameraReport(
                uav=i, time_boot_ms=ms, lat=float(lat), lon=float(lon),
                alt=float(origin.alt_m + alt_eps[i]),
                vel_n=float(ts.vy + vel_eps[i, 1]), vel_e=float(ts.vx + vel_eps[i, 0]),
                vel_d=0.0, h_acc=self.sigma, v_acc=cam.sigma_alt, vel_acc=cam.sigma_vel,
                dist=math.dist((s.x, s.y, s.z), (ts.x, ts.y, 0.0)),
                hdg=math.atan2(ts.vx, ts.vy) % (2 * math.pi),
            )
            self.reports.append(report)
            out.append((i, _camera_active(report), None))
        return out

    def _in_view(self, uav_xyz: np.ndarray, x: float, y: float) -> np.ndarray:
        """(n,) bool: the target at (x, y, 0) lies within each camera's field of view, the
        angle between the mount's line of sight and the line to the target at most
        ``fov_deg / 2`` (with Eq. 45's line of sight and range, what the camera sees).

        Args:
            uav_xyz: (n, 3) the cameras' positions, map frame, m.
        """
        assert self.config.camera.fov_deg is not None
        half = math.radians(self.config.camera.fov_deg) / 2.0
        out = np.zeros(len(self.vehicles), dtype=bool)
        for i, v in enumerate(self.vehicles):
            d = np.array([x, y, 0.0]) - uav_xyz[i]
            norm = float(np.linalg.norm(d))
            if norm <= 1e-9:
                out[i] = True
                continue
            cos = float(np.dot(v.boresight(), d)) / norm
            out[i] = math.acos(max(-1.0, min(1.0, cos))) <= half + 1e-12
        return out

    def tick(self) -> list[Outgoing]:
        """One physics tick; begins the step at a step boundary, ends it after its last tick."""
        out: list[Outgoing] = []
        if not self._begun:
            out += self.step_begin()
        t = self.t
        h = 1.0 / self.physics_hz
        for i, v in enumerate(self.vehicles):
            out += [(i, m, channel) for channel, m in v.telemetry_due(t)]
            v.control(t)
            if not v.landed:  # on the ground it stays where it came down
                v.airframe.advance(h)
                v.after_advance()
        self._tick += 1
        if self._tick % self.ticks_per_step == 0:
            self.target.step(self.dt)
            self.k += 1
            self.stats.steps += 1
            self._begun = False
        return out

    def step_end(self) -> list[Outgoing]:
        """The rest of the current step: ticks up to t_{k+1}, then the target's ΔT."""
        out: list[Outgoing] = []
        k = self.k
        while self.k == k:
            out += self.tick()
        return out


def _camera_active(r: CameraReport) -> Any:
    """CAMERA_TRACKING_GEO_STATUS with the target (tracking_status ACTIVE)."""
    return dialect.MAVLink_camera_tracking_geo_status_message(
        dialect.CAMERA_TRACKING_STATUS_FLAGS_ACTIVE, round(r.lat * 1e7), round(r.lon * 1e7),
        r.alt, r.h_acc, r.v_acc, r.vel_n, r.vel_e, r.vel_d, r.vel_acc, r.dist, r.hdg,
        math.nan, 0)


def _target_cue(origin: Any, x: float, y: float, vx: float, vy: float, sigma: float,
                ms: int) -> Any:
    """FOLLOW_TARGET with the target's true position (degE7) and NED velocity, σ² as cov."""
    lat, lon, _ = origin.to_geodetic(x, y, 0.0)
    pos_vel = 0b11  # est_capabilities: bit 0 position, bit 1 velocity
    return dialect.MAVLink_follow_target_message(
        ms, pos_vel, round(float(lat) * 1e7), round(float(lon) * 1e7), float(origin.alt_m),
        [vy, vx, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0],
        [sigma * sigma, sigma * sigma, 0.0], 0)


def _camera_idle() -> Any:
    """CAMERA_TRACKING_GEO_STATUS IDLE: the explicit absence of a detection."""
    nan = math.nan
    return dialect.MAVLink_camera_tracking_geo_status_message(
        dialect.CAMERA_TRACKING_STATUS_FLAGS_IDLE, 0, 0, nan, nan, nan, nan, nan, nan, nan,
        nan, nan, nan, 0)

