"""``persense bench``: how long a planning step takes, against a plain reference, on this machine.

Closed loops of :class:`planner.session.PlannerSession` (paper planner, level ``all``, a
``traffic_rules`` target, UAVs flown by Eq. 10) on generated Manhattan cities; each step's
wall time is split into prediction (``Predictor.predict``), visibility (the guidance's one
batched ``VisibilityModel.visible`` call) and the rest (candidate tables, joint search,
tracking, patterns). The reference re-plans recorded steps from the same inputs and random
state with per-sample Python loops for Alg. 3, per-ray ``line_of_sight_reference`` for Eq. 45
and the exhaustive A^N joint search (N <= 3), and must choose the same commands.

A real map (:class:`RealCity`, e.g. the imported Helsinki extract) is measured beside the
Table 1 city in the same run: the time and memory of its visibility and prediction tables
built in full, a round trip of its shadow-table rows through the disk cache
(``gcs.visibility_cache``), and its planning step for the same UAV counts, with the ratio to
the Table 1 city's.

A benchmark, not a test: the figures are medians of a noisy, shared machine; compare ratios
measured in one run.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs.visibility_cache import VisibilityCache
from planner.citymap import CityMap
from planner.config import GuidanceParams, PlannerConfig, UavParams
from planner.errors import ConfigError
from planner.guidance import (
    _coordinate_descent,
    _exhaustive,
    _unary,
    candidate_tables,
    collision_penalty,
    plan_guidance,
)
from planner.kinematics import UavState, propagate_uav, step_uav
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.patterns import PatternAccuracies
from planner.prediction import (
    LostCarry,
    Predictor,
    ProbabilityMap,
    TargetEstimate,
    turn_election,
)
from planner.seeds import ScenarioStreams
from planner.session import PlannerSession
from planner.tracking import Detection
from planner.visibility import VisibilityModel, line_of_sight_reference

from .target import TargetSimulator, initial_behavioural_record

__all__ = [
    "BenchSettings", "RealCity", "StepTimes", "reference_guidance", "reference_predict",
    "run_bench",
]

Float = NDArray[np.float64]


@dataclass(frozen=True, kw_only=True)
class BenchSettings:
    """What ``persense bench`` measures.

    Attributes:
        steps: closed-loop steps per configuration (the first ``warmup`` are not timed).
        warmup: steps run before timing starts (shadow-table rows and manoeuvre tables fill).
        uav_counts, horizons, blocks: the configurations (blocks: a city of B×B blocks).
        reference_uavs: UAV counts compared with the reference (exhaustive A^N: N <= 3).
        reference_steps: recorded steps re-planned by the reference, per UAV count.
        seed: seed of every city, target and session.
        real_uavs: UAV counts flown on the real map (each one of ``uav_counts``, whose
            Table 1 figure it is compared with).
        real_build_uavs: fleets whose tables are built in full on the real map (the rows of
            every road cell at each UAV's altitude).
    """

    steps: int = 150
    warmup: int = 30
    uav_counts: tuple[int, ...] = (2, 4, 8, 16)
    horizons: tuple[int, ...] = (7, 14, 28)
    blocks: tuple[int, ...] = (10, 40)
    reference_uavs: tuple[int, ...] = (2, 3)
    reference_steps: int = 6
    seed: int = 1
    real_uavs: tuple[int, ...] = (2, 16)
    real_build_uavs: tuple[int, ...] = (2, 16)

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ConfigError("steps", f"must be >= 1, not {self.steps}")
        if not 0 <= self.warmup < self.steps:
            raise ConfigError("warmup", f"must be 0..steps-1 ({self.steps - 1}), "
                                        f"not {self.warmup}")
        if self.reference_steps < 1:
            raise ConfigError("reference_steps",
                              f"must be >= 1, not {self.reference_steps}")
        if not set(self.real_uavs) <= set(self.uav_counts):
            raise ConfigError("real_uavs", f"must be among uav_counts {self.uav_counts}, "
                                           f"not {self.real_uavs}")
        if any(n < 1 for n in self.real_build_uavs):
            raise ConfigError("real_build_uavs", f"must be >= 1, not {self.real_build_uavs}")


@dataclass(frozen=True)
class RealCity:
    """A real map measured beside the Table 1 city.

    Attributes:
        name: what the report calls it (a file name).
        city: the map.
    """

    name: str
    city: CityMap


@dataclass(frozen=True)
class StepTimes:
    """Per-step wall times of one configuration, ms, (steps,) each."""

    total: Float
    prediction: Float
    visibility: Float

    @property
    def rest(self) -> Float:
        return np.maximum(self.total - self.prediction - self.visibility, 0.0)

    def summary(self) -> dict[str, float]:
        out = {}
        for name in ("total", "prediction", "visibility", "rest"):
            v = getattr(self, name)
            out[f"{name}_median_ms"] = float(np.median(v))
            out[f"{name}_p99_ms"] = float(np.percentile(v, 99))
        return out


# --- timed planner parts (subclasses, so the session drives them unchanged) -------------------


@dataclass(frozen=True, eq=False)
class _TimedVisibility(VisibilityModel):
    """Records the wall time of the guidance's batched calls (UAV arrays of 4+ dimensions)."""

    log: list[float] = field(default_factory=list, repr=False)

    def visible(self, uav_xyz: ArrayLike, target_xy: ArrayLike) -> NDArray[np.bool_]:
        started = time.perf_counter()
        out = super().visible(uav_xyz, target_xy)
        if np.ndim(uav_xyz) >= 4:
            self.log.append(time.perf_counter() - started)
        return out


class _TimedPredictor(Predictor):
    """Records each prediction's wall time, inputs and the generator state before it."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.log: list[float] = []
        self.calls: list[tuple[TargetEstimate, dict[str, Any], PatternAccuracies, str,
                               LostCarry | None, ProbabilityMap]] = []
        self.record = False

    def predict(
        self, estimate: TargetEstimate, rng: np.random.Generator, *,
        accuracies: PatternAccuracies | None = None, level: str | None = None,
        **options: Any,
    ) -> ProbabilityMap:
        # options: the predictor's other keywords (the cooperative mode's), passed through.
        state = dict(rng.bit_generator.state) if self.record else {}
        started = time.perf_counter()
        out = super().predict(estimate, rng, accuracies=accuracies, level=level, **options)
        self.log.append(time.perf_counter() - started)
        if self.record:
            self.calls.append((estimate, state, accuracies or PatternAccuracies(),
                               level or self.params.level, options.get("carry"), out))
        return out


# --- the closed loop ---------------------------------------------------------------------------


@dataclass
class _Recorded:
    uavs: list[UavState]
    estimate: TargetEstimate
    rng_state: dict[str, Any]
    accuracies: PatternAccuracies
    level: str
    carry: LostCarry | None
    prediction: ProbabilityMap
    choice: NDArray[np.int64]


def _closed_loop(
    city: CityMap, config: PlannerConfig, n_uavs: int, steps: int, warmup: int, seed: int,
    *, record: int = 0, visibility: VisibilityModel | None = None,
    tables: tuple[_TimedVisibility, _TimedPredictor] | None = None,
) -> tuple[StepTimes, list[_Recorded], _TimedVisibility, _TimedPredictor]:
    """Fly ``steps`` steps; time the last ``steps - warmup``; record the first ``record``.

    ``tables``: the visibility model and predictor of an earlier loop to fly with again (their
    rows and manoeuvre tables already filled), instead of fresh ones.
    """
    streams = ScenarioStreams.of(seed)
    target_ss, uav_ss = streams.target, streams.uavs
    session_ss, record_ss = streams.planner, streams.record
    if tables is not None:
        vis, pred = tables
        vis.log.clear()
        pred.log.clear()
    else:
        vis = _TimedVisibility(city, config.sensor.range)
        if visibility is not None:
            vis = _TimedVisibility(city, visibility.sensor_range, visibility.shadow_bins)
        pred = _TimedPredictor(city, params=config.prediction, target=config.target,
                               dt=config.dt)
    target = TargetSimulator(city, "traffic_rules", np.random.default_rng(target_ss), t0=0.0)
    history = initial_behavioural_record(city, "traffic_rules",
                                         np.random.default_rng(record_ss), n=10)
    session = PlannerSession(city, config, seed=session_ss, initial_record=history,
                             visibility=vis, predictor=pred)
    t0 = target.state
    session.cue(0.0, (t0.x, t0.y), (t0.vx, t0.vy), sigma=config.sensor.sigma)
    rng = np.random.default_rng(uav_ss)
    uavs = []
    for i in range(n_uavs):
        d, bearing = rng.uniform(150.0, 300.0), rng.uniform(0.0, 2.0 * math.pi)
        uavs.append(UavState(uav_id=i, x=t0.x + d * math.sin(bearing),
                             y=t0.y + d * math.cos(bearing), z=config.uav.altitude(i),
                             psi=rng.uniform(0.0, 2.0 * math.pi), speed=config.uav.speed))
    noise = np.random.default_rng(0)
    totals: list[float] = []
    recorded: list[_Recorded] = []
    for k in range(steps):
        t = k * config.dt
        ts = target.state
        xyz = np.array([[u.x, u.y, u.z] for u in uavs])
        seen = VisibilityModel.visible(vis, xyz, np.broadcast_to([ts.x, ts.y], (n_uavs, 2)))
        eps = noise.normal(0.0, config.sensor.sigma, size=(n_uavs, 2))
        dets = [Detection(t=t, x=ts.x + eps[i, 0], y=ts.y + eps[i, 1],
                          sigma=config.sensor.sigma, source=i)
                for i in range(n_uavs) if seen[i]]
        pred.record = len(recorded) < record
        n_calls = len(pred.calls)
        started = time.perf_counter()
        plan = session.step(t, uavs, dets)
        totals.append(time.perf_counter() - started)
        if pred.record and len(pred.calls) > n_calls and plan.guidance is not None:
            est, state, acc, level, carry, p = pred.calls[-1]
            recorded.append(_Recorded(list(uavs), est, state, acc, level, carry, p,
                                      plan.guidance.choice.copy()))
        rates = [c.psi_rate for c in plan.commands] if plan.commands else [0.0] * n_uavs
        new = []
        for u, r in zip(uavs, rates, strict=True):
            x, y, psi = step_uav(u.x, u.y, u.psi, u.speed, r, config.dt)
            new.append(dataclasses.replace(u, x=float(x), y=float(y),
                                           psi=float(math.remainder(float(psi), 2 * math.pi))))
        uavs = new
        target.step(config.dt)
    cut = slice(warmup, None)
    times = StepTimes(np.array(totals[cut]) * 1e3, np.array(pred.log[cut]) * 1e3,
                      np.array(vis.log[cut]) * 1e3)
    return times, recorded, vis, pred


# --- the reference -------------------------------------------------------------------------------


def reference_predict(
    predictor: Predictor, estimate: TargetEstimate, rng: np.random.Generator, *,
    accuracies: PatternAccuracies, level: str, carry: LostCarry | None = None,
) -> Float:
    """Alg. 3 for the road levels one sample at a time: (k*, N_sim, 2) sample positions.

    The random draws are those of :meth:`Predictor.predict` (a vector per step, as there),
    each PMF is built for one sample from Eq. 24/27 and Eq. 30-32, and TURN_ELECTION picks
    one manoeuvre; so the same generator state gives the same samples. A ``carry`` the
    predictor would continue (the same loss one step on) is continued here too: its steps
    2..k*, then one more step of every sample from the state it holds.
    """
    from planner._road_samples import snap_to_road
    from planner.prediction import _Context

    if level == "none":
        raise ValueError("the reference predictor covers the road levels")
    roads = predictor._roads
    k, n = predictor.params.horizon, predictor.params.n_sim
    extra = round(estimate.lost_for / predictor.dt)
    speed = max(float(np.hypot(*estimate.velocity)), predictor.target.v3)
    ctx = _Context(predictor, level, accuracies, speed)  # only its PMF methods are used
    radius = predictor.params.intersection_radius
    start = carry.road if carry is not None else None
    after = predictor.params.carry_after
    if (after is None or estimate.lost_for < after or carry is None or start is None
            or carry.key != predictor._carry_key(level, estimate, accuracies)
            or extra != round(carry.lost_for / predictor.dt) + 1):
        start = None
    if start is not None:
        seg = [int(d) >> 1 for d in start.d]
        fwd = [int(d) & 1 == 0 for d in start.d]
        s = [float(v) for v in start.s]
        lateral = start.lateral
    else:
        snap = snap_to_road(roads, predictor.city.roads, estimate.position, estimate.velocity,
                            radius=radius, stopped_speed=0.5)
        lateral = rng.uniform(-0.5, 0.5, n)
        fwd_v = rng.random(n) < 0.5 if snap.direction == 0 else np.full(n, snap.direction > 0)
        length = float(roads.seg_length[snap.seg])
        along = snap.s_start + estimate.position_sigma * rng.standard_normal(n)
        seg = [snap.seg] * n
        fwd = [bool(f) for f in fwd_v]
        s = [max(float(a) if f else length - float(a), 0.0)
             for a, f in zip(along, fwd, strict=True)]

    def cross() -> None:
        for _ in range(64):
            over = [i for i in range(n) if s[i] >= roads.seg_length[seg[i]]]
            if not over:
                return
            p = rng.random(len(over))
            for q, i in enumerate(over):
                node = int(roads.to_node(np.array([seg[i]]), np.array([fwd[i]]))[0])
                arrival = np.array([2 * seg[i] + (0 if fwd[i] else 1)])
                pmf, slots = ctx.intersection_pmf(arrival)
                x = int(turn_election(p[q : q + 1], pmf)[0])
                new = int(roads.exit_directed[node, slots[0, x]])
                s[i] -= float(roads.seg_length[seg[i]])
                seg[i], fwd[i] = new >> 1, new & 1 == 0
        for i in range(n):
            s[i] = min(s[i], float(np.nextafter(roads.seg_length[seg[i]], 0.0)))

    def drive() -> None:
        seg_len = [float(roads.seg_length[g]) for g in seg]
        mid = [i for i in range(n) if s[i] > radius and seg_len[i] - s[i] > radius]
        if mid:
            p = rng.random(len(mid))
            for q, i in enumerate(mid):
                pmf = ctx.midblock_pmf(np.array([seg[i]]), np.array([fwd[i]]))
                if int(turn_election(p[q : q + 1], pmf)[0]) == 1:  # U-turn
                    fwd[i] = not fwd[i]
                    s[i] = seg_len[i] - s[i]
        for i in range(n):
            s[i] += speed * predictor.dt
        cross()

    def positions() -> Float:
        return np.array([roads.positions(np.array([seg[i]]), np.array([fwd[i]]),
                                         np.array([s[i]]), np.array([lateral[i]]))[0]
                         for i in range(n)])

    out = np.empty((k, n, 2))
    if start is not None and carry is not None:
        out[:-1] = carry.samples[1:]
        drive()
        out[-1] = positions()
        return out
    cross()
    for step in range(extra + k):
        drive()
        if step >= extra:
            out[step - extra] = positions()
    return out


def _reference_map(predictor: Predictor, samples: Float) -> tuple[Float, Float]:
    """Eq. 15 by counting, sample by sample: prob (k*, P) and cell_xy (k*, P, 2)."""
    grid = predictor.city.cells
    k = samples.shape[0]
    counts: list[dict[int, int]] = [{} for _ in range(k)]
    for m in range(k):
        for x, y in samples[m]:
            c = int(predictor._nearest_road_cell[grid.cell_of(np.array([[x, y]]))[0]])
            counts[m][c] = counts[m].get(c, 0) + 1
    width = max(len(c) for c in counts)
    prob = np.zeros((k, width))
    cell_xy = np.zeros((k, width, 2))
    for m in range(k):
        cells = sorted(counts[m])
        for p, c in enumerate(cells):
            prob[m, p] = counts[m][c] / samples.shape[1]
            cell_xy[m, p] = grid.centres[c]
        cell_xy[m, len(cells):] = grid.centres[cells[0]]
    return prob, cell_xy


def reference_guidance(
    city: CityMap, uavs: Sequence[UavState], prob: Float, cell_xy: Float, *,
    uav: UavParams, params: GuidanceParams, dt: float, sensor_range: float,
) -> tuple[tuple[int, ...], float]:
    """Π2 by brute force: per-ray line of sight, then every one of the A^N joint candidates.

    Returns:
        The chosen candidate index of each UAV and its cost.
    """
    n, k = len(uavs), prob.shape[0]
    rates = [f * uav.psi_rate_max for f in params.rate_fractions]
    a = len(rates)
    paths = []
    for u in uavs:
        row = []
        for r in rates:
            px, py, _ = propagate_uav(u.x, u.y, u.psi, u.speed, r, dt, k)
            row.append([(float(px[m]), float(py[m]), u.z) for m in range(k)])
        paths.append(row)
    unary = np.zeros((n, a))
    for i, u in enumerate(uavs):
        sees_any = False
        for c in range(a):
            lost = 0.0
            for m in range(k):
                for p in range(prob.shape[1]):
                    if prob[m, p] <= 0.0:
                        continue
                    xyz = paths[i][c][m]
                    seen = (math.dist(xyz, (*cell_xy[m, p], 0.0)) < sensor_range
                            and line_of_sight_reference(city, xyz, cell_xy[m, p]))
                    sees_any = sees_any or seen
                    lost += 0.0 if seen else float(prob[m, p])
            frac = rates[c] * u.speed / uav.u_max
            unary[i, c] = params.w1 * lost + params.w2 * 0.5 * k * frac**2  # Eq. 51, 52
        if params.tie_break and not sees_any:  # the documented tie-break (planner.guidance)
            for c in range(a):
                end = paths[i][c][-1][:2]
                expected = sum(math.dist(end, cell_xy[-1, p]) * float(prob[-1, p])
                               for p in range(prob.shape[1]))
                unary[i, c] += params.tie_break_weight * expected / max(u.speed * k * dt, 1e-9)
    pair: dict[tuple[int, int, int, int], float] = {}
    for i, j in itertools.permutations(range(n), 2):
        for ci in range(a):
            for cj in range(a):
                pair[i, ci, j, cj] = sum(
                    float(collision_penalty(math.dist(paths[i][ci][m], paths[j][cj][m]),
                                            params.d_min, params.delta_d))
                    for m in range(k))
    best, best_cost = (0,) * n, math.inf
    for choice in itertools.product(range(a), repeat=n):
        cost = sum(float(unary[i, c]) for i, c in enumerate(choice))
        for i, j in itertools.permutations(range(n), 2):
            cost += params.w3 * pair[i, choice[i], j, choice[j]]
        if cost < best_cost:
            best, best_cost = choice, cost
    return best, best_cost


def _compare(
    city: CityMap, config: PlannerConfig, predictor: Predictor, visibility: VisibilityModel,
    rec: _Recorded,
) -> dict[str, Any]:
    """Re-plan one recorded step with the reference and with the fast path, timed."""
    g = config.guidance
    started = time.perf_counter()
    rng = np.random.default_rng()
    rng.bit_generator.state = rec.rng_state
    samples = reference_predict(predictor, rec.estimate, rng, accuracies=rec.accuracies,
                                level=rec.level, carry=rec.carry)
    prob, cell_xy = _reference_map(predictor, samples)
    ref_choice, _ = reference_guidance(city, rec.uavs, prob, cell_xy, uav=config.uav, params=g,
                                       dt=config.dt, sensor_range=config.sensor.range)
    ref_s = time.perf_counter() - started
    started = time.perf_counter()
    rng = np.random.default_rng()
    rng.bit_generator.state = rec.rng_state
    fast_map = predictor.predict(rec.estimate, rng, accuracies=rec.accuracies, level=rec.level,
                                 carry=rec.carry)
    fast = plan_guidance(rec.uavs, fast_map, visibility, uav=config.uav, params=g, dt=config.dt)
    fast_s = time.perf_counter() - started
    tables = candidate_tables(rec.uavs, fast_map, visibility, uav=config.uav, params=g,
                              dt=config.dt)
    exhaustive, _ = _exhaustive(tables, g)
    start = np.argmin(_unary(tables, g), axis=1).astype(np.int64)
    coordinate, _ = _coordinate_descent(tables, g, start)
    return {
        "same_samples": bool(np.array_equal(samples, rec.prediction.samples)),
        "same_commands": tuple(int(c) for c in fast.choice) == tuple(ref_choice)
        and bool(np.array_equal(fast.choice, rec.choice)),
        "coordinate_matches_exhaustive": bool(np.array_equal(coordinate, exhaustive)),
        "reference_s": ref_s,
        "fast_s": fast_s,
    }


# --- a real map beside the Table 1 city -----------------------------------------------------


def _array_bytes(obj: Any, seen: set[int]) -> int:
    """nbytes of the numpy arrays reachable from ``obj`` (attributes, dicts, sequences),
    each buffer once; the map and references back to a whole model are not followed."""
    if isinstance(obj, np.ndarray):
        owner = obj
        while isinstance(owner.base, np.ndarray):
            owner = owner.base
        if id(owner) in seen:
            return 0
        seen.add(id(owner))
        return int(owner.nbytes)
    if id(obj) in seen or isinstance(obj, (CityMap, Predictor, VisibilityModel)):
        return 0
    seen.add(id(obj))
    if isinstance(obj, dict):
        return sum(_array_bytes(v, seen) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_array_bytes(v, seen) for v in obj)
    fields = getattr(obj, "__dict__", None)
    if fields is None and hasattr(obj, "__slots__"):
        fields = {n: getattr(obj, n) for n in obj.__slots__ if hasattr(obj, n)}
    return sum(_array_bytes(v, seen) for v in (fields or {}).values())


def _build_tables(
    city: CityMap, config: PlannerConfig, n_uavs: int,
) -> tuple[dict[str, Any], VisibilityModel]:
    """Build the tables a flight of ``n_uavs`` at level ``all`` uses, in full, timed.

    Visibility: :meth:`VisibilityModel.for_map`, then the shadow-table row of every road cell
    (where level ``all`` puts probability) at each UAV's altitude. Prediction: the
    :class:`Predictor`, its directed-segment tables and the manoeuvre tables of level ``all``
    for the three speed classes (Eq. 28) with no pattern recognised. Memory is the arrays'
    ``nbytes`` (allocated, so the shadow tables' reserve is included).
    """
    road = city.cells.road_cells
    altitudes = np.array([config.uav.altitude(i) for i in range(n_uavs)])
    started = time.perf_counter()
    vis = VisibilityModel.for_map(city, sensor_range=config.sensor.range)
    store = vis._shadow
    slots = store.slots(altitudes, create=True)
    vis._fill(np.repeat(slots, road.size), np.tile(road, n_uavs))
    vis_s = time.perf_counter() - started
    started = time.perf_counter()
    pred = Predictor(city, params=config.prediction, target=config.target, dt=config.dt)
    pred._full_tables()
    t = config.target
    for speed in (0.5 * t.v1, 0.5 * (t.v1 + t.v2), t.v2 + 1.0):  # one per speed class
        pred._context("all", PatternAccuracies(), speed)
    pred_s = time.perf_counter() - started
    shadow = store.lo.nbytes + store.hi.nbytes + store.row_of.nbytes + store.base.nbytes
    used = 1 + store.n_rows  # with the filler row
    per_altitude = (used * store.n_bins * 16 + store.row_of.nbytes + store.base.nbytes) \
        / len(store.altitudes)
    return {
        "uavs": n_uavs,
        "altitudes": len(store.altitudes),
        "rows": store.n_rows,
        "visibility_s": vis_s,
        "prediction_s": pred_s,
        "visibility_mb": shadow / 1e6,
        "visibility_mb_per_altitude": per_altitude / 1e6,
        "prediction_mb": _array_bytes(vars(pred), set()) / 1e6,
    }, vis


def _cache_round_trip(vis: VisibilityModel) -> dict[str, Any]:
    """Save ``vis``'s rows with the daemon's disk cache, load them into a fresh model."""
    with tempfile.TemporaryDirectory(prefix="persense-bench-") as directory:
        cache = VisibilityCache(directory)
        started = time.perf_counter()
        files = cache.save(vis)
        save_s = time.perf_counter() - started
        size = sum(f.stat().st_size for f in cache.directory.iterdir())
        fresh = VisibilityModel.for_map(vis.city, sensor_range=vis.sensor_range,
                                        shadow_bins=vis.shadow_bins)
        started = time.perf_counter()
        added = cache.load(fresh, vis._shadow.altitudes.tolist())
        load_s = time.perf_counter() - started
    same = all(a.altitude == b.altitude and np.array_equal(a.cells, b.cells)
               and np.array_equal(a.lo, b.lo) and np.array_equal(a.hi, b.hi)
               and np.array_equal(a.exact_only, b.exact_only)
               for a, b in zip(vis.shadow_rows(), fresh.shadow_rows(), strict=True))
    return {"files": files, "mb": size / 1e6, "save_s": save_s, "load_s": load_s,
            "rows_loaded": added, "same_rows": same}


def _real_city_bench(
    settings: BenchSettings, config: PlannerConfig, real: RealCity, table1: dict[str, Any],
    log: Callable[[str], None],
) -> dict[str, Any]:
    """The real map's figures; ``table1``: run_bench's figures of the Table 1 city so far."""
    city = real.city
    out: dict[str, Any] = {
        "name": real.name, "cells": city.cells.n_cells,
        "road_cells": int(city.cells.road_cells.size), "buildings": len(city.buildings),
        "segments": len(city.roads.segments), "junctions": len(city.roads.intersections),
        "builds": [], "steps": [],
    }
    log(f"real map {real.name}: {out['cells']} cells ({out['road_cells']} road), "
        f"{out['buildings']} buildings, {out['segments']} segments, "
        f"{out['junctions']} junctions")
    for n in settings.real_build_uavs:
        build, vis = _build_tables(city, config, n)
        out["builds"].append(build)
        log(f"{'':15s}{n:>2} UAVs  tables built in full: visibility {build['visibility_s']:.2f} s"
            f" ({build['altitudes']} altitudes, {build['rows']} rows, "
            f"{build['visibility_mb']:.1f} MB; {build['visibility_mb_per_altitude']:.1f} MB "
            f"per altitude), prediction {build['prediction_s']:.2f} s "
            f"({build['prediction_mb']:.1f} MB)")
    if out["builds"]:
        cache = _cache_round_trip(vis)
        out["cache"] = cache
        log(f"{'':15s}disk cache of the last build: {cache['files']} files, "
            f"{cache['mb']:.1f} MB, saved in {cache['save_s']:.2f} s, loaded in "
            f"{cache['load_s']:.2f} s ({cache['rows_loaded']} rows); same rows: "
            f"{cache['same_rows']}")
    horizon = settings.horizons[0]
    cfg = config.replace(prediction=dataclasses.replace(config.prediction, horizon=horizon))
    for n in settings.real_uavs:
        cold, _, vis_n, pred_n = _closed_loop(city, cfg, n, settings.steps, settings.warmup,
                                              settings.seed)
        warm, *_ = _closed_loop(city, cfg, n, settings.steps, settings.warmup, settings.seed,
                                tables=(vis_n, pred_n))
        c, w = cold.summary(), warm.summary()
        row: dict[str, Any] = {"uavs": n, "horizon": horizon}
        for name, s, suffix in (("", c, ""), ("warm ", w, "_warm")):
            base = table1[f"plan_step_ms_median_{n}uav{suffix}"]
            row[f"total_median_ms{suffix}"] = s["total_median_ms"]
            row[f"total_p99_ms{suffix}"] = s["total_p99_ms"]
            row[f"visibility_median_ms{suffix}"] = s["visibility_median_ms"]
            row[f"prediction_median_ms{suffix}"] = s["prediction_median_ms"]
            row[f"table1_median_ms{suffix}"] = base
            row[f"ratio{suffix}"] = s["total_median_ms"] / base
            log(f"{'':15s}{n:>2} UAVs  t* {horizon:>2}  {name + 'tables:':13s}step median "
                f"{s['total_median_ms']:6.2f} ms  p99 {s['total_p99_ms']:6.2f}  | prediction "
                f"{s['prediction_median_ms']:5.2f}  visibility {s['visibility_median_ms']:5.2f}"
                f"  rest {s['rest_median_ms']:5.2f}  | {row[f'ratio{suffix}']:.1f}x the "
                f"Table 1 city ({base:.2f} ms)")
        out["steps"].append(row)
    return out


def run_bench(
    settings: BenchSettings,
    config: PlannerConfig,
    *,
    campaign_wall: Callable[[], tuple[float, str]] | None = None,
    real: RealCity | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Measure everything ``persense bench`` reports; ``log`` gets one line per figure.

    Args:
        settings: sizes.
        config: planner parameters (the paper's by default); level ``all`` is used.
        campaign_wall: measures the full Table 2 campaign: (wall s, how it was obtained).
        real: a real map measured beside the Table 1 city (figures under ``real_city``).

    Returns:
        The figures, keyed as ``persense bench --json`` prints them.
    """
    config = config.with_level("all").with_planner("paper")
    out: dict[str, Any] = {"configs": []}
    cities = {b: generate_manhattan(dataclasses.replace(ManhattanSpec(), blocks_x=b,
                                                        blocks_y=b),
                                    np.random.default_rng(settings.seed))
              for b in settings.blocks}
    base_blocks, base_h = settings.blocks[0], settings.horizons[0]
    configs = [(base_blocks, n, base_h) for n in settings.uav_counts]
    configs += [(base_blocks, settings.uav_counts[0], h) for h in settings.horizons[1:]]
    configs += [(b, settings.uav_counts[0], base_h) for b in settings.blocks[1:]]
    for blocks, n, horizon in configs:
        cfg = config.replace(prediction=dataclasses.replace(config.prediction, horizon=horizon))
        times, _, vis, pred = _closed_loop(cities[blocks], cfg, n, settings.steps,
                                           settings.warmup, settings.seed)
        row = {"blocks": blocks, "uavs": n, "horizon": horizon, **times.summary()}
        out["configs"].append(row)
        log(f"{blocks:>2}x{blocks:<2} blocks  {n:>2} UAVs  t* {horizon:>2}  step median "
            f"{row['total_median_ms']:6.2f} ms  p99 {row['total_p99_ms']:6.2f}  | prediction "
            f"{row['prediction_median_ms']:5.2f}  visibility {row['visibility_median_ms']:5.2f}"
            f"  rest {row['rest_median_ms']:5.2f}")
        if blocks == base_blocks and horizon == base_h:
            out[f"plan_step_ms_median_{n}uav"] = row["total_median_ms"]
            out[f"plan_step_ms_p99_{n}uav"] = row["total_p99_ms"]
            # The same flight again on the filled tables: the steady state of a daemon on
            # its map (or one started from the disk cache), without first-use row fills.
            warm, *_ = _closed_loop(cities[blocks], cfg, n, settings.steps, settings.warmup,
                                    settings.seed, tables=(vis, pred))
            w = warm.summary()
            out[f"plan_step_ms_median_{n}uav_warm"] = w["total_median_ms"]
            out[f"plan_step_ms_p99_{n}uav_warm"] = w["total_p99_ms"]
            log(f"{'':15s}{n:>2} UAVs  t* {horizon:>2}  warm tables: step median "
                f"{w['total_median_ms']:6.2f} ms  p99 {w['total_p99_ms']:6.2f}  | prediction "
                f"{w['prediction_median_ms']:5.2f}  visibility {w['visibility_median_ms']:5.2f}"
                f"  rest {w['rest_median_ms']:5.2f}")

    # Visibility options, on the guidance's own batches: shadow tables vs the exact kernel.
    city = cities[base_blocks]
    n_vis = settings.uav_counts[-1]
    for bins, name in ((256, "shadow_table"), (0, "exact_kernel")):
        option = VisibilityModel.for_map(city, sensor_range=config.sensor.range,
                                         shadow_bins=bins)
        times, *_ = _closed_loop(city, config, n_vis, settings.steps, settings.warmup,
                                 settings.seed, visibility=option)
        out[f"visibility_ms_median_{n_vis}uav_{name}"] = float(np.median(times.visibility))
        log(f"visibility, {n_vis} UAVs, {name:12s}: median "
            f"{np.median(times.visibility):6.2f} ms per step")

    # The reference, on recorded steps of the base configuration.
    comparisons = []
    for n in settings.reference_uavs:
        # The fast path re-plans with the loop's own (warm) predictor and visibility model.
        _, recorded, vis, predictor = _closed_loop(
            city, config, n, settings.warmup + settings.reference_steps, settings.warmup,
            settings.seed, record=10**6)
        for rec in recorded[settings.warmup:]:
            comparisons.append({"uavs": n, **_compare(city, config, predictor, vis, rec)})
    ref = np.array([c["reference_s"] for c in comparisons])
    fast = np.array([c["fast_s"] for c in comparisons])
    out["reference_speedup"] = float(np.median(ref) / np.median(fast))
    out["reference_steps"] = len(comparisons)
    out["reference_same_commands"] = all(c["same_commands"] for c in comparisons)
    out["reference_same_samples"] = all(c["same_samples"] for c in comparisons)
    out["coordinate_matches_exhaustive"] = float(
        np.mean([c["coordinate_matches_exhaustive"] for c in comparisons]))
    log(f"reference ({len(comparisons)} steps, N in {settings.reference_uavs}): median "
        f"{np.median(ref) * 1e3:.0f} ms vs fast {np.median(fast) * 1e3:.2f} ms, speed-up "
        f"{out['reference_speedup']:.0f}x; same commands: {out['reference_same_commands']}, "
        f"same samples: {out['reference_same_samples']}; coordinate descent = exhaustive in "
        f"{out['coordinate_matches_exhaustive']:.0%} of these steps")
    if real is not None:  # after every Table 1 figure, which it leaves as they were
        out["real_city"] = _real_city_bench(settings, config, real, out, log)
    if campaign_wall is not None:
        wall, how = campaign_wall()
        out["campaign_full_wall_s"] = wall
        out["campaign_full_wall_how"] = how
        log(f"full Table 2 campaign (400 runs x 300 steps): {wall:.1f} s ({how})")
    return out
