"""The in-process closed loop: true target, simulated UAVs and cameras, one planner session.

This is the fast path for Monte Carlo campaigns: no MAVLink and no ground-station policy, the
planner's commands flown as they are. Truth and knowledge stay separate: the planner only
ever sees noisy detections, produced when a UAV's camera has line of sight within range (the
planner's own Eq. 45 model, evaluated on the true positions). The same scenario through the
ground station's policy and the MAVLink wire is :func:`sim_bridge.memory_loop.run_in_memory`
(in one process) or ``persense sim`` with ``persense gcs`` (two).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from gcs.settings import ScenarioSpec
from planner.behaviour import Passage
from planner.citymap import CityMap
from planner.config import PlannerConfig
from planner.kinematics import UavState
from planner.prediction import Predictor, ProbabilityMap
from planner.seeds import ScenarioStreams
from planner.session import PlannerSession, PlanStep
from planner.tracking import Detection
from planner.visibility import VisibilityModel

from .target import (
    TargetSimulator,
    TargetState,
    initial_behavioural_record,
)
from .vehicle import FixedWing, VehicleParams, VehicleState

__all__ = [
    "TRACE_COLUMNS",
    "ScenarioResult",
    "ScenarioSpec",
    "TargetTruth",
    "run_scenario",
    "scenario_record",
    "simulate_target",
    "trace_columns",
]



@dataclass(frozen=True, eq=False)
class ScenarioResult:
    """Outcome of one run.

    Attributes:
        visibility_ratio: fraction of steps in which at least one UAV had LOS within range of
            the true target.
        visible: (steps, n_uavs) per-UAV truth visibility.
        plan_step_s: (steps,) wall time of each planning step, s.
        trace: the campaign trace columns (``TRACE_COLUMNS``), when asked for.
        snapshot: the probability map at the middle step, when asked for (for figures).
    """

    visibility_ratio: float
    visible: NDArray[np.bool_]
    plan_step_s: NDArray[np.float64]
    trace: dict[str, NDArray[np.float64]] | None = None
    snapshot: ProbabilityMap | None = field(default=None, repr=False)

    @property
    def steps(self) -> int:
        return int(self.visible.shape[0])


def trace_columns(n_uavs: int) -> tuple[str, ...]:
    """Trace CSV columns: t, target_x, target_y, per-UAV x/y/z/psi/visible, visible (any)."""
    cols = ["t", "target_x", "target_y"]
    for i in range(n_uavs):
        cols += [f"uav{i}_x", f"uav{i}_y", f"uav{i}_z", f"uav{i}_psi", f"uav{i}_visible"]
    return (*cols, "visible")


TRACE_COLUMNS = trace_columns(2)


@dataclass(frozen=True, eq=False)
class TargetTruth:
    """The true target of one scenario, driven in advance.

    The target ignores the UAVs, so what it drives depends only on the city, the behaviour,
    its two seed streams, ΔT and the run's length: every information level and planner of a
    scenario faces the same one (the campaign's common random numbers), and a campaign
    drives it once per scenario instead of once per run.

    Attributes:
        city: the map it drives on (``run_scenario`` requires the same object).
        key: (behaviour, simulated dynamics, steps, ΔT, record length, the target and
            record streams' entropy and spawn keys); ``run_scenario`` checks it against its own.
        states: the state at t = k·ΔT for k = 0..steps (the last one is never observed).
        record: the initial behavioural record (section 6).
    """

    city: CityMap
    key: tuple[object, ...]
    states: tuple[TargetState, ...]
    record: tuple[Passage, ...]


def _truth_key(spec: ScenarioSpec, steps: int, dt: float, target_ss: np.random.SeedSequence,
               record_ss: np.random.SeedSequence) -> tuple[object, ...]:
    return (spec.behaviour, spec.target, steps, dt, spec.record_length, target_ss.entropy,
            target_ss.spawn_key, record_ss.entropy, record_ss.spawn_key)


def simulate_target(
    city: CityMap, spec: ScenarioSpec, seed: np.random.SeedSequence, dt: float
) -> TargetTruth:
    """Drive the target of ``run_scenario(city, ..., spec, seed)`` with ΔT = ``dt`` in advance.

    ``seed`` is not consumed: its streams are those ``run_scenario`` spawns from a fresh
    sequence of the same entropy and spawn key.
    """
    streams = ScenarioStreams.of(seed)
    return _drive_target(city, spec, streams.target, streams.record, dt,
                         round(spec.duration / dt))


def scenario_record(
    city: CityMap, spec: ScenarioSpec, seed: int | np.random.SeedSequence,
) -> list[Passage]:
    """The initial behavioural record :func:`run_scenario` gives the planner for ``seed``
    (paper section 6), which the closed loop hands the daemon (``--initial-record``)."""
    return _record(city, spec, ScenarioStreams.of(seed).record)


def _record(city: CityMap, spec: ScenarioSpec,
            record_ss: np.random.SeedSequence) -> list[Passage]:
    return initial_behavioural_record(
        city, spec.behaviour, np.random.default_rng(record_ss), n=spec.record_length,
        dynamics=spec.target)


def _drive_target(
    city: CityMap, spec: ScenarioSpec, target_ss: np.random.SeedSequence,
    record_ss: np.random.SeedSequence, dt: float, steps: int,
) -> TargetTruth:
    target = TargetSimulator(city, spec.behaviour, np.random.default_rng(target_ss), t0=0.0,
                             dynamics=spec.target)
    record = _record(city, spec, record_ss)
    states = [target.state]
    for _ in range(steps):
        states.append(target.step(dt))
    return TargetTruth(city, _truth_key(spec, steps, dt, target_ss, record_ss), tuple(states),
                       tuple(record))


def initial_uav_states(
    target_xy: NDArray[np.float64], spec: ScenarioSpec, config: PlannerConfig,
    rng: np.random.Generator,
) -> list[VehicleState]:
    """UAVs airborne 150-300 m from the target's start with random headings (section 6)."""
    out = []
    for i in range(spec.n_uavs):
        d = rng.uniform(*spec.start_distance)
        bearing = rng.uniform(0.0, 2.0 * math.pi)
        psi = rng.uniform(0.0, 2.0 * math.pi)
        z = config.uav.altitude(i)
        out.append(VehicleState(x=float(target_xy[0] + d * math.sin(bearing)),
                                y=float(target_xy[1] + d * math.cos(bearing)), z=z, psi=psi))
    return out


def run_scenario(
    city: CityMap,
    config: PlannerConfig,
    spec: ScenarioSpec,
    seed: np.random.SeedSequence,
    *,
    vehicle: VehicleParams | None = None,
    visibility: VisibilityModel | None = None,
    predictor: Predictor | None = None,
    record_trace: bool = False,
    snapshot_step: int | None = None,
    truth: TargetTruth | None = None,
    observe: Callable[[int, PlanStep], None] | None = None,
) -> ScenarioResult:
    """Fly one scenario in lockstep at ΔT = ``config.dt``.

    Common random numbers: the target's trajectory, the UAVs' initial states and the
    detection noise come from streams spawned off ``seed`` that do not depend on the planner
    or the information level, so the levels of one scenario face the same target.

    ``truth``: the target of this scenario already driven (:func:`simulate_target` of the
    same city, spec, seed and ΔT), shared by the runs of one scenario; the outcome is the
    same as without it.

    ``observe``: called with (step index k, the planner's step) after every planning step,
    for measurements of the planner's internals (benchmarks/prediction_accuracy.py); it
    must not change what it is given.

    Raises:
        ValueError: ``truth`` belongs to another city, scenario, seed or ΔT.
    """
    streams = ScenarioStreams.of(seed)
    target_ss, uav_ss, noise_ss = streams.target, streams.uavs, streams.noise
    planner_ss, record_ss = streams.planner, streams.record
    vp = vehicle or VehicleParams(airspeed=config.uav.speed, loiter_radius=config.uav.r_min)
    vis_model = visibility or VisibilityModel.for_map(city, sensor_range=config.sensor.range)
    steps = round(spec.duration / config.dt)
    if truth is None:
        truth = _drive_target(city, spec, target_ss, record_ss, config.dt, steps)
    elif truth.city is not city or truth.key != _truth_key(spec, steps, config.dt, target_ss,
                                                           record_ss):
        raise ValueError("truth: driven for another city, scenario, seed or time step")
    truth_states = truth.states
    session = PlannerSession(city, config, seed=planner_ss, initial_record=truth.record,
                             visibility=vis_model, predictor=predictor)
    t0 = truth_states[0]
    session.cue(0.0, (t0.x, t0.y), (t0.vx, t0.vy), sigma=config.sensor.sigma)
    uav_rng = np.random.default_rng(uav_ss)
    vehicles = [FixedWing(s, vp) for s in initial_uav_states(np.array([t0.x, t0.y]), spec,
                                                             config, uav_rng)]
    noise = np.random.default_rng(noise_ss)
    n = spec.n_uavs
    visible = np.zeros((steps, n), dtype=bool)
    plan_s = np.zeros(steps)
    trace = np.zeros((steps, len(trace_columns(n)))) if record_trace else None
    snapshot: ProbabilityMap | None = None
    sigma = config.sensor.sigma
    # The true target once per UAV at every step, (steps, n, 2): the targets of each step's
    # pairs, as a view.
    target_pairs = np.repeat(
        np.array([[s.x, s.y] for s in truth_states[:steps]]).reshape(steps, 1, 2), n, axis=1)
    # Noise is drawn for every UAV at every step, seen or not, to keep streams aligned; all
    # at once, which is the same stream as one (n, 2) draw per step (the Generator fills an
    # array element by element from the bit stream).
    eps_all = noise.normal(0.0, sigma, size=(steps, n, 2))
    for k in range(steps):
        t = k * config.dt
        ts = truth_states[k]
        states = [v.state for v in vehicles]
        uav_xyz = np.array([[s.x, s.y, s.z] for s in states])
        # The flat kernel of Eq. 45 on the n (UAV, target) pairs: visible()'s answers
        # without its broadcasting.
        seen = vis_model.visible_pairs(uav_xyz, target_pairs[k])
        visible[k] = seen
        eps = eps_all[k]
        detections = [
            Detection(t=t, x=ts.x + eps[i, 0], y=ts.y + eps[i, 1], sigma=sigma, source=i)
            for i, s in enumerate(seen.tolist()) if s
        ]
        uavs = [UavState(uav_id=i, x=s.x, y=s.y, z=s.z, psi=s.psi, speed=vp.airspeed)
                for i, s in enumerate(states)]
        started = time.perf_counter()
        plan = session.step(t, uavs, detections)
        plan_s[k] = time.perf_counter() - started
        if observe is not None:
            observe(k, plan)
        if snapshot_step is not None and k == snapshot_step:
            # The map alone: its carry (the samples' state) is the planner's, not the figure's.
            snapshot = (None if plan.prediction is None
                        else dataclasses.replace(plan.prediction, carry=None))
        if trace is not None:
            row = [t, ts.x, ts.y]
            for i, s in enumerate(states):
                row += [s.x, s.y, s.z, s.psi, float(seen[i])]
            trace[k] = [*row, float(seen.any())]
        for i, veh in enumerate(vehicles):
            if plan.commands:  # without a track the vehicles hold their last bank command
                veh.set_bank(plan.commands[i].bank_angle)
            veh.advance(config.dt)
    cols = trace_columns(n)
    return ScenarioResult(
        visibility_ratio=float(visible.any(axis=1).mean()) if steps else 0.0,
        visible=visible,
        plan_step_s=plan_s,
        trace={c: trace[:, j] for j, c in enumerate(cols)} if trace is not None else None,
        snapshot=snapshot,
    )
