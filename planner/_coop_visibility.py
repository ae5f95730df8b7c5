"""Eq. 45 for the cooperative planner's candidate paths, on the map's non-zero cells only.

The probability map pads every step to the widest one (planner.prediction.ProbabilityMap);
here the K cells with P(c, m) > 0 are listed once, and each UAV position is evaluated only
against the cells of its own step. Sequences that share their first segment share positions,
so each distinct position of a step is evaluated once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .guidance import PredictionLike, VisibilityFn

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
    if grid > 0.0:
        square = np.floor(xy / grid).astype(np.int64)
        _, key = np.unique(np.column_stack([step, square]), axis=0, return_inverse=True)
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


def visibility_matrix(
    paths: Float, divisors: Int, n_table: int, entries: MapEntries, visibility: VisibilityFn
) -> Float:
    """V(c, p_i(t + m·ΔT)) of every sequence against every map entry of its step.

    Args:
        paths: (N, S, H, 3) candidate positions, map frame, m.
        divisors: (H,) d_m: sequences s, s' < ``n_table`` are at the same place at step m
            iff s // d_m == s' // d_m (planner._coop_sequences.prefix_divisors).
        n_table: S0, the sequences of the lexicographic table; those from S0 on are
            evaluated on their own.
        entries: the map's non-zero entries.
        visibility: an Eq. 45 model.

    Returns:
        (N, S, K) 1.0 where the UAV on that sequence sees that entry's cell at its step,
        else 0.0. Each distinct position is evaluated once.
    """
    n, s, h, _ = paths.shape
    k = entries.prob.size
    extra = np.arange(n_table, s)
    uav_rows: list[Float] = []
    cell_idx: list[Int] = []
    scatter: list[tuple[int, Int, int, int, int, int]] = []  # (i, inverse, lo, hi, start, u)
    offset = 0
    for m in range(h):
        lo, hi = int(entries.bounds[m]), int(entries.bounds[m + 1])
        if hi == lo:
            continue
        d = int(divisors[m])
        first = np.concatenate([np.arange(0, n_table, d), extra])
        inverse = np.concatenate([np.arange(n_table) // d, len(first) - len(extra)
                                  + np.arange(len(extra))])
        cells = np.tile(np.arange(lo, hi), len(first))
        for i in range(n):
            uav_rows.append(np.repeat(paths[i, first, m], hi - lo, axis=0))
            cell_idx.append(cells)
            scatter.append((i, inverse, lo, hi, offset, len(first)))
            offset += len(first) * (hi - lo)
    out = np.zeros((n, s, k))
    if offset == 0:
        return out
    seen = visibility.visible(np.concatenate(uav_rows), entries.xy[np.concatenate(cell_idx)])
    for i, inverse, lo, hi, start, u in scatter:
        out[i, :, lo:hi] = seen[start : start + u * (hi - lo)].reshape(u, hi - lo)[inverse]
    return out
