"""The MAVLink closed loop in one process: the simulator's core against the ground station's.

:func:`run_in_memory` flies one scenario with the two sans-I/O cores that ``persense sim
--lockstep`` and ``persense gcs`` wrap, :class:`sim_bridge.simulator.Simulator` and
:class:`gcs.station.GroundStation`, joined by the MAVLink codec instead of UDP: every message
is encoded to its wire frame by the sender's :class:`gcs.mavlink.MavlinkCodec` and decoded by
the receiver's, so every number crosses the wire types (degE7, float32, ms) as it does
between the two programs. Commands are matched to their COMMAND_ACK as the daemon's links
match them. The ground station's policy is the daemon's own object, not a copy of it: the
same seed gives the trajectory of the two-process closed loop, bit for bit, in a fraction of
its time and with no socket.

Time: the shell clock the station judges link loss and the step grace by is the simulated
time. Lockstep: each step ends when every vehicle in its guidance mode has its answer; a
step the station leaves unanswered once everything sent is handled waits out the step grace
on that clock (the station then plans with what it has, as the daemon does), and one still
unanswered after that is a lockstep timeout, counted, as ``persense sim`` counts it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gcs.gcs_config import GcsSettings
from gcs.guidance_out import ARDUPLANE_GUIDED, PX4_OFFBOARD, CommandRequest, command_message
from gcs.mavlink import MavlinkCodec, MessageReceived, dialect
from gcs.settings import ScenarioSpec, VehicleParams
from gcs.station import (
    Evaluation,
    GroundStation,
    LeaveSafe,
    RunCommands,
    SendMessages,
    StepPlanned,
    gcs_heartbeat,
)
from planner.behaviour import Passage
from planner.citymap import CityMap
from planner.config import PlannerConfig
from planner.prediction import ProbabilityMap
from planner.visibility import VisibilityModel

from .mavlink_vehicle import Autopilot, StreamRates
from .simulator import CameraParams, Outgoing, SimConfig, Simulator

__all__ = ["InMemoryRun", "run_in_memory"]

M = dialect
_GCS_SYSTEM_ID = 255


@dataclass(frozen=True, eq=False)
class InMemoryRun:
    """One scenario flown by :func:`run_in_memory`.

    Attributes:
        truth: the simulator's truth rows as columns (``closed_loop.trace_columns``), one
            row per step, as ``persense sim --truth-log`` writes them.
        status: the ground station's status document at the end.
        steps: simulated steps. lockstep_timeouts: steps left unanswered.
        plan_step_s: (steps planned,) wall time of the station's work for each step, s.
        snapshot: the probability map of the step asked for, when asked for.
        plan_views: the station's plan view (gcs.plan_view) after each step asked for, by
            step.
    """

    truth: dict[str, np.ndarray]
    status: dict[str, Any]
    steps: int
    lockstep_timeouts: int
    plan_step_s: np.ndarray
    snapshot: ProbabilityMap | None = None
    plan_views: dict[int, dict[str, Any]] = dataclasses.field(default_factory=dict)

    @property
    def visibility_ratio(self) -> float:
        """The share of steps in which some UAV had the target in sight (truth)."""
        seen = self.truth["visible"]
        return float(seen.mean()) if len(seen) else 0.0


class _Wire:
    """One end's codecs: frames from the station to the simulator and back."""

    def __init__(self, sim: Simulator) -> None:
        self.to_sim = MavlinkCodec(system_id=_GCS_SYSTEM_ID, component_id=0)
        self.sim_rx = MavlinkCodec(system_id=_GCS_SYSTEM_ID, component_id=0)
        self.gcs_rx = MavlinkCodec(system_id=_GCS_SYSTEM_ID, component_id=0)
        self.vehicle_tx = [MavlinkCodec(system_id=v.system_id, component_id=v.component_id)
                           for v in sim.vehicles]

    @staticmethod
    def _cross(tx: MavlinkCodec, rx: MavlinkCodec, msg: Any, now_us: int) -> list[Any]:
        rx.receive_datagram(tx.encode(msg, now_us=now_us), now_us=now_us)
        return [e.msg for e in rx.events_received() if isinstance(e, MessageReceived)]

    def from_vehicle(self, uav: int, msg: Any, now_us: int) -> list[Any]:
        return self._cross(self.vehicle_tx[uav], self.gcs_rx, msg, now_us)

    def from_station(self, msg: Any, now_us: int) -> list[Any]:
        return self._cross(self.to_sim, self.sim_rx, msg, now_us)


class _Loop:
    """The shell between the two cores: what each sends, delivered to the other in order."""

    def __init__(self, sim: Simulator, station: GroundStation) -> None:
        self.sim, self.station = sim, station
        self.wire = _Wire(sim)
        self.now = 0.0  # the shell clock: simulated time plus the step graces waited out
        self.work_s = 0.0
        self.step_s: list[float] = []
        self._acks: deque[Any] = deque()

    @property
    def now_us(self) -> int:
        return round(self.now * 1e6)

    def to_station(self, outgoing: Sequence[Outgoing]) -> None:
        """The simulator's messages to the station, and everything that follows from them."""
        started = time.perf_counter()
        for uav, msg, _ in outgoing:
            if not self.sim.sends(uav):
                continue
            for decoded in self.wire.from_vehicle(uav, msg, self.now_us):
                if decoded.get_type() == "COMMAND_ACK":
                    self._acks.append(decoded)
                self.station.receive(decoded, link=0, now=self.now)
                self._act()
        self.work_s += time.perf_counter() - started

    def tick(self) -> None:
        self.station.tick(self.now)
        self._act()

    def heartbeat(self) -> None:
        """The GCS heartbeat and the uplink probe (TIMESYNC, ts1 the simulated time, ns)."""
        probe = self.station.timesync_request(round(self.now * 1e9))
        for msg in (gcs_heartbeat(), probe):
            self._to_sim(msg)

    def _to_sim(self, msg: Any) -> None:
        for decoded in self.wire.from_station(msg, self.now_us):
            self.to_station(self.sim.deliver(decoded, channel=0))

    def _act(self) -> None:
        for action in self.station.actions_to_do():
            match action:
                case SendMessages(messages=messages):
                    for msg in messages:
                        self._to_sim(msg)
                case RunCommands(system_id=sysid, component_id=component, requests=requests):
                    for request in requests:
                        self._command(sysid, component, request)
                case LeaveSafe(requests=requests):
                    for sysid, component, request in requests:
                        self._command(sysid, component, request)
                case StepPlanned():
                    self.step_s.append(self.work_s)
                    self.work_s = 0.0

    def _command(self, sysid: int, component: int, request: CommandRequest) -> None:
        """One request and its COMMAND_ACK (the simulator answers at once, or never: an
        unresponsive vehicle's command is a timeout)."""
        self._acks.clear()
        self._to_sim(command_message(request, sysid, component))
        ack = next((a for a in self._acks if int(a.command) == request.command
                    and a.get_srcSystem() == sysid), None)
        if ack is None:
            self.station.command_finished(sysid, request, error="no COMMAND_ACK")
        elif int(ack.result) != M.MAV_RESULT_ACCEPTED:
            self.station.command_finished(sysid, request,
                                          error=f"refused with MAV_RESULT {int(ack.result)}")
        else:
            self.station.command_finished(sysid, request)


def run_in_memory(
    city: CityMap,
    planner: PlannerConfig,
    gcs: GcsSettings,
    spec: ScenarioSpec,
    seed: int | np.random.SeedSequence,
    *,
    vehicle: VehicleParams,
    initial_record: Sequence[Passage] = (),
    autopilot: Autopilot = Autopilot.ARDUPILOT,
    camera: CameraParams | None = None,
    rates: StreamRates | None = None,
    visibility: VisibilityModel | None = None,
    snapshot_step: int | None = None,
    plan_view_steps: Sequence[int] = (),
) -> InMemoryRun:
    """Fly scenario ``seed`` in lockstep, the vehicles starting in their guidance mode.

    Args:
        city: the map both cores fly.
        planner: the planner configuration (ΔT, UAVs, sensor).
        gcs: the ground station's ``gcs:`` section (profile, geofence, streams, ...); its
            ``vehicles`` become the simulator's system ids.
        spec: the scenario (behaviour, UAVs, duration, start distances).
        seed: the scenario seed: the simulator's streams and the station's evaluation seed
            (:class:`planner.seeds.ScenarioStreams`).
        vehicle: the airframe constants.
        initial_record: the target's behavioural record before the track starts, as
            ``persense gcs --initial-record`` takes it.
        autopilot: the simulated autopilot (ArduPlane or PX4).
        camera, rates: the simulator's camera model and stream rates (default: its own).
        visibility: the map's visibility model, shared across runs (a memo of the map).
        snapshot_step: keep the probability map the station planned with at this step.
        plan_view_steps: keep the station's plan view after these steps.
    """
    initial_mode = PX4_OFFBOARD if autopilot is Autopilot.PX4 else ARDUPLANE_GUIDED
    config = SimConfig(n_uavs=spec.n_uavs, behaviour=spec.behaviour, seed=seed,
                       autopilot=autopilot, lockstep=True, initial_mode=initial_mode, cue=True,
                       camera=camera or CameraParams(), rates=rates or StreamRates())
    sim = Simulator(city, planner, vehicle, spec, config)
    # The vehicles to wait for at every step are the simulator's (``persense gcs
    # --vehicles 1,..,N`` in the two-process loop).
    gcs = dataclasses.replace(gcs, vehicles=tuple(v.system_id for v in sim.vehicles))
    station = GroundStation(city, planner, gcs, evaluation=Evaluation(seed=seed),
                            initial_record=initial_record,
                            vehicle_bank_limit=math.radians(vehicle.bank_limit_deg),
                            visibility=visibility)
    loop = _Loop(sim, station)
    steps = round(spec.duration / sim.dt)
    beat = 1.0 / gcs.heartbeat_hz
    next_beat = 0.0
    timeouts = 0
    snapshot: ProbabilityMap | None = None
    waited = 0.0  # the step graces waited out so far, s
    plan_views: dict[int, dict[str, Any]] = {}
    while sim.stats.steps < steps:
        loop.now = sim.t + waited
        if loop.now >= next_beat - 1e-9:
            loop.heartbeat()
            next_beat += beat
        k = sim.k
        loop.to_station(sim.step_begin())
        loop.tick()
        if not sim.lockstep_ready():
            waited += gcs.step_grace
            loop.now = sim.t + waited
            loop.tick()
            if not sim.lockstep_ready():
                timeouts += 1
        if snapshot_step == k and station.last_plan is not None:
            plan = station.last_plan.prediction
            snapshot = None if plan is None else dataclasses.replace(plan, carry=None)
        if k in plan_view_steps and (view := station.plan_view()) is not None:
            plan_views[k] = view
        loop.to_station(sim.step_end())
    columns = sim.columns
    rows = np.array(sim.truth, dtype=float).reshape(-1, len(columns))
    return InMemoryRun(
        truth={c: rows[:, j] for j, c in enumerate(columns)},
        status=station.status(), steps=sim.stats.steps, lockstep_timeouts=timeouts,
        plan_step_s=np.array(loop.step_s), snapshot=snapshot, plan_views=plan_views)
