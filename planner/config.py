"""Planner configuration: frozen dataclasses, parsed and validated once from a mapping.

Defaults are the paper's Table 1 where it gives a value and ours elsewhere; configs/paper.yaml
holds every value with its provenance. :func:`planner_config_from_mapping` takes the parsed
YAML (a plain dict) and names the offending field in every error.
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar, get_args, get_origin

from .errors import ConfigError

__all__ = [
    "INFORMATION_LEVELS",
    "MAX_HORIZON",
    "MAX_N_SIM",
    "PLANNERS",
    "CooperativeParams",
    "CooperativePredictionParams",
    "GuidanceParams",
    "PlannerConfig",
    "PredictionParams",
    "SensorParams",
    "TargetParams",
    "UavParams",
    "brief_repr",
    "dataclass_from_mapping",
    "planner_config_from_mapping",
]

InformationLevel = Literal["none", "road", "dynamics", "all"]
PlannerName = Literal["paper", "cooperative"]
INFORMATION_LEVELS: tuple[str, ...] = ("none", "dynamics", "road", "all")
PLANNERS: tuple[str, ...] = ("paper", "cooperative")


@dataclass(frozen=True, kw_only=True)
class UavParams:
    """Fixed-wing UAV kinematics (paper 3.3, Eq. 10).

    Attributes:
        speed: constant airspeed v, m/s (paper Table 1: 29).
        r_min: minimum turning radius R_min, m (paper Table 1: 100).
        altitudes: flight height above the origin of UAV i, m (paper Table 1: 100; ours:
            100 and 110 so that two UAVs never share an altitude); with more UAVs than
            entries the list is repeated, each repetition stacked above the last
            (``altitude``).
    """

    speed: float = 29.0
    r_min: float = 100.0
    altitudes: tuple[float, ...] = (100.0, 110.0)

    @property
    def u_max(self) -> float:
        """Maximum lateral acceleration u_max = v² / R_min, m/s² (paper 3.3)."""
        return self.speed**2 / self.r_min

    @property
    def psi_rate_max(self) -> float:
        """Maximum heading rate ψ̇_max = u_max / v = v / R_min, rad/s (Eq. 50)."""
        return self.speed / self.r_min

    def rate_scale(self, speed: float) -> float:
        """The fraction of ψ̇_max a UAV flying at ``speed`` may turn at: 1 up to the
        configured speed v; above it v / speed, so that its lateral acceleration
        speed·ψ̇ stays within u_max (Eq. 50 at the speed flown; the bank angle it needs is
        then no more than at v), and its radius, above R_min. Below v, ψ̇_max keeps the
        radius at R_min or more."""
        return self.speed / speed if speed > self.speed else 1.0

    def altitude(self, i: int) -> float:
        """Height of UAV ``i``, m: ``altitudes`` in turn, each further repetition above the
        last by the list's span plus 10 m, so that no two UAVs share an altitude (a third
        UAV at the first one's height would leave Eq. 54 as the only separation)."""
        alts = self.altitudes
        span = max(alts) - min(alts) + 10.0
        return alts[i % len(alts)] + span * (i // len(alts))


@dataclass(frozen=True, kw_only=True)
class TargetParams:
    """Ground-target dynamics (paper 3.4, 4.1.1, Table 1).

    Attributes:
        v1: no turn above, m/s (paper: 22).
        v2: no U-turn above, m/s (paper: 18).
        v3: speeds below count as v3 in prediction, m/s (paper: 4).
        v_max: v_T,max, top speed, m/s (ours: 25).
        r_min: minimum turning radius R_min^T, m (ours: 10).
        accel_max: bound on acceleration and deceleration, m/s² (ours: 3).
    """

    v1: float = 22.0
    v2: float = 18.0
    v3: float = 4.0
    v_max: float = 25.0
    r_min: float = 10.0
    accel_max: float = 3.0


@dataclass(frozen=True, kw_only=True)
class SensorParams:
    """The UAV camera.

    Attributes:
        range: maximum sensing range R_C, m (Eq. 45; ours: 400).
        sigma: detection position noise, 1σ per axis, m (ours: 3).
    """

    range: float = 400.0
    sigma: float = 3.0


@dataclass(frozen=True, kw_only=True)
class CooperativePredictionParams:
    """The prediction of the ``cooperative`` planner mode (docs/prediction.md); all ours.

    The ``paper`` mode never uses these: its prediction is section 4's.

    Attributes:
        braking: Eq. 27 at the slowest speed a sample can reach at the next intersection by
            braking at ``TargetParams.accel_max`` (v² − 2·a·d, d the road ahead), instead of
            at its speed now, so a fast target far enough from the node may still turn; a
            sample that turns (U-turns) above V1 (V2) is set back by the braking and
            re-acceleration it costs.
        traffic_rules_weight, shortest_path_weight, decelerating_weight,
            high_turn_ratio_weight: each pattern's accuracy A_i (Eq. 32) is multiplied by
            its weight before it refines the PMF (1 as the paper; 0 switches it off).
            Ours: 1, except the shortest-path pattern, 0: Eq. 34 holds on about half the
            steps of targets that do not follow shortest routes, and then cuts every other
            exit to 5 % (docs/behaviour.md).
        decelerating_ahead: with ``braking``, the decelerating pattern (Eq. 36-37) refines
            only the next intersection's PMF, and "not slowing, so straight on" only while
            the target would already have to be braking to turn there (within
            (v² − V1²)/(2·a_max) + v·Δt of it); a target that brakes late says nothing
            earlier, and nothing about the intersections after the next. Ours: on; on
            220 paired closed-loop runs at level all it raised the visibility by 0.013
            (decelerating target 0.028; docs/research/cooperative-log.md).
    """

    braking: bool = True
    traffic_rules_weight: float = 1.0
    shortest_path_weight: float = 0.0
    decelerating_weight: float = 1.0
    high_turn_ratio_weight: float = 1.0
    decelerating_ahead: bool = True


@dataclass(frozen=True, kw_only=True)
class PredictionParams:
    """Monte Carlo prediction of future target positions (paper 4).

    Attributes:
        level: information level: none (Eq. 16-20), road (Alg. 3 with Eq. 24-25), dynamics
            (road plus Eq. 27-29), all (dynamics plus every recognised pattern, Eq. 30-32).
        n_sim: Monte Carlo propagations N_sim (ours: 100).
        horizon: look-ahead t* in time steps (paper Table 1: 7).
        midblock_uturn_prob: per-step probability of a U-turn between intersections (ours:
            0.02; drawing Eq. 24 literally every second would U-turn half the samples).
        k_reduction: K of Eq. 31 (paper: 0.95).
        gamma: infraction threshold γ of Eq. 33 (ours: 3).
        turn_ratio_threshold: T_r that triggers the high-turning-ratio pattern (paper: 0.85).
        intersection_radius: a sample or a track is "at" an intersection within this
            distance of its centre, m (ours: half the road width, 10).
        shortest_path_min_legs: when > 0, the shortest-path pattern is recognised only after
            a run of this many legs that is exactly a shortest legal route; 0 (the default)
            is Eq. 34 as written, which a randomly driving target satisfies about half the
            time (see docs/behaviour.md for the measured trade-off).
        carry_after: once the target has been lost this long, s, each prediction continues
            the previous one's samples instead of drawing them all again (ours,
            docs/prediction.md "Carrying samples while the target is lost"): the same
            distribution at every horizon step, one step of draws instead of k* (or of
            round(lost_for/Δt) + k* propagation steps), so a long loss costs a bounded time
            per step (ours: 30; carried from the first lost step the correlated maps cost
            visibility, from 30 s nothing measurable). None: every prediction draws afresh,
            as Alg. 1 and 3 read.
        cooperative: the ``cooperative`` planner mode's prediction (ours; the ``paper``
            mode ignores it).
    """

    level: InformationLevel = "all"
    n_sim: int = 100
    horizon: int = 7
    midblock_uturn_prob: float = 0.02
    k_reduction: float = 0.95
    gamma: int = 3
    turn_ratio_threshold: float = 0.85
    intersection_radius: float = 10.0
    shortest_path_min_legs: int = 0
    carry_after: float | None = 30.0
    cooperative: CooperativePredictionParams = field(
        default_factory=CooperativePredictionParams
    )


_EQ49 = (-1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0)


@dataclass(frozen=True, kw_only=True)
class CooperativeParams:
    """The ``cooperative`` planner (planner.cooperative, docs/cooperative.md); all ours.

    Attributes:
        segment_steps: steps of each constant-rate segment of a command sequence; their sum
            is the planning horizon H, which is also the prediction's (ours: 4 + 8 = 12).
        segment_fractions: the heading rates each segment may hold, as fractions of ψ̇_max
            (ours: Eq. 49's nine, then five).
        discount: weight γ^m of horizon step m in the visibility loss (ours: 1, no discount).
        redundancy_weight: weight λ of each UAV's own expected loss added to the joint one,
            so that a UAV with nothing left to add still keeps the target in view as a
            spare when the plan goes wrong (ours: 0.3).
        terminal_weight: weight of the terminal value, each UAV's expected distance from
            its lead point to the target's last predicted cell, per distance flown over the
            horizon (ours: 1).
        terminal_lead: the lead point sits this far ahead of a UAV's final position along
            its final heading, m, so that heading towards the target counts (ours: 100,
            R_min).
        terminal_radius: distances up to this count as zero in the terminal value, m
            (ours: 100).
        control_weight: weight of ½Σ_m (u/u_max)² (ours: 0.02: a full turn over the whole
            horizon costs an eighth of a step of lost sight).
        entry_grid: the objective's spatial resolution, m: each step's predicted cells are
            merged into squares of this side before line of sight is evaluated (ours: 20,
            one road width; 0 keeps the 10 m cells).
        warm_start: add the previous plan, moved on by one step, to each UAV's sequences.
        joint_terminal_weight: weight of the joint terminal value, the expected distance from
            the target's last predicted cell to the *nearest* UAV's lead point (beyond
            ``terminal_radius``, per distance flown), so that the UAVs end the horizon spread
            over the branches the target can take next (ours: 1).
    """

    segment_steps: tuple[int, ...] = (4, 8)
    segment_fractions: tuple[tuple[float, ...], ...] = (_EQ49, (-1.0, -0.5, 0.0, 0.5, 1.0))
    discount: float = 1.0
    redundancy_weight: float = 0.3
    terminal_weight: float = 1.0
    terminal_lead: float = 100.0
    terminal_radius: float = 100.0
    control_weight: float = 0.02
    entry_grid: float = 20.0
    warm_start: bool = True
    joint_terminal_weight: float = 1.0

    @property
    def horizon(self) -> int:
        """H, steps: the sum of the segments."""
        return int(sum(self.segment_steps))


@dataclass(frozen=True, kw_only=True)
class GuidanceParams:
    """Discretised receding-horizon guidance Π2 (paper 5.2).

    Attributes:
        planner: ``paper``: Eq. 47-54 plus the documented tie-break; ``cooperative``: the
            joint objective over command sequences of ``cooperative``.
        rate_fractions: the heading-rate set of Eq. 49 as fractions of ψ̇_max.
        w1, w2, w3: weights of visibility loss (Eq. 51), control effort (Eq. 52, normalised
            by u_max²) and collision penalty (Eq. 54) (ours: 1, 0.01, 10; the paper gives
            no weights for Eq. 42. W2 is calibrated against Table 2, docs/defaults.md: at
            0.1 the effort term outweighed the spread of a wide map's predicted loss and
            the UAVs flew straight away from a lost target).
        d_min, delta_d: collision-penalty distance and width of Eq. 54, m (ours: 50, 40).
        tie_break: add the distance-to-prediction term that breaks ties when no candidate
            sees any predicted position (ours: true; false is the strict paper).
        tie_break_weight: its weight on the end-of-horizon distance to the last predicted
            step, divided by the distance flown over the horizon (ours: 1.0, so closing by a
            horizon's flight outweighs a full-rate turn's control effort).
        exhaustive_max_uavs: up to this many UAVs the joint 9^N search of Π2 is exhaustive,
            beyond it sequential best response (coordinate descent, docs/performance.md)
            (ours: 3; 1 forces coordinate descent for every team, to compare the two).
    """

    planner: PlannerName = "paper"
    rate_fractions: tuple[float, ...] = _EQ49
    w1: float = 1.0
    w2: float = 0.01
    w3: float = 10.0
    d_min: float = 50.0
    delta_d: float = 40.0
    tie_break: bool = True
    tie_break_weight: float = 1.0
    exhaustive_max_uavs: int = 3
    cooperative: CooperativeParams = field(default_factory=CooperativeParams)


@dataclass(frozen=True, kw_only=True)
class PlannerConfig:
    """Everything the planner session needs. ``dt`` is ΔT, s (paper Table 1: 1)."""

    dt: float = 1.0
    uav: UavParams = field(default_factory=UavParams)
    target: TargetParams = field(default_factory=TargetParams)
    sensor: SensorParams = field(default_factory=SensorParams)
    prediction: PredictionParams = field(default_factory=PredictionParams)
    guidance: GuidanceParams = field(default_factory=GuidanceParams)

    def __post_init__(self) -> None:
        _validate(self)

    def replace(self, **changes: Any) -> PlannerConfig:
        """A copy with top-level fields replaced (``cfg.replace(prediction=...)``)."""
        return dataclasses.replace(self, **changes)

    def with_level(self, level: str) -> PlannerConfig:
        """A copy at another information level (validated)."""
        lv = typing.cast(InformationLevel, level)
        return self.replace(prediction=dataclasses.replace(self.prediction, level=lv))

    def with_planner(self, planner: str) -> PlannerConfig:
        """A copy with another planner mode (validated)."""
        name = typing.cast(PlannerName, planner)
        return self.replace(guidance=dataclasses.replace(self.guidance, planner=name))


# Sizes the prediction allocates arrays of (N_sim samples x k* steps, float64): beyond
# these bounds (1000 and 140 times the defaults) the arrays would not fit in memory, so the
# value is refused here rather than as a numpy error or an out-of-memory kill mid-run.
MAX_N_SIM = 100_000
MAX_HORIZON = 1_000
# The cooperative planner's command sequences per UAV (the product of its segments' rate
# counts; 45 by default). Its tables grow as S² for two UAVs and (N·S)² for the collision
# term, and one step's time with them: at 216 sequences a step took 0.1 s and 110 MB of
# memory with two UAVs, 0.4 s with eight; at 1000, 1.9 s and 590 MB with two, 9.9 s and
# 1.3 GB with eight, every step overrunning the 1 s period.
MAX_SEQUENCES = 256


def _positive(path: str, v: float) -> None:
    if not (math.isfinite(v) and v > 0):
        raise ConfigError(path, f"must be a finite number > 0, not {v!r}")


def _validate(cfg: PlannerConfig) -> None:
    _positive("dt", cfg.dt)
    u = cfg.uav
    _positive("uav.speed", u.speed)
    _positive("uav.r_min", u.r_min)
    if not u.altitudes:
        raise ConfigError("uav.altitudes", "needs at least one altitude")
    for i, a in enumerate(u.altitudes):
        _positive(f"uav.altitudes[{i}]", a)
    t = cfg.target
    for name in ("v1", "v2", "v3", "v_max", "r_min", "accel_max"):
        _positive(f"target.{name}", getattr(t, name))
    if not t.v3 < t.v2 < t.v1 <= t.v_max:
        raise ConfigError("target", "needs v3 < v2 < v1 <= v_max")
    _positive("sensor.range", cfg.sensor.range)
    if not (math.isfinite(cfg.sensor.sigma) and cfg.sensor.sigma >= 0):
        raise ConfigError("sensor.sigma", "must be a finite number >= 0")
    p = cfg.prediction
    if p.level not in INFORMATION_LEVELS:
        raise ConfigError("prediction.level", f"{p.level!r} is not one of {INFORMATION_LEVELS}")
    if not 1 <= p.n_sim <= MAX_N_SIM:
        raise ConfigError("prediction.n_sim",
                          f"must be in 1..{MAX_N_SIM}, not {brief_repr(p.n_sim)}")
    if not 1 <= p.horizon <= MAX_HORIZON:
        raise ConfigError("prediction.horizon",
                          f"must be in 1..{MAX_HORIZON} steps, not {brief_repr(p.horizon)}")
    if not 0.0 <= p.midblock_uturn_prob <= 1.0:
        raise ConfigError("prediction.midblock_uturn_prob", "must be in [0, 1]")
    if not 0.0 <= p.k_reduction < 1.0:
        raise ConfigError("prediction.k_reduction", "must be in [0, 1)")
    if p.gamma < 0:
        raise ConfigError("prediction.gamma", "must be >= 0")
    if not 0.0 <= p.turn_ratio_threshold <= 1.0:
        raise ConfigError("prediction.turn_ratio_threshold", "must be in [0, 1]")
    _positive("prediction.intersection_radius", p.intersection_radius)
    if p.shortest_path_min_legs < 0:
        raise ConfigError("prediction.shortest_path_min_legs", "must be >= 0")
    if p.carry_after is not None and not (math.isfinite(p.carry_after) and p.carry_after >= 0.0):
        raise ConfigError("prediction.carry_after",
                          f"must be a finite number of seconds >= 0 or null, not {p.carry_after}")
    _validate_cooperative_prediction(p.cooperative)
    g = cfg.guidance
    if g.planner not in PLANNERS:
        raise ConfigError("guidance.planner", f"{g.planner!r} is not one of {PLANNERS}")
    if not g.rate_fractions:
        raise ConfigError("guidance.rate_fractions", "needs at least one value")
    for i, f in enumerate(g.rate_fractions):
        if not (math.isfinite(f) and -1.0 <= f <= 1.0):
            raise ConfigError(f"guidance.rate_fractions[{i}]", "must be in [-1, 1]")
    for name in ("w1", "w2", "w3", "tie_break_weight"):
        v = getattr(g, name)
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"guidance.{name}", "must be a finite number >= 0")
    if isinstance(g.exhaustive_max_uavs, bool) or g.exhaustive_max_uavs < 1:
        raise ConfigError("guidance.exhaustive_max_uavs",
                          f"must be an integer >= 1, not {g.exhaustive_max_uavs!r}")
    _positive("guidance.d_min", g.d_min)
    _positive("guidance.delta_d", g.delta_d)
    _validate_cooperative(g.cooperative)


def _validate_cooperative_prediction(c: CooperativePredictionParams) -> None:
    for name in ("traffic_rules_weight", "shortest_path_weight", "decelerating_weight",
                 "high_turn_ratio_weight"):
        v = getattr(c, name)
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise ConfigError(f"prediction.cooperative.{name}", f"must be in [0, 1], not {v!r}")


def _validate_cooperative(c: CooperativeParams) -> None:
    where = "guidance.cooperative"
    if not c.segment_steps or len(c.segment_steps) != len(c.segment_fractions):
        raise ConfigError(f"{where}.segment_steps",
                          "needs one entry per segment_fractions entry, at least one")
    for i, steps in enumerate(c.segment_steps):
        if steps < 1:
            raise ConfigError(f"{where}.segment_steps[{i}]", "must be >= 1")
    if c.horizon > MAX_HORIZON:
        raise ConfigError(f"{where}.segment_steps",
                          f"sum to {brief_repr(c.horizon)} steps, more than {MAX_HORIZON}")
    for i, fractions in enumerate(c.segment_fractions):
        if not fractions:
            raise ConfigError(f"{where}.segment_fractions[{i}]", "needs at least one value")
        for j, f in enumerate(fractions):
            if not (math.isfinite(f) and -1.0 <= f <= 1.0):
                raise ConfigError(f"{where}.segment_fractions[{i}][{j}]", "must be in [-1, 1]")
    sequences = math.prod(len(f) for f in c.segment_fractions)
    if sequences > MAX_SEQUENCES:
        raise ConfigError(f"{where}.segment_fractions",
                          f"give {brief_repr(sequences)} command sequences (the product of the "
                          f"segments' rate counts), more than {MAX_SEQUENCES}")
    if not 0.0 < c.discount <= 1.0:
        raise ConfigError(f"{where}.discount", "must be in (0, 1]")
    for name in ("redundancy_weight", "terminal_weight", "terminal_lead", "terminal_radius",
                 "control_weight", "entry_grid", "joint_terminal_weight"):
        v = getattr(c, name)
        if not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"{where}.{name}", "must be a finite number >= 0")


T = TypeVar("T")

# Values are quoted in error messages through a bounded repr: a message stays one short line
# whatever the value (a list of a hundred thousand entries, an integer of a thousand digits).
_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 2, 4, 4, 60, 60


def brief_repr(value: Any) -> str:
    """``repr(value)`` cut to at most 100 characters, for error messages."""
    text = _REPR.repr(value)
    return text if len(text) <= 100 else text[:97] + "..."


def number_or_reason(value: Any) -> float | str:
    """``value`` as a finite float, or why it is not one (for the caller's error): not a
    number (booleans are not), beyond a double's range, or not finite."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return f"must be a number, not {brief_repr(value)}"
    try:
        number = float(value)
    except OverflowError:  # an int beyond 1.8e308
        return f"must be a finite number, not {brief_repr(value)}"
    if not math.isfinite(number):
        return f"must be a finite number, not {value!r}"
    return number


def _coerce(value: Any, tp: Any, path: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and convert lists to tuples."""
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return dataclass_from_mapping(tp, value, path)
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(path, f"{brief_repr(value)} is not one of {get_args(tp)}")
        return value
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(path, f"must be a list, not {type(value).__name__}")
        (item_tp, _) = get_args(tp)
        return tuple(_coerce(v, item_tp, f"{path}[{i}]") for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, path)
            except ConfigError as exc:
                errors.append(exc.reason)
        raise ConfigError(path, "; ".join(errors))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, f"must be true or false, not {brief_repr(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, f"must be an integer, not {brief_repr(value)}")
        return value
    if tp is float:
        number = number_or_reason(value)
        if isinstance(number, str):
            raise ConfigError(path, number)
        return number
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(path, f"must be a string, not {brief_repr(value)}")
        if "\0" in value:  # no path, URL or name holds one; open() would raise ValueError
            raise ConfigError(path, "must not contain a NUL character")
        return value
    return value


def dataclass_from_mapping(cls: type[T], data: Any, path: str = "") -> T:
    """Build the frozen dataclass ``cls`` from a mapping, field by field.

    Missing fields take their defaults; unknown keys and wrongly typed values raise a
    :class:`ConfigError` naming the dotted field path.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(path or "config", f"must be a mapping, not {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = path or "config"
        raise ConfigError(f"{where}.{unknown[0]}" if path else unknown[0],
                          f"unknown field; {where} takes {sorted(fields)}")
    kwargs = {}
    for name, value in data.items():
        kwargs[name] = _coerce(value, hints[name], f"{path}.{name}" if path else name)
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(path or "config", str(exc)) from None


def planner_config_from_mapping(data: Any) -> PlannerConfig:
    """Parse the planner part of a configuration (``configs/paper.yaml``'s ``planner:``)."""
    return dataclass_from_mapping(PlannerConfig, data)
