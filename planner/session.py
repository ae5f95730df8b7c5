"""The planner's one entry point: observations in, heading-rate commands out, every ΔT.

The daemon, the in-process campaign and the tests all drive :class:`PlannerSession`; there is
one implementation of the method. A session owns the track estimator, the behaviour record,
the predictor and the guidance, and one explicit random generator: the same seed and the same
observations give the same commands, bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from .behaviour import (
    BehaviourHistory,
    Passage,
    PassageDetector,
    RecordMeasures,
    pattern_accuracies,
    record_measures,
)
from .citymap import CityMap
from .config import PlannerConfig
from .guidance import GuidanceResult
from .kinematics import UavState
from .modes import MODES, PlannerMode
from .patterns import PatternAccuracies
from .prediction import (
    LostCarry,
    Predictor,
    ProbabilityMap,
    TargetEstimate,
)
from .tracking import Detection, TrackEstimator, TrackParams, TrackUpdate
from .visibility import VisibilityModel

__all__ = ["GRAVITY", "PlanStep", "PlannerSession", "UavCommand"]

GRAVITY = 9.80665  # m/s²


@dataclass(frozen=True, kw_only=True)
class UavCommand:
    """The command for one UAV for the next ΔT.

    Attributes:
        uav_id: as in the UavState it answers.
        psi_rate: heading rate ψ̇, rad/s (right turn positive), |ψ̇| ≤ ψ̇_max.
        lateral_accel: u = v·ψ̇ (Eq. 50), m/s², |u| ≤ u_max.
        bank_angle: the coordinated-turn bank φ = atan(v·ψ̇/g), rad.
        path: (horizon, 3) the planned path under this command, map frame, m.
    """

    uav_id: int
    psi_rate: float
    lateral_accel: float
    bank_angle: float
    path: np.ndarray = field(repr=False)


@dataclass(frozen=True, eq=False)
class PlanStep:
    """What one :meth:`PlannerSession.step` produced.

    Attributes:
        t: the step's time, s.
        commands: one per UAV passed in, in the same order; empty while there is no track.
        guidance: the typed guidance result (costs, paths), or None without a track.
        estimate: the target estimate the prediction started from (the last one while lost).
        prediction: the probability map over the horizon, or None.
        accuracies: the recognised behaviour patterns' accuracies.
        detections: how each detection of this step was handled.
    """

    t: float
    commands: tuple[UavCommand, ...]
    guidance: GuidanceResult | None
    estimate: TargetEstimate | None
    prediction: ProbabilityMap | None
    accuracies: PatternAccuracies
    detections: tuple[TrackUpdate, ...] = ()

    @property
    def tracked(self) -> bool:
        """A detection was accepted in this step."""
        return any(u.accepted for u in self.detections)


class PlannerSession:
    """Persistent-sensing planner for one target and any number of UAVs.

    Args:
        city: the map.
        config: all planner parameters (validated).
        seed: the seed of the session's generator (an int, a SeedSequence or a Generator).
        initial_record: the "initial behavioural record" of paper section 6 (passages).
        visibility: a shared Eq. 45 model for ``city`` (built when omitted).
        predictor: a shared predictor for ``city`` (built when omitted).
        track: track-estimator tuning.
    """

    def __init__(
        self,
        city: CityMap,
        config: PlannerConfig | None = None,
        *,
        seed: int | np.random.SeedSequence | np.random.Generator = 0,
        initial_record: Iterable[Passage] = (),
        visibility: VisibilityModel | None = None,
        predictor: Predictor | None = None,
        track: TrackParams | None = None,
    ) -> None:
        self.city = city
        self.config = config or PlannerConfig()
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.visibility = visibility or VisibilityModel.for_map(
            city, sensor_range=self.config.sensor.range
        )
        self.predictor = predictor or Predictor(
            city, params=self.config.prediction, target=self.config.target, dt=self.config.dt
        )
        self.tracker = TrackEstimator(track)
        self.history = BehaviourHistory.seeded(initial_record)
        self._detector = PassageDetector(
            city, params=self.config.prediction, target=self.config.target
        )
        self._last_fix: TargetEstimate | None = None
        self._speeds: list[tuple[float, float]] = []  # (t, speed) of fresh estimates
        # Pattern accuracies of the last fix: they depend only on the record, the fix and
        # the speeds before it, so they are measured once per fresh fix (and per params).
        self._accuracies: tuple[tuple[object, ...], PatternAccuracies] | None = None
        # The record's part of them changes only with a passage (and the params): measured
        # once per record.
        self._record: tuple[tuple[object, ...], RecordMeasures] | None = None
        # One instance of each planner mode run so far, with its state between steps (a
        # mode switched away from and back to carries on from where it was).
        self._modes: dict[str, PlannerMode] = {}
        # What the last prediction left for the next while the target stays lost
        # (prediction.carry_after).
        self._carry: LostCarry | None = None

    # Operator controls -------------------------------------------------------------------
    def set_level(self, level: str) -> None:
        """Switch the information level (validated like the configuration)."""
        self.config = self.config.with_level(level)

    def set_planner(self, planner: str) -> None:
        """Switch the planner mode (validated like the configuration)."""
        self.config = self.config.with_planner(planner)

    # Observations ------------------------------------------------------------------------
    def cue(
        self, t: float, position: ArrayLike, velocity: ArrayLike = (0.0, 0.0), *,
        sigma: float = 3.0,
    ) -> None:
        """Start the track from a cue "by other means" (paper 3.1: initially detected)."""
        self.tracker.initialise(t, position, velocity, position_sigma=sigma,
                                velocity_sigma=max(sigma, 1.0))
        # A new track: the old one's speeds say nothing of it (Eq. 36-37 would fit the new
        # track's first speed together with the old track's).
        self._speeds.clear()
        self._fix(t)

    def _fix(self, t: float) -> None:
        pos, vel = self.tracker.position, self.tracker.velocity
        self._last_fix = TargetEstimate(
            t=t, position=pos, velocity=vel, position_sigma=self.tracker.position_sigma
        )
        self._speeds.append((t, float(np.hypot(*vel))))
        del self._speeds[:-8]

    def _acceleration(self) -> float:
        """Along-track acceleration from the recent fresh estimates, m/s²."""
        if len(self._speeds) < 3:
            return 0.0
        recent = self._speeds[-4:]
        t0 = recent[0][0]
        if recent[-1][0] - t0 <= 0:
            return 0.0
        # The least-squares slope of speed over time in closed form (the degree-1 fit over
        # at most 4 points). It may differ from np.polyfit's in the last bits; it is only
        # compared with a threshold (behaviour.pattern_accuracies: slowing down below
        # -slowing_accel), and the patterns measured with it are the same.
        xs = [t - t0 for t, _ in recent]
        vs = [v for _, v in recent]
        x_mean = sum(xs) / len(xs)
        v_mean = sum(vs) / len(vs)
        sxx = sum((x - x_mean) * (x - x_mean) for x in xs)
        sxy = sum((x - x_mean) * (v - v_mean) for x, v in zip(xs, vs, strict=True))
        return sxy / sxx

    def step(
        self, t: float, uavs: Sequence[UavState], detections: Sequence[Detection] = ()
    ) -> PlanStep:
        """Fuse this step's detections and plan the next ΔT.

        Args:
            t: the current time, s (the vehicles' clock).
            uavs: every UAV to plan for, in the order the commands come back.
            detections: the detections since the last step; one exists only when some UAV
                could see the target.

        Returns:
            The commands and everything that led to them.
        """
        updates = []
        fresh = False
        for det in sorted(detections, key=lambda d: d.t):
            u = self.tracker.update(det)
            updates.append(u)
            fresh = fresh or u.accepted
            if u.accepted and u.reason in ("initialised", "reset"):
                self._speeds.clear()
        if fresh:
            self.tracker.predict_to(t)
            self._fix(t)
            passage = self._detector.update(t, self.tracker.position, self.tracker.velocity)
            if passage is not None:
                self.history = self.history.with_passage(passage)
        if self._last_fix is None:
            return PlanStep(t, (), None, None, None, PatternAccuracies(), tuple(updates))
        estimate, accuracies, prediction = self._predict(t)
        result = self._mode().plan(uavs, prediction, self.visibility, self.config)
        commands = tuple(
            UavCommand(
                uav_id=u.uav_id,
                psi_rate=float(rate),
                lateral_accel=float(u.speed * rate),
                bank_angle=math.atan(u.speed * float(rate) / GRAVITY),
                path=result.paths[i],
            )
            for i, (u, rate) in enumerate(zip(uavs, result.psi_rates, strict=True))
        )
        return PlanStep(t, commands, result, estimate, prediction, accuracies, tuple(updates))

    def _predict(self, t: float) -> tuple[TargetEstimate, PatternAccuracies, ProbabilityMap]:
        """The estimate at ``t`` (the last fix, lost for the time since), the recognised
        patterns and the probability map the planner mode plans on."""
        fix = self._last_fix
        assert fix is not None
        lost_for = max(0.0, t - fix.t)
        # A fresh fix is the estimate itself (lost_for 0): no copy to validate again.
        estimate = fix if lost_for == fix.lost_for else dataclasses.replace(fix, lost_for=lost_for)
        accuracies = PatternAccuracies()
        if self.config.prediction.level == "all":
            accuracies = self._pattern_accuracies(fix)
        prediction = self._mode().predictor(self.predictor, self.config).predict(
            estimate, self.rng, accuracies=accuracies, level=self.config.prediction.level,
            carry=self._carry,
        )
        self._carry = prediction.carry
        return estimate, accuracies, prediction

    def _pattern_accuracies(self, fix: TargetEstimate) -> PatternAccuracies:
        """Eq. 33-38 for the record and the last fix, measured once per fix."""
        key = (fix, self.history, self.config.prediction, self.config.target)
        cached = self._accuracies
        if cached is not None and all(a is b for a, b in zip(cached[0], key, strict=True)):
            return cached[1]
        record_key = key[1:]
        known = self._record
        if known is not None and all(a is b for a, b in zip(known[0], record_key, strict=True)):
            record = known[1]
        else:
            record = record_measures(self.history, city=self.city,
                                     params=self.config.prediction, target=self.config.target)
            self._record = (record_key, record)
        accuracies = pattern_accuracies(
            self.history,
            city=self.city,
            params=self.config.prediction,
            target=self.config.target,
            velocity=fix.velocity,
            position=fix.position,
            acceleration=self._acceleration(),
            record=record,
        )
        self._accuracies = (key, accuracies)
        return accuracies

    def _mode(self) -> PlannerMode:
        """The planner mode the configuration names (``guidance.planner``)."""
        name = self.config.guidance.planner
        mode = self._modes.get(name)
        if mode is None:
            mode = self._modes[name] = MODES[name](self.city)
        return mode
