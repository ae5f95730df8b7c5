"""Behaviour recognition: the target's record of intersection passages and the accuracies of
the four behavioural patterns of paper section 4.1.2 (Eq. 33-38).

:class:`PassageDetector` turns the estimated track (one sample per ΔT) into
:class:`Passage` records; :class:`BehaviourHistory` holds them, immutably; and
:func:`pattern_accuracies` measures how well the record matches each pattern, as the
:class:`~planner.patterns.PatternAccuracies` the prediction consumes (Eq. 30-32).

Frame: x east, y north, metres; speeds m/s; headings and bearings in degrees from north,
clockwise. Manoeuvres are Eq. 22's: 0 straight, 1 U-turn, 2 right, 3 left, the class of the
turn angle between the heading on arrival and the bearing of the road left by
(:func:`planner.citymap.manoeuvre_class`).
docs/behaviour.md gives every choice made where the paper leaves room, with its reason.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .citymap import LEFT, RIGHT, STRAIGHT, UTURN, CityMap, manoeuvre_class, turn_angle
from .config import PredictionParams, TargetParams
from .errors import PlannerError
from .patterns import PatternAccuracies

__all__ = [
    "STRAIGHT",
    "TURNINGS",
    "UTURN",
    "BehaviourError",
    "BehaviourHistory",
    "Passage",
    "PassageDetector",
    "RecordMeasures",
    "decelerating_accuracy",
    "high_turn_ratio_accuracy",
    "manoeuvre_of",
    "passages_from_json",
    "passages_to_json",
    "pattern_accuracies",
    "record_measures",
    "shortest_path_route",
    "shortest_path_run",
    "traffic_rules_accuracy",
]

Float = NDArray[np.float64]

# "Turnings" (Eq. 37, 38) are right and left turns. A U-turn is not one: the paper keeps it a
# manoeuvre apart (Eq. 21, 22) with its own speed limit V2 (section 4.1.1).
TURNINGS = (RIGHT, LEFT)


class BehaviourError(PlannerError, ValueError):
    """A passage record or a track sample is invalid. ``what`` names it."""

    def __init__(self, what: str, reason: str) -> None:
        super().__init__(what, reason)
        self.what = what
        self.reason = reason

    def __str__(self) -> str:
        return f"invalid behaviour record: {self.what}: {self.reason}"


def manoeuvre_of(entry_heading: float, exit_heading: float) -> int:
    """Eq. 22's manoeuvre for a passage arriving at ``entry_heading``, leaving by a road of
    bearing ``exit_heading`` (degrees): the class of the turn angle between them
    (:func:`planner.citymap.manoeuvre_class`; on a grid the same heading is 0 straight, the
    opposite 1 U-turn, 90° clockwise 2 right, 90° counter-clockwise 3 left)."""
    return manoeuvre_class(turn_angle(entry_heading, exit_heading))


@dataclass(frozen=True, kw_only=True)
class Passage:
    """One intersection the target passed.

    Attributes:
        t: time of the closest approach to the intersection's centre, s.
        node: row index of the intersection in the map's node arrays.
        entry_heading: heading of travel when arriving, degrees in [0, 360) from north
            (the bearing of the arrival road's last piece, driven towards the node).
        exit_heading: bearing of the road it left by (its first piece), degrees in [0, 360).
        manoeuvre: Eq. 22 (0 straight, 1 U-turn, 2 right, 3 left); must agree with the pair
            of headings (:func:`manoeuvre_of`).
        approach_speed: cruise speed on the approach (the highest over the last ~100 m), m/s.
        speed_at_node: lowest speed in the intersection, m/s.
        decelerated: the target slowed down materially on the approach (by at least 10 % of
            the approach speed, see :class:`PassageDetector`).
        legal: the exit was allowed by d_M (paper section 3.2).

    Raises:
        BehaviourError: a heading or manoeuvre out of range or inconsistent, a negative
            node, or a speed or time that is not a finite number (speeds >= 0).
    """

    t: float
    node: int
    entry_heading: float
    exit_heading: float
    manoeuvre: int
    approach_speed: float
    speed_at_node: float
    decelerated: bool
    legal: bool

    def __post_init__(self) -> None:
        for name in ("entry_heading", "exit_heading"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value < 360.0):
                raise BehaviourError(f"passage.{name}",
                                     f"must be a bearing in [0, 360) degrees, not {value!r}")
        if self.manoeuvre not in (0, 1, 2, 3):
            raise BehaviourError("passage.manoeuvre", f"must be 0..3, not {self.manoeuvre!r}")
        expected = manoeuvre_of(self.entry_heading, self.exit_heading)
        if self.manoeuvre != expected:
            raise BehaviourError(
                "passage.manoeuvre",
                f"{self.manoeuvre} disagrees with entry {self.entry_heading:g}° -> exit "
                f"{self.exit_heading:g}° (Eq. 22 gives {expected})",
            )
        if self.node < 0:
            raise BehaviourError("passage.node", f"must be >= 0, not {self.node}")
        if not math.isfinite(self.t):
            raise BehaviourError("passage.t", f"must be finite, not {self.t!r}")
        for name in ("approach_speed", "speed_at_node"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise BehaviourError(f"passage.{name}", f"must be a finite number >= 0, not {v!r}")


MAX_RECORD_PASSAGES = 10_000
"""The most passages an initial behavioural record file may hold (section 6 uses 10)."""

_PASSAGE_TYPES: dict[str, tuple[type, ...]] = {
    "t": (int, float), "node": (int,), "entry_heading": (int, float),
    "exit_heading": (int, float),
    "manoeuvre": (int,), "approach_speed": (int, float), "speed_at_node": (int, float),
    "decelerated": (bool,), "legal": (bool,),
}


def passages_to_json(passages: Iterable[Passage]) -> list[dict[str, Any]]:
    """A record as JSON-ready objects, one per passage with :class:`Passage`'s fields."""
    return [asdict(p) for p in passages]


def passages_from_json(doc: Any) -> tuple[Passage, ...]:
    """A record from :func:`passages_to_json`'s form, every field checked.

    Raises:
        BehaviourError: naming ``passages[i].field``: not a list of objects, a field missing,
            unknown or of the wrong type, a value out of range, or more than
            :data:`MAX_RECORD_PASSAGES` passages.
    """
    if not isinstance(doc, list):
        raise BehaviourError("passages", "must be a list of passages")
    if len(doc) > MAX_RECORD_PASSAGES:
        raise BehaviourError("passages", f"{len(doc)} passages, more than {MAX_RECORD_PASSAGES}")
    names = {f.name for f in fields(Passage)}
    out = []
    for i, item in enumerate(doc):
        where = f"passages[{i}]"
        if not isinstance(item, dict):
            raise BehaviourError(where, "must be an object")
        for key in item:
            if key not in names:
                raise BehaviourError(f"{where}.{key}", f"unknown field; fields: {sorted(names)}")
        for name, types in _PASSAGE_TYPES.items():
            if name not in item:
                raise BehaviourError(f"{where}.{name}", "is required")
            value = item[name]
            # bool is an int in Python: only the boolean fields take it.
            if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
                raise BehaviourError(f"{where}.{name}",
                                     f"must be {' or '.join(t.__name__ for t in types)}")
            if isinstance(value, int | float) and not isinstance(value, bool):
                try:
                    float(value)
                except OverflowError:
                    raise BehaviourError(f"{where}.{name}", "does not fit a float") from None
        try:
            out.append(Passage(
                t=float(item["t"]), node=item["node"],
                entry_heading=float(item["entry_heading"]),
                exit_heading=float(item["exit_heading"]), manoeuvre=item["manoeuvre"],
                approach_speed=float(item["approach_speed"]),
                speed_at_node=float(item["speed_at_node"]),
                decelerated=item["decelerated"], legal=item["legal"]))
        except BehaviourError as exc:
            raise BehaviourError(f"{where}.{exc.what.removeprefix('passage.')}",
                                 exc.reason) from None
    return tuple(out)


@dataclass(frozen=True)
class BehaviourHistory:
    """The target's record of passages, oldest first. Immutable: adding returns a new record.

    Attributes:
        passages: in time order (non-decreasing ``t``).
    """

    passages: tuple[Passage, ...] = ()

    def __post_init__(self) -> None:
        ts = [p.t for p in self.passages]
        for i in range(1, len(ts)):
            if ts[i] < ts[i - 1]:
                raise BehaviourError(
                    f"passages[{i}]", f"t = {ts[i]} is earlier than the previous {ts[i - 1]}"
                )

    def with_passage(self, passage: Passage) -> BehaviourHistory:
        """This record with ``passage`` appended.

        Raises:
            BehaviourError: the passage is invalid or earlier than the last one.
        """
        return BehaviourHistory((*self.passages, passage))

    @classmethod
    def seeded(cls, record: Iterable[Passage]) -> BehaviourHistory:
        """The "initial behavioural record" of paper section 6: the target's passages before
        the track starts, oldest first and contiguous with the live track (the node of the
        last one is the last intersection the target passed before it was first seen).

        Raises:
            BehaviourError: a passage is invalid or the record is out of time order.
        """
        return cls(tuple(record))


# --------------------------------------------------------------------------------------------
# Accuracies, Eq. 33-38


def traffic_rules_accuracy(
    passages: tuple[Passage, ...], *, gamma: int, restricted: NDArray[np.bool_]
) -> float:
    """Eq. 33. ``restricted`` (M,): the node has an existing exit that d_M forbids.

    Evidence first: the accuracy is 0 until the target has passed at least one intersection
    where it could have broken a rule (the paper's formula gives 1 with no passage at all; a
    passage through a node where every exit is allowed cannot show an infraction either).
    """
    if not any(restricted[p.node] for p in passages):
        return 0.0
    infractions = sum(1 for p in passages if not p.legal)
    if infractions > gamma:
        return 0.0
    return 1.0 - infractions / (infractions + 2.0)


def shortest_path_route(
    passages: tuple[Passage, ...], road_distance: Float
) -> tuple[int | None, bool]:
    """Eq. 34 over the sequence of nodes passed: the current route's origin and Cond_SP.

    The origin starts at the first node passed. Cond_SP at a passage is whether the road
    distance from the origin to the node reached exceeds that to the previous node. A shortest-
    path target drives to a sequence of destinations, so when the condition fails a new route
    has begun: the origin moves to the previous node (the farthest point of the old route,
    where the target turned towards its next destination). Cond_SP of that step stays false.

    Returns:
        (origin node or None without passages, Cond_SP at the last passage).
    """
    if not passages:
        return None, False
    origin = passages[0].node
    cond = False
    for prev, cur in itertools.pairwise(passages):
        d_prev = road_distance[origin, prev.node]
        d_cur = road_distance[origin, cur.node]
        cond = bool(np.isfinite(d_cur) and d_cur > d_prev)
        if not cond:
            origin = prev.node
    return origin, cond


def shortest_path_run(
    passages: tuple[Passage, ...], road_distance: Float, node_xy: Float, *, tol: float = 1.0,
    leg_length: Callable[[Passage, Passage], float] | None = None,
) -> tuple[int | None, int]:
    """The current shortest-route run: its origin and how many legs it has.

    A run is the longest suffix of the passages that, driven from its first node, is a
    shortest legal route: the length driven (node to node, m) equals the directed road
    distance from the origin to the node reached, within ``tol`` m. When a leg breaks that,
    a new run starts at the leg's start.

    This is stricter than Eq. 34 on purpose. Eq. 34 asks only that the distance from the
    origin grew over the last step; with the origin moved at every failure it then holds for
    about half the steps of a target that drives at random, and Eq. 35 turns that into an
    accuracy of 1 that cuts every other exit to 5 %. A run of several legs that is exactly a
    shortest route is evidence a random target rarely produces.

    ``leg_length(prev, cur)`` gives the length driven from one passage to the next, m
    (default: the straight distance between the two nodes, a straight road's length).

    Returns:
        (origin node or None without passages, legs in the current run).
    """
    if not passages:
        return None, 0
    origin = passages[0].node
    driven = 0.0
    legs = 0
    for prev, cur in itertools.pairwise(passages):
        leg = (float(np.hypot(*(node_xy[cur.node] - node_xy[prev.node])))
               if leg_length is None else leg_length(prev, cur))
        if abs(road_distance[origin, cur.node] - (driven + leg)) <= tol:
            driven += leg
            legs += 1
        elif abs(road_distance[prev.node, cur.node] - leg) <= tol:
            origin, driven, legs = prev.node, leg, 1
        else:
            origin, driven, legs = cur.node, 0.0, 0
    return origin, legs


def decelerating_accuracy(passages: tuple[Passage, ...], *, v1: float) -> float:
    """Eq. 36-37 over the passages approached above V1.

    The section's precondition (straights driven faster than the maximum turning speed V1, so
    that turning needs a deceleration) is checked passage by passage: a passage approached at
    or below V1 says nothing about decelerating before turning and is left out of every count.
    A term whose denominator is 0 is 0.
    """
    fast = [p for p in passages if p.approach_speed > v1]
    turnings = [p for p in fast if p.manoeuvre in TURNINGS]
    forward = [p for p in fast if p.manoeuvre == STRAIGHT]
    n1 = sum(p.decelerated for p in turnings) / len(turnings) if turnings else 0.0
    n2 = sum(not p.decelerated for p in forward) / len(forward) if forward else 0.0
    return 0.2 * n1 + 0.8 * n2


def high_turn_ratio_accuracy(passages: tuple[Passage, ...], *, threshold: float) -> float:
    """Eq. 38: T_r = turnings / intersections passed; A = 5/3·T_r − 2/3 when T_r ≥ threshold.

    Clipped at 0: the line crosses 0 at T_r = 0.4, which matters only for a threshold below
    the paper's 0.85. No passage, no ratio: 0.
    """
    if not passages:
        return 0.0
    ratio = sum(1 for p in passages if p.manoeuvre in TURNINGS) / len(passages)
    if ratio < threshold:
        return 0.0
    return min(1.0, max(0.0, 5.0 / 3.0 * ratio - 2.0 / 3.0))


@dataclass(frozen=True)
class RecordMeasures:
    """What of the pattern accuracies depends on the record alone (Eq. 33-38), measured once
    per record and reused for every fix until a passage is added.

    Attributes:
        traffic_rules: A of Eq. 33.
        origin_node: the shortest-path route's origin (None without passages).
        cond_sp: Cond_SP of the record (Eq. 34), before the check of the fix.
        decelerating: Eq. 36-37, before the precondition on the fix's speed.
        high_turn_ratio: A of Eq. 38.
    """

    traffic_rules: float
    origin_node: int | None
    cond_sp: bool
    decelerating: float
    high_turn_ratio: float


def record_measures(
    history: BehaviourHistory, *, city: CityMap, params: PredictionParams, target: TargetParams
) -> RecordMeasures:
    """The record's part of :func:`pattern_accuracies` (see there).

    Raises:
        BehaviourError: a passage's node is not a node of ``city``.
    """
    passages = history.passages
    roads = city.roads
    n_nodes = len(roads.intersections)
    for i, p in enumerate(passages):
        if p.node >= n_nodes:
            raise BehaviourError(f"passages[{i}].node", f"{p.node} is not one of {n_nodes} nodes")
    restricted = np.any((roads.exit_segment >= 0) & ~roads.allowed, axis=1)
    traffic = traffic_rules_accuracy(passages, gamma=params.gamma, restricted=restricted)
    if params.shortest_path_min_legs > 0:
        # Ours: Cond_SP needs a run of that many legs that is exactly a shortest route.
        origin, legs = shortest_path_run(passages, roads.road_distance, roads.node_xy,
                                         leg_length=lambda a, b: _leg_length(a, b, city))
        cond_sp = legs >= params.shortest_path_min_legs
    else:  # the paper's Eq. 34 as written
        origin, cond_sp = shortest_path_route(passages, roads.road_distance)
    decel = decelerating_accuracy(passages, v1=target.v1)
    turn_ratio = high_turn_ratio_accuracy(passages, threshold=params.turn_ratio_threshold)
    return RecordMeasures(
        traffic_rules=traffic, origin_node=origin, cond_sp=cond_sp, decelerating=decel,
        high_turn_ratio=turn_ratio,
    )


def pattern_accuracies(
    history: BehaviourHistory,
    *,
    city: CityMap,
    params: PredictionParams,
    target: TargetParams,
    velocity: ArrayLike,
    acceleration: float,
    position: ArrayLike | None = None,
    slowing_accel: float = 0.5,
    record: RecordMeasures | None = None,
) -> PatternAccuracies:
    """The accuracy A_i of each behavioural pattern (Eq. 32) for the record so far.

    Args:
        history: the target's passages.
        city: the map the passages' nodes index into.
        params: ``gamma`` (Eq. 33) and ``turn_ratio_threshold`` (Eq. 38).
        target: ``v1`` and ``v3`` (section 4.1.1).
        velocity: (2,) the track estimate's velocity now, map frame, m/s.
        acceleration: the along-track acceleration d|v|/dt now, m/s².
        position: (2,) the track estimate's position now, map frame, m. When given, the
            shortest-path check between passages applies only while the target is on the
            road it left the last intersection by (see :func:`_driving_back`).
        slowing_accel: the target is slowing down when ``acceleration < -slowing_accel``,
            m/s² (ours: 0.5; half the ~0.9 m/s² that brings v_max = 25 down to V1 = 22 over
            the 80 m between two Table 1 intersections).
        record: :func:`record_measures` of the same history, city, params and target, when
            already known (measured here when None).

    Returns:
        The accuracies, ``slowing_down`` and the shortest-path route's ``origin_node``.

    Raises:
        BehaviourError: a passage's node is not a node of ``city``.
    """
    if record is None:
        record = record_measures(history, city=city, params=params, target=target)
    passages = history.passages
    pos = None if position is None else np.asarray(position, dtype=float).reshape(2)
    v = np.asarray(velocity, dtype=float).reshape(2)
    speed = float(np.hypot(v[0], v[1]))
    slowing_down = bool(acceleration < -slowing_accel)

    cond_sp = record.cond_sp
    if cond_sp and speed >= target.v3 and _driving_back(passages[-1], pos, v, city):
        cond_sp = False
    shortest = 1.0 if cond_sp else 0.0  # Eq. 35

    # Section 4.1.2's precondition holds now only while the target drives faster than V1 or
    # is braking (at or below V1, not braking, it can turn without decelerating).
    decel = record.decelerating
    if not (speed > target.v1 or slowing_down):
        decel = 0.0

    return PatternAccuracies(
        traffic_rules=record.traffic_rules,
        shortest_path=shortest,
        decelerating=decel,
        high_turn_ratio=record.high_turn_ratio,
        slowing_down=slowing_down,
        origin_node=record.origin_node,
    )


def _leg_length(prev: Passage, cur: Passage, city: CityMap) -> float:
    """m driven from ``prev`` to ``cur``: the length of the road ``prev`` left by when it
    leads to ``cur``'s node, else (and on a straight road) the distance between the nodes."""
    roads = city.roads
    chord = float(np.hypot(*(roads.node_xy[cur.node] - roads.node_xy[prev.node])))
    slot = roads.exit_slot(prev.node, prev.exit_heading)
    seg = int(roads.exit_segment[prev.node, slot])
    if seg < 0 or not roads.segments[seg].points or roads.exit_node[prev.node, slot] != cur.node:
        return chord
    return float(roads.seg_length[seg])


def _driving_back(
    last: Passage, position: Float | None, velocity: Float, city: CityMap
) -> bool:
    """Eq. 34 between passages: on the road it left ``last`` by (within one road width of
    its centreline, room for the estimate's error; assumed when ``position`` is None), the
    target drives back towards that node (a mid-block U-turn), which brings it nearer the
    route's origin. On a polyline, "back" is against the road's direction on the piece
    nearest the estimate (its first piece without a position)."""
    roads = city.roads
    slot = roads.exit_slot(last.node, last.exit_heading)
    seg = int(roads.exit_segment[last.node, slot])
    if seg < 0:
        return False
    if roads.segments[seg].points:
        forward = roads.seg_nodes[seg, 0] == last.node  # the road leaves by its start
        q = (roads.nearest_piece(seg, float(position[0]), float(position[1]))
             if position is not None else
             int(roads.seg_first_piece[seg]) + (0 if forward else len(roads.segments[seg].points)))
        a = roads.piece_a[q]
        ab = roads.piece_b[q] - a
        if position is not None:
            u = float(np.clip((position - a) @ ab / float(ab @ ab), 0.0, 1.0))
            if float(np.hypot(*(position - a - u * ab))) > roads.seg_width[seg]:
                return False
        return float(velocity @ (ab if forward else -ab)) < 0.0
    a = roads.node_xy[last.node]
    ab = roads.node_xy[roads.exit_node[last.node, slot]] - a
    if position is not None:
        u = float(np.clip((position - a) @ ab / float(ab @ ab), 0.0, 1.0))
        if float(np.hypot(*(position - a - u * ab))) > roads.seg_width[seg]:
            return False
    return float(velocity @ ab) < 0.0


# --------------------------------------------------------------------------------------------
# Passage detection


@dataclass
class _Visit:
    """The intersection the track is in now (mutable, owned by one PassageDetector)."""

    node: int
    entry_heading: float | None  # None: the track began here, arriving from an unknown road
    approach_speed: float
    t_closest: float
    d_closest: float
    speed_closest: float  # at the closest approach, interpolated along the step
    near_speeds: list[float]  # of the samples within the intersection radius
    stopped: bool  # a sample within the exit radius, from the final approach on, below V3


def _weighted_median(values: Float, weights: Float) -> float:
    """The value below which half the weight lies (unweighted when there is no weight)."""
    if not float(weights.sum()) > 0.0:
        weights = np.ones_like(values)
    order = np.argsort(values, kind="stable")
    cum = np.cumsum(weights[order])
    k = min(int(np.searchsorted(cum, 0.5 * cum[-1])), len(values) - 1)
    return float(values[order][k])


class PassageDetector:
    """Turns the estimated track, one sample per ΔT, into :class:`Passage` records.

    The track is "at" an intersection once the straight step between two consecutive samples
    comes within ``params.intersection_radius`` of its centre (a segment/circle test, so a
    target crossing the radius between samples at 25 m/s is not missed). It leaves when a
    sample is beyond ``exit_radius`` and moving away faster than V3, or beyond twice that, or
    when the track reaches the next intersection. The hysteresis keeps a target stopped at
    the stop line, its estimate jittering across the radius, from making passages, and keeps
    an estimate that overshoots a turn from reading as going straight. If neither end of a
    step is near a node but the two ends lie on two roads meeting at one, the step passed
    that intersection (a corner cut between samples).

    Entry and exit directions are the roads, among those the node has, nearest in bearing to
    where the track was before and after; legality is d_M of the exit. A step longer than
    ``max_gap`` seconds or than V_T,max allows restarts the detector without a passage.

    Speeds are medians, because a track estimate's speed jitters (about 1.7 m/s, 1σ, for a
    constant-velocity filter on 3 m detections at 1 Hz) and a highest or lowest sample would
    read that jitter as braking:

    - ``approach_speed``: the median over the last ``approach_length`` metres driven before
      the step that reaches the intersection, weighted by distance driven (∫|v|dt), so that
      neither the braking at its end nor a stop, nor the estimate's jitter about a stopped
      target, sets the cruise speed;
    - ``speed_at_node``: the median over the samples within the intersection radius, or the
      speed at the closest approach (interpolated along the step) when the track crossed it
      between samples;
    - ``decelerated``: ``speed_at_node < (1 − deceleration_fraction) · approach_speed``, or
      the target stopped (a speed below V3, paper 4.1.1) within ``exit_radius`` on its final
      approach or in the intersection: a stop at the stop line is a deceleration whether or
      not the estimate reaches the radius.

    Args:
        city: the map.
        params: ``intersection_radius``.
        target: ``v3`` (the speed below which a target counts as stopped) and ``v_max``.
        exit_radius: m (ours: twice the intersection radius, i.e. one Table 1 road width).
        approach_length: m driven (ours: 100, a Table 1 block: braking from 25 m/s at the
            3 m/s² bound for a U-turn takes 100 m).
        deceleration_fraction: ours: 0.1. A turn from v_max = 25 m/s down to V1 = 22 m/s is a
            12 % drop; the median speeds' jitter still makes about one tracked straight
            passage in eight at 24 m/s read as decelerated.
        max_gap: longest step between samples that is traced as one move, s (ours: the
            shortest segment's length over V_T,max, 4 s on Table 1's map: in that time the
            target can have passed at most one intersection, which the step then finds).

    Ownership: a detector is mutable and belongs to one track; :meth:`update` returns the
    passage completed by the new sample, if any.
    """

    def __init__(
        self,
        city: CityMap,
        *,
        params: PredictionParams,
        target: TargetParams,
        exit_radius: float | None = None,
        approach_length: float = 100.0,
        deceleration_fraction: float = 0.1,
        max_gap: float | None = None,
    ) -> None:
        roads = city.roads
        self._roads = roads
        self._xy: Float = roads.node_xy
        self._radius = float(params.intersection_radius)
        self._exit_radius = float(exit_radius) if exit_radius is not None else 2.0 * self._radius
        if not self._exit_radius >= self._radius:
            raise BehaviourError("exit_radius", "must be >= the intersection radius")
        self._v3 = float(target.v3)
        self._v_max = float(target.v_max)
        self._approach_length = float(approach_length)
        self._decel_fraction = float(deceleration_fraction)
        if max_gap is None:
            shortest = float(roads.seg_length.min()) if len(roads.segments) else 0.0
            max_gap = shortest / float(target.v_max)
        self._max_gap = float(max_gap)
        # (M, K, 2) unit vector of each exit road's first piece, NaN where the node has none.
        far = roads.exit_node
        if roads.is_straight:
            vec = self._xy[np.maximum(far, 0)] - self._xy[:, None]
        else:
            d = np.maximum(roads.exit_directed, 0)
            seg, back = d >> 1, (d & 1) == 1
            first = roads.seg_first_piece[seg]
            last = first + np.array([len(s.points) for s in roads.segments],
                                    dtype=np.int64)[seg]
            q = np.where(back, last, first)
            vec = np.where(back[..., None], -1.0, 1.0) * (roads.piece_b[q] - roads.piece_a[q])
        vec = np.where((far >= 0)[..., None], vec, np.nan)
        self._bearing: Float = roads.exit_bearing
        norm = np.linalg.norm(vec, axis=-1, keepdims=True)
        self._exit_unit: Float = vec / np.where(norm > 0, norm, np.nan)
        self._last: tuple[float, Float, float] | None = None  # t, position, speed
        self._visit: _Visit | None = None
        # The last approach_length metres (and one sample more): distance driven so far, m;
        # speed, m/s; position (2,), m.
        self._recent: deque[tuple[float, float, Float]] = deque()
        self._length = 0.0
        self._pending: deque[Passage] = deque()

    # Public --------------------------------------------------------------------------------
    def update(self, t: float, position: ArrayLike, velocity: ArrayLike) -> Passage | None:
        """Feed one track sample; return the passage it completes, if any.

        Args:
            t: s, increasing from call to call.
            position: (2,) map frame, m.
            velocity: (2,) map frame, m/s.

        Returns:
            The oldest passage not yet returned. A step that completes two (a step across a
            segment shorter than itself) returns the second on the next call.

        Raises:
            BehaviourError: ``t`` does not increase, or a value is not finite.
        """
        p1 = np.asarray(position, dtype=float).reshape(2)
        v1 = np.asarray(velocity, dtype=float).reshape(2)
        if not (math.isfinite(t) and math.isfinite(p1[0]) and math.isfinite(p1[1])
                and math.isfinite(v1[0]) and math.isfinite(v1[1])):
            raise BehaviourError("track sample", f"t, position, velocity must be finite at t={t}")
        speed1 = float(np.hypot(v1[0], v1[1]))
        if self._last is None:
            self._restart(t, p1, v1, speed1)
            return self._pop()
        t0, p0, speed0 = self._last
        if t <= t0:
            raise BehaviourError("track sample", f"t = {t} does not follow t = {t0}")
        step = float(np.hypot(*(p1 - p0)))
        if t - t0 > self._max_gap or step > self._v_max * (t - t0) + 2.0 * self._radius:
            self._restart(t, p1, v1, speed1)
            return self._pop()
        self._step(t0, p0, speed0, t, p1, v1, speed1)
        self._length += 0.5 * (speed0 + speed1) * (t - t0)
        self._remember(speed1, p1)
        self._last = (t, p1, speed1)
        return self._pop()

    # Internals -----------------------------------------------------------------------------
    def _pop(self) -> Passage | None:
        return self._pending.popleft() if self._pending else None

    def _restart(self, t: float, p: Float, v: Float, speed: float) -> None:
        """Begin a new track piece at (t, p) with no known past."""
        self._visit = None
        self._length = 0.0
        self._recent.clear()
        self._remember(speed, p)
        d = np.hypot(*(self._xy - p).T)
        n = int(np.argmin(d)) if len(d) else -1
        if n >= 0 and d[n] <= self._radius:
            # Started inside an intersection: the road it came by is behind its velocity.
            # Unknown when it is (nearly) stopped or no road lies within 45° behind it.
            entry = None
            if speed >= self._v3:
                back = self._road_towards(n, -v)
                if float(self._exit_unit[n, back] @ (-v / speed)) >= math.sqrt(0.5):
                    entry = self._arrival_heading(n, back)
            self._visit = _Visit(
                n, entry, speed, t, float(d[n]), speed, [speed], speed < self._v3
            )
        self._last = (t, p, speed)

    def _road_towards(self, node: int, direction: Float) -> int:
        """Exit slot of the node's road nearest in bearing to ``direction``."""
        norm = float(np.hypot(direction[0], direction[1]))
        cos = self._exit_unit[node] @ (direction / norm if norm > 0 else direction)
        if np.all(np.isnan(cos)):
            return 0
        return int(np.nanargmax(cos))

    def _arrival_heading(self, node: int, slot: int) -> float:
        """Heading of a target arriving at ``node`` by the road of exit ``slot``, degrees."""
        return (float(self._bearing[node, slot]) + 180.0) % 360.0

    def _remember(self, speed: float, position: Float) -> None:
        """Keep the samples of the last ``approach_length`` metres driven (and one more)."""
        self._recent.append((self._length, speed, position))
        while len(self._recent) > 1 and self._recent[1][0] < self._length - self._approach_length:
            self._recent.popleft()
        visit = self._visit
        if visit is not None:
            d = float(np.hypot(*(position - self._xy[visit.node])))
            if d <= self._radius:
                visit.near_speeds.append(speed)
            visit.stopped |= d <= self._exit_radius and speed < self._v3

    def _enter(self, node: int, entry: float, t: float, d: float, speed: float) -> None:
        """Open a visit: the approach speed, and whether the final approach stopped."""
        start = self._length - self._approach_length
        window = [(length, s) for length, s, _ in self._recent if length >= start]
        lengths = np.array([length for length, _ in window])
        weights = np.diff(lengths, prepend=lengths[0])
        approach = _weighted_median(np.array([s for _, s in window]), weights)
        stopped = False
        for _, s, p in reversed(self._recent):
            if float(np.hypot(*(p - self._xy[node]))) > self._exit_radius:
                break
            stopped |= s < self._v3
        self._visit = _Visit(node, entry, approach, t, d, speed, [], stopped)

    def _step(
        self, t0: float, p0: Float, speed0: float, t1: float, p1: Float, v1: Float, speed1: float
    ) -> None:
        xy = self._xy
        ab = p1 - p0
        denom = float(ab @ ab)
        # np.clip(., 0, 1) without its dispatch (the same values, up to the sign of a zero).
        s = (np.minimum(np.maximum(((xy - p0) @ ab) / denom, 0.0), 1.0) if denom > 0
             else np.zeros(len(xy)))
        closest = p0 + s[:, None] * ab
        dist = np.hypot(*(xy - closest).T)
        touched = np.flatnonzero(dist <= self._radius)
        if len(touched) == 0 and self._visit is None:
            touched = self._corner_cut(p0, p1)
        for n in touched[np.argsort(s[touched], kind="stable")] if len(touched) else ():
            node = int(n)
            t_n = t0 + float(s[n]) * (t1 - t0)
            speed_n = speed0 + float(s[n]) * (speed1 - speed0)
            visit = self._visit
            if visit is not None and visit.node == node:
                if dist[n] < visit.d_closest:
                    visit.t_closest, visit.d_closest = t_n, float(dist[n])
                    visit.speed_closest = speed_n
                continue
            if visit is not None:  # reached the next intersection before leaving this one
                self._finish(visit, self._road_towards(visit.node, closest[n] - xy[visit.node]))
            entry = self._arrival_heading(node, self._road_towards(node, p0 - xy[node]))
            self._enter(node, entry, t_n, float(dist[n]), speed_n)
        visit = self._visit
        if visit is None:
            return
        rel = p1 - xy[visit.node]
        d1 = float(np.hypot(rel[0], rel[1]))
        radial = float(v1 @ rel) / d1 if d1 > 0 else 0.0
        if d1 > self._exit_radius and (radial > self._v3 or d1 > 2.0 * self._exit_radius):
            self._finish(visit, self._road_towards(visit.node, rel))

    def _corner_cut(self, p0: Float, p1: Float) -> NDArray[np.int64]:
        """The node shared by the roads nearest to p0 and to p1, when those differ."""
        roads = self._roads
        if not roads.segments:
            return np.zeros(0, dtype=np.int64)
        segs = np.argmin(roads.point_to_segment_distance(np.stack([p0, p1])), axis=1)
        if segs[0] == segs[1]:
            return np.zeros(0, dtype=np.int64)
        shared = np.intersect1d(roads.seg_nodes[segs[0]], roads.seg_nodes[segs[1]])
        return np.asarray(shared[:1], dtype=np.int64)

    def _finish(self, visit: _Visit, exit_slot: int) -> None:
        self._visit = None
        if visit.entry_heading is None:
            return
        exit_heading = float(self._bearing[visit.node, exit_slot])
        at_node = float(np.median(visit.near_speeds)) if visit.near_speeds else (
            visit.speed_closest
        )
        self._pending.append(
            Passage(
                t=visit.t_closest,
                node=visit.node,
                entry_heading=visit.entry_heading,
                exit_heading=exit_heading,
                manoeuvre=manoeuvre_of(visit.entry_heading, exit_heading),
                approach_speed=visit.approach_speed,
                speed_at_node=at_node,
                decelerated=visit.stopped
                or at_node < (1.0 - self._decel_fraction) * visit.approach_speed,
                legal=bool(self._roads.allowed[visit.node, exit_slot]),
            )
        )
