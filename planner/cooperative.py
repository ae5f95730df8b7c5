"""The ``cooperative`` planner: a joint visibility objective over command sequences.

Beside the paper's guidance (planner.guidance, Eq. 47-54), which sums each UAV's own expected
loss (Eq. 51) and holds one heading rate over the horizon (Eq. 49), this planner

* minimises the joint probability that no UAV sees the target,
  J_vis = Σ_m Σ_c γ^m·P(c, m)·Π_i (1 − V_i(c, m)), so that two UAVs gain nothing by watching
  the same branch of the prediction while another branch goes unwatched; for two UAVs and
  sequences A and B the whole table is one matrix product, (miss_A · w) @ miss_Bᵀ;
* searches piecewise-constant command sequences over a longer horizon (segments of
  ``CooperativeParams``, e.g. 4 s at one of Eq. 49's rates, then 8 s at one of five), plus
  the previous plan moved on by one step (a warm start);
* adds a terminal value: each UAV's expected distance from its lead point (a point ahead of
  its final position along its final heading) to the target's last predicted cells, so that
  the plan ends where the target can be next, facing it;
* adds a joint terminal value: the expected distance from the target's last predicted
  cells to the *nearest* UAV's lead point, Σ_c P(c, H)·min_i L_i(c), so that the UAVs end
  the horizon spread over the branches the target can take next;
* adds each UAV's own expected loss with a small weight (redundancy): with the joint term
  alone a UAV with nothing left to add drifts off, and is far away when the prediction
  turns out wrong;
* keeps Eq. 52 (control effort) and Eq. 54 (the collision penalty of planner.guidance).

The predictor's branches are used through the joint term: samples that leave the next
intersection by different exits are different cells, and a plan that covers two exits with
two UAVs scores better than one that covers the likelier exit twice.

Two UAVs are searched exhaustively (S² joint sequences); more by coordinate descent on the
same joint objective. As in planner.guidance, only the first step is applied.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ._coop_sequences import sequence_paths, sequence_table, shifted_plan
from ._coop_visibility import map_entries, visibility_matrix
from .config import GuidanceParams, UavParams
from .guidance import (
    GuidanceResult,
    PredictionLike,
    VisibilityFn,
    as_probability,
    collision_penalty,
)
from .kinematics import UavState, turn_rate_limits

__all__ = ["CooperativeResult", "CooperativeTables", "cooperative_tables", "plan_cooperative"]

Float = NDArray[np.float64]
Int = NDArray[np.int64]

_MAX_SWEEPS = 20


@dataclass(frozen=True, eq=False)
class CooperativeTables:
    """Per UAV i and sequence s (S sequences each), what the joint search combines.

    Attributes:
        fractions: (N, S, H) heading rate of every step, as a fraction of ψ̇_max.
        paths: (N, S, H, 3) positions p_i(t + m·ΔT), m = 1..H, map frame, m.
        miss: (N, S, K) 1 − V over the map's K non-zero entries (planner._coop_visibility).
        weight: (K,) γ^m·P(c, m) of each entry.
        prob: (K,) P(c, m) of each entry.
        steps: H.
        terminal: (N, S) W_T·Σ_c P(c, H)·max(0, ‖lead − c‖ − r_T) / (v·H·ΔT), the
            terminal value of each sequence's lead point.
        control: (N, S) ½Σ_m (u/u_max)², times the control weight.
        redundancy: (N, S) λ·Σ_k w_k·(1 − V_i): each UAV's own loss (the paper's J¹ over
            this horizon), times the redundancy weight λ.
        pair: (N, S, N, S) Σ_m f(s_ij(m)) (Eq. 54) times 2·W3 for i ≠ j (both UAVs pay, as
            in the paper's Σ_i Σ_{j≠i}); zero for i == j.
        lead: (N, S, K_T) max(0, ‖lead − c‖ − r_T) / (v·H·ΔT) of each sequence's lead point
            against each of the last step's K_T entries.
        lead_weight: (K_T,) W_J·P(c, H): the joint terminal value of an assignment is
            Σ_c lead_weight_c·min_i lead_i(c), the distance to the nearest UAV's lead point.
    """

    fractions: Float
    paths: Float
    miss: Float
    weight: Float
    prob: Float
    steps: int
    terminal: Float
    control: Float
    redundancy: Float
    pair: Float
    lead: Float
    lead_weight: Float

    @property
    def unary(self) -> Float:
        """(N, S) the terms of one UAV alone: terminal, control and redundancy."""
        return np.asarray(self.terminal + self.control + self.redundancy)


@dataclass(frozen=True, eq=False)
class CooperativeResult:
    """The planning result and what the next step's warm start needs.

    Attributes:
        guidance: the typed result every caller reads (planner.guidance.GuidanceResult);
            ``choice`` indexes each UAV's sequences (the last one is the warm start when
            there is one), ``paths`` is (N, H, 3).
        fractions: (N, H) the chosen sequences as fractions of ψ̇_max.
    """

    guidance: GuidanceResult
    fractions: Float


@functools.lru_cache(maxsize=8)
def _base_table(
    segment_steps: tuple[int, ...], segment_fractions: tuple[tuple[float, ...], ...]
) -> Float:
    """planner._coop_sequences.sequence_table, made once per parameter set (read-only)."""
    table = sequence_table(segment_steps, segment_fractions)
    table.flags.writeable = False
    return table


def cooperative_tables(
    uavs: Sequence[UavState],
    prediction: PredictionLike,
    visibility: VisibilityFn,
    *,
    uav: UavParams,
    params: GuidanceParams,
    dt: float,
    previous: Mapping[int, Float] | None = None,
) -> CooperativeTables:
    """Evaluate every sequence of every UAV against the probability map.

    Args:
        uavs: N current UAV states.
        prediction: the probability map; its horizon must be ``params.cooperative.horizon``.
        visibility: an Eq. 45 model.
        uav, params, dt: kinematics, guidance parameters and ΔT.
        previous: each UAV's last chosen sequence (fractions of ψ̇_max, by ``uav_id``).

    Raises:
        ValueError: the prediction's horizon is not the sequences'.
    """
    coop = params.cooperative
    h = coop.horizon
    if prediction.prob.shape[0] != h:
        raise ValueError(f"the cooperative planner needs a {h}-step prediction, "
                         f"not {prediction.prob.shape[0]}")
    n = len(uavs)
    base = _base_table(coop.segment_steps, coop.segment_fractions)  # (S0, H)
    tables = np.broadcast_to(base, (n, *base.shape))
    if coop.warm_start:
        warm = np.zeros((n, 1, h))  # straight on, for a UAV without a previous plan
        for i, u in enumerate(uavs):
            prev = None if previous is None else previous.get(u.uav_id)
            if prev is not None and prev.shape == (h,):
                warm[i, 0] = shifted_plan(prev)
        tables = np.concatenate([tables, warm], axis=1)
    fractions = np.asarray(tables, dtype=float)  # (N, S, H)
    # Eq. 48-49: |ψ̇| ≤ ψ̇_max, and ≤ u_max / speed for a UAV faster than v.
    rates = fractions * turn_rate_limits(uav, uavs)[:, None, None]
    paths = sequence_paths(uavs, rates, dt)

    entries = map_entries(prediction, coop.entry_grid)
    weight = entries.prob * coop.discount ** (entries.step + 1)
    last = slice(int(entries.bounds[h - 1]), int(entries.bounds[h]))
    psi_end = np.array([u.psi for u in uavs])[:, None] + np.sum(rates, axis=-1) * dt  # (N, S)
    ahead = np.stack([np.sin(psi_end), np.cos(psi_end)], axis=-1)  # (N, S, 2) final heading
    miss = 1.0 - visibility_matrix(paths, entries, visibility)
    prob = entries.prob

    # Terminal value: the lead point of each sequence against the last step's cells.
    v = np.array([u.speed for u in uavs])[:, None]
    lead = paths[:, :, -1, :2] + coop.terminal_lead * ahead
    dx = lead[:, :, None, 0] - entries.xy[None, None, last, 0]
    dy = lead[:, :, None, 1] - entries.xy[None, None, last, 1]
    d = np.sqrt(dx * dx + dy * dy)
    flown = np.maximum(v * h * dt, 1e-9)[:, :, None]
    beyond = np.maximum(d - coop.terminal_radius, 0.0)
    terminal = (coop.terminal_weight * entries.prob[None, None, last]
                * beyond / flown).sum(axis=-1)
    lead_cost = beyond / flown  # (N, S, K_T)
    lead_weight = coop.joint_terminal_weight * entries.prob[last]

    # Eq. 52 with u = v·ψ̇ (Eq. 50), normalised by u_max², per step of the sequence.
    frac = rates * v[:, :, None] / uav.u_max
    control = coop.control_weight * 0.5 * np.sum(frac**2, axis=-1)

    # Eq. 54 as in planner.guidance: J³ = Σ_m Σ_{j≠i} f(s_ij(m)).
    pair = np.zeros((n, fractions.shape[1], n, fractions.shape[1]))
    reach = float(np.max(v)) * h * dt
    # tanh(x) rounds to exactly 1.0 for x >= 20, so f(d) = 0.0 from d0 + Δd/2 + 20·Δd/8 on.
    far = params.d_min + params.delta_d / 2.0 + 20.0 * params.delta_d / 8.0
    for i in range(n):
        for j in range(i + 1, n):
            gap = float(np.linalg.norm(uavs[i].position - uavs[j].position))
            if gap > 2.0 * reach + params.d_min + 4.0 * params.delta_d:
                continue  # f < 1e-15 along every pair of sequences
            # Steps at which the two UAVs' position boxes (over all sequences) come within
            # `far`: at the others every f is exactly 0.0 and is left so.
            pi, pj = paths[i], paths[j]
            box_gap = np.maximum(np.maximum(pj[..., :2].min(axis=0) - pi[..., :2].max(axis=0),
                                            pi[..., :2].min(axis=0) - pj[..., :2].max(axis=0)),
                                 0.0)  # (H, 2)
            close = np.flatnonzero(np.hypot(box_gap[:, 0], box_gap[:, 1]) < far)
            if close.size == 0:
                continue
            gx = pi[:, None, close, 0] - pj[None, :, close, 0]  # (S, S, H')
            gy = pi[:, None, close, 1] - pj[None, :, close, 1]
            gz = float(uavs[i].z) - float(uavs[j].z)  # altitudes are held along every path
            s = np.sqrt(gx * gx + gy * gy + gz * gz)
            if float(s.min()) >= far:
                continue
            per_step = np.zeros((*s.shape[:2], h))
            per_step[:, :, close] = collision_penalty(s, params.d_min, params.delta_d)
            f = per_step.sum(axis=-1)
            pair[i, :, j, :] = 2.0 * params.w3 * f
            pair[j, :, i, :] = 2.0 * params.w3 * f.T
    redundancy = coop.redundancy_weight * (miss @ weight)
    return CooperativeTables(fractions, paths, miss, weight, prob, h, terminal,
                             control, redundancy, pair, lead_cost, lead_weight)


def _joint_lead(t: CooperativeTables, choice: Sequence[int]) -> float:
    """The joint terminal value of one assignment: Σ_c W_J·P(c, H)·min_i lead_i(c)."""
    if not np.any(t.lead_weight):
        return 0.0
    nearest = np.min([t.lead[i, a] for i, a in enumerate(choice)], axis=0)
    return float(nearest @ t.lead_weight)


def _total(t: CooperativeTables, choice: Sequence[int]) -> float:
    """The joint objective of one assignment of sequences."""
    idx = range(len(choice))
    miss = np.prod([t.miss[i, a] for i, a in zip(idx, choice, strict=True)], axis=0)
    total = float(miss @ t.weight)
    total += sum(float(t.unary[i, a]) for i, a in zip(idx, choice, strict=True))
    total += _joint_lead(t, choice)
    for i, a in zip(idx, choice, strict=True):
        for j, b in zip(idx, choice, strict=True):
            if i < j:
                total += float(t.pair[i, a, j, b])
    return total


def _best_response(t: CooperativeTables, choice: Int, i: int) -> Float:
    """(S,) the joint objective over UAV i's sequences, the others held at ``choice``."""
    n = len(choice)
    others = [j for j in range(n) if j != i]
    miss_others = np.prod([t.miss[j, choice[j]] for j in others], axis=0)  # (K,)
    cost = t.miss[i] @ (t.weight * miss_others)
    cost = cost + t.unary[i]
    if np.any(t.lead_weight):
        nearest = np.min([t.lead[j, choice[j]] for j in others], axis=0)  # (K_T,)
        cost = cost + np.minimum(t.lead[i], nearest) @ t.lead_weight
    for j in others:
        cost = cost + t.pair[i, :, j, choice[j]]
    return np.asarray(cost)


def _search(t: CooperativeTables) -> tuple[Int, int, str]:
    """Minimise the joint objective: exhaustive up to two UAVs, else coordinate descent."""
    n, s = t.control.shape
    if n == 1:
        cost = t.miss[0] @ t.weight + t.unary[0] + t.lead[0] @ t.lead_weight
        return np.array([int(np.argmin(cost))], dtype=np.int64), s, "exhaustive"
    if n == 2:
        # (S, S): Σ_k w_k·miss_0·miss_1. einsum, not BLAS: on a loaded machine OpenBLAS's
        # threads wait on each other for milliseconds over a table this small.
        joint = np.einsum("ak,bk->ab", t.miss[0] * t.weight, t.miss[1])
        joint += t.unary[0][:, None] + t.unary[1][None, :] + t.pair[0, :, 1, :]
        if np.any(t.lead_weight):  # (S, S, K_T) → (S, S): the nearest lead point per cell
            joint += np.minimum(t.lead[0][:, None, :], t.lead[1][None, :, :]) @ t.lead_weight
        a, b = np.unravel_index(int(np.argmin(joint)), joint.shape)
        return np.array([a, b], dtype=np.int64), int(joint.size), "exhaustive"
    # Start from each UAV's own best, then best responses.
    own = np.einsum("nsk,k->ns", t.miss, t.weight) + t.unary + t.lead @ t.lead_weight
    choice = np.argmin(own, axis=1).astype(np.int64)
    if t.fractions.shape[1] > 1:  # the warm start, when it is cheaper jointly
        warm = np.full(n, s - 1, dtype=np.int64)
        if _total(t, warm.tolist()) < _total(t, choice.tolist()):
            choice = warm
    evaluated = 0
    for _ in range(_MAX_SWEEPS):
        changed = False
        for i in range(n):
            cost = _best_response(t, choice, i)
            evaluated += s
            best = int(np.argmin(cost))
            if cost[best] < cost[choice[i]] - 1e-12:
                choice[i] = best
                changed = True
        if not changed:
            break
    return choice, evaluated, "coordinate"


def plan_cooperative(
    uavs: Sequence[UavState],
    prediction: PredictionLike,
    visibility: VisibilityFn,
    *,
    uav: UavParams,
    params: GuidanceParams,
    dt: float,
    previous: Mapping[int, Float] | None = None,
) -> CooperativeResult:
    """Choose every UAV's command sequence jointly; apply only the first step.

    Args:
        uavs: current states, one per UAV.
        prediction: the probability map over ``params.cooperative.horizon`` steps.
        visibility: an Eq. 45 model (planner.visibility.VisibilityModel).
        uav, params, dt: kinematics, guidance parameters and ΔT.
        previous: the last step's chosen sequences by ``uav_id`` (the warm start).

    Returns:
        The guidance result (first-step heading rates, |ψ̇| ≤ ψ̇_max and |speed·ψ̇| ≤
        u_max) and the sequences.

    Raises:
        ValueError: the prediction's horizon is not ``params.cooperative.horizon``.
    """
    n = len(uavs)
    h = params.cooperative.horizon
    if n == 0:
        empty = GuidanceResult(True, np.zeros(0), np.zeros(0, dtype=np.int64), 0.0)
        return CooperativeResult(empty, np.zeros((0, h)))
    t = cooperative_tables(uavs, prediction, visibility, uav=uav, params=params, dt=dt,
                           previous=previous)
    choice, evaluated, search = _search(t)
    idx = np.arange(n)
    chosen_miss = t.miss[idx, choice]  # (N, K)
    none_sees = np.prod(chosen_miss, axis=0)
    terminal = float(t.terminal[idx, choice].sum()) + _joint_lead(t, choice.tolist())
    collision = sum(float(t.pair[i, choice[i], j, choice[j]])
                    for i in range(n) for j in range(i + 1, n))
    costs = {
        "visibility": float(none_sees @ t.weight),
        "control": float(t.control[idx, choice].sum()),
        "collision": collision,
        "redundancy": float(t.redundancy[idx, choice].sum()),
        "terminal": terminal,
    }
    fractions = t.fractions[idx, choice]  # (N, H)
    result = GuidanceResult(
        success=True,
        psi_rates=fractions[:, 0] * turn_rate_limits(uav, uavs),
        choice=choice,
        cost=float(sum(costs.values())),
        costs=costs,
        visibility_loss=chosen_miss @ t.prob,
        paths=t.paths[idx, choice],
        predicted_visibility=as_probability((1.0 - none_sees) @ t.prob / h),
        search=search,
        evaluated=evaluated,
    )
    return CooperativeResult(result, fractions)
