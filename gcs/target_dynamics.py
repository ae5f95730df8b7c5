"""The simulated target's dynamics: the ``scenario.target`` section of a configuration.

The truth the simulators drive (sim_bridge.target.TargetSimulator), kept apart from the
planner's model of the target (``planner.target``, planner.config.TargetParams): the two may
differ, and :func:`check_target_models` refuses a configuration whose simulated target
does what the planner's model rules out. Here rather than in sim_bridge because the
configuration (gcs.settings.ScenarioSpec) holds it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

from planner.config import TargetParams
from planner.errors import ConfigError

__all__ = ["TargetDynamics", "check_target_models"]


@dataclass(frozen=True, kw_only=True)
class TargetDynamics:
    """Dynamic limits and behaviour parameters of the simulated target.

    Defaults are the paper's (Table 1, sections 3.4 and 4.1.1) where it gives one; the rest
    are ours, chosen for a Table 1 city of 100-m blocks.

    Attributes:
        v1: V1, m/s: no left or right turn above it (paper: 22).
        v2: V2, m/s: no U-turn above it (paper: 18).
        v3: V3, m/s: below it a target is "slow" and the predictor assumes V3
            (paper: 4). The simulator itself may really stop.
        r_min: R_min^T, m (paper: 10).
        v_max: v_T,max, m/s (ours: 25).
        accel_max: m/s² (ours: 3).
        decel_max: m/s², the braking the envelope plans with (ours: 3).
        lateral_accel_max: m/s²: a manoeuvre at the node also needs v²/R_min^T <= this
            (ours: 48.4 = V1²/R_min^T, the value the paper's V1 and R_min^T imply; lower it
            for a more cautious driver).
        manoeuvre_speed_margin: m/s: the target plans turns and U-turns this far below their
            limits, so that "below V1" holds with room for estimation noise (ours: 1).
        cruise_speed_range: (lo, hi), m/s: a new cruise speed is drawn uniformly at every
            block and after every stop (ours: 5 to 25).
        fast_cruise_speed_range: (lo, hi), m/s: ``decelerating`` draws its one cruise speed
            from it at the start; lo must exceed V1 (ours: 23.5 to 25).
        decision_distance: m before an intersection at which the target commits to its
            manoeuvre (ours: 40, under 2 s at top speed; from 25 m/s a turn is then still
            feasible, a U-turn is not).
        approach_window: m before an intersection over which ``approach_speed`` is measured,
            cut short at the previous intersection (ours: 50).
        deceleration_threshold: m/s: a passage is ``decelerated`` when the speed at the node
            is at least this much below the approach speed (ours: 1).
        stop_probability: per block, for every behaviour but ``decelerating`` (ours: 0.05).
        stop_duration_range: (lo, hi), s (ours: 2 to 15).
        stop_clearance: m: stops and mid-block U-turns keep this far from either end of the
            block (ours: 10, half the Table 1 road width: outside the intersection).
        midblock_uturn_probability: per block, ``random`` only, and only when both its speed
            entering the block and its cruise speed allow a U-turn (ours: 0.1).
        turn_probability: ``high_turn_ratio``: chance of turning where it may go on (ours: 0.95).
        min_turn_ratio: ``high_turn_ratio`` never lets its turn ratio fall below this
            (ours: 0.9; the paper's pattern fires at 0.85, Eq. 38).
        integration_step: s, the fixed grid the motion is integrated on, <= 0.1 (ours: 0.05).
    """

    v1: float = 22.0
    v2: float = 18.0
    v3: float = 4.0
    r_min: float = 10.0
    v_max: float = 25.0
    accel_max: float = 3.0
    decel_max: float = 3.0
    lateral_accel_max: float = 48.4
    manoeuvre_speed_margin: float = 1.0
    cruise_speed_range: tuple[float, float] = (5.0, 25.0)
    fast_cruise_speed_range: tuple[float, float] = (23.5, 25.0)
    decision_distance: float = 40.0
    approach_window: float = 50.0
    deceleration_threshold: float = 1.0
    stop_probability: float = 0.05
    stop_duration_range: tuple[float, float] = (2.0, 15.0)
    stop_clearance: float = 10.0
    midblock_uturn_probability: float = 0.1
    turn_probability: float = 0.95
    min_turn_ratio: float = 0.9
    integration_step: float = 0.05

    def __post_init__(self) -> None:
        def bad(name: str, reason: str) -> ConfigError:
            return ConfigError(f"scenario.target.{name}", reason)

        for f in fields(self):
            value = getattr(self, f.name)
            values = value if isinstance(value, tuple) else (value,)
            if not all(isinstance(v, int | float) and math.isfinite(v) for v in values):
                raise bad(f.name, f"must be finite number(s), not {value!r}")
        positive = (
            "v1", "v2", "v3", "r_min", "v_max",
            "accel_max", "decel_max", "lateral_accel_max", "decision_distance",
            "approach_window", "integration_step",
        )  # fmt: skip
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise bad(name, f"must be > 0, not {getattr(self, name)!r}")
        for name in ("manoeuvre_speed_margin", "deceleration_threshold", "stop_clearance"):
            if getattr(self, name) < 0.0:
                raise bad(name, f"must be >= 0, not {getattr(self, name)!r}")
        if not self.v3 < self.v2 <= self.v1 <= self.v_max:
            raise bad("v1", "need v3 < V2 <= V1 <= v_max")
        if self.integration_step > 0.1:
            raise bad("integration_step", f"must be <= 0.1 s, not {self.integration_step!r}")
        for name in ("stop_probability", "midblock_uturn_probability", "turn_probability",
                     "min_turn_ratio"):  # fmt: skip
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise bad(name, f"must be in [0, 1], not {getattr(self, name)!r}")
        for name in ("cruise_speed_range", "fast_cruise_speed_range", "stop_duration_range"):
            if len(getattr(self, name)) != 2:
                raise bad(name, f"must be [lo, hi], not {getattr(self, name)!r}")
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi:
                raise bad(name, f"must be (lo, hi) with 0 < lo <= hi, not {(lo, hi)!r}")
        for name in ("cruise_speed_range", "fast_cruise_speed_range"):
            if getattr(self, name)[1] > self.v_max:
                raise bad(name, f"must not exceed v_max {self.v_max}")
        if self.fast_cruise_speed_range[0] <= self.v1:
            raise bad("fast_cruise_speed_range", "must lie above v1 (V1)")
        if self.uturn_speed_cap <= 0.0:
            raise bad("manoeuvre_speed_margin", "leaves no speed at which to U-turn")

    @classmethod
    def from_params(cls, params: TargetParams) -> TargetDynamics:
        """The truth matching the predictor's model of the target (``planner.config``).

        V1, V2, V3, v_T,max, R_min^T and the acceleration bound (for both acceleration and
        braking) come from ``params``; the cruise ranges scale with them (the defaults' rule:
        any speed from 5 m/s up, and for ``decelerating`` the upper half of (V1, v_T,max]);
        everything else keeps its default. ``dataclasses.replace`` adjusts the rest.
        """
        return cls(
            v1=params.v1,
            v2=params.v2,
            v3=params.v3,
            v_max=params.v_max,
            r_min=params.r_min,
            accel_max=params.accel_max,
            decel_max=params.accel_max,
            lateral_accel_max=params.v1**2 / params.r_min,
            cruise_speed_range=(min(5.0, params.v_max), params.v_max),
            fast_cruise_speed_range=((params.v1 + params.v_max) / 2.0, params.v_max),
        )

    @property
    def turn_speed_cap(self) -> float:
        """Highest planned speed at a left or right turn, m/s."""
        limit = min(self.v1, math.sqrt(self.lateral_accel_max * self.r_min))
        return limit - self.manoeuvre_speed_margin

    @property
    def uturn_speed_cap(self) -> float:
        """Highest planned speed at a U-turn, m/s."""
        limit = min(self.v2, math.sqrt(self.lateral_accel_max * self.r_min))
        return limit - self.manoeuvre_speed_margin

    @property
    def manoeuvre_caps(self) -> tuple[float, float, float, float]:
        """Highest planned speed at the node per manoeuvre of Eq. 22, m/s."""
        return (self.v_max, self.uturn_speed_cap, self.turn_speed_cap, self.turn_speed_cap)


def check_target_models(model: TargetParams, truth: TargetDynamics) -> None:
    """Refuse a simulated target that the planner's model of it rules out.

    The planner's prediction never draws a speed above v_T,max (Eq. 17), a turn above V1 or a
    U-turn above V2 (Eq. 27; section 4.1.1), or a change of speed beyond its acceleration
    bound; a simulated target that does any of these drives where the planner has put no
    probability, which reads as a failure of the method rather than of the configuration.
    A planner model looser than the truth is allowed (it is only less informed).

    Raises:
        ConfigError: naming the ``scenario.target`` field and the planner's bound it exceeds.
    """
    pairs = (("v_max", truth.v_max, "v_max", model.v_max),
             ("v1", truth.v1, "v1", model.v1),
             ("v2", truth.v2, "v2", model.v2),
             ("accel_max", truth.accel_max, "accel_max", model.accel_max),
             ("decel_max", truth.decel_max, "accel_max", model.accel_max))
    for name, value, bound_name, bound in pairs:
        if value > bound:
            raise ConfigError(
                f"scenario.target.{name}",
                f"{value:g} exceeds planner.target.{bound_name} {bound:g}: the simulated "
                f"target would do what the planner's model of it rules out; raise "
                f"planner.target.{bound_name} or lower scenario.target.{name}")
