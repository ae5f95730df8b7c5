"""Eq. 45 for the cooperative planner's candidate paths, on the map's non-zero cells only.

The probability map pads every step to the widest one (planner.prediction.ProbabilityMap);
here the K cells with P(c, m) > 0 are listed once, and every candidate position of step m is
paired with the cells of step m only: N·S·K pairs, about 10 000 in a closed loop.

Most of those pairs are decided by a look-up in the visibility model's per-cell shadow tables
(planner._shadow_table, docs/performance.md): seen from a cell centre T, a UAV at horizontal
offset ρ in direction bin j sees T when ρ ≤ lo_j and is hidden when ρ > hi_j, whatever its
exact direction within the bin; the range test of Eq. 45 is exact arithmetic. Here that
look-up is one vectorised pass over all pairs, with no per-pair bookkeeping; only the pairs
it leaves undecided (a shadow's edge crosses their bin, a cell without a row yet, a cell
next to a building, an altitude without a table) go to ``VisibilityModel.visible_pairs``,
which answers them exactly and fills the missing rows. The look-up never changes an answer,
so the matrix equals ``visibility.visible`` pair for pair (tests/planner/test_cooperative.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .guidance import PredictionLike, VisibilityFn
from .visibility import VisibilityModel

__all__ = ["MapEntries", "map_entries", "visibility_matrix"]

Float = NDArray[np.float64]
Int = NDArray[np.int64]

@dataclass(frozen=True, eq=False)
class MapEntries:
    """The non-zero entries of a probability map, ordered by step.

    Attributes:
        step: (K,) horizon step index m − 1 of each entry.
        xy: (K, 2) cell centre, map frame, m.
        prob: (K,) P(c, m) > 0.
        bounds: (H + 1,) entries of step m − 1 are ``bounds[m - 1]:bounds[m]``.
    """

    step: Int
    xy: Float
    prob: Float
    bounds: Int


def map_entries(prediction: PredictionLike, grid: float = 0.0) -> MapEntries:
    """List the cells with P(c, m) > 0 of every step, ordered by step.

    Args:
        prediction: the probability map.
        grid: when > 0, the cells of each step are merged into squares of this side, m:
            each square holds its cells' summed probability at the centre of its most
            probable cell (a cell centre, so Eq. 45 may be answered from the visibility
            model's per-cell tables): the objective's spatial resolution. 0 keeps the cells.
    """
    prob = prediction.prob  # (H, P)
    nonzero = np.nonzero(prob > 0.0)
    step: Int = nonzero[0].astype(np.int64)
    xy: Float = prediction.cell_xy[nonzero]
    p: Float = prob[nonzero]
    if grid > 0.0 and p.size:
        square = np.floor(xy / grid).astype(np.int64)
        # One integer per (step, square), increasing in the lexicographic order of the
        # triple, so that the squares come out ordered by step, then x, then y.
        square -= square.min(axis=0)
        span = square.max(axis=0) + 1
        flat = (step * span[0] + square[:, 0]) * span[1] + square[:, 1]
        _, key = np.unique(flat, return_inverse=True)
        key = key.ravel()
        mass: Float = np.asarray(np.bincount(key, weights=p), dtype=float)
        # The most probable cell of each square (the first of equals): sort by square, then
        # by decreasing probability, and keep each square's first.
        order = np.lexsort((-p, key))
        head = order[np.concatenate([[True], key[order][1:] != key[order][:-1]])]
        step, xy, p = step[head], xy[head], mass
    counts = np.bincount(step, minlength=prob.shape[0])
    bounds = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return MapEntries(step, xy, p, bounds)


def visibility_matrix(paths: Float, entries: MapEntries, visibility: VisibilityFn) -> Float:
    """V(c, p_i(t + m·ΔT)) of every sequence against every map entry of its step.

    Args:
        paths: (N, S, H, 3) candidate positions, map frame, m; each UAV's altitude is the
            same along all its positions (the guidance holds altitude).
        entries: the map's non-zero entries.
        visibility: an Eq. 45 model; a planner.visibility.VisibilityModel is answered
            through its shadow tables, any other one through ``visible``.

    Returns:
        (N, S, K) 1.0 where the UAV on that sequence sees that entry's cell at its step,
        else 0.0.
    """
    n, s = paths.shape[:2]
    k = entries.prob.size
    if k == 0 or n == 0:
        return np.zeros((n, s, k))
    if not isinstance(visibility, VisibilityModel):
        uav = paths[:, :, entries.step, :]  # (N, S, K, 3)
        return np.asarray(visibility.visible(uav, entries.xy), dtype=float)
    return _shadow_visible(visibility, paths, entries).astype(float)


def _shadow_visible(model: VisibilityModel, paths: Float, entries: MapEntries
                    ) -> NDArray[np.bool_]:
    """Eq. 45 for (N, S, K) pairs (the position of each sequence at each entry's step, the
    entry's cell centre), table first.

    The look-up is the model's own (``table_rows``, ``decide_by_table``); the pairs it
    cannot decide, including those whose row is not there yet, are passed to
    ``visible_pairs``, which fills rows as it always does.
    """
    n, s = paths.shape[:2]
    xy = entries.xy
    k = len(xy)
    # (N, S, K), C-contiguous, so that every array below is too and ravel() is a view.
    ux = np.ascontiguousarray(paths[:, :, :, 0][:, :, entries.step])
    uy = np.ascontiguousarray(paths[:, :, :, 1][:, :, entries.step])
    heights = paths[:, :, :, 2]
    z = heights[:, 0, 0]  # (N,)
    wx = ux - xy[:, 0]  # target -> UAV, m
    wy = uy - xy[:, 1]
    rho2 = wx * wx + wy * wy
    zz = (z * z)[:, None, None]
    in_range = np.sqrt(rho2 + zz) < model.sensor_range  # Eq. 45, strict, as the model
    decided = ~in_range  # out of range: hidden
    seen = np.zeros((n, s, k), dtype=bool)
    assert decided.flags.c_contiguous and seen.flags.c_contiguous
    flat_z = bool(np.all(heights == heights[:, :1, :1]))  # one table altitude per UAV
    rows = model.table_rows(z, xy) if flat_z else None
    if rows is not None:
        iu = np.flatnonzero(in_range & (rows[:, None, :] >= 0))
        if iu.size:
            ru = rows[iu // (s * k), iu % k]
            yes, no = model.decide_by_table(ru, wx.ravel()[iu], wy.ravel()[iu],
                                            np.sqrt(rho2.ravel()[iu]))
            seen.ravel()[iu[yes]] = True
            decided.ravel()[iu[yes | no]] = True
    todo = np.flatnonzero(~decided)
    if todo.size:
        uav = np.column_stack([ux.ravel()[todo], uy.ravel()[todo],
                               heights.reshape(n, -1)[todo // (s * k), 0]])
        seen.ravel()[todo] = model.visible_pairs(uav, xy[todo % k])
    return seen
