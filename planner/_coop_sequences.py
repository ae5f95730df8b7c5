"""Command sequences of the cooperative planner: piecewise-constant heading rates.

A sequence is one heading rate per horizon step, built from consecutive segments, each
holding one rate from its own set (as fractions of ψ̇_max, so |u| ≤ u_max by construction,
Eq. 48-50). The paper's candidates (Eq. 49) are the one-segment case.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .kinematics import UavState

__all__ = ["sequence_paths", "sequence_table", "shifted_plan"]

Float = NDArray[np.float64]
Int = NDArray[np.int64]


def sequence_table(
    segment_steps: Sequence[int], segment_fractions: Sequence[Sequence[float]]
) -> Float:
    """Every combination of one fraction per segment, expanded to one value per step.

    Args:
        segment_steps: steps of each segment; their sum is the horizon H.
        segment_fractions: the fractions of ψ̇_max each segment may hold, in [-1, 1].

    Returns:
        (S, H) fractions of ψ̇_max, S = Π_j len(segment_fractions[j]), in lexicographic
        order of the segments' choices (so sequences sharing a first segment are adjacent).
    """
    rows = [
        np.repeat(np.asarray(combo, dtype=float), np.asarray(segment_steps))
        for combo in itertools.product(*segment_fractions)
    ]
    return np.asarray(rows, dtype=float).reshape(len(rows), int(sum(segment_steps)))


def shifted_plan(previous: Float) -> Float:
    """The previous step's chosen sequence moved on by one step, its last rate held.

    Args:
        previous: (H,) fractions of ψ̇_max planned one step ago.

    Returns:
        (H,) the same manoeuvre seen from now (the warm start).
    """
    return np.concatenate([previous[1:], previous[-1:]])


def sequence_paths(uavs: Sequence[UavState], rates: Float, dt: float) -> Float:
    """Eq. 10 stepped along each UAV's sequences.

    As in planner.kinematics.propagate_uav, the heading used during step m is
    ψ_k + Σ_{j<m} ψ̇_j·ΔT, and position m is reached at its end.

    Args:
        uavs: N UAV states.
        rates: (N, S, H) heading rates, rad/s.
        dt: ΔT, s.

    Returns:
        (N, S, H, 3) positions p_i(t + m·ΔT), m = 1..H, map frame, m.
    """
    x0 = np.array([u.x for u in uavs])[:, None, None]
    y0 = np.array([u.y for u in uavs])[:, None, None]
    psi0 = np.array([u.psi for u in uavs])[:, None, None]
    v = np.array([u.speed for u in uavs])[:, None, None]
    z = np.array([u.z for u in uavs])[:, None, None]
    turned = np.cumsum(rates * dt, axis=-1)
    headings = psi0 + np.concatenate([np.zeros_like(turned[..., :1]), turned[..., :-1]], -1)
    px = x0 + np.cumsum(v * np.sin(headings) * dt, axis=-1)
    py = y0 + np.cumsum(v * np.cos(headings) * dt, axis=-1)
    return np.stack([px, py, np.broadcast_to(z, px.shape)], axis=-1)
