"""Discretised receding-horizon guidance Π2 (paper 5.2, Eq. 47-54).

Each UAV's candidate command is one heading rate from ψ̇_max·{−1, −¾, …, 1} (Eq. 49), held over
the horizon. The commands of all UAVs are chosen jointly to minimise
Σ_i (W1·J¹_i + W2·J²_i + W3·J³_i). Like a receding-horizon controller, only the first step is
applied; the caller re-plans every ΔT.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .config import GuidanceParams, UavParams
from .kinematics import UavState, propagate_uav, turn_rate_limits

__all__ = [
    "CandidateTables",
    "GuidanceResult",
    "VisibilityFn",
    "as_probability",
    "candidate_tables",
    "collision_penalty",
    "plan_guidance",
]

Float = NDArray[np.float64]
Int = NDArray[np.int64]


class VisibilityFn(Protocol):
    """Eq. 45 evaluated with broadcasting: uav_xyz (..., 3), target_xy (..., 2) -> (...) bool."""

    def visible(self, uav_xyz: ArrayLike, target_xy: ArrayLike) -> NDArray[np.bool_]: ...


class PredictionLike(Protocol):
    """The parts of a probability map guidance reads (see planner.prediction)."""

    @property
    def prob(self) -> Float: ...  # (k*, P)

    @property
    def cell_xy(self) -> Float: ...  # (k*, P, 2)


def as_probability(value: float) -> float:
    """``value`` clipped to [0, 1]: a probability computed as a sum of probabilities.

    A row of the probability map sums to 1 only up to rounding (1 + 2.2e-16 is common), so
    Σ_m Σ_c P(c, m)·seen / k* can come out a few ulp above 1 when every cell is seen; what
    the planner reports as a probability never leaves [0, 1].
    """
    return min(1.0, max(0.0, float(value)))


def collision_penalty(d: ArrayLike, d_min: float, delta_d: float) -> Float:
    """Eq. 54: f(d, d0, Δd) = ½·[1 − tanh((d − d0 − Δd/2) / (Δd/8))]."""
    d = np.asarray(d, dtype=float)
    return np.asarray(0.5 * (1.0 - np.tanh((d - d_min - delta_d / 2.0) / (delta_d / 8.0))))


@dataclass(frozen=True, eq=False)
class CandidateTables:
    """Everything the joint search needs, per UAV i and candidate a (A candidates).

    Attributes:
        rates: (N, A) heading-rate candidates of each UAV, rad/s.
        paths: (N, A, k*, 3) positions p_i(t + m·ΔT), m = 1..k*, map frame, m.
        visible: (N, A, k*, P) Eq. 45 for each predicted cell.
        visibility_loss: (N, A) J¹ (Eq. 51).
        control: (N, A) J² (Eq. 52) divided by u_max².
        tie_break: (N, A) the documented tie-break term (0 for UAVs that are not tied).
        pair_penalty: (N, A, N, A) Σ_m f(s_ij(m)) (Eq. 54); zero on the diagonal i == j.
    """

    rates: Float
    paths: Float
    visible: NDArray[np.bool_]
    visibility_loss: Float
    control: Float
    tie_break: Float
    pair_penalty: Float


def candidate_tables(
    uavs: Sequence[UavState],
    prediction: PredictionLike,
    visibility: VisibilityFn,
    *,
    uav: UavParams,
    params: GuidanceParams,
    dt: float,
) -> CandidateTables:
    """Evaluate every candidate of every UAV against the probability map."""
    n = len(uavs)
    k = prediction.prob.shape[0]
    # Eq. 49, per UAV (turn_rate_limits: ψ̇_max, or u_max / speed above v).
    fractions = np.asarray(params.rate_fractions, dtype=float)
    rates = fractions[None, :] * turn_rate_limits(uav, uavs)[:, None]
    state = np.array([(u.x, u.y, u.psi, u.speed, u.z) for u in uavs], dtype=float)
    state = state.reshape(n, 5)
    x0, y0, psi0, v = state[:, 0:1], state[:, 1:2], state[:, 2:3], state[:, 3:4]  # (N, 1)
    z = state[:, 4]
    px, py, _ = propagate_uav(x0, y0, psi0, v, rates, dt, k)  # (N, A, k*)
    paths = np.empty((*px.shape, 3))
    paths[..., 0] = px
    paths[..., 1] = py
    paths[..., 2] = z[:, None, None]

    prob = prediction.prob  # (k*, P)
    # The UAV points keep their own axes (N, A, k*, 1): the table keys are then found for
    # N·A·k* points rather than for every pair.
    vis = visibility.visible(paths[:, :, :, None, :], prediction.cell_xy[None, None, :, :, :])
    vis = vis & (prob[None, None] > 0.0)
    # Eq. 51: J¹_i = Σ_m Σ_c (1 − V(c, p_i(t + mΔT))) · P(c, m).
    loss = prob.sum() - np.einsum("namp,mp->na", vis.astype(float), prob)
    loss = np.asarray(loss, dtype=float)
    # Eq. 52 with u = v·ψ̇ (Eq. 50), normalised by u_max² so W2 is dimensionless:
    # J²_i = ½ Σ_m (u / u_max)², the command being held over the horizon.
    frac = rates * v / uav.u_max  # (N, A)
    control = 0.5 * k * frac**2

    # Tie-break. When no candidate of UAV i sees any predicted position, all its J¹ are equal
    # and the strict method flies straight on (least effort) and never returns. For such a UAV
    # only, add the expected end-of-horizon distance to the last predicted step, divided by
    # the distance flown over the horizon, so that turning back towards the target wins.
    tie = np.zeros((n, rates.shape[1]))
    sees_any = np.asarray(vis.reshape(n, -1).any(axis=1)) if n else np.zeros(0, dtype=bool)
    if params.tie_break and not sees_any.all():
        end = paths[:, :, -1, :2]  # (N, A, 2)
        cells = prediction.cell_xy[-1]  # (P, 2)
        # np.linalg.norm(., axis=-1) over (x, y), written out: the same two squares and sum.
        dx = end[:, :, None, 0] - cells[None, None, :, 0]
        dy = end[:, :, None, 1] - cells[None, None, :, 1]
        d = np.sqrt(dx * dx + dy * dy)  # (N, A, P)
        expected = np.einsum("nap,p->na", d, prob[-1])
        flown = np.maximum(v * k * dt, 1e-9)
        tie = np.where(sees_any[:, None], 0.0, params.tie_break_weight * expected / flown)

    # Eq. 53-54. The paper's Eq. 53 multiplies f by s_ij, which makes the penalty vanish as two
    # UAVs close in, so it would reward collisions; we use J³_i = Σ_m Σ_{j≠i} f(s_ij(m)).
    pair = _pair_penalty(paths, v[:, 0] * dt * k, params)
    return CandidateTables(rates, paths, vis, loss, control, tie, pair)


# f of Eq. 54 is exactly 0.0 in double precision once (d − d0 − Δd/2) / (Δd/8) >= this
# (tanh rounds to 1 from about 19.1 on).
_PENALTY_ZERO = 20.0


@functools.cache
def _ordered_pairs(n: int) -> tuple[Int, Int]:
    """Every (i, j), i != j, in row-major order (the order of a double loop), read-only."""
    i, j = np.nonzero(~np.eye(n, dtype=bool))
    i.setflags(write=False)
    j.setflags(write=False)
    return i, j


@functools.cache
def _upper_pairs(n: int) -> tuple[Int, Int]:
    """``np.triu_indices(n, 1)``, read-only, made once per UAV count."""
    iu, ju = np.triu_indices(n, 1)
    iu.setflags(write=False)
    ju.setflags(write=False)
    return iu, ju


def _pair_penalty(paths: Float, reach: Float, params: GuidanceParams) -> Float:
    """(N, A, N, A) Σ_m f(s_ij(m)) of Eq. 54 for paths (N, A, k*, 3), zero for i == j.

    Each unordered pair of UAVs is evaluated once (s_ij = s_ji exactly) and a pair that
    cannot come within f's reach over the horizon is skipped: both fly at most ``reach``
    (N,) m from where they are, and beyond _PENALTY_ZERO f is exactly zero.
    """
    n, a = paths.shape[:2]
    pair = np.zeros((n, a, n, a))
    if n < 2:
        return pair
    iu, ju = _upper_pairs(n)
    start = paths[:, 0, 0, :]  # first step of any candidate; reach covers the rest
    gap = start[iu] - start[ju]
    gap = np.sqrt(np.add.reduce(gap * gap, axis=-1))  # np.linalg.norm(gap, axis=-1)
    never = params.d_min + params.delta_d / 2.0 + _PENALTY_ZERO * params.delta_d / 8.0
    close = gap - (reach[iu] + reach[ju]) * (1.0 + 1e-9) - 1e-6 <= never
    if not close.any():
        return pair
    if close.size == 1:  # two UAVs: plain slices instead of gathers, the same arithmetic
        diff = paths[0][:, None, :, :] - paths[1][None, :, :, :]  # (A, A, k*, 3)
    else:
        iu, ju = iu[close], ju[close]
        diff = paths[iu][:, :, None, :, :] - paths[ju][:, None, :, :, :]  # (M, A, A, k*, 3)
    dist = np.sqrt(diff[..., 0] * diff[..., 0] + diff[..., 1] * diff[..., 1]
                   + diff[..., 2] * diff[..., 2])
    f = collision_penalty(dist, params.d_min, params.delta_d).sum(axis=-1)  # ([M,] A, A)
    if close.size == 1:
        pair[0, :, 1, :] = f
        pair[1, :, 0, :] = f.T
    else:
        pair[iu, :, ju, :] = f
        pair[ju, :, iu, :] = f.transpose(0, 2, 1)
    return pair


@dataclass(frozen=True, eq=False)
class GuidanceResult:
    """A typed planning result; apply only ``psi_rates`` for the first step.

    Attributes:
        success: a command was chosen for every UAV.
        psi_rates: (N,) heading-rate commands, rad/s, |ψ̇| ≤ ψ̇_max.
        choice: (N,) index of each UAV's candidate in ``rate_fractions``.
        cost: the minimised objective.
        costs: the weighted terms of that cost: visibility (W1·ΣJ¹), control (W2·ΣJ²),
            collision (W3·ΣJ³), tie_break.
        visibility_loss: (N,) J¹ of each UAV's chosen candidate.
        paths: (N, k*, 3) each UAV's predicted path under its command.
        predicted_visibility: expected probability that some UAV sees the target, averaged
            over the horizon.
        search: ``exhaustive`` or ``coordinate``; evaluated: joint candidates costed.
    """

    success: bool
    psi_rates: Float
    choice: Int
    cost: float
    costs: dict[str, float] = field(default_factory=dict)
    visibility_loss: Float = field(default_factory=lambda: np.zeros(0))
    paths: Float = field(default_factory=lambda: np.zeros((0, 0, 3)))
    predicted_visibility: float = 0.0
    search: str = ""
    evaluated: int = 0


def _unary(t: CandidateTables, params: GuidanceParams) -> Float:
    return params.w1 * t.visibility_loss + params.w2 * t.control + t.tie_break


def _joint_cost(t: CandidateTables, params: GuidanceParams, choice: Sequence[int]) -> float:
    """Σ_i unary(i, a_i) + Σ_i Σ_{j≠i} W3·pair(i, a_i, j, a_j), summed left to right."""
    unary = _unary(t, params)
    c = np.asarray(choice, dtype=np.intp)
    n = len(c)
    i, j = _ordered_pairs(n)  # (i, j) pairs in row-major order
    terms = np.concatenate(
        [[0.0], unary[np.arange(n), c], params.w3 * t.pair_penalty[i, c[i], j, c[j]]]
    )
    return float(np.add.accumulate(terms)[-1])  # sequential, as a Python loop adds


def _exhaustive(t: CandidateTables, params: GuidanceParams) -> tuple[Int, int]:
    """Minimise over all A^N joint candidates, with broadcasting (small N only)."""
    n, a = t.visibility_loss.shape
    unary = _unary(t, params)
    total = np.zeros((a,) * n)
    for i in range(n):
        shape = [1] * n
        shape[i] = a
        total = total + unary[i].reshape(shape)
    for i, j in itertools.permutations(range(n), 2):
        shape = [1] * n
        shape[i] = a
        shape[j] = a
        block = t.pair_penalty[i, :, j, :]
        if i > j:
            block = block.T
        total = total + params.w3 * block.reshape(shape)
    # np.unravel_index of the first minimum, written out (row-major digits base A).
    flat = int(np.argmin(total))
    best = [0] * n
    for i in range(n - 1, -1, -1):
        flat, best[i] = divmod(flat, a)
    return np.asarray(best, dtype=np.int64), int(total.size)


def _coordinate_descent(
    t: CandidateTables, params: GuidanceParams, start: Int, max_sweeps: int = 20
) -> tuple[Int, int]:
    """Sequential best response: each UAV in turn picks its best candidate given the others'."""
    n, a = t.visibility_loss.shape
    unary = _unary(t, params)
    choice = start.copy()
    evaluated = 0
    weight = 2.0 * params.w3
    others = [np.array([j for j in range(n) if j != i], dtype=np.intp) for i in range(n)]
    for _ in range(max_sweeps):
        changed = False
        for i in range(n):
            # unary + Σ_{j≠i} 2·W3·pair, added in j order (np.add.accumulate is sequential).
            js = others[i]
            terms = np.concatenate([unary[i][None, :], weight * t.pair_penalty[i, :, js,
                                                                               choice[js]]])
            cost = np.add.accumulate(terms, axis=0)[-1]
            evaluated += a
            best = int(np.argmin(cost))
            if cost[best] < cost[choice[i]] - 1e-12:
                choice[i] = best
                changed = True
        if not changed:
            break
    return choice, evaluated


def plan_guidance(
    uavs: Sequence[UavState],
    prediction: PredictionLike,
    visibility: VisibilityFn,
    *,
    uav: UavParams,
    params: GuidanceParams,
    dt: float,
    previous: Sequence[int] | None = None,
) -> GuidanceResult:
    """Solve Π2 (Eq. 47-49) for all UAVs jointly.

    Args:
        uavs: current states, one per UAV.
        prediction: the probability map over the horizon.
        visibility: an Eq. 45 model (see planner.visibility.VisibilityModel).
        uav, params, dt: kinematics, guidance parameters and ΔT.
        previous: last step's candidate indices, the start of coordinate descent (used
            above ``params.exhaustive_max_uavs`` UAVs; up to it the 9^N search is
            exhaustive).

    Returns:
        The chosen heading rates and the cost of each objective.
    """
    n = len(uavs)
    if n == 0:
        return GuidanceResult(True, np.zeros(0), np.zeros(0, dtype=np.int64), 0.0)
    t = candidate_tables(uavs, prediction, visibility, uav=uav, params=params, dt=dt)
    if n <= params.exhaustive_max_uavs:
        choice, evaluated = _exhaustive(t, params)
        search = "exhaustive"
    else:
        start = np.argmin(_unary(t, params), axis=1).astype(np.int64)
        if previous is not None and len(previous) == n:
            prev = np.asarray(previous, dtype=np.int64)
            if _joint_cost(t, params, prev.tolist()) < _joint_cost(t, params, start.tolist()):
                start = prev
        choice, evaluated = _coordinate_descent(t, params, start)
        search = "coordinate"
    idx = np.arange(n)
    j1 = t.visibility_loss[idx, choice]
    j2 = t.control[idx, choice]
    tie = t.tie_break[idx, choice]
    pi, pj = _ordered_pairs(n)
    j3 = 0.0
    for term in t.pair_penalty[pi, choice[pi], pj, choice[pj]].tolist():
        j3 += term  # in the order of a double loop over (i, j)
    vis = t.visible[idx, choice]  # (N, k*, P)
    seen = vis.any(axis=0)  # (k*, P)
    k = prediction.prob.shape[0]
    predicted_visibility = as_probability((seen * prediction.prob).sum() / max(k, 1))
    costs = {
        "visibility": params.w1 * float(j1.sum()),
        "control": params.w2 * float(j2.sum()),
        "collision": params.w3 * j3,
        "tie_break": float(tie.sum()),
    }
    return GuidanceResult(
        success=True,
        psi_rates=t.rates[idx, choice],
        choice=choice,
        cost=float(sum(costs.values())),
        costs=costs,
        visibility_loss=j1,
        paths=t.paths[idx, choice],
        predicted_visibility=predicted_visibility,
        search=search,
        evaluated=evaluated,
    )


