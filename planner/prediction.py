"""Monte Carlo prediction of future target positions: paper section 4 (Eq. 15-38, Alg. 1-3).

For horizon steps m = 1..k* (k* = ``PredictionParams.horizon``, step m at ``m·dt`` after now)
the :class:`Predictor` draws N_sim samples and turns them into a probability map per step,
P(c, m) = N_rep(c, m) / N_sim (Eq. 15). Each step is normalised on its own, so every row of
the map sums to one. The paper divides by N_sam = k*·N_sim instead (Eq. 18); that only scales
the guidance objective (Eq. 51) by the constant 1/k* and changes no decision.

What each information level uses (docs/prediction.md has the full account):

* ``none``: Eq. 16-20. A uniform disk around the last estimate, radius
  v_T,max·(m·dt + lost_for) at step m; draws in a building or off the map are redrawn. Each
  sample goes to the closest road cell (section 4, after Eq. 20; the cell holding it on a map
  without road cells). Velocity, the road graph and patterns are unused.
* ``road``: Alg. 3 with Eq. 24-25 on the road graph, one-way flags ignored. At an
  intersection any manoeuvre that has an exit, uniformly (Eq. 24 with E_I = 1), a
  manoeuvre's share split equally among its exits (docs/prediction.md); between intersections a
  U-turn with probability ``midblock_uturn_prob`` per step, else straight on. Samples go to
  the nearest road cell.
* ``dynamics``: as ``road`` with Eq. 27-29 in place of Eq. 24.
* ``all``: as ``dynamics``, then every recognised pattern refines the PMF (Eq. 30-32).

While the target stays lost, a prediction may continue the previous one (:class:`LostCarry`,
``PredictionParams.carry_after``): the estimate is the same and ``lost_for`` has grown by
Δt, so its step m has the distribution of the previous prediction's step m + 1. It keeps those
k* − 1 steps and draws only its last one.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import operator
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from ._free_space import FreeSpace
from ._road_samples import RoadTables, snap_to_road
from .citymap import DIRECTION_VECTORS, CityMap, cardinal_of
from .config import (
    INFORMATION_LEVELS,
    CooperativePredictionParams,
    PredictionParams,
    TargetParams,
)
from .errors import PlannerError
from .patterns import PATTERNS, PatternAccuracies

__all__ = [
    "MANOEUVRE_CARDINAL_SHIFT",
    "LostCarry",
    "PredictionError",
    "Predictor",
    "ProbabilityMap",
    "TargetEstimate",
    "refine_pmf",
    "turn_election",
    "turn_pmf_dynamics",
    "turn_pmf_road",
    "velocity_update",
]

Float = NDArray[np.float64]
Int = NDArray[np.int64]
Bool = NDArray[np.bool_]

# Manoeuvres, the random variable X of Eq. 22.
STRAIGHT, U_TURN, RIGHT, LEFT = 0, 1, 2, 3

# A projected speed below this counts as stopped: the travel direction is unknown and each
# road sample draws its own, m/s.
_STOPPED_SPEED = 0.5
# Bounds on the vectorised loops: redraw rounds of the disk sampler, and intersections one
# sample may cross in one resolution (a 25 m/s step crosses one 100 m block at most).
_MAX_REDRAWS = 32
_MAX_HOPS = 64
# Manoeuvre tables kept per predictor (each a few tens of KiB).
_MAX_CONTEXTS = 64
# The A_i of a PatternAccuracies in PATTERNS order, as one tuple (a context's key).
_pattern_values = operator.attrgetter(*PATTERNS)
# Each predictor's token in the keys of the carries it makes: unlike id(), never reused.
_PREDICTOR_TOKENS = itertools.count()


class PredictionError(PlannerError, ValueError):
    """Invalid prediction input. ``what`` names the offending argument or field."""

    def __init__(self, what: str, reason: str) -> None:
        super().__init__(what, reason)
        self.what = what
        self.reason = reason

    def __str__(self) -> str:
        return f"invalid prediction input: {self.what}: {self.reason}"


@dataclass(frozen=True, kw_only=True, eq=False)
class TargetEstimate:
    """The target estimate a prediction starts from. ``eq=False``: it holds arrays.

    Attributes:
        t: time of the estimate, s.
        position: (2,) m, map frame.
        velocity: (2,) m/s, map frame.
        position_sigma: 1σ position uncertainty, m.
        lost_for: time since the last detection, s (0 while tracked): the paper's
            t − t_lost (section 4). The estimate is then the last one before the loss.
    """

    t: float
    position: Float
    velocity: Float
    position_sigma: float = 0.0
    lost_for: float = 0.0

    def __post_init__(self) -> None:
        for name in ("position", "velocity"):
            arr = np.array(getattr(self, name), dtype=float)
            if arr.shape != (2,) or not (math.isfinite(arr[0]) and math.isfinite(arr[1])):
                raise PredictionError(f"estimate.{name}", f"must be 2 finite numbers, not {arr}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        for name in ("position_sigma", "lost_for"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0.0):
                raise PredictionError(f"estimate.{name}", f"must be finite and >= 0, not {v}")
        if not math.isfinite(self.t):
            raise PredictionError("estimate.t", f"must be finite, not {self.t}")


@dataclass(frozen=True, eq=False)
class ProbabilityMap:
    """The probability map of Eq. 15, one row per horizon step m = 1..k*.

    Step m holds the predicted positions ``m·dt`` after the time the prediction is made for
    (the estimate's time plus ``lost_for``).

    Attributes:
        samples: (k*, N_sim, 2) predicted sample positions, m, map frame.
        cells: (k*, P) int64 cell indices present at each step, ascending, padded with -1.
        prob: (k*, P) P(c, m) = N_rep(c, m) / N_sim; 0 on padding; each row sums to 1 up to
            rounding (a few ulp either side).
        cell_xy: (k*, P, 2) centres of those cells, m (padding: the row's first cell).
        level: the information level that produced the map.
        carry: what the next prediction of the same lost target may continue from
            (:meth:`Predictor.predict`'s ``carry``); None when the predictor keeps none.
    """

    samples: Float
    cells: Int
    prob: Float
    cell_xy: Float
    level: str
    carry: LostCarry | None = None

    @property
    def horizon(self) -> int:
        """k*, the number of steps."""
        return int(self.samples.shape[0])


# --- Eq. 22 and Alg. 2: manoeuvres as velocity rotations -------------------------------------


@dataclass(frozen=True, eq=False)
class LostCarry:
    """What one prediction leaves for the next while the target stays lost (ours).

    Alg. 1 and 3 draw every prediction afresh. While the target is lost the estimate stays
    the last one and only ``lost_for`` grows, by Δt a planning step. Step m of the next
    prediction then has exactly the distribution of step m + 1 of this one:
    * Eq. 16-20 (``none``): r_m = v_T,max·(m·Δt + lost_for) is this prediction's r_{m+1};
    * Alg. 3 (the road levels): round(lost_for/Δt) + m propagation steps from the same
      initial state, the chain being Markov in each sample's state.
    The next prediction therefore keeps this one's steps 2..k* and draws only its step k*:
    N_sim new draws in place of k*·N_sim, and one propagation step in place of
    round(lost_for/Δt) + k*. Consecutive maps of one loss share samples; each map, taken
    alone, has the distribution fresh draws would give (docs/prediction.md).

    Attributes:
        key: the predictor, level, estimate and patterns it was drawn for; a carry is used
            only by a prediction with the same key.
        lost_for: the ``lost_for`` it was drawn for, s.
        samples: (k*, N_sim, 2) its sample positions, m.
        road: the road levels' sample state after the last kept step (None at ``none``).
    """

    key: tuple[object, ...]
    lost_for: float
    samples: Float
    road: _RoadState | None = None


@dataclass(frozen=True, eq=False)
class _RoadState:
    """Every sample's state after a prediction's last kept step (Alg. 3): directed
    segment ``d``, place ``s`` and segment length, kept horizon steps ``kept_d``/``kept_s``
    (k*, N_sim), and what stays fixed along the propagation (lateral place, speed, the
    per-step distance, the braking marks, the manoeuvre tables)."""

    d: Int
    s: Float
    seg_len: Float
    kept_d: Int
    kept_s: Float
    lateral: Float
    speeds: Float
    ds: Float
    brake_from: Float | None
    ctx: _Context

    def frozen(self) -> _RoadState:
        """Itself, its arrays made read-only: a carry is continued from copies."""
        for arr in (self.d, self.s, self.seg_len, self.kept_d, self.kept_s, self.lateral,
                    self.speeds, self.ds, self.brake_from):
            if arr is not None:
                arr.setflags(write=False)
        return self


def velocity_update(turn: ArrayLike, velocity: ArrayLike) -> Float:
    """VELOCITY_UPDATE (Alg. 2) with the meaning of Eq. 22.

    Alg. 2 as printed maps x = 1 to (v_y, v_x), a reflection, x = 2 to a left turn and x = 3
    to a reversal, which contradicts Eq. 22 (1 U-turn, 2 right, 3 left); Eq. 22 is followed:
    0 keeps v, 1 reverses it, 2 rotates it −90° (clockwise: N -> E), 3 rotates it +90°
    (N -> W).

    Args:
        turn: (...,) manoeuvres in {0, 1, 2, 3}.
        velocity: (..., 2) m/s, map frame (x east, y north).

    Returns:
        (..., 2) the updated velocities.
    """
    x = np.asarray(turn, dtype=np.int64)
    v = np.asarray(velocity, dtype=float)
    vx, vy = v[..., 0], v[..., 1]
    new_x = np.select([x == STRAIGHT, x == U_TURN, x == RIGHT], [vx, -vx, vy], -vy)
    new_y = np.select([x == STRAIGHT, x == U_TURN, x == RIGHT], [vy, -vy, -vx], vx)
    return np.stack([new_x, new_y], axis=-1)


# (4,) cardinal index step of each manoeuvre (0 N, 1 E, 2 S, 3 W): heading (h + shift) % 4.
MANOEUVRE_CARDINAL_SHIFT: Int = np.array(
    [cardinal_of(*velocity_update(x, DIRECTION_VECTORS[0])) for x in range(4)], dtype=np.int64
)
MANOEUVRE_CARDINAL_SHIFT.setflags(write=False)


# --- PMFs of X: Eq. 24-25, Eq. 27-29, Eq. 30-32 and their election (Alg. 1) --------------------


def turn_pmf_road(at_intersection: ArrayLike) -> Float:
    """Eq. 24: f_X = E_I·U{0, 3} + (1 − E_I)·U{0, 1}, with E_I of Eq. 25.

    Args:
        at_intersection: (...,) bool, E_I.

    Returns:
        (..., 4) PMF over [straight, U-turn, right, left].
    """
    e = np.asarray(at_intersection, dtype=float)[..., None]
    return np.asarray(e * np.full(4, 0.25) + (1.0 - e) * np.array([0.5, 0.5, 0.0, 0.0]))


def turn_pmf_dynamics(speed: ArrayLike, at_intersection: ArrayLike, target: TargetParams) -> Float:
    """Eq. 27, literally, with the indicator functions of Eq. 28 and Kronecker deltas of Eq. 29.

    f_X(x) = (δ_x0 + I_[0,V2](v)·δ_x1 + 2·E_I·I_[0,V1](v)·U{2,3}(x))
             / (1 + I_[0,V2](v) + 2·E_I·I_[0,V1](v)),
    where a speed below V3 counts as V3 (section 4.1.1). The factor 2 gives each turn the
    weight of going straight: at an intersection below V2 all four manoeuvres are equally
    likely; between V2 and V1 straight, right and left have 1/3 each.

    Args:
        speed: (...,) m/s, >= 0.
        at_intersection: (...,) bool, E_I of Eq. 25.
        target: V1, V2, V3.

    Returns:
        (..., 4) PMF over [straight, U-turn, right, left] (broadcast shape of the inputs).
    """
    v = np.maximum(np.asarray(speed, dtype=float), target.v3)  # v < V3 counts as V3
    e = np.asarray(at_intersection, dtype=float)
    v, e = np.broadcast_arrays(v, e)
    i2 = (v <= target.v2).astype(float)  # I_[0,V2](v), Eq. 28
    i1 = (v <= target.v1).astype(float)  # I_[0,V1](v)
    turn = 2.0 * e * i1 * 0.5  # 2·E_I·I_[0,V1](v)·U{2,3}(x) for x in {2, 3}
    numerator = np.stack([np.ones_like(v), i2, turn, turn], axis=-1)
    return np.asarray(numerator / (1.0 + i2 + 2.0 * e * i1)[..., None])


def refine_pmf(pmf: ArrayLike, allowed_mask: ArrayLike, accuracy: float, k: float) -> Float:
    """Eq. 30-32: shrink the manoeuvres a behavioural pattern does not allow.

    r(x) = f_X(x)·A_i(x)·K (Eq. 31) with A_i(x) = 0 where the pattern allows x and A_i
    elsewhere (Eq. 32); f̄_X(x) = (f_X(x) − r(x)) / Σ_x (f_X(x) − r(x)). Eq. 30 prints the
    denominator as Σ f̄_X, the very quantity it defines; normalising by Σ (f_X − r) is the
    only reading under which f̄_X is a PMF.

    Args:
        pmf: (..., 4) PMF(s) f_X, each summing to one.
        allowed_mask: (..., 4) bool, the manoeuvres the pattern allows (broadcasts).
        accuracy: A_i in [0, 1].
        k: K of Eq. 31 in [0, 1) (paper: 0.95).

    Returns:
        (..., 4) the refined PMF(s) f̄_X.

    Raises:
        PredictionError: ``accuracy`` or ``k`` out of range, or a PMF with no mass.
    """
    if not 0.0 <= accuracy <= 1.0:
        raise PredictionError("accuracy", f"must be in [0, 1], not {accuracy}")
    if not 0.0 <= k < 1.0:
        raise PredictionError("k", f"must be in [0, 1), not {k}")
    f = np.asarray(pmf, dtype=float)
    a = np.where(np.asarray(allowed_mask, dtype=bool), 0.0, accuracy)  # A_i(x), Eq. 32
    reduced = f - f * a * k  # f_X − r, Eq. 31
    total = reduced.sum(axis=-1, keepdims=True)
    if np.any(total <= 0.0):
        raise PredictionError("pmf", "has no probability mass to refine")
    return np.asarray(reduced / total)  # Eq. 30, normalised by Σ (f_X − r)


def turn_election(p_sel: ArrayLike, pmf: ArrayLike) -> Int:
    """TURN_ELECTION (Alg. 1), vectorised: x with F_X(x−1) <= p_sel < F_X(x).

    Args:
        p_sel: (N,) draws of U_c(0, 1) (Eq. 26).
        pmf: (N, 4) PMFs of X, one per draw.

    Returns:
        (N,) int64 elected manoeuvres; never one with zero probability (a CDF that rounds
        below one cannot elect a trailing manoeuvre of zero mass).
    """
    f = np.asarray(pmf, dtype=float)
    p = np.asarray(p_sel, dtype=float)
    cdf = np.cumsum(f, axis=-1)  # F_X(0..3)
    tail = np.cumsum(f[..., ::-1], axis=-1)[..., ::-1]  # Σ_{y >= x} f_X(y)
    # F_X(x) for x = 0..2, as +inf where nothing of mass follows x: p_sel can pass it only
    # through rounding.
    bounds = np.where(tail[..., 1:] > 0.0, cdf[..., :-1], np.inf)
    return np.asarray(np.sum(bounds <= p[..., None], axis=-1), dtype=np.int64)


# --- The predictor: Alg. 3 ---------------------------------------------------------------------


class Predictor:
    """Probability maps of the future target positions on one city map (Alg. 3).

    Construction precomputes the per-map tables (road graph arrays, building footprints,
    nearest road cell of every cell); :meth:`predict` is then cheap enough to call once per
    planning step.
    """

    def __init__(
        self, city: CityMap, *, params: PredictionParams, target: TargetParams, dt: float,
        cooperative: CooperativePredictionParams | None = None,
    ) -> None:
        """Args:
            city: the map.
            params: N_sim, k*, level, mid-block U-turn rate, K, intersection radius.
            target: V1, V2, V3, v_T,max (and accel_max, for ``cooperative.braking``).
            dt: Δt, s, > 0.
            cooperative: the cooperative planner mode's refinements of the model
                (docs/prediction.md); None: section 4's model, as the paper mode uses it.

        Raises:
            PredictionError: ``dt`` not a positive finite number.
        """
        if not (math.isfinite(dt) and dt > 0.0):
            raise PredictionError("dt", f"must be a finite number > 0, not {dt}")
        self.city = city
        self.params = params
        self.target = target
        self.dt = float(dt)
        self.cooperative = cooperative
        self._roads = RoadTables.of(city.roads)
        self._free = FreeSpace.of(city.buildings, city.extent)
        cells = city.cells
        road_cells = cells.road_cells
        if road_cells.size:
            _, nearest = cKDTree(cells.centres[road_cells]).query(cells.centres)
            self._nearest_road_cell: Int = np.asarray(road_cells[nearest], dtype=np.int64)
        else:
            self._nearest_road_cell = np.full(cells.n_cells, -1, dtype=np.int64)
        self._nearest_road_cell.setflags(write=False)
        # Manoeuvre tables per (level, speed class, patterns): a memo of pure functions of
        # the map and the key, so predictions do not depend on what was predicted before.
        self._contexts: dict[tuple[object, ...], _Context] = {}
        # The parts of a context that no pattern accuracy changes: the index tables of every
        # directed segment (mid-block and as an arrival), built on first use, and the PMFs
        # before any pattern refines them, per (level, speed class, prior).
        self._full: _FullTables | None = None
        self._base_pmfs: dict[tuple[object, ...], Float] = {}
        self._token = next(_PREDICTOR_TOKENS)

    def predict(
        self,
        estimate: TargetEstimate,
        rng: np.random.Generator,
        *,
        accuracies: PatternAccuracies | None = None,
        level: str | None = None,
        carry: LostCarry | None = None,
    ) -> ProbabilityMap:
        """The probability map of the next k* steps.

        Args:
            estimate: the target estimate; when the target is lost, the last one, with
                ``lost_for`` the time since.
            rng: every random draw comes from it.
            accuracies: the recognised patterns (used at level ``all`` only; None: none).
            level: information level; default ``params.level``.
            carry: the previous map's ``carry``. It is continued (:class:`LostCarry`) when
                ``lost_for`` >= ``params.carry_after``, it was
                drawn by this predictor for the same level, estimate and patterns, and
                ``lost_for`` is one step on (``none``: by Δt within 1 µs; the road levels:
                round(lost_for/Δt) one more); otherwise every sample is drawn afresh.

        Returns:
            The map, with the ``carry`` for the next prediction when ``params.carry_after``
            is set; same ``rng`` state and ``carry``, same map,
            bit for bit.

        Raises:
            PredictionError: unknown level, accuracies out of [0, 1], or a road level on a
                map without roads.
        """
        lv = self.params.level if level is None else level
        if lv not in INFORMATION_LEVELS:
            raise PredictionError("level", f"{lv!r} is not one of {INFORMATION_LEVELS}")
        acc = accuracies if accuracies is not None else PatternAccuracies()
        for name in PATTERNS:
            a = float(getattr(acc, name))
            if not 0.0 <= a <= 1.0:
                raise PredictionError(f"accuracies.{name}", f"must be in [0, 1], not {a}")
        coop = self.cooperative
        if coop is not None and lv == "all":
            # Ours (cooperative mode): each pattern's A_i scaled by its configured weight.
            acc = dataclasses.replace(
                acc,
                traffic_rules=acc.traffic_rules * coop.traffic_rules_weight,
                shortest_path=acc.shortest_path * coop.shortest_path_weight,
                decelerating=acc.decelerating * coop.decelerating_weight,
                high_turn_ratio=acc.high_turn_ratio * coop.high_turn_ratio_weight,
            )
        after = self.params.carry_after
        keep = after is not None
        key = self._carry_key(lv, estimate, acc) if keep else ()
        start = (carry if keep and carry is not None and carry.key == key
                 and after is not None and estimate.lost_for >= after else None)
        road: _RoadState | None = None
        if lv == "none":
            if start is not None and abs(estimate.lost_for - start.lost_for - self.dt) <= 1e-6:
                last = self._sample_disk(estimate, rng, first=self.params.horizon)
                samples = np.concatenate((start.samples[1:], last))
            else:
                samples = self._sample_disk(estimate, rng)
            cells = self.city.cells.cell_of(samples)
            if self._nearest_road_cell[0] >= 0:
                # Section 4, after Eq. 20: "all p_T,t are associated with the closest road
                # cells" when the map is known; a map without road cells keeps the cell
                # that holds the sample.
                cells = self._nearest_road_cell[cells]
        else:
            if self._roads.seg_nodes.shape[0] == 0 or self._nearest_road_cell[0] < 0:
                raise PredictionError("level", f"{lv!r} needs a map with roads")
            if (start is not None and start.road is not None
                    and round(estimate.lost_for / self.dt)
                    == round(start.lost_for / self.dt) + 1):
                samples, road = self._continue(start.road, rng)
            else:
                samples, road = self._propagate(estimate, rng, lv, acc)
            # Closest road cell (section 4): the cell holding the sample, moved to the
            # nearest road cell when the sample sits at the road's very edge.
            cells = self._nearest_road_cell[self.city.cells.cell_of(samples)]
        out = self._probability_map(samples, cells, lv)
        if not keep:
            return out
        return dataclasses.replace(out, carry=LostCarry(key, estimate.lost_for, out.samples, road))

    def _carry_key(self, level: str, estimate: TargetEstimate,
                   acc: PatternAccuracies) -> tuple[object, ...]:
        """What a :class:`LostCarry` must have been drawn for to be continued."""
        return (self._token, level, estimate.t, estimate.position.tobytes(),
                estimate.velocity.tobytes(), estimate.position_sigma, _pattern_values(acc),
                acc.origin_node, acc.slowing_down)

    # --- none: Eq. 16-20 ----------------------------------------------------------------------

    def _sample_disk(self, estimate: TargetEstimate, rng: np.random.Generator,
                     first: int = 1) -> Float:
        """(k* − first + 1, N_sim, 2) uniform draws from the candidate region R_ftp of
        steps ``first``..k* (Eq. 16).

        Eq. 17 gives one radius, v_T,max·t*, for the whole window; here step m has its own,
        r_m = v_T,max·(m·dt + lost_for): the region reachable by the time of step m, with
        the lost-target substitution of section 4 (t* -> t + t* − t_lost) applied per step.
        Eq. 18 writes the draws as r_j(cos θ_j, sin θ_j) without the centre; they are offsets
        from the last estimate. Draws in a building or off the map (where no cell exists)
        are redrawn, at most _MAX_REDRAWS times; a draw still infeasible after that is put
        at the disk's centre, or at the nearest road cell's centre when the centre itself is
        in a building.
        """
        n = self.params.n_sim
        steps = np.arange(first, self.params.horizon + 1, dtype=float)
        k = steps.size
        radius = self.target.v_max * (steps * self.dt + estimate.lost_for)  # (k,) m, Eq. 17
        centre = estimate.position
        cx, cy = centre[0], centre[1]
        flat = np.empty((k * n, 2))
        todo = np.arange(k * n)
        radius_of = np.repeat(radius, n)  # (k*·N_sim,) the radius of each draw's step
        for _ in range(_MAX_REDRAWS):
            r = radius_of[todo] * np.sqrt(rng.random(todo.size))  # r² ~ U(0, r_ftp²), Eq. 19
            theta = rng.uniform(0.0, 2.0 * np.pi, todo.size)  # Eq. 20
            x = cx + r * np.cos(theta)
            y = cy + r * np.sin(theta)
            flat[todo, 0] = x
            flat[todo, 1] = y
            todo = todo[~self._free.contains_xy(x, y)]
            if todo.size == 0:
                break
        if todo.size:
            fallback = centre
            if not self._free.contains(centre[None, :])[0]:
                cell = int(self.city.cells.cell_of(centre[None, :])[0])
                fallback = self.city.cells.centres[self._nearest_road_cell[cell]]
            flat[todo] = fallback
        return flat.reshape(k, n, 2)

    # --- road, dynamics, all: Alg. 3 on the road graph -----------------------------------------

    def _propagate(
        self, estimate: TargetEstimate, rng: np.random.Generator, level: str,
        acc: PatternAccuracies,
    ) -> tuple[Float, _RoadState]:
        """(k*, N_sim, 2) sample positions propagated along the road graph (Alg. 3, Eq. 12),
        and the samples' state after the last step.

        Initial state: the estimate snapped to its segment (:func:`snap_to_road`); the
        along-road place spread by N(0, position_sigma); the direction from the velocity, or
        drawn per sample when the target is stopped; a lateral place uniform across the
        road width (section 3.1: the target may be anywhere across it), kept by the sample.
        Speed: max(|v|, V3) for every sample, constant over the horizon (section 4.1.1:
        a slower or stopped target is expected to drive on at V3; the paper predicts
        manoeuvres, not accelerations).

        Each step, a sample away from both ends of its segment (farther than the
        intersection radius) draws straight or U-turn; then every sample drives speed·dt,
        and one that reaches an intersection draws a manoeuvre there and carries the
        leftover distance onto the segment it leaves by. A lost target (section 4) is first
        propagated round(lost_for / dt) extra steps; the last k* steps are kept.
        """
        roads = self._roads
        k, n = self.params.horizon, self.params.n_sim
        extra = round(estimate.lost_for / self.dt)
        speed = max(float(np.hypot(*estimate.velocity)), self.target.v3)  # m/s
        snap = snap_to_road(
            roads, self.city.roads, estimate.position, estimate.velocity,
            radius=self.params.intersection_radius, stopped_speed=_STOPPED_SPEED,
        )
        lateral = rng.uniform(-0.5, 0.5, n)  # fraction of the road width
        fwd = rng.random(n) < 0.5 if snap.direction == 0 else np.full(n, snap.direction > 0)
        length = float(roads.seg_length[snap.seg])
        along = snap.s_start + estimate.position_sigma * rng.standard_normal(n)  # from start
        seg = np.full(n, snap.seg, dtype=np.int64)
        # A sample spread behind the node it left is put at that node: which segment lies
        # behind is not known. One spread past the node ahead is resolved as a crossing.
        s = np.maximum(np.where(fwd, along, length - along), 0.0)
        ctx = self._context(level, acc, speed)
        # With braking (cooperative mode): where on its segment each sample could begin to
        # brake for the node ahead, m: its place now; once past its first node, −1 − that
        # place (the node itself after a crossing), so the next node can be told apart.
        brake_from = s.copy() if ctx.braking else None
        speeds = np.full(n, speed)
        # A sample is (directed segment, s): d = 2·seg + (0 forward, 1 backward), the row of
        # the context's directed tables. The state of each kept step is stored; the positions
        # of all of them are computed at the end, in one pass.
        d = 2 * seg + ~fwd
        kept_d = np.empty((k, n), dtype=np.int64)
        kept_s = np.empty((k, n))
        ds = speeds * self.dt  # Eq. 12, m per step
        seg_len = ctx.d_length[d]  # (N,) m, of each sample's segment
        ctx.cross_intersections(d, s, seg_len, rng, brake_from, speeds)
        for step in range(extra + k):
            _drive(ctx, d, s, seg_len, ds, rng, brake_from, speeds)
            if step >= extra:
                kept_d[step - extra] = d
                kept_s[step - extra] = s
        state = _RoadState(d, s, seg_len, kept_d, kept_s, lateral, speeds, ds, brake_from, ctx)
        return self._positions(state), state.frozen()

    def _continue(self, start: _RoadState, rng: np.random.Generator
                  ) -> tuple[Float, _RoadState]:
        """:meth:`_propagate` one step on from ``start`` (:class:`LostCarry`): its kept
        steps 2..k*, then one more propagation step."""
        d, s, seg_len = start.d.copy(), start.s.copy(), start.seg_len.copy()
        brake_from = None if start.brake_from is None else start.brake_from.copy()
        _drive(start.ctx, d, s, seg_len, start.ds, rng, brake_from, start.speeds)
        state = dataclasses.replace(
            start, d=d, s=s, seg_len=seg_len, brake_from=brake_from,
            kept_d=np.concatenate((start.kept_d[1:], d[None])),
            kept_s=np.concatenate((start.kept_s[1:], s[None])),
        )
        return self._positions(state), state.frozen()

    def _positions(self, state: _RoadState) -> Float:
        """(k*, N_sim, 2) the positions of the kept steps of ``state``."""
        k, n = state.kept_d.shape
        kept_seg = (state.kept_d >> 1).reshape(-1)
        kept_fwd = ((state.kept_d & 1) == 0).reshape(-1)
        # s < 0 only while braking (cooperative mode) holds a sample at its node.
        out = self._roads.positions(kept_seg, kept_fwd,
                                    np.maximum(state.kept_s.reshape(-1), 0.0),
                                    state.lateral[None, :].repeat(k, axis=0).reshape(-1))
        return out.reshape(k, n, 2)

    def _full_tables(self) -> _FullTables:
        """The index tables of every directed segment and arrival, built once."""
        if self._full is None:
            self._full = _FullTables.of(self._roads)
        return self._full

    def _context(self, level: str, acc: PatternAccuracies, speed: float) -> _Context:
        """The manoeuvre tables of one (level, speed class, patterns), built on first use.

        Speed enters the PMFs only through the indicators of Eq. 28, so one table serves
        every speed in the same class; a pattern enters through its accuracy (and the
        origin node or the slowing-down flag it uses).
        """
        v = max(speed, self.target.v3)  # as turn_pmf_dynamics clips it
        coop = self.cooperative
        braking = coop is not None and coop.braking and level in ("dynamics", "all")
        ahead = braking and coop is not None and coop.decelerating_ahead
        key = (level, v <= self.target.v1, v <= self.target.v2, _pattern_values(acc),
               acc.origin_node, acc.slowing_down, braking, ahead)
        ctx = self._contexts.get(key)
        if ctx is None:
            ctx = _Context(self, level, acc, speed, braking=braking, decelerating_ahead=ahead)
            if len(self._contexts) >= _MAX_CONTEXTS:
                self._contexts.pop(next(iter(self._contexts)))
            self._contexts[key] = ctx
        return ctx

    # --- Eq. 15 -----------------------------------------------------------------------------

    def _probability_map(self, samples: Float, cells: Int, level: str) -> ProbabilityMap:
        """Count samples per cell per step: P(c, m) = N_rep(c, m) / N_sim (Eq. 15)."""
        k, n = cells.shape
        ordered = np.sort(cells, axis=1)  # each step's cells, ascending
        first = np.ones((k, n), dtype=bool)  # a cell's first sample in its step
        np.not_equal(ordered[:, 1:], ordered[:, :-1], out=first[:, 1:])
        rank = np.cumsum(first, axis=1) - 1  # of each distinct cell within its step
        width = int(rank[:, -1].max()) + 1
        at = np.flatnonzero(first)  # flat index of each (step, cell)'s first sample
        ends = np.empty_like(at)  # where each run ends: the next run's start, or the end
        ends[:-1] = at[1:]
        ends[-1] = k * n
        counts = ends - at  # N_rep(c, m): every step starts a new run
        step = at // n
        out_cells = np.full((k, width), -1, dtype=np.int64)
        out_prob = np.zeros((k, width))
        col = rank.reshape(-1)[at]
        out_cells[step, col] = ordered.reshape(-1)[at]
        out_prob[step, col] = counts / n
        out_xy = self.city.cells.centres[np.where(out_cells >= 0, out_cells, out_cells[:, :1])]
        for arr in (samples, out_cells, out_prob, out_xy):
            arr.setflags(write=False)
        return ProbabilityMap(samples, out_cells, out_prob, out_xy, level)


def _drive(ctx: _Context, d: Int, s: Float, seg_len: Float, ds: Float,
           rng: np.random.Generator, brake_from: Float | None, speeds: Float) -> None:
    """One propagation step of every sample, in place (Alg. 3, Eq. 12)."""
    if brake_from is None:
        ctx.drive_step(d, s, seg_len, ds, rng)
    else:
        ctx.midblock_manoeuvre(d, s, seg_len, rng, brake_from)
        s += ds  # Eq. 12
        ctx.cross_intersections(d, s, seg_len, rng, brake_from, speeds)


@dataclass(frozen=True, eq=False)
class _FullTables:
    """Index tables of every directed segment (row 2·seg + 0 forward, 1 backward): driven
    mid-block, and as the arrival at the node it drives to, for the manoeuvre tables of the
    contexts. An arrival's columns are its exits (RoadNetwork.turn_exit: in manoeuvre order,
    -1 padded to the most exits of any node, K)."""

    seg_all: Int
    fwd_all: Bool
    mid_to_node: Int
    mid_from_node: Int
    mid_legal: Bool  # driving the directed segment is legal
    mid_legal_back: Bool  # driving it the other way is legal
    arrival_all: Int  # (2S,) every arrival, by its directed segment
    node_all: Int  # (2S,) the node it arrives at
    slots: Int  # (2S, K) exit slot of the node per column (-1: none)
    classes: Int  # (2S, K) the manoeuvre of each column (Eq. 22; -1: none)
    exists: Bool  # (2S, K) that exit exists
    allowed: Bool  # (2S, K) traffic rules allow it (d_M)
    exit_node: Int  # (2S, K) the node it leads to
    int_exit_d: Int  # (2S, K) the directed segment it leaves by (-1: none, never elected)
    d_length: Float  # (2S,) m
    d_row: Int  # (2S,) arrival row of the directed segment (itself)

    @staticmethod
    def of(roads: RoadTables) -> _FullTables:
        n_seg = roads.seg_nodes.shape[0]
        seg_all = np.repeat(np.arange(n_seg, dtype=np.int64), 2)
        fwd_all = np.tile(np.array([True, False]), n_seg)
        arrival_all = np.arange(2 * n_seg, dtype=np.int64)
        node_all = np.asarray(roads.seg_nodes[:, ::-1]).reshape(-1)  # to-node of each
        slots = roads.turn_exit
        exists = slots >= 0
        at = (node_all[:, None], np.maximum(slots, 0))
        tables = _FullTables(
            seg_all=seg_all, fwd_all=fwd_all,
            mid_to_node=roads.to_node(seg_all, fwd_all),
            mid_from_node=roads.from_node(seg_all, fwd_all),
            mid_legal=roads.legal(seg_all, fwd_all),
            mid_legal_back=roads.legal(seg_all, ~fwd_all),
            arrival_all=arrival_all, node_all=node_all, slots=slots,
            classes=roads.turn_class, exists=exists,
            allowed=roads.allowed[at] & exists,
            exit_node=np.where(exists, roads.exit_node[at], -1),
            int_exit_d=np.where(exists, roads.exit_directed[at], -1),
            d_length=np.repeat(roads.seg_length, 2),
            d_row=arrival_all.copy(),
        )
        for field in dataclasses.fields(tables):
            getattr(tables, field.name).setflags(write=False)
        return tables


def _election_bounds(pmf: Float) -> Float:
    """(N, K - 1) the bounds TURN_ELECTION compares p_sel with, per PMF row (N, K)."""
    cdf = np.cumsum(pmf, axis=-1)
    tail = np.cumsum(pmf[..., ::-1], axis=-1)[..., ::-1]
    return np.ascontiguousarray(np.where(tail[..., 1:] > 0.0, cdf[..., :-1], np.inf))


def _elect(p_sel: Float, bounds: Float) -> Int:
    """:func:`turn_election` given the bounds of each draw's PMF: (N,) and (N, K - 1)."""
    x = np.zeros(p_sel.shape[0], dtype=np.int64)
    for j in range(bounds.shape[1]):
        x += bounds[:, j] <= p_sel
    return x


class _Context:
    """The manoeuvre PMFs of one prediction (level, speed, pattern accuracies fixed)."""

    def __init__(
        self, predictor: Predictor, level: str, acc: PatternAccuracies, speed: float, *,
        braking: bool = False, decelerating_ahead: bool = False,
    ) -> None:
        self.roads = predictor._roads
        self.braking = braking
        self.dt = predictor.dt
        self.params = predictor.params
        self.target = predictor.target
        self.level = level
        self.speed = speed
        self.acc = acc
        origin = acc.origin_node
        self.origin_distance: Float | None = (
            None if origin is None else predictor.city.roads.road_distance[origin]
        )  # (M,) m, legal driving distance from p_T(0)'s node
        # (pattern, A_i) in PATTERNS order, recognised ones only; the shortest-path pattern
        # needs the node of p_T(0).
        self.patterns = [
            (name, float(getattr(acc, name)))
            for name in PATTERNS
            if level == "all" and float(getattr(acc, name)) > 0.0
            and (name != "shortest_path" or origin is not None)
        ]
        # The PMFs of every directed segment, mid-block and as the arrival at its to-node
        # (intersection), with their TURN_ELECTION bounds: the per-step work is then a
        # look-up. Row of a directed segment, and of its arrival: 2·seg + (0 forward, 1
        # backward).
        full = predictor._full_tables()
        self._full = full
        self._base_pmfs = predictor._base_pmfs
        self.mid_bounds = _election_bounds(self.midblock_pmf(full.seg_all, full.fwd_all))
        arrival_all = full.arrival_all
        pmf, _ = self.intersection_pmf(arrival_all)
        self.int_bounds = _election_bounds(pmf)
        if braking:
            # Ours (cooperative mode): the tables of the slower arrival-speed classes the
            # sample can brake into, by Eq. 28's indicators: [0, V2], (V2, V1], above V1.
            t = self.target
            speeds = (t.v2, t.v1, t.v1 + 1.0)  # Eq. 27 depends on v only through Eq. 28
            self.class_bounds = np.stack([
                _election_bounds(self.intersection_pmf(arrival_all, speed=v)[0])
                for v in speeds
            ])  # (3, 4M, 3)
            # decelerating_ahead: the tables of the later intersections, without the
            # decelerating pattern; the next one keeps class_bounds.
            self.ahead_limited = False
            self.later_bounds = self.class_bounds
            if decelerating_ahead and any(name == "decelerating" for name, _ in self.patterns):
                # Not slowing says "straight on" only within braking distance (+ one step).
                self.ahead_limited = not acc.slowing_down
                self.later_bounds = np.stack([
                    _election_bounds(self.intersection_pmf(
                        arrival_all, speed=v, skip="decelerating")[0])
                    for v in speeds
                ])
        self.d_length = full.d_length
        self.d_row = full.d_row
        self.int_exit_d = full.int_exit_d
        # The mid-block bounds of straight and U-turn (the bounds ascend, so x = U-turn is
        # b_straight <= p < b_uturn).
        self.mid_b0 = np.ascontiguousarray(self.mid_bounds[:, 0])
        self.mid_b1 = np.ascontiguousarray(self.mid_bounds[:, 1])
        self.int_b = [np.ascontiguousarray(self.int_bounds[:, j])
                      for j in range(self.int_bounds.shape[1])]
        self.n_columns = self.int_bounds.shape[1] + 1  # K
        # Without patterns that depend on the road (levels road and dynamics, and the
        # patterns decelerating and high_turn_ratio) every directed segment has the same
        # mid-block bounds: a draw is then compared with two numbers instead of gathered ones.
        b0, b1 = self.mid_b0, self.mid_b1
        self.mid_uniform: tuple[float, float] | None = None
        if b0.size and bool(np.all(b0 == b0[0])) and bool(np.all(b1 == b1[0])):
            self.mid_uniform = (float(b0[0]), float(b1[0]))
        self.int_classes = full.classes
        # int_exit_d flattened: the exit of column x at arrival row r is entry K·r + x.
        self.int_exit_flat = np.ascontiguousarray(self.int_exit_d).reshape(-1)
        self.radius = self.params.intersection_radius
        t = self.target
        # The speed cap of each manoeuvre (straight, U, R, L) for the braking lag.
        self.manoeuvre_cap = np.array([np.inf, t.v2, t.v1, t.v1])

    # Mid-block (E_I = 0) ----------------------------------------------------------------------

    def midblock_pmf(self, seg: Int, fwd: Bool) -> Float:
        """(N, 4) per-step PMF between intersections for samples ``(seg, fwd)``.

        Eq. 24 (and Eq. 27 below V2) gives a U-turn ½ whenever E_I = 0. Drawn every step, as
        Alg. 3 does, that would turn half the samples round each second; a U-turn that the
        equation allows is drawn with probability ``midblock_uturn_prob`` per step instead,
        and straight on takes the rest. Turns have no mass mid-block.
        """
        full = self._full
        whole = full is not None and seg is full.seg_all and fwd is full.fwd_all
        key = ("mid", *self._speed_class(self.speed))
        pmf = self._base_pmfs.get(key) if whole else None
        if pmf is None or pmf.shape[0] != seg.size:
            if self.level == "road":
                literal = turn_pmf_road(False)  # Eq. 24, E_I = 0
            else:
                literal = turn_pmf_dynamics(self.speed, False, self.target)  # Eq. 27, E_I = 0
            p_u = self.params.midblock_uturn_prob if literal[U_TURN] > 0.0 else 0.0
            pmf = np.zeros((seg.size, 4))
            pmf[:, STRAIGHT] = 1.0 - p_u
            pmf[:, U_TURN] = p_u
            if whole:
                self._remember(key, pmf)
        if not self.patterns:
            return pmf
        roads = self.roads
        if whole:
            assert full is not None
            to_node, from_node = full.mid_to_node, full.mid_from_node
        else:
            to_node = roads.to_node(seg, fwd)
            from_node = roads.from_node(seg, fwd)
        for name, a in self.patterns:
            allowed = np.zeros((seg.size, 4), dtype=bool)
            if name == "traffic_rules":
                # Straight on if driving the legal way, U-turn if the reverse is legal: no
                # U-turn on a one-way segment driven the right way.
                if whole:
                    assert full is not None
                    allowed[:, STRAIGHT] = full.mid_legal
                    allowed[:, U_TURN] = full.mid_legal_back
                else:
                    allowed[:, STRAIGHT] = roads.legal(seg, fwd)
                    allowed[:, U_TURN] = roads.legal(seg, ~fwd)
            elif name == "shortest_path":
                # The move whose next node is farther (by road) from p_T(0) than the other end.
                d = self.origin_distance
                assert d is not None
                allowed[:, STRAIGHT] = d[to_node] > d[from_node]
                allowed[:, U_TURN] = d[from_node] > d[to_node]
            else:
                allowed[:] = self._turn_pattern_mask(name)
            pmf = refine_pmf(pmf, allowed, a, self.params.k_reduction)
        return pmf

    def drive_step(self, d: Int, s: Float, length: Float, ds: Float,
                   rng: np.random.Generator) -> None:
        """One horizon step without braking (in place): :meth:`midblock_manoeuvre`, then
        every sample drives ``ds`` (N,) m (Eq. 12), then :meth:`cross_intersections`.

        The same draws, comparisons and arithmetic as those three calls, in one: fewer
        array calls per step (a step is about thirty of them on 100 samples, each costing
        more than its arithmetic). The draw of each mid-block sample decides a U-turn
        exactly as Alg. 1 does (x = U-turn iff F_X(0) <= p_sel < F_X(1)); with bounds
        common to every segment they are compared as two numbers, and p_sel < 1 always
        holds for F_X(1) >= 1.
        """
        radius = self.radius
        uniform = self.mid_uniform
        if uniform is not None and uniform[0] == math.inf:
            # No U-turn has mass anywhere (above V2, Eq. 28): the draws are still made.
            count = int(np.count_nonzero((s > radius) & (length - s > radius)))
            if count:
                rng.random(count)  # Eq. 26
        elif (mid := ((s > radius) & (length - s > radius)).nonzero()[0]).size:  # Eq. 25
            p = rng.random(mid.size)  # Eq. 26
            if uniform is None:
                row = d[mid]
                u = mid[(self.mid_b0[row] <= p) & (p < self.mid_b1[row])]  # Alg. 1: U-turn
            elif uniform[1] >= 1.0:
                u = mid[uniform[0] <= p]
            else:
                u = mid[(uniform[0] <= p) & (p < uniform[1])]
            if u.size:
                d[u] ^= 1
                s[u] = length[u] - s[u]
        s += ds  # Eq. 12
        over = (s >= length).nonzero()[0]
        if over.size == 0:
            return
        int_b, n_columns = self.int_b, self.n_columns
        d_row, d_length, exit_flat = self.d_row, self.d_length, self.int_exit_flat
        for _ in range(_MAX_HOPS):
            row = d_row[d[over]]
            p = rng.random(over.size)  # Eq. 26
            # Alg. 1, as _elect, on the flat index of (row, x).
            flat = row * n_columns
            for b in int_b:
                flat += b[row] <= p
            length_over = length[over]
            s_over = s[over] - length_over  # carry the leftover distance
            s[over] = s_over
            new_d = exit_flat[flat]
            d[over] = new_d
            length_over = d_length[new_d]
            length[over] = length_over
            over = over[s_over >= length_over]
            if over.size == 0:
                return
        # Still past the end after _MAX_HOPS crossings in one step: wait at the node.
        s[:] = np.minimum(s, np.nextafter(length, 0.0))

    def midblock_manoeuvre(
        self, d: Int, s: Float, length: Float, rng: np.random.Generator,
        brake_from: Float | None = None,
    ) -> None:
        """Draw straight / U-turn for the samples away from both ends (in place).

        ``d`` (N,): each sample's directed segment, 2·seg + (0 forward, 1 backward); ``s``
        (N,) m driven from the node it left; ``length`` (N,) m, its segment's length
        (``d_length[d]``, which a U-turn keeps).
        """
        radius = self.params.intersection_radius
        mid = ((s > radius) & (length - s > radius)).nonzero()[0]  # E_I = 0, Eq. 25
        if mid.size == 0:
            return
        row = d[mid]
        p = rng.random(mid.size)  # Eq. 26
        u = mid[(self.mid_b0[row] <= p) & (p < self.mid_b1[row])]  # Alg. 1: x = U-turn
        d[u] ^= 1
        s[u] = length[u] - s[u]
        if brake_from is not None:  # the node ahead is now behind: brake from here
            brake_from[u] = np.where(brake_from[u] < 0.0, -s[u] - 1.0, s[u])

    # At an intersection (E_I = 1) -------------------------------------------------------------

    def intersection_pmf(
        self, arrival: Int, *, speed: float | None = None, skip: str | None = None
    ) -> tuple[Float, Int]:
        """PMF over the exits of samples arriving by the directed segments ``arrival`` (N,)
        at the node they drive to (at ``speed``, m/s; default the context's).

        Columns are the arrival's exits in manoeuvre order (RoadNetwork.turn_exit). Each
        manoeuvre's probability (Eq. 24 or Eq. 27) is shared equally among the exits of its
        class there (docs/prediction.md: on a grid every class has at most one exit, and
        the PMF is the paper's). A manoeuvre with no exit has zero mass (the rest
        renormalised, or every existing exit alike if nothing is left), before any pattern
        refines the PMF.

        Returns:
            ``(pmf (N, K), exit slot of the node per column (N, K), -1 where none)``.
        """
        roads = self.roads
        full = self._full
        whole = full is not None and arrival is full.arrival_all
        v = self.speed if speed is None else speed
        if whole:
            assert full is not None
            slots, classes, exists = full.slots, full.classes, full.exists
            node = full.node_all
        else:
            slots = roads.turn_exit[arrival]
            classes = roads.turn_class[arrival]
            exists = slots >= 0
            node = roads.seg_nodes[arrival >> 1, 1 - (arrival & 1)]
        cls = np.maximum(classes, 0)
        key = ("int", *self._speed_class(v))
        pmf = self._base_pmfs.get(key) if whole else None
        if pmf is None:
            if self.level == "road":
                base = turn_pmf_road(True)  # Eq. 24, E_I = 1
            else:
                base = turn_pmf_dynamics(v, True, self.target)  # Eq. 27, E_I = 1
            # Ours: a class's probability shared equally among its exits (one on a grid).
            same = (classes[:, :, None] == classes[:, None, :]) & exists[:, None, :]
            share = same.sum(axis=2).astype(float)  # exits of each column's class
            pmf = np.where(exists, base[cls] / np.maximum(share, 1.0), 0.0)
            total = pmf.sum(axis=1)
            none_left = total <= 0.0
            pmf[none_left] = exists[none_left]
            pmf /= pmf.sum(axis=1, keepdims=True)
            if whole:
                self._remember(key, pmf)
        for name, a in self.patterns:
            if name == skip:
                continue
            if name == "traffic_rules":
                # d_M of the intersection
                allowed = (full.allowed if whole and full is not None
                           else roads.allowed[node[:, None], np.maximum(slots, 0)] & exists)
            elif name == "shortest_path":
                d = self.origin_distance
                assert d is not None
                nxt = (full.exit_node if whole and full is not None
                       else roads.exit_node[node[:, None], np.maximum(slots, 0)])
                allowed = exists & (d[np.maximum(nxt, 0)] > d[node][:, None])
            else:
                allowed = self._turn_pattern_mask(name)[cls] & exists
            pmf = refine_pmf(pmf, allowed, a, self.params.k_reduction)
        return pmf, slots

    def cross_intersections(
        self, d: Int, s: Float, length: Float, rng: np.random.Generator,
        brake_from: Float | None = None, speeds: Float | None = None,
    ) -> None:
        """Move every sample past the end of its segment onto the next one (in place).

        ``d`` (N,) directed segments, ``s`` (N,) m and ``length`` (N,) m as in
        :meth:`midblock_manoeuvre` (``length`` is kept up to date).
        With ``brake_from`` (N,) (braking, cooperative mode), each sample's PMF is Eq. 27 at
        the slowest speed it can reach at the node, braking at a_max from ``brake_from``
        on its segment: v_arr² = max(0, v² − 2·a_max·(length − brake_from)); a sample that
        turns faster than V1 (U-turns faster than V2) loses (v − cap)²/a_max metres to the
        braking and re-acceleration. ``speeds`` (N,) m/s: each sample's (default the
        context's). A sample crosses again only if it crossed in the round before, so each
        round looks at the previous round's crossers alone, in ascending order.
        """
        v_all = speeds if speeds is not None or brake_from is None else np.full(
            d.size, self.speed)
        over = (s >= length).nonzero()[0]
        int_b = self.int_b
        for _ in range(_MAX_HOPS):
            if over.size == 0:
                return
            row = self.d_row[d[over]]
            length_over = length[over]
            if brake_from is None:
                p = rng.random(over.size)  # Eq. 26
                x = np.zeros(over.size, dtype=np.int64)  # Alg. 1, as _elect
                for b in int_b:
                    x += b[row] <= p
                s_over = s[over] - length_over  # carry the leftover distance
            else:
                # m of road to brake in; brake_from < 0 marks a sample past its first node
                # (it brakes from -brake_from - 1).
                from_over = brake_from[over]
                start = np.where(from_over < 0.0, -from_over - 1.0, from_over)
                ahead = length_over - start
                assert v_all is not None
                v = np.maximum(v_all[over], self.target.v3)
                cls = self._arrival_class(ahead, v)
                if self.later_bounds is self.class_bounds:
                    bounds = self.class_bounds[cls, row]
                else:
                    # decelerating_ahead: the pattern speaks of the next node, in its range.
                    nxt = from_over >= 0.0
                    if self.ahead_limited:
                        nxt &= ahead <= self._braking_distance(v) + v * self.dt
                    bounds = np.where(nxt[:, None], self.class_bounds[cls, row],
                                      self.later_bounds[cls, row])
                x = _elect(rng.random(over.size), bounds)  # Eq. 26, Alg. 1
                s_over = s[over] - length_over  # carry the leftover distance
                # The lag may exceed the leftover: the sample then waits at the node (s < 0
                # is drawn at the node) until it has made up for it.
                s_over -= self._manoeuvre_lag(self.int_classes[row, x], v)
                brake_from[over] = -1.0  # brakes from the node (0), past its first node
            s[over] = s_over
            new_d = self.int_exit_d[row, x]
            d[over] = new_d
            length_over = self.d_length[new_d]
            length[over] = length_over
            over = over[s_over >= length_over]
        if over.size:
            # Still past the end after _MAX_HOPS crossings in one step (segments far shorter
            # than a step): wait at the node.
            s[:] = np.minimum(s, np.nextafter(length, 0.0))

    def _braking_distance(self, v: Float) -> Float:
        """(N,) m to brake from ``v`` (N,) m/s to V1 at a_max (ours, cooperative mode)."""
        t = self.target
        return np.asarray(np.maximum(v * v - t.v1 * t.v1, 0.0) / (2.0 * t.accel_max))

    def _arrival_class(self, distance: Float, v: Float) -> Int:
        """(N,) Eq. 28's class of the slowest arrival speed after braking from ``v`` (N,)
        m/s over ``distance`` (N,) m at a_max: 0 at most V2, 1 at most V1, 2 above (ours,
        cooperative mode)."""
        t = self.target
        v_arr = np.sqrt(np.maximum(v * v - 2.0 * t.accel_max * np.maximum(distance, 0.0), 0.0))
        return np.asarray((v_arr > t.v2).astype(np.int64) + (v_arr > t.v1), dtype=np.int64)

    def _manoeuvre_lag(self, x: Int, v: Float) -> Float:
        """(N,) m lost by braking from ``v`` (N,) m/s to the manoeuvre's cap (V1 turns, V2
        U-turns) at a_max and re-accelerating: (v − cap)²/a_max (ours, cooperative mode)."""
        t = self.target
        cap = self.manoeuvre_cap[x]
        return np.asarray(np.maximum(v - cap, 0.0) ** 2 / t.accel_max)

    def _speed_class(self, v: float) -> tuple[object, ...]:
        """What of the level and speed ``v`` (m/s) the PMFs before patterns depend on: Eq. 27
        only through Eq. 28's indicators (v clipped at V3, as turn_pmf_dynamics does)."""
        if self.level == "road":
            return ("road",)
        w = max(v, self.target.v3)
        return (self.level, w <= self.target.v1, w <= self.target.v2)

    def _remember(self, key: tuple[object, ...], pmf: Float) -> None:
        """Keep a PMF table before patterns (read-only; refine_pmf returns new arrays)."""
        pmf.setflags(write=False)
        if len(self._base_pmfs) >= _MAX_CONTEXTS:
            self._base_pmfs.pop(next(iter(self._base_pmfs)))
        self._base_pmfs[key] = pmf

    def _turn_pattern_mask(self, name: str) -> Bool:
        """(4,) allowed manoeuvres of the patterns that do not depend on the road."""
        if name == "decelerating":
            # Decelerating before an intersection announces a turn; not decelerating, going
            # straight on.
            turns = self.acc.slowing_down
            return np.array([not turns, False, turns, turns])
        if name == "high_turn_ratio":
            return np.array([False, False, True, True])
        raise AssertionError(name)
