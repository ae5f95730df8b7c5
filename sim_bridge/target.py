"""Ground-target behaviour simulators: the truth of paper section 6's five scenario sets.

The target is the paper's point mass (section 3.4, Eq. 11-12) driving on road centrelines,
segment by segment, under the dynamic constraints of section 3.4 and 4.1.1 (V1, V2, V3,
R_min^T; values from Table 1) plus a top speed and bounded acceleration. At each intersection
it takes one of the manoeuvres of Eq. 21-22 that exists there and that it can still brake for;
which one depends on its behaviour set (section 6; the patterns of section 4.1.2):

=================  ==========================================================================
``random``         uniform among the feasible manoeuvres, varying speed
``traffic_rules``  as ``random``, but only exits that d_M allows (never against a one-way)
``shortest_path``  shortest legal routes to a sequence of random destinations
``high_turn_ratio`` turns left or right at 90 % or more of the intersections
``decelerating``   cruises above V1; slows below V1 before every turn, never before a straight
=================  ==========================================================================

Model (docs/target-behaviours.md gives the reasons):

* A manoeuvre happens at the intersection centre: the velocity rotates there, as in the
  paper's Algorithm 2, and the position never leaves the centrelines. What makes it honest is
  the speed at the node: at most ``min(V1, sqrt(a_lat·R_min^T))`` for a turn and
  ``min(V2, sqrt(a_lat·R_min^T))`` for a U-turn, less a margin.
* Speed follows a per-block cruise speed at ±3 m/s², under a braking envelope: for every
  constraint ahead (an intersection's cap, a planned stop) ``v² <= cap² + 2·a_dec·distance``.
  The target commits to a manoeuvre ``decision_distance`` before the intersection, choosing
  among those whose cap it can still brake to; that is the paper's "dynamically feasible".
* The motion is piecewise constant acceleration, integrated exactly on a fixed time grid
  (``integration_step``) with events (intersections, stops, U-turns) at their exact times.
  The trajectory therefore does not depend on the ``dt`` passed to :meth:`step`: querying
  ``step(1.0)`` or fifty ``step(0.02)`` lands on the same trajectory, and the same seed with
  the same ``dt`` sequence gives the same floats bit for bit.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np
from scipy.sparse.csgraph import dijkstra

from gcs.target_dynamics import TargetDynamics
from planner.behaviour import STRAIGHT, TURNINGS, UTURN, Passage
from planner.citymap import CityMap
from planner.errors import ConfigError
from planner.patterns import BEHAVIOURS

from ._target_legs import LegTable, safe_speeds

__all__ = [
    "BEHAVIOURS",
    "MidblockUTurn",
    "TargetDynamics",
    "TargetSimulator",
    "TargetState",
    "UnknownBehaviourError",
    "initial_behavioural_record",
]


DEFAULT_DYNAMICS = TargetDynamics()  # scenario.target's defaults (frozen, so shareable)
_EPS_T = 1e-9  # s: two times closer than this are the same instant
_STOP_TOLERANCE = 1e-3  # m: at rest this close to a planned stop point is "there"


class UnknownBehaviourError(ConfigError):
    """A behaviour key that is not one of :data:`BEHAVIOURS`."""

    def __init__(self, key: str) -> None:
        super().__init__(
            "target.behaviour", f"unknown behaviour {key!r}; valid: {', '.join(BEHAVIOURS)}"
        )
        self.key = key
        self.valid = BEHAVIOURS


def _check_behaviour(behaviour: str) -> None:
    if behaviour not in BEHAVIOURS:
        raise UnknownBehaviourError(behaviour)


@dataclass(frozen=True)
class TargetState:
    """The target's state x_T (Eq. 11) at time ``t``: map frame, m and m/s."""

    t: float
    x: float
    y: float
    vx: float
    vy: float

    @property
    def speed(self) -> float:
        """|v_T|, m/s."""
        return math.hypot(self.vx, self.vy)

    @property
    def heading(self) -> float:
        """ψ, rad in [0, 2π), from north clockwise; 0 when the target is at rest."""
        return math.atan2(self.vx, self.vy) % (2.0 * math.pi)


@dataclass(frozen=True)
class MidblockUTurn:
    """A U-turn between intersections (``random`` only; Eq. 24's off-intersection case).

    Attributes:
        t: s. segment: segment index. x, y: map frame, m. speed: m/s.
    """

    t: float
    segment: int
    x: float
    y: float
    speed: float


_T = TypeVar("_T", Passage, MidblockUTurn)

# One stretch of constant acceleration on one leg: the unit the trajectory is made of.
# (t_start, duration, leg, s0, v0, a, odometer0)
_Piece = tuple[float, float, int, float, float, float, float]

_NODE, _DECIDE, _UTURN_POINT, _REST, _VERTEX = 1, 2, 3, 4, 5


class TargetSimulator:
    """A ground target driving one behaviour set on a city's roads, stepped in time.

    Args:
        city: the map; the target drives its road centrelines.
        behaviour: one of :data:`BEHAVIOURS`.
        rng: the only source of randomness; consumed as the target drives.
        dynamics: limits and behaviour parameters.
        start_node: intersection row index the target starts at; ``None`` draws one.
        t0: time of the initial state, s.

    Raises:
        UnknownBehaviourError: ``behaviour`` is not a key of :data:`BEHAVIOURS`.
        ConfigError: ``start_node`` is out of range or has no exit, or ``t0`` is not finite.

    The target starts at ``start_node`` already moving along one of its exits at its cruise
    speed (capped so that it can brake for what lies ahead): section 6 begins with a target
    detected on the move.
    """

    def __init__(
        self,
        city: CityMap,
        behaviour: str,
        rng: np.random.Generator,
        *,
        dynamics: TargetDynamics = DEFAULT_DYNAMICS,
        start_node: int | None = None,
        t0: float = 0.0,
    ) -> None:
        _check_behaviour(behaviour)
        if not math.isfinite(t0):
            raise ConfigError("target.t0", f"must be a finite number, not {t0!r}")
        self.city = city
        self.behaviour = behaviour
        self.dynamics = dynamics
        self._rng = rng
        legs = LegTable.of(city, lateral_accel=dynamics.lateral_accel_max)
        self._legs = legs
        obey = behaviour in ("traffic_rules", "shortest_path")
        self._permitted = legs.permitted(obey_oneway=obey)
        self._caps = dynamics.manoeuvre_caps
        self._safe_entry, self._best = safe_speeds(
            legs, self._permitted, self._caps,
            decel=dynamics.decel_max, v_max=dynamics.v_max,
        )  # fmt: skip
        self._brake_max = dynamics.v_max**2 / (2.0 * dynamics.decel_max)
        # Shortest-path targets keep their route planned this far ahead of the current block's
        # end, so that every manoeuvre on it is decided well beyond braking distance.
        self._route_horizon = self._brake_max + dynamics.decision_distance
        self._h = dynamics.integration_step
        self._t0 = float(t0)
        self._t = float(t0)
        self._t_carry = 0.0  # Kahan compensation: many small dt sum to the exact total
        self._k = 0  # grid substeps integrated

        self._leg = -1
        self._s = 0.0  # m along the current leg
        self._v = 0.0  # m/s
        self._odo = 0.0  # m driven
        self._last_manoeuvre = 0.0  # odometer at the last intersection or U-turn, m
        self._v_des = 0.0  # cruise speed, m/s
        self._plan: deque[int] = deque()  # exits decided at the nodes ahead, in order
        self._plan_length = 0.0  # m from the current leg's end to the plan's end
        self._plan_end = -1  # node the plan ends at
        self._stop_at: float | None = None  # s of a planned stop on this leg
        self._stop_duration = 0.0
        self._stopped_until: float | None = None
        self._uturn_at: float | None = None  # s of a planned mid-block U-turn on this leg
        self._constraints: list[tuple[float, float]] | None = None  # (s of point, cap)
        self._n_decided = 0
        self._n_decided_turns = 0
        self._passages: list[Passage] = []
        self._uturns: list[MidblockUTurn] = []
        self._destinations: list[int] = []
        self._samples: deque[tuple[float, float]] = deque()  # (odometer, speed)

        start = self._pick_start(start_node)
        if behaviour == "shortest_path":
            self._plan_end = start
            self._append_route(self._next_destination(start))
            exit_dir = self._pop_exit(start)
        else:
            options = self._permitted[start]
            exit_dir = options[int(rng.integers(len(options)))]
        self._leg = start * legs.width + exit_dir
        self._enter_leg(initial=True)
        self._samples.append((0.0, self._v))
        self._pieces: list[_Piece] = [(self._t0, 0.0, self._leg, 0.0, self._v, 0.0, 0.0)]
        self._state = self._state_at(self._t)

    # -- public surface -------------------------------------------------------------------

    @property
    def state(self) -> TargetState:
        """The state at the current time."""
        return self._state

    @property
    def t(self) -> float:
        """Current time, s."""
        return self._t

    @property
    def passages(self) -> list[Passage]:
        """Intersections passed up to now, oldest first (truth)."""
        return self._visible(self._passages)

    @property
    def midblock_uturns(self) -> list[MidblockUTurn]:
        """U-turns made between intersections up to now, oldest first (``random`` only)."""
        return self._visible(self._uturns)

    @property
    def destinations(self) -> tuple[int, ...]:
        """``shortest_path``: the destinations drawn so far, in order (the last ones lie
        ahead: the route is planned beyond braking distance). Empty for other behaviours."""
        return tuple(self._destinations)

    @property
    def odometer(self) -> float:
        """Distance driven along the roads since the start, m."""
        _, _, _, odo = self._evaluate(self._t)
        return odo

    def step(self, dt: float) -> TargetState:
        """Advance the target by ``dt`` seconds and return its new state.

        Raises:
            ValueError: ``dt`` is negative or not finite.
        """
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt must be a finite number >= 0, not {dt!r}")
        y = dt - self._t_carry
        t = self._t + y
        self._t_carry = (t - self._t) - y
        self._t = t
        while self._t0 + self._k * self._h < self._t - _EPS_T:
            self._integrate_substep()
        self._state = self._state_at(self._t)
        return self._state

    # -- evaluation -----------------------------------------------------------------------

    def _visible(self, items: list[_T]) -> list[_T]:
        n = len(items)
        while n and items[n - 1].t > self._t + _EPS_T:
            n -= 1
        return items[:n]

    def _evaluate(self, t: float) -> tuple[int, float, float, float]:
        """(leg, s, v, odometer) at time t within the last integrated substep."""
        piece = self._pieces[0]
        for p in reversed(self._pieces):
            if p[0] <= t + _EPS_T:
                piece = p
                break
        t_start, dur, leg, s0, v0, a, odo0 = piece
        tau = min(max(t - t_start, 0.0), dur)
        if t >= t_start + dur - _EPS_T:
            tau = dur
        ds = v0 * tau + 0.5 * a * tau * tau
        return leg, s0 + ds, max(v0 + a * tau, 0.0), odo0 + ds

    def _state_at(self, t: float) -> TargetState:
        leg, s, v, _ = self._evaluate(t)
        lg = self._legs
        if lg.pieces[leg] is None:
            ux, uy = lg.ux[leg], lg.uy[leg]
            return TargetState(t, lg.x0[leg] + s * ux, lg.y0[leg] + s * uy, v * ux, v * uy)
        x, y, ux, uy = lg.at(leg, s)
        return TargetState(t, x, y, v * ux, v * uy)

    # -- set-up and planning --------------------------------------------------------------

    def _pick_start(self, start_node: int | None) -> int:
        m = self._legs.n_nodes
        if start_node is None:
            candidates = [n for n in range(m) if self._permitted[n]]
            if not candidates:
                raise ConfigError("target.start_node", "the map has no road to drive on")
            return candidates[int(self._rng.integers(len(candidates)))]
        if not 0 <= start_node < m:
            raise ConfigError("target.start_node", f"{start_node} is not in [0, {m})")
        if not self._permitted[start_node]:
            raise ConfigError("target.start_node", f"intersection {start_node} has no exit")
        return int(start_node)

    def _draw_cruise(self) -> float:
        dyn = self.dynamics
        lo, hi = (
            dyn.fast_cruise_speed_range
            if self.behaviour == "decelerating"
            else dyn.cruise_speed_range
        )
        return float(self._rng.uniform(lo, hi))

    def _next_destination(self, frm: int) -> int:
        """A random destination reachable from ``frm`` by legal roads."""
        dist = self.city.roads.road_distance[frm]
        candidates = np.flatnonzero(np.isfinite(dist) & (np.arange(len(dist)) != frm))
        if len(candidates) == 0:
            raise ConfigError("target.start_node", f"no intersection reachable from {frm}")
        return int(candidates[int(self._rng.integers(len(candidates)))])

    def _append_route(self, destination: int) -> None:
        route = self.city.roads.shortest_route(self._plan_end, destination)
        for here, there in itertools.pairwise(route):
            self._push_exit(here, self._legs.direction_to(here, there))
        self._destinations.append(destination)

    def _push_exit(self, node: int, exit_dir: int) -> None:
        leg = node * self._legs.width + exit_dir
        self._plan.append(exit_dir)
        self._plan_length += self._legs.length[leg]
        self._plan_end = self._legs.to[leg]
        self._constraints = None

    def _pop_exit(self, node: int) -> int:
        exit_dir = self._plan.popleft()
        self._plan_length -= self._legs.length[node * self._legs.width + exit_dir]
        if not self._plan:
            self._plan_length = 0.0
        return exit_dir

    def _enter_leg(self, *, initial: bool = False) -> None:
        """Start a block: a new cruise speed, route extension, and maybe a stop or U-turn."""
        self._s = 0.0
        self._stop_at = self._uturn_at = None
        self._constraints = None
        if initial or self.behaviour != "decelerating":
            # ``decelerating`` keeps the cruise speed it starts with: a change of cruise speed
            # near an intersection would read as slowing down before a straight.
            self._v_des = self._draw_cruise()
        if self.behaviour == "shortest_path":
            while self._plan_length < self._route_horizon:
                self._append_route(self._next_destination(self._plan_end))
        if initial:
            self._v = min(self._v_des, self._envelope_speed())
        self._plan_block_events()
        self._constraints = None

    def _plan_block_events(self) -> None:
        """Maybe a stop (every behaviour but ``decelerating``: a stop and the re-acceleration
        after it would read as slowing before a straight), else maybe a mid-block U-turn
        (``random`` only, and only when already slow enough for one)."""
        dyn, rng = self.dynamics, self._rng
        length = self._legs.length[self._leg]
        if self.behaviour != "decelerating" and dyn.stop_probability > 0.0:
            # Far enough in to brake from the entry speed; clear of both intersections.
            lo = max(dyn.stop_clearance, self._v * self._v / (2.0 * dyn.decel_max))
            hi = length - dyn.stop_clearance
            if hi > lo and rng.random() < dyn.stop_probability:
                self._stop_at = float(rng.uniform(lo, hi))
                self._stop_duration = float(rng.uniform(*dyn.stop_duration_range))
                return
        if self.behaviour == "random" and dyn.midblock_uturn_probability > 0.0:
            cap = self._caps[UTURN]
            # Before the decision point, so that the next intersection is still undecided.
            hi = length - max(dyn.decision_distance, dyn.stop_clearance)
            if (
                self._v <= cap
                and self._v_des <= cap
                and hi > dyn.stop_clearance
                and rng.random() < dyn.midblock_uturn_probability
            ):
                self._uturn_at = float(rng.uniform(dyn.stop_clearance, hi))

    def _effective_cap(self, node: int, arrive: int, exit_dir: int) -> float:
        """Speed cap at ``node``, reached by leg ``arrive``, for taking exit ``exit_dir``,
        including what lies beyond it."""
        return min(
            self._caps[self._legs.turn[arrive][exit_dir]],
            self._safe_entry[node * self._legs.width + exit_dir],
        )

    def _build_constraints(self) -> list[tuple[float, float]]:
        """(s of point on the current leg's axis, speed cap there), nearest first."""
        legs, leg = self._legs, self._leg
        cons: list[tuple[float, float]] = []
        if self._stop_at is not None:
            cons.append((self._stop_at, 0.0))
        # The curves of this leg still ahead (before a planned U-turn), lateral
        # acceleration bound; the vertex reached is an event that rebuilds the list.
        end = self._uturn_at if self._uturn_at is not None else math.inf
        cons.extend((s_j, cap) for s_j, cap in legs.curves[leg] if self._s + 1e-9 < s_j < end)
        if self._uturn_at is not None:
            # After the U-turn the leg's start node lies s_u ahead, reached by the reverse leg.
            s_u = self._uturn_at
            beyond = self._best[legs.reverse[leg]]
            c = min(self._caps[UTURN], math.sqrt(beyond**2 + 2.0 * self.dynamics.decel_max * s_u))
            cons.append((s_u, c))
            return cons
        dist = legs.length[leg]
        node, arrive = legs.to[leg], leg
        limit = dist + self._brake_max
        for exit_dir in self._plan:
            cons.append((dist, self._effective_cap(node, arrive, exit_dir)))
            nxt = node * legs.width + exit_dir
            cons.extend((dist + s_j, cap) for s_j, cap in legs.curves[nxt])
            dist += legs.length[nxt]
            node, arrive = legs.to[nxt], nxt
            if dist > limit:
                return cons
        cons.append((dist, self._best[arrive]))
        return cons

    def _constraint_list(self) -> list[tuple[float, float]]:
        if self._constraints is None:
            self._constraints = self._build_constraints()
        return self._constraints

    def _envelope_speed(self) -> float:
        """The highest speed from which every constraint ahead can still be met, m/s."""
        two_a = 2.0 * self.dynamics.decel_max
        v = self.dynamics.v_max
        for point, cap in self._constraint_list():
            v = min(v, math.sqrt(cap * cap + two_a * max(point - self._s, 0.0)))
        return v

    def _decision_pending(self) -> bool:
        return self.behaviour != "shortest_path" and not self._plan and self._uturn_at is None

    def _decide(self) -> None:
        """Commit to the manoeuvre at the end of the current leg (section 6's behaviours)."""
        legs, dyn, rng = self._legs, self.dynamics, self._rng
        node, arrive = legs.to[self._leg], self._leg
        turn = legs.turn[arrive]
        dist = legs.length[self._leg] - self._s
        v = self._v
        options = self._permitted[node]
        reach = v * v - 2.0 * dyn.decel_max * dist  # cap² needed to brake for it in time
        feasible = [e for e in options if self._effective_cap(node, arrive, e) ** 2 >= reach - 1e-9]
        if not feasible:  # only by rounding: the envelope keeps the best option feasible
            feasible = [max(options, key=lambda e: self._effective_cap(node, arrive, e))]
        pool = feasible
        if self.behaviour == "high_turn_ratio":
            turns = [e for e in feasible if turn[e] in TURNINGS]
            others = [e for e in feasible if turn[e] not in TURNINGS]
            if turns and others:
                may_go_on = self._n_decided_turns / (self._n_decided + 1) >= dyn.min_turn_ratio
                go_on = may_go_on and rng.random() >= dyn.turn_probability
                pool = others if go_on else turns
        elif self.behaviour == "decelerating":
            onward = [e for e in feasible if turn[e] == STRAIGHT]
            others = [e for e in feasible if turn[e] != STRAIGHT]
            # Go on only where it need not brake for what lies beyond (a short dead end, on
            # a hand-made map): it never slows down before a straight.
            cruise = max(v, self._v_des)
            if others and not any(self._effective_cap(node, arrive, e) >= cruise for e in onward):
                pool = others
        exit_dir = pool[int(rng.integers(len(pool)))] if len(pool) > 1 else pool[0]
        self._n_decided += 1
        self._n_decided_turns += turn[exit_dir] in TURNINGS
        self._push_exit(node, exit_dir)

    def _fastest_since(self, start: float) -> float:
        """Highest speed since odometer ``start`` up to now, m/s."""
        fastest = -math.inf
        later: tuple[float, float] | None = None
        for odo, v in reversed(self._samples):
            if odo < start:
                if later is not None:  # v² is linear in distance under constant acceleration
                    o1, v1 = later
                    f = (start - odo) / (o1 - odo)
                    fastest = max(fastest, math.sqrt(max(v * v + (v1 * v1 - v * v) * f, 0.0)))
                break
            fastest = max(fastest, v)
            later = (odo, v)
        return fastest

    # -- integration ----------------------------------------------------------------------

    def _integrate_substep(self) -> None:
        """Integrate one grid substep, event by event."""
        h = self._h
        t = self._t0 + self._k * h
        t_end = self._t0 + (self._k + 1) * h
        pieces: list[_Piece] = []
        for _ in range(10_000):
            if t_end - t <= _EPS_T:
                break
            if self._stopped_until is not None:
                if self._stopped_until > t + _EPS_T:
                    pieces.append((t, t_end - t, self._leg, self._s, 0.0, 0.0, self._odo))
                    break
                self._stopped_until = None
                self._v_des = self._draw_cruise()
            t += self._piece(t, t_end - t, pieces)
        else:  # pragma: no cover - every event moves the target or consumes itself
            raise RuntimeError(f"target simulation made no progress at t = {t}")
        if not pieces:
            pieces.append((t_end, 0.0, self._leg, self._s, self._v, 0.0, self._odo))
        self._pieces = pieces
        self._k += 1
        keep = self._odo - self.dynamics.approach_window
        samples = self._samples
        while len(samples) > 2 and samples[1][0] < keep:
            samples.popleft()

    def _choose_accel(self, rem: float) -> float:
        """The acceleration for the next ``rem`` seconds: towards the cruise speed, and no
        faster than every constraint ahead allows (max braking always satisfies them)."""
        # The hot path of the target (every substep): min()/max() are written as the
        # comparisons the builtins make (the first argument kept on ties), the same floats.
        dyn = self.dynamics
        v, s, dec = self._v, self._s, dyn.decel_max
        a = (self._v_des - v) / rem  # min(towards cruise, accel_max, towards v_max)
        if dyn.accel_max < a:
            a = dyn.accel_max
        top = (dyn.v_max - v) / rem
        if top < a:
            a = top
        if -dec > a:
            a = -dec
        # Constraint (point, cap): after rem at acceleration a, v'² <= cap² + 2·dec·(d - Δs);
        # that is alpha·a² + beta·a + gamma <= 0 and holds at a = -dec.
        alpha = rem * rem
        beta = 2.0 * v * rem + dec * alpha
        for point, cap in self._constraint_list():
            gamma = v * v - cap * cap - 2.0 * dec * (point - s) + 2.0 * dec * v * rem
            if (alpha * a + beta) * a + gamma > 0.0:
                disc = beta * beta - 4.0 * alpha * gamma
                if disc < 0.0:
                    disc = 0.0
                root = -2.0 * gamma / (beta + math.sqrt(disc))  # the upper root
                if root < a:
                    a = root
        if -dec > a:
            a = -dec
        if v + a * rem < 0.0:
            a = -dec  # it comes to rest within rem: brake fully, the safe side
        return a

    def _piece(self, t: float, rem: float, pieces: list[_Piece]) -> float:
        """Drive at constant acceleration until the next event or ``rem``; return the time."""
        dyn, legs = self.dynamics, self._legs
        pending = self._decision_pending()
        if pending and legs.length[self._leg] - self._s <= dyn.decision_distance + 1e-9:
            self._decide()
            pending = self._decision_pending()
        a = self._choose_accel(rem)  # changes neither the plan nor a planned U-turn
        v, s = self._v, self._s
        if v <= 0.0 and a <= 0.0:
            pieces.append((t, rem, self._leg, s, 0.0, 0.0, self._odo))
            self._v = 0.0
            self._maybe_begin_stop(t + rem)
            return rem

        length = legs.length[self._leg]
        point, kind = (
            (self._uturn_at, _UTURN_POINT) if self._uturn_at is not None else (length, _NODE)
        )
        if pending and length - dyn.decision_distance > s:
            point, kind = min((point, kind), (length - dyn.decision_distance, _DECIDE))
        if legs.curves[self._leg]:
            vertex = legs.next_vertex(self._leg, s)
            if vertex is not None and vertex < point:
                point, kind = vertex, _VERTEX
        tau, event = rem, 0
        if a < 0.0 and v + a * rem <= 0.0:
            tau, event = v / -a, _REST
        delta = point - s
        disc = v * v + 2.0 * a * delta
        if delta <= 0.0:
            tau_hit = 0.0
        elif disc >= 0.0 and v + math.sqrt(disc) > 0.0:
            tau_hit = 2.0 * delta / (v + math.sqrt(disc))
        else:
            tau_hit = math.inf
        if tau_hit <= tau:
            tau, event = tau_hit, kind

        pieces.append((t, tau, self._leg, s, v, a, self._odo))
        ds = v * tau + 0.5 * a * tau * tau
        if event in (_NODE, _UTURN_POINT, _DECIDE, _VERTEX):
            ds = point - s
        self._s = s + ds
        self._odo += ds
        v_end = v + a * tau
        self._v = 0.0 if event == _REST else (v_end if v_end >= 0.0 else 0.0)  # max(., 0.0)
        self._samples.append((self._odo, self._v))
        t_event = t + tau
        if event == _NODE:
            self._cross_node(t_event)
        elif event == _UTURN_POINT:
            self._midblock_uturn(t_event)
        elif event == _REST:
            self._maybe_begin_stop(t_event)
        elif event == _VERTEX:
            self._constraints = None  # the curve is behind
        return tau

    def _maybe_begin_stop(self, t: float) -> None:
        if self._stop_at is not None and abs(self._s - self._stop_at) <= _STOP_TOLERANCE:
            self._stopped_until = t + self._stop_duration
            self._stop_at = None
            self._constraints = None

    def _cross_node(self, t: float) -> None:
        legs, dyn = self._legs, self.dynamics
        node, arrive = legs.to[self._leg], self._leg
        exit_dir = self._pop_exit(node)
        leg = node * legs.width + exit_dir
        # The approach is the road leading here: the window stops at the previous manoeuvre.
        approach = self._fastest_since(max(self._odo - dyn.approach_window, self._last_manoeuvre))
        v = self._v
        self._passages.append(
            # The truth of a passage is the planner's Passage: its approach_speed is the
            # highest over the last approach_window m (not before the previous manoeuvre),
            # and decelerated means a drop of deceleration_threshold m/s by the node.
            Passage(
                t=float(t),
                node=int(node),
                entry_heading=legs.arrive_bearing[arrive],
                exit_heading=legs.bearing[leg],
                manoeuvre=legs.turn[arrive][exit_dir],
                approach_speed=float(approach),
                speed_at_node=float(v),
                decelerated=bool(approach - v >= dyn.deceleration_threshold),
                legal=bool(legs.legal[leg]),
            )
        )
        self._leg = leg
        self._last_manoeuvre = self._odo
        self._enter_leg()

    def _midblock_uturn(self, t: float) -> None:
        legs = self._legs
        leg = self._leg
        x, y, _, _ = legs.at(leg, self._s)
        self._uturns.append(MidblockUTurn(t, legs.seg[leg], x, y, self._v))
        self._last_manoeuvre = self._odo
        s_back = legs.length[leg] - self._s
        self._leg = legs.reverse[leg]
        self._uturn_at = None
        self._constraints = None
        self._s = s_back


class _RecordDrive(TargetSimulator):
    """A ``shortest_path`` drive whose first destination is given."""

    def __init__(
        self,
        city: CityMap,
        rng: np.random.Generator,
        *,
        dynamics: TargetDynamics,
        start_node: int,
        first_destination: int,
    ) -> None:
        self._first_destination: int | None = first_destination
        super().__init__(city, "shortest_path", rng, dynamics=dynamics, start_node=start_node)

    def _next_destination(self, frm: int) -> int:
        if self._first_destination is not None:
            destination, self._first_destination = self._first_destination, None
            return destination
        return super()._next_destination(frm)


def _far_pair(city: CityMap, hops: int, rng: np.random.Generator) -> tuple[int, int]:
    """A random (origin, destination) whose shortest legal route has at least ``hops`` legs."""
    graph = city.roads.directed_graph()
    m = len(city.roads.intersections)
    for origin in rng.permutation(m):
        _, pred = dijkstra(graph, directed=True, indices=int(origin), return_predecessors=True)
        count = [-1] * m
        count[int(origin)] = 0
        for node in range(m):
            chain, up = [], node
            while count[up] < 0 and pred[up] >= 0:
                chain.append(up)
                up = int(pred[up])
            if count[up] >= 0:  # else unreachable: leave the chain at -1
                for k, c in enumerate(reversed(chain), start=1):
                    count[c] = count[up] + k
        far = [node for node in range(m) if count[node] >= hops]
        if far:
            return int(origin), far[int(rng.integers(len(far)))]
    raise ConfigError(
        "target.record_length", f"no shortest route on this map passes {hops} intersections"
    )


def initial_behavioural_record(
    city: CityMap,
    behaviour: str,
    rng: np.random.Generator,
    *,
    n: int = 10,
    dynamics: TargetDynamics = DEFAULT_DYNAMICS,
    t_end: float = 0.0,
) -> list[Passage]:
    """Section 6's "initial behavioural record": ``n`` past passages true to the behaviour.

    The record is a drive of the same simulator on the same map, so every passage is as the
    behaviour produces them: ``traffic_rules`` all legal; ``high_turn_ratio`` at least
    ``min_turn_ratio`` turns; ``decelerating`` slowed before every turn and never before a
    straight; ``shortest_path`` the first intersections of one long shortest route, so that the
    road distance from its origin grows at every one (Cond_SP, Eq. 34). Its times are shifted
    so that the last passage is at ``t_end - 1`` s: the record is the past of a live target.

    Args:
        city: the map.
        behaviour: one of :data:`BEHAVIOURS`.
        rng: source of randomness.
        n: number of passages, >= 1.
        dynamics: as for :class:`TargetSimulator`.
        t_end: the record lies before this time, s.

    Returns:
        ``n`` passages, oldest first.

    Raises:
        UnknownBehaviourError: ``behaviour`` is not a key of :data:`BEHAVIOURS`.
        ConfigError: ``n < 1``; or, for ``shortest_path``, no shortest route on the map passes
            ``n + 1`` intersections.
    """
    _check_behaviour(behaviour)
    if n < 1:
        raise ConfigError("target.record_length", f"must be >= 1, not {n!r}")
    sim: TargetSimulator
    if behaviour == "shortest_path":
        origin, destination = _far_pair(city, n + 1, rng)
        sim = _RecordDrive(
            city, rng, dynamics=dynamics, start_node=origin, first_destination=destination
        )
    else:
        sim = TargetSimulator(city, behaviour, rng, dynamics=dynamics)
    # A block takes well under 1000 s even at the slowest cruise speed with a stop.
    while len(sim.passages) < n:
        if sim.t > 1000.0 * n:
            raise ConfigError("target.record_length", f"{n} passages took over {sim.t:.0f} s")
        sim.step(1.0)
    record = sim.passages[:n]
    shift = t_end - 1.0 - record[-1].t
    return [replace(p, t=p.t + shift) for p in record]
