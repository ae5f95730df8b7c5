"""Line of sight from a UAV to a ground point: the visibility V of paper Eq. 45.

V = 1 iff the 3-D segment r from the UAV (x, y, z) to the target (x, y, 0) meets no building
of the environment E (Eq. 2, 3) and |r| < R_C. Frame: x east, y north, z up, metres.

Boundary convention (ours; the paper does not say): a building blocks only where the segment
passes through its *interior*, strictly inside the footprint and strictly below the roof
(0 < z < h). So a ray that grazes a roof edge, runs along a wall or a roof, or touches a
corner is visible; a target standing exactly on a wall is visible when the ray reaches it from
outside the building and hidden when the ray comes down through the building; a target
strictly inside a footprint is never visible. The range test is strict, as in Eq. 45.

Reduction to 2-D (exact for prisms). Parameterise the ray from the target, P(τ) = T + τ·w
with w = U_xy − T_xy, τ in [0, 1]; its height is z(τ) = τ·z_u. A building of height h can
block only where 0 < z(τ) < h, that is on τ < τ_h = min(h / z_u, 1); measured from the UAV
(t = 1 − τ) this is the paper-style t > 1 − h / z_u. The building blocks iff the 2-D
sub-segment P([0, τ_h]) meets the open footprint. Parameterising from the target keeps the
target end exact, which is where the boundary convention matters.

The vectorised kernel, per chunk of pairs:
  1. range test (Eq. 45) and, for the pairs in range, a cull of the buildings whose bounding
     box the pair's longest blocking sub-segment (τ up to max h / z_u) can reach;
  2. for each surviving (pair, building), the slab test of the sub-segment against the open
     bounding box, which is the whole exact answer for an axis-aligned rectangle;
  3. for the other footprints (grouped by vertex count), the sub-segment is cut at every
     parameter where it can meet the boundary and the midpoint of each piece is tested for
     lying strictly inside the polygon, which is exact for any simple polygon, convex or not.
:func:`line_of_sight_reference` decides the same question one ray and one edge at a time.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._shadow_table import SHADOW_TABLE_VERSION, Band, ShadowGeometry, shadow_bounds_bands
from .citymap import CityMap
from .errors import ConfigError

__all__ = ["ShadowRows", "VisibilityModel", "line_of_sight_reference"]

Float = NDArray[np.float64]
Int = NDArray[np.intp]
Bool = NDArray[np.bool_]

# Elements in the kernel's largest temporaries: the (buildings, pairs) cull masks, the
# per-candidate arrays and the (candidates, pieces, edges) tables of step 3. 2**18 float64 is
# 2 MiB per array; with every pair near every building the working set peaks near 20 MiB.
_CHUNK_ELEMENTS = 2**18

# Shadow tables (planner._shadow_table). A table built for altitude z0 serves UAVs within
# _ALTITUDE_BAND m of it; at most _MAX_ALTITUDES tables, pairs at other altitudes go to the
# exact kernel. _DECIDE_MARGIN keeps rounding of the bounds from deciding a pair.
_ALTITUDE_BAND = 0.5
_MAX_ALTITUDES = 32
_DECIDE_MARGIN = 1e-7
_NO_ROW, _EXACT_ONLY = -1, -2
_NO_KEY = -(2**40)  # a key term that makes the whole key negative
_MEMO_SIZE = 16  # altitude arrays whose table keys are remembered
# The row store is grown at once to every row its tables can ever hold (one per cell and
# table) when that takes at most this many bytes per bound array, else by doubling: a grown
# array is zeros the system maps on first touch, so the reserve costs only what is filled,
# and the rows are not copied again each time the store doubles (level none fills about
# 9,000 rows a map in a few hundred calls).
_RESERVE_BYTES = 64 * 2**20
# visible_pairs batches of at most this many pairs whose targets are not cell centres skip
# the broadcasting and the table look-up (VisibilityModel._visible_few).
_FEW_PAIRS = 16
# Pairs left to the exact kernel by the tables are decided one at a time in Python floats
# (VisibilityModel._few_blocked) when there are at most this many: about 4 µs a pair against
# the kernel's 25-30 µs for a handful.
_FEW_EXACT = 6
# _visible_few decides in Python floats when every coordinate is below this magnitude (no
# difference, product or quotient of the slab test can then overflow to inf/inf = NaN, where
# numpy and Python would part ways), and the buildings of its candidate grid's buckets, about
# _FEW_BUCKETS per side of the map's extent.
_FEW_LIMIT = 1e100
_FEW_BUCKETS = 32


@dataclass(frozen=True, eq=False)
class _PolygonGroup:
    """The footprints with K vertices that are not axis-aligned rectangles, stacked.

    Attributes:
        start: (n, K, 2) vertex q_j, map frame, m.
        end: (n, K, 2) vertex q_{j+1} (cyclic), m.
    """

    start: Float
    end: Float


@dataclass(frozen=True, eq=False)
class _Footprints:
    """Per-building arrays of a map, B buildings.

    Attributes:
        box: (B, 4) footprint bounding box xmin, ymin, xmax, ymax, m.
        cull_box: (B, 4) ``box`` grown by a rounding margin, for the conservative cull.
        height: (B,) m.
        max_height: m (0 for an empty map).
        is_box: (B,) the footprint is its own bounding box (step 2 is the exact answer).
        group: (B,) index into ``groups`` of the other footprints, -1 for rectangles.
        row: (B,) row of the building within its group, -1 for rectangles.
        groups: the non-rectangular footprints, one group per vertex count.
        all_boxes: every footprint is an axis-aligned rectangle (no ``groups``).
    """

    box: Float
    cull_box: Float
    height: Float
    max_height: float
    is_box: Bool
    group: Int
    row: Int
    groups: tuple[_PolygonGroup, ...]
    all_boxes: bool


def _is_axis_aligned_rectangle(fp: Float) -> bool:
    """Whether the (K, 2) footprint is exactly the rectangle of its bounding box."""
    if len(fp) != 4:
        return False
    (x0, y0), (x1, y1) = fp.min(axis=0), fp.max(axis=0)
    if {(float(x), float(y)) for x, y in fp} != {(x0, y0), (x1, y0), (x1, y1), (x0, y1)}:
        return False
    # Consecutive corners share one coordinate: a rectangle, not a bow tie.
    nxt = np.roll(fp, -1, axis=0)
    return bool(np.all(np.sum(fp == nxt, axis=1) == 1))


def _footprints(city: CityMap) -> _Footprints:
    fps = [b.footprint for b in city.buildings]
    n = len(fps)
    box = np.array(
        [[*fp.min(axis=0), *fp.max(axis=0)] for fp in fps], dtype=float
    ).reshape(n, 4)
    scale = max(1.0, float(np.abs(box).max(initial=0.0)))
    margin = 1e-9 * scale
    cull_box = box + np.array([-margin, -margin, margin, margin])
    height = np.array([b.height for b in city.buildings], dtype=float)
    is_box = np.array([_is_axis_aligned_rectangle(fp) for fp in fps], dtype=bool)
    group = np.full(n, -1, dtype=np.intp)
    row = np.full(n, -1, dtype=np.intp)
    by_k: dict[int, list[int]] = {}
    for i, fp in enumerate(fps):
        if not is_box[i]:
            by_k.setdefault(len(fp), []).append(i)
    groups = []
    for g, (_, members) in enumerate(sorted(by_k.items())):
        start = np.stack([fps[i] for i in members]).astype(float)
        groups.append(_PolygonGroup(start, np.roll(start, -1, axis=1)))
        group[members] = g
        row[members] = np.arange(len(members))
    arrays = (box, cull_box, height, is_box, group, row)
    for a in arrays:
        a.setflags(write=False)
    return _Footprints(
        box, cull_box, height, float(height.max(initial=0.0)), is_box, group, row, tuple(groups),
        bool(is_box.all()),
    )


@dataclass(frozen=True, eq=False)
class ShadowRows:
    """The shadow-table rows of one altitude, as plain arrays: what a cache outside the
    planner keeps (docs/performance.md). A row is a pure function of the map, R_C, the bin
    count, the table altitude and the cell, so rows computed elsewhere give the same answers.

    Attributes:
        altitude: the table's altitude z0, m; it serves UAVs within 0.5 m of it.
        cells: (n,) int64 cell indices, ascending and distinct.
        lo, hi: (n, n_bins) float64 bounds of planner._shadow_table, m (rows of
            ``exact_only`` cells are meaningless, zero).
        exact_only: (n,) bool, cells left to the exact kernel altogether.
    """

    altitude: float
    cells: NDArray[np.int64]
    lo: Float
    hi: Float
    exact_only: Bool

    def check(self, *, n_cells: int, n_bins: int) -> None:
        """Raise ValueError unless these rows fit a map of ``n_cells`` cells and tables of
        ``n_bins`` bins: shapes, dtypes, cells ascending, distinct and in range, no NaN."""
        n = len(self.cells)
        z0 = float(self.altitude)
        if not (math.isfinite(z0) and z0 > 0.0):
            raise ValueError(f"the table altitude must be finite and > 0 m, not {z0!r}")
        shapes_ok = (
            self.cells.ndim == 1 and self.cells.dtype.kind in "iu"
            and self.exact_only.shape == (n,) and self.exact_only.dtype == np.bool_
            and self.lo.shape == (n, n_bins) and self.hi.shape == (n, n_bins)
            and self.lo.dtype == np.float64 and self.hi.dtype == np.float64
        )
        if not shapes_ok:
            raise ValueError(
                f"rows for {n_bins} bins need cells (n,) int, lo and hi (n, {n_bins}) "
                "float64 and exact_only (n,) bool"
            )
        cells = self.cells.astype(np.int64)
        if n and (cells.min() < 0 or cells.max() >= n_cells or np.any(np.diff(cells) <= 0)):
            raise ValueError(f"cells must be ascending, distinct and in 0..{n_cells - 1}")
        keep = ~self.exact_only
        if np.isnan(self.lo[keep]).any() or np.isnan(self.hi[keep]).any():
            raise ValueError("shadow-table bounds must not be NaN")


class _ShadowStore:
    """The shadow-table rows computed so far, per altitude (filled lazily, never changed).

    A memo, not state: a row depends only on the map, R_C, the altitude and the cell, so
    filling it on first use gives the same answers as building every row up front.

    Attributes:
        altitudes: (A,) the altitude z0 of each table, m.
        row_of: (A, N_C) row of (table, cell) in ``lo``/``hi``, _NO_ROW or _EXACT_ONLY.
        lo, hi: (rows, n_bins) the bounds of planner._shadow_table, m. Row 0 is a filler
            that decides nothing (lo = −∞, hi = ∞); the rows of cells start at 1.
        base: (1 + A·N_C,) for key 1 + table·N_C + cell, the offset of the row's first bin
            in the flattened ``lo``/``hi``: 0 (the filler) for _EXACT_ONLY and for key 0,
            the key of pairs without a table; −n_bins for rows not computed yet.
    """

    def __init__(self, n_cells: int, n_bins: int) -> None:
        self.n_cells = n_cells
        self.n_bins = n_bins
        self.altitudes = np.zeros(0)
        self.row_of = np.full((0, n_cells), _NO_ROW, dtype=np.int64)
        self.lo = np.full((1, n_bins), -np.inf)
        self.hi = np.full((1, n_bins), np.inf)
        self.base = np.zeros(1, dtype=np.int64)
        self.n_rows = 0
        self._terms: dict[tuple[tuple[int, ...], bytes], NDArray[np.int64]] = {}

    def slots(self, z: Float, *, create: bool) -> Int:
        """(n,) table of each altitude z (n,), m; -1 where there is none (and no room).

        Each altitude takes the first table within _ALTITUDE_BAND of it; altitudes with none
        create tables in ascending order, so a new table also serves the altitudes after it.
        """
        if len(self.altitudes):
            known = np.abs(z[..., None] - self.altitudes) <= _ALTITUDE_BAND  # (*z, A)
            if known.any(axis=-1).all():  # the usual case: every UAV at a known altitude
                return np.asarray(np.argmax(known, axis=-1), dtype=np.intp)
        values, inverse = np.unique(z, return_inverse=True)
        out = np.full(len(values), -1, dtype=np.intp)
        for i, zv in enumerate(values.tolist()):
            near = np.flatnonzero(np.abs(self.altitudes - zv) <= _ALTITUDE_BAND)
            if near.size:
                out[i] = near[0]
            elif create and len(self.altitudes) < _MAX_ALTITUDES:
                self.altitudes = np.append(self.altitudes, zv)
                self.row_of = np.vstack(
                    [self.row_of, np.full((1, self.n_cells), _NO_ROW, dtype=np.int64)]
                )
                self.base = np.concatenate(
                    [self.base, np.full(self.n_cells, -self.n_bins, dtype=np.int64)]
                )
                out[i] = len(self.altitudes) - 1
        return out[inverse.reshape(-1)].reshape(z.shape)

    def key_terms(self, z: Float) -> NDArray[np.int64]:
        """1 + table·N_C for the table of each altitude z (any shape, created if need be),
        _NO_KEY where there is none: the table's part of a row key.

        Remembered for altitude arrays whose every altitude has a table: tables are only
        ever added after the others, so the first one within _ALTITUDE_BAND of such an
        altitude stays the same (guidance asks for the same UAV altitudes every step).
        """
        memo = (z.shape, z.tobytes())
        terms = self._terms.get(memo)
        if terms is not None:
            return terms
        slot = self.slots(z, create=True)
        terms = np.where(slot >= 0, slot * self.n_cells + 1, _NO_KEY)
        if np.all(slot >= 0):
            if len(self._terms) >= _MEMO_SIZE:
                self._terms.clear()
            terms.setflags(write=False)
            self._terms[memo] = terms
        return terms

    def add_rows(self, slot: int, cells: Int, lo: Float, hi: Float, exact_only: Bool) -> None:
        keep = cells[~exact_only]
        need = 1 + self.n_rows + keep.size  # with the filler row 0
        if need > len(self.lo):
            full = 1 + len(self.altitudes) * self.n_cells  # every (table, cell) a row
            cap = max(need, 2 * len(self.lo), 64)
            if full * self.n_bins * 8 <= _RESERVE_BYTES:
                cap = max(need, full)
            grown_lo = np.zeros((cap, self.n_bins))
            grown_hi = np.zeros((cap, self.n_bins))
            grown_lo[: 1 + self.n_rows] = self.lo[: 1 + self.n_rows]
            grown_hi[: 1 + self.n_rows] = self.hi[: 1 + self.n_rows]
            self.lo, self.hi = grown_lo, grown_hi
        rows = np.arange(1 + self.n_rows, need)
        self.lo[rows] = lo[~exact_only]
        self.hi[rows] = hi[~exact_only]
        self.row_of[slot, keep] = rows
        self.row_of[slot, cells[exact_only]] = _EXACT_ONLY
        key = 1 + slot * self.n_cells
        self.base[key + keep] = rows * self.n_bins
        self.base[key + cells[exact_only]] = 0
        self.n_rows = need - 1

    def rows_of(self, slot: int) -> ShadowRows:
        row = self.row_of[slot]
        cells = np.flatnonzero(row != _NO_ROW).astype(np.int64)
        r = row[cells]
        exact_only = r == _EXACT_ONLY
        lo = np.zeros((len(cells), self.n_bins))
        hi = np.zeros((len(cells), self.n_bins))
        lo[~exact_only] = self.lo[r[~exact_only]]
        hi[~exact_only] = self.hi[r[~exact_only]]
        return ShadowRows(float(self.altitudes[slot]), cells, lo, hi, exact_only)


@dataclass(frozen=True, eq=False)
class _FewIndex:
    """The buildings as Python floats, and a uniform grid of buckets listing the buildings
    whose ``cull_box`` meets each bucket: the candidates of :meth:`VisibilityModel._visible_few`.

    A bucket's index along an axis is ``floor((v − origin) / size)`` clipped to the grid, a
    non-decreasing function of v, so a cull box and a query interval that overlap share a
    bucket: the buckets give a superset of the buildings the cull keeps, and the cull's own
    comparisons then keep exactly those.

    Attributes:
        cull: per building the ``cull_box`` (xmin, ymin, xmax, ymax), m.
        box: per building the footprint's bounding box, m.
        height: per building, m.
        is_box: per building, the footprint is its own bounding box.
        x0, y0, size: the grid's lower-left corner and bucket side, m. nx, ny: buckets.
        buckets: (ny·nx) building indices per bucket, row-major.
    """

    cull: tuple[tuple[float, float, float, float], ...]
    box: tuple[tuple[float, float, float, float], ...]
    height: tuple[float, ...]
    is_box: tuple[bool, ...]
    x0: float
    y0: float
    size: float
    nx: int
    ny: int
    buckets: tuple[tuple[int, ...], ...]

    def bucket(self, v: float, origin: float, n: int) -> int:
        return min(max(math.floor((v - origin) / self.size), 0), n - 1)


def _few_index(fp: _Footprints) -> _FewIndex:
    cull = [(a, b, c, d) for a, b, c, d in fp.cull_box.tolist()]
    if cull:
        x0, y0 = float(fp.cull_box[:, 0].min()), float(fp.cull_box[:, 1].min())
        extent = max(float(fp.cull_box[:, 2].max()) - x0, float(fp.cull_box[:, 3].max()) - y0)
    else:
        x0 = y0 = extent = 0.0
    size = max(extent / _FEW_BUCKETS, 1e-6 * max(1.0, abs(x0), abs(y0)))
    nx = ny = _FEW_BUCKETS + 1
    members: list[list[int]] = [[] for _ in range(nx * ny)]
    index = _FewIndex(
        tuple(cull), tuple((a, b, c, d) for a, b, c, d in fp.box.tolist()),
        tuple(fp.height.tolist()), tuple(fp.is_box.tolist()), x0, y0, size, nx, ny, (),
    )
    for i, (bx0, by0, bx1, by1) in enumerate(cull):
        for iy in range(index.bucket(by0, y0, ny), index.bucket(by1, y0, ny) + 1):
            for ix in range(index.bucket(bx0, x0, nx), index.bucket(bx1, x0, nx) + 1):
                members[iy * nx + ix].append(i)
    return _FewIndex(
        index.cull, index.box, index.height, index.is_box, x0, y0, size, nx, ny,
        tuple(tuple(m) for m in members),
    )


def _few_meets_box(
    ox: float, oy: float, dx: float, dy: float, box: tuple[float, float, float, float],
    tau_h: float,
) -> bool:
    """:func:`_meets_open_box` for one candidate in Python floats, the same operations.

    Without NaN (the caller's _FEW_LIMIT) numpy's minimum/maximum are Python's min/max up to
    the sign of a zero, which no comparison below sees.
    """
    ax, ay, bx, by = box
    lo_x, hi_x = _slab_1d(ox, dx, ax, bx)
    lo_y, hi_y = _slab_1d(oy, dy, ay, by)
    return max(max(lo_x, lo_y), 0.0) < min(min(hi_x, hi_y), tau_h)


def _slab_1d(o: float, d: float, a: float, b: float) -> tuple[float, float]:
    """The ray o + t·d's parameter interval inside the open slab a < x < b, one axis."""
    if d != 0.0:
        ta, tb = (a - o) / d, (b - o) / d
        return min(ta, tb), max(ta, tb)
    if a < o < b:
        return -math.inf, math.inf
    return math.inf, -math.inf


def _buried_cells(city: CityMap, fp: _Footprints) -> Bool:
    """(1 + N_C,) entry 1 + c: the centre of cell c lies strictly inside an axis-aligned
    rectangular footprint (entry 0, for targets that are not cell centres, is False).

    The centres are compared as planner.citymap.CellGrid.centres computes them, the same
    values VisibilityModel._cell_keys matches targets against.
    """
    grid = city.cells
    inside = np.zeros((grid.ny, grid.nx), dtype=bool)
    centres = grid.centres
    xs, ys = centres[: grid.nx, 0], centres[:: grid.nx, 1]  # ascending
    for (bx0, by0, bx1, by1), rect in zip(fp.box.tolist(), fp.is_box.tolist(), strict=True):
        if not rect:
            continue
        cols = np.flatnonzero((xs > bx0) & (xs < bx1))
        rows = np.flatnonzero((ys > by0) & (ys < by1))
        if cols.size and rows.size:
            inside[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = True
    out = np.concatenate([[False], inside.reshape(-1)])
    out.setflags(write=False)
    return out


def _range_bound(r: float) -> float:
    """The least double x with sqrt(x) >= r: for every double d >= 0, sqrt(d) < r iff
    d < _range_bound(r), the square root being correctly rounded and so non-decreasing."""
    x = r * r
    while x > 0.0 and math.sqrt(x) >= r:
        x = math.nextafter(x, 0.0)
    while math.sqrt(x) < r:
        x = math.nextafter(x, math.inf)
    return x


def _check_pairs(uav: Float, target: Float) -> None:
    # A finite sum has only finite terms: that cheap test first, the exact one when it fails
    # (finite terms may still overflow the sum).
    finite = math.isfinite(uav.sum()) and math.isfinite(target.sum())
    if not (finite or (np.isfinite(uav).all() and np.isfinite(target).all())):
        raise ValueError("uav_xyz and target_xy must be finite")
    if uav.size and uav[..., 2].min() <= 0.0:
        raise ValueError("every UAV altitude uav_xyz[..., 2] must be > 0 m (above the ground)")


@dataclass(frozen=True, eq=False)
class VisibilityModel:
    """Eq. 45 on one city map: visibility of ground points from UAVs.

    Build it once per map with :meth:`for_map`; it keeps the per-building arrays the kernel
    needs and is safe to share (immutable).

    Attributes:
        city: the map whose buildings occlude.
        sensor_range: R_C, m, > 0 (``math.inf`` for no range limit).
    """

    city: CityMap
    sensor_range: float  # R_C, m
    shadow_bins: int = 256
    _footprints: _Footprints = field(init=False, repr=False)
    _geometry: ShadowGeometry = field(init=False, repr=False)
    _shadow: _ShadowStore = field(init=False, repr=False)
    _buried: Bool = field(init=False, repr=False)
    _few: _FewIndex = field(init=False, repr=False)
    _range_bound: float = field(init=False, repr=False)
    _cell_origin: Float = field(init=False, repr=False)
    _cell_last: Float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        r = float(self.sensor_range)
        if not r > 0.0:  # also rejects NaN
            raise ConfigError("visibility.sensor_range", f"must be > 0 m, not {r!r}")
        if self.shadow_bins < 0:
            raise ConfigError("visibility.shadow_bins", f"must be >= 0, not {self.shadow_bins}")
        object.__setattr__(self, "sensor_range", r)
        object.__setattr__(self, "_footprints", _footprints(self.city))
        object.__setattr__(self, "_geometry", ShadowGeometry.of(self.city))
        object.__setattr__(
            self, "_shadow", _ShadowStore(self.city.cells.n_cells, max(self.shadow_bins, 1))
        )
        object.__setattr__(self, "_buried", _buried_cells(self.city, self._footprints))
        object.__setattr__(self, "_few", _few_index(self._footprints))
        object.__setattr__(self, "_range_bound", _range_bound(r))
        grid = self.city.cells
        object.__setattr__(self, "_cell_origin", np.array([grid.x0, grid.y0], dtype=float))
        object.__setattr__(self, "_cell_last", np.array([grid.nx - 1, grid.ny - 1], dtype=float))

    @classmethod
    def for_map(
        cls, city: CityMap, *, sensor_range: float, shadow_bins: int = 256
    ) -> VisibilityModel:
        """The visibility model of ``city``: bounding boxes and edge arrays precomputed.

        Args:
            city: the map.
            sensor_range: R_C, m (Eq. 45).
            shadow_bins: directions per turn of the shadow tables that answer pairs whose
                target is a cell centre (docs/performance.md); 0 sends every pair to the
                exact kernel. The answers are the same either way.

        Raises:
            ConfigError: ``sensor_range`` is not > 0, or ``shadow_bins`` < 0.
        """
        return cls(city, sensor_range, shadow_bins)

    @property
    def shadow_table_key(self) -> tuple[int, int, float]:
        """What shadow-table rows depend on besides the map and the altitude:
        ``(construction version, bins per turn, R_C)``; a cache keys rows by it."""
        return (SHADOW_TABLE_VERSION, self.shadow_bins, self.sensor_range)

    def shadow_rows(self) -> tuple[ShadowRows, ...]:
        """Every shadow-table row computed (or added) so far, one entry per table altitude."""
        if self.shadow_bins == 0:
            return ()
        return tuple(self._shadow.rows_of(s) for s in range(len(self._shadow.altitudes)))

    def add_shadow_rows(self, rows: ShadowRows) -> int:
        """Use precomputed shadow-table rows (from :meth:`shadow_rows` of a model of the same
        map, R_C and ``shadow_bins``) instead of computing them on first use.

        Rows of cells the table already has are skipped (they are equal). The answers of
        :meth:`visible` do not change either way; only the rows' cost does.

        Args:
            rows: the rows of one altitude.

        Returns:
            The number of rows added.

        Raises:
            ValueError: tables off (``shadow_bins`` = 0), arrays of the wrong shapes or dtypes,
                cells out of range or repeated, NaN bounds, or a table already serving this
                altitude that was built for another one.
        """
        store = self._shadow
        if self.shadow_bins == 0:
            raise ValueError("this model has no shadow tables (shadow_bins=0)")
        rows.check(n_cells=store.n_cells, n_bins=store.n_bins)
        z0 = float(rows.altitude)
        slot = int(store.slots(np.array([z0]), create=True)[0])
        if slot < 0:
            raise ValueError(f"no room for another table altitude ({_MAX_ALTITUDES} in use)")
        if float(store.altitudes[slot]) != z0:
            raise ValueError(
                f"altitude {z0} m is served by the table built at {store.altitudes[slot]} m"
            )
        cells = rows.cells.astype(np.int64)
        new = store.row_of[slot, cells] == _NO_ROW
        store.add_rows(slot, cells[new], rows.lo[new], rows.hi[new], rows.exact_only[new])
        return int(np.count_nonzero(new))

    def visible(self, uav_xyz: ArrayLike, target_xy: ArrayLike) -> Bool:
        """V of Eq. 45 for every UAV/target combination, with numpy broadcasting.

        Args:
            uav_xyz: (..., 3) UAV positions x, y, z, map frame, m; z > 0.
            target_xy: (..., 2) target ground points x, y (z = 0), m.

        Returns:
            (...) bool, the batch shapes broadcast together: True where the target is seen.

        Raises:
            ValueError: wrong trailing dimensions, batch shapes that do not broadcast,
                non-finite values, or a UAV at or below the ground.
        """
        uav = np.asarray(uav_xyz, dtype=float)
        target = np.asarray(target_xy, dtype=float)
        if uav.ndim < 1 or uav.shape[-1] != 3:
            raise ValueError(f"uav_xyz must have shape (..., 3), not {uav.shape}")
        if target.ndim < 1 or target.shape[-1] != 2:
            raise ValueError(f"target_xy must have shape (..., 2), not {target.shape}")
        shape = np.broadcast_shapes(uav.shape[:-1], target.shape[:-1])
        _check_pairs(uav, target)
        if not shape:  # one pair
            return self._visible(uav[None], target[None], (1,)).reshape(())
        return self._visible(uav, target, shape)

    def table_rows(self, z: Float, xy: Float) -> NDArray[np.int64] | None:
        """(N, K) the shadow-table row of each UAV altitude z (N,) and cell centre xy (K, 2),
        or a negative number where there is none (no table at that altitude, no row for that
        cell yet, a cell left to the exact kernel, or a point that is not exactly a cell
        centre). Nothing is filled. None when the model has no tables (``shadow_bins`` = 0).

        With :meth:`decide_by_table`, this lets a caller that pairs many positions with few
        cells (the cooperative planner) decide most pairs in one pass and send the rest to
        :meth:`visible_pairs`, with the same answers.
        """
        if self.shadow_bins == 0:
            return None
        store = self._shadow
        slot = np.asarray(store.slots(np.asarray(z, dtype=float), create=False))  # -1: none
        if not np.any(slot >= 0):
            return np.full((len(z), len(xy)), -1, dtype=np.int64)
        grid = self.city.cells
        cell = grid.cell_of(xy)
        centre = grid.centres[cell]
        exact = (centre[:, 0] == xy[:, 0]) & (centre[:, 1] == xy[:, 1])
        rows = np.asarray(store.row_of)[np.maximum(slot, 0)[:, None], cell[None, :]]
        rows = np.where((slot >= 0)[:, None] & exact[None, :], rows, -1)
        return np.asarray(rows, dtype=np.int64)

    def decide_by_table(
        self, rows: NDArray[np.int64], wx: Float, wy: Float, rho: Float
    ) -> tuple[Bool, Bool]:
        """Look pairs up in the shadow-table rows of :meth:`table_rows` (all >= 0).

        Args:
            rows: (n,) each pair's row. wx, wy: (n,) target -> UAV, m; rho = hypot(wx, wy).

        Returns:
            ``(seen, hidden)``, (n,) each: the bounds show the pair seen / hidden; a pair with
            neither must go to :meth:`visible_pairs`. Pairs out of range are the caller's.
        """
        store = self._shadow
        col = _direction_bin(wx, wy, store.n_bins)
        seen = rho <= store.lo[rows, col] * (1.0 - _DECIDE_MARGIN)
        hidden = rho > store.hi[rows, col] * (1.0 + _DECIDE_MARGIN)
        return seen, hidden

    def visible_pairs(self, uav_xyz: ArrayLike, target_xy: ArrayLike) -> Bool:
        """V of Eq. 45 for P (UAV, target) pairs: the flat vectorised kernel.

        Args:
            uav_xyz: (P, 3) UAV positions, map frame, m; z > 0.
            target_xy: (P, 2) target ground points, m.

        Returns:
            (P,) bool.

        Raises:
            ValueError: shapes other than (P, 3) and (P, 2), non-finite values, or a UAV at
                or below the ground.
        """
        uav = np.asarray(uav_xyz, dtype=float)
        target = np.asarray(target_xy, dtype=float)
        if uav.ndim != 2 or uav.shape[1] != 3 or target.shape != (len(uav), 2):
            raise ValueError(
                f"need uav_xyz (P, 3) and target_xy (P, 2), not {uav.shape} and {target.shape}"
            )
        _check_pairs(uav, target)
        if len(uav) <= _FEW_PAIRS:
            seen = self._visible_few(uav, target)
            if seen is not None:
                return seen
        return self._visible(uav, target, (len(uav),))

    def _visible_few(self, uav: Float, target: Float) -> Bool | None:
        """Eq. 45 for a handful of flat pairs none of whose targets is a cell centre (the
        true target's check each step), in Python floats. None when some target is a cell
        centre (then :meth:`_visible` looks the tables up) or some coordinate reaches
        _FEW_LIMIT.

        The answers are :meth:`_visible`'s bit for bit: the same range test, cull and slab
        test as the kernel, operation for operation in IEEE double arithmetic (the
        candidates come from the buckets of :class:`_FewIndex`, the same set), the polygon
        test by the kernel itself; a target that is not a cell centre reads the tables'
        filler row, which decides nothing. The tables are created for new altitudes as
        :meth:`_visible` creates them, so the store holds the same tables either way.
        """
        pairs = [(*u, *t) for u, t in zip(uav.tolist(), target.tolist(), strict=True)]
        if any(abs(v) >= _FEW_LIMIT for p in pairs for v in p):
            return None
        if self.shadow_bins != 0:
            grid = self.city.cells
            gx, gy, size = float(grid.x0), float(grid.y0), float(grid.size)
            mx, my = float(grid.nx - 1), float(grid.ny - 1)
            for _, _, _, tx, ty in pairs:  # _cell_keys: exactly a cell's centre?
                ix = min(max(float(math.floor((tx - gx) / size)), 0.0), mx)
                iy = min(max(float(math.floor((ty - gy) / size)), 0.0), my)
                if gx + (ix + 0.5) * size == tx and gy + (iy + 0.5) * size == ty:
                    return None
            store = self._shadow
            altitudes = store.altitudes.tolist()
            if any(
                all(abs(p[2] - a) > _ALTITUDE_BAND for a in altitudes) for p in pairs
            ):
                store.slots(uav[:, 2], create=True)
        r = self.sensor_range
        few = self._few
        seen = []
        for ux, uy, z, tx, ty in pairs:
            wx, wy = ux - tx, uy - ty
            ok = math.sqrt(wx * wx + wy * wy + z * z) < r
            if ok and few.cull:
                ok = not self._few_blocked(tx, ty, wx, wy, z)
            seen.append(ok)
        return np.array(seen, dtype=bool)

    @staticmethod
    def _few_fits(uav: Float, target: Float) -> bool:
        """Whether every coordinate of the (n, 3) UAVs and (n, 2) targets is below _FEW_LIMIT
        in magnitude, so that :meth:`_few_blocked` may decide them."""
        return bool(
            np.abs(uav).max(initial=0.0) < _FEW_LIMIT
            and np.abs(target).max(initial=0.0) < _FEW_LIMIT
        )

    def _few_blocked(self, tx: float, ty: float, wx: float, wy: float, z: float) -> bool:
        """:meth:`_blocked` for one pair in Python floats (step 3 by the kernel itself)."""
        fp = self._footprints
        few = self._few
        # Step 1: the sub-segment P([0, max h / z]) and the cull of its bounding box.
        tau_any = min(fp.max_height / z, 1.0)
        fx, fy = tx + tau_any * wx, ty + tau_any * wy
        x_lo, x_hi = min(tx, fx), max(tx, fx)
        y_lo, y_hi = min(ty, fy), max(ty, fy)
        bx0, bx1 = few.bucket(x_lo, few.x0, few.nx), few.bucket(x_hi, few.x0, few.nx)
        by0, by1 = few.bucket(y_lo, few.y0, few.ny), few.bucket(y_hi, few.y0, few.ny)
        if bx0 == bx1 and by0 == by1:
            candidates: Iterable[int] = few.buckets[by0 * few.nx + bx0]
        else:
            candidates = {
                i
                for iy in range(by0, by1 + 1)
                for b in few.buckets[iy * few.nx + bx0 : iy * few.nx + bx1 + 1]
                for i in b
            }
        for i in candidates:
            cx0, cy0, cx1, cy1 = few.cull[i]
            if not (cx1 >= x_lo and cx0 <= x_hi and cy1 >= y_lo and cy0 <= y_hi):
                continue
            tau_h = min(few.height[i] / z, 1.0)  # blocking reach, Eq. 45
            # Step 2, exact for rectangles; step 3 for the other footprints.
            if not _few_meets_box(tx, ty, wx, wy, few.box[i], tau_h):
                continue
            if few.is_box[i] or self._meets_polygons(
                np.array([[tx, ty]]), np.array([[wx, wy]]), np.array([i], dtype=np.intp),
                np.array([tau_h]),
            )[0]:
                return True
        return False

    def _visible(self, uav: Float, target: Float, shape: tuple[int, ...]) -> Bool:
        """Eq. 45 for the pairs of uav (..., 3) and target (..., 2), whose batch shapes
        broadcast to ``shape``; inputs already checked.

        The arrays of the pairs are formed by broadcasting: guidance passes few distinct UAV
        points and cells, each met by many pairs, and their table keys are found before.
        """
        wx = uav[..., 0] - target[..., 0]  # (shape) target -> UAV, horizontal, m
        wy = uav[..., 1] - target[..., 1]
        z = uav[..., 2]
        h2 = wx * wx
        r2 = wy * wy
        h2 += r2  # wx² + wy²
        np.add(h2, z * z, out=r2)  # |r|², rounded as before the square root
        # |r| < R_C (Eq. 45) as |r|² < _range_bound, the same booleans. C order whatever the
        # inputs' strides: the exact kernel's answers are written back through a flat view.
        seen: Bool = np.ascontiguousarray(r2 < self._range_bound)
        if len(self._footprints.height) == 0:
            return seen
        flat = seen.reshape(-1)  # a view: seen is C-contiguous
        todo = np.flatnonzero(flat)  # the pairs in range, ascending
        if self.shadow_bins != 0:
            # The keys create the tables of new altitudes, whether or not a pair is in range.
            cell_key = self._cell_keys(target)
            keys = self._row_keys(z, cell_key)
            if todo.size:
                # Only the pairs in range are looked up: an out-of-range pair is unseen whatever
                # the tables say (guidance asks many cells beyond R_C of a candidate point).
                key = np.take(keys, todo)
                hidden, decided = self._shadow_decide(
                    np.take(wx, todo), np.take(wy, todo), np.take(h2, todo), key,
                    np.ones(todo.size, dtype=bool),
                )
                # A target strictly inside a footprint is seen from nowhere (docs/visibility.md):
                # for a cell centre inside a rectangle the kernel's slab test finds the segment's
                # start inside the open box, whatever the UAV, so it is not asked.
                buried = np.take(self._buried, cell_key.astype(np.int64) + 1, mode="clip")
                if buried.any():
                    buried = np.broadcast_to(buried, shape).reshape(-1)[todo]
                    hidden |= buried
                    decided |= buried
                flat[todo[hidden]] = False
                todo = todo[~decided]
        if todo.size:
            # The UAV point and the target of each pair left, from their own batches.
            at = np.unravel_index(todo, shape)
            u = _pick(uav, at)  # (n, 3)
            t = _pick(target, at)  # (n, 2)
            w = u[:, :2] - t
            if todo.size <= _FEW_EXACT and self._few_fits(u, t):
                # A handful left (the usual case off level none): one pair at a time in Python
                # floats, the kernel's answers (_few_blocked) without its fixed cost.
                for i, tx, ty, wx_i, wy_i, z_i in zip(
                    todo.tolist(), t[:, 0].tolist(), t[:, 1].tolist(), w[:, 0].tolist(),
                    w[:, 1].tolist(), u[:, 2].tolist(), strict=True,
                ):
                    if self._few_blocked(tx, ty, wx_i, wy_i, z_i):
                        flat[i] = False
                return seen
            step = max(1, _CHUNK_ELEMENTS // len(self._footprints.height))
            for lo in range(0, todo.size, step):
                part = slice(lo, lo + step)
                idx = todo[part]
                flat[idx[self._blocked(t[part], w[part], u[part, 2])]] = False
        return seen

    def _table_keys(self, uav: Float, target: Float) -> NDArray[np.int64] | None:
        """The key of each pair's shadow-table row: 1 + table·N_C + cell, broadcast over the
        UAV points' and targets' batches; 0 where the pair must go to the exact kernel (no
        table for that altitude, or a target that is not exactly a cell centre): any
        negative number, which the look-up clips to 0. None when the tables are off.
        """
        if self.shadow_bins == 0:
            return None
        return self._row_keys(uav[..., 2], self._cell_keys(target))

    def _row_keys(self, z: Float, cell_key: Float) -> NDArray[np.int64]:
        """:meth:`_table_keys` from the UAV altitudes and the targets' :meth:`_cell_keys`."""
        return np.asarray(self._shadow.key_terms(z) + cell_key.astype(np.int64))

    def _cell_keys(self, target: Float) -> Float:
        """(...) the cell of each target (..., 2) as a float, _NO_KEY where the target is not
        exactly that cell's centre: the cell's part of a row key."""
        grid = self.city.cells
        origin, last = self._cell_origin, self._cell_last
        # planner.citymap.CellGrid.cell_of and .centres, both axes at once: the same
        # operations, so the same cell and the same centre (in place, clip = max then min).
        ixy = target - origin
        ixy /= grid.size
        np.floor(ixy, out=ixy)
        np.clip(ixy, 0.0, last, out=ixy)
        centre = ixy + 0.5
        centre *= grid.size
        centre += origin
        on_centre = centre == target
        cell = ixy[..., 1] * grid.nx
        cell += ixy[..., 0]
        return np.asarray(np.where(on_centre[..., 0] & on_centre[..., 1], cell, float(_NO_KEY)))

    def _shadow_decide(
        self, wx: Float, wy: Float, h2: Float, key: NDArray[np.int64], seen: Bool
    ) -> tuple[Bool, Bool]:
        """Look the pairs up in the shadow tables, filling the rows the pairs in range need.

        Args:
            wx, wy: (shape) target -> UAV, m; h2 = wx² + wy². key: (shape) of
                :meth:`_table_keys`. seen: (shape) the pairs in range.

        Returns:
            ``(hidden, decided)``, (shape) each: the look-up shows the pair hidden; it
            decides the pair (seen or hidden). Pairs without a row are never decided.
        """
        store = self._shadow
        base = np.take(store.base, key, mode="clip")
        missing = seen & (base < 0)
        if missing.any():
            k = key[missing] - 1
            self._fill(k // store.n_cells, k % store.n_cells)
            base = np.take(store.base, key, mode="clip")
        col = _direction_bin(wx, wy, store.n_bins)
        at = base + col  # in the filler row 0 where base is 0; clipped to it where < 0
        lo = np.take(store.lo.reshape(-1), at, mode="clip")
        hi = np.take(store.hi.reshape(-1), at, mode="clip")
        rho = np.sqrt(h2)
        hidden = rho > hi * (1.0 + _DECIDE_MARGIN)
        decided = hidden | (rho <= lo * (1.0 - _DECIDE_MARGIN))
        return hidden, decided

    def _fill(self, slot: Int, cell: Int) -> None:
        """Compute the shadow-table rows of the (slot, cell) combinations given.

        The tables' rows are built in one pass over the cells any of them needs
        (planner._shadow_table.shadow_bounds_bands), each table getting its own cells only.
        """
        store = self._shadow
        keys = np.unique(slot.astype(np.int64) * store.n_cells + cell)
        slots = keys // store.n_cells
        cells = np.unique(keys % store.n_cells)
        todo = np.unique(slots).tolist()
        r = self.sensor_range
        bands = []
        for sl in todo:
            z0 = float(store.altitudes[sl])
            z_lo, z_hi = max(z0 - _ALTITUDE_BAND, 1e-9), z0 + _ALTITUDE_BAND
            reach = math.sqrt(max(r * r - z_lo * z_lo, 0.0)) if math.isfinite(r) else math.inf
            wanted = np.isin(cells, keys[slots == sl] % store.n_cells)
            bands.append(Band(z_lo, z_hi, reach, wanted))
        rows = shadow_bounds_bands(
            self._geometry, self.city.cells.centres[cells], bands, n_bins=store.n_bins
        )
        for sl, band, (lo, hi, exact_only) in zip(todo, bands, rows, strict=True):
            store.add_rows(sl, cells[band.wanted], lo, hi, exact_only)

    def _blocked(self, target: Float, w: Float, z: Float) -> Bool:
        """(n,) whether some building meets the segment: target (n, 2), w (n, 2), z (n,)."""
        fp = self._footprints
        # Step 1: the sub-segment P([0, max h / z]) that any building could block on.
        tau_any = np.minimum(fp.max_height / z, 1.0)  # (n,)
        far = target + tau_any[:, None] * w  # (n, 2) m
        x_lo, x_hi = np.minimum(target[:, 0], far[:, 0]), np.maximum(target[:, 0], far[:, 0])
        y_lo, y_hi = np.minimum(target[:, 1], far[:, 1]), np.maximum(target[:, 1], far[:, 1])
        cb = fp.cull_box
        # (B, n), pairs along the fast axis: long contiguous inner loops.
        near = (cb[:, 2:3] >= x_lo) & (cb[:, 0:1] <= x_hi)
        near &= (cb[:, 3:4] >= y_lo) & (cb[:, 1:2] <= y_hi)
        bld, pair = np.nonzero(near)  # candidates, (C,) each
        tau_h = np.minimum(fp.height[bld] / z[pair], 1.0)  # (C,) blocking reach, Eq. 45
        o, d = target[pair], w[pair]
        # Step 2: exact for rectangles, a necessary condition for the other footprints.
        hit = _meets_open_box(o, d, fp.box[bld], tau_h)
        if not fp.all_boxes:
            rest = np.flatnonzero(hit & ~fp.is_box[bld])
            if rest.size:
                hit[rest] = self._meets_polygons(o[rest], d[rest], bld[rest], tau_h[rest])
        blocked = np.zeros(len(z), dtype=bool)
        blocked[pair[hit]] = True
        return blocked

    def _meets_polygons(self, o: Float, d: Float, bld: Int, tau_h: Float) -> Bool:
        """Step 3 for candidates on non-rectangular footprints, one vertex count at a time."""
        fp = self._footprints
        out = np.zeros(len(bld), dtype=bool)
        group_of = fp.group[bld]
        for g, grp in enumerate(fp.groups):
            sel = np.flatnonzero(group_of == g)
            k = grp.start.shape[1]
            step = max(1, _CHUNK_ELEMENTS // ((k + 1) * k))
            for lo in range(0, sel.size, step):
                part = sel[lo : lo + step]
                rows = fp.row[bld[part]]
                out[part] = _meets_open_polygon(
                    o[part], d[part], tau_h[part], grp.start[rows], grp.end[rows]
                )
        return out


def _direction_bin(wx: Float, wy: Float, n_bins: int) -> NDArray[np.intp]:
    """The shadow-table bin of the direction (wx, wy), target -> UAV: one of n_bins."""
    col = np.floor(np.arctan2(wy, wx) * (n_bins / (2.0 * math.pi))).astype(np.intp)
    if n_bins & (n_bins - 1) == 0:
        col &= n_bins - 1  # = col % n_bins for a power of two, negative col included
    else:
        col %= n_bins
    return col


def _pick(a: Float, at: tuple[Int, ...]) -> Float:
    """(n, D) the rows of ``a`` (..., D) that numpy broadcasting pairs with the multi-indices
    ``at`` (n,) each of the broadcast batch shape (leading axes added, length-1 axes repeated)."""
    batch = a.shape[:-1]
    lead = len(at) - len(batch)
    index = tuple(0 if m == 1 else i for i, m in zip(at[lead:], batch, strict=True))
    if any(m != 1 for m in batch):  # an index array: advanced indexing gives (n, D)
        return np.asarray(a[index])
    return np.broadcast_to(a[index], (len(at[0]), a.shape[-1]))


def _meets_open_box(o: Float, d: Float, box: Float, tau_h: Float) -> Bool:
    """Whether o + τ·d, τ in [0, tau_h], meets the open box (C, 4); o, d (C, 2), tau_h (C,).

    The slab method, both axes at once: per axis the open τ-interval on which
    box_lo < o + τ·d < box_hi; they and the closed [0, tau_h] intersect iff the largest
    lower end is below the smallest upper end (tau_h > 0 always).
    """
    a, b = box[:, :2], box[:, 2:]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ta = (a - o) / d
        tb = (b - o) / d
    lo = np.minimum(ta, tb)
    hi = np.maximum(ta, tb)
    flat = d == 0.0  # parallel to that axis: inside the slab everywhere or nowhere
    if flat.any():
        inside = (a < o) & (o < b)
        lo = np.where(flat, np.where(inside, -np.inf, np.inf), lo)
        hi = np.where(flat, np.where(inside, np.inf, -np.inf), hi)
    enter = np.maximum(np.maximum(lo[:, 0], lo[:, 1]), 0.0)
    leave = np.minimum(np.minimum(hi[:, 0], hi[:, 1]), tau_h)
    return np.asarray(enter < leave)


def _meets_open_polygon(o: Float, d: Float, tau_h: Float, q: Float, q_next: Float) -> Bool:
    """Whether o + τ·d, τ in [0, tau_h], meets the open polygon with edges q -> q_next.

    Shapes: o, d (C, 2), tau_h (C,), q and q_next (C, K, 2), map frame, m.

    The segment is cut at every τ where it crosses the line of an edge not parallel to it.
    That includes every point where it touches the boundary: a run along edges parallel to it
    ends at vertices shared with non-parallel edges, whose lines it crosses there. Between two
    consecutive cuts the segment is wholly inside, wholly outside or wholly on the boundary,
    so the midpoint of each piece decides; a midpoint on an edge is boundary, not interior.
    """
    n = len(q)
    e = q_next - q  # (C, K, 2) edge vectors
    g = q - o[:, None, :]  # (C, K, 2) vertex relative to the target
    dx, dy = d[:, 0:1], d[:, 1:2]  # (C, 1)
    denom = dx * e[..., 1] - dy * e[..., 0]  # (C, K) d x e
    offset = g[..., 0] * e[..., 1] - g[..., 1] * e[..., 0]  # (C, K) g x e = e x (o - q)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        crossing = offset / denom
    # A parallel edge (or d = 0, the UAV straight overhead) adds the cut τ = 0 it already has.
    cut = np.clip(np.where(denom != 0.0, crossing, 0.0), 0.0, tau_h[:, None])
    cuts = np.sort(
        np.concatenate([np.zeros((n, 1)), cut, tau_h[:, None]], axis=1), axis=1
    )  # (C, K + 2)
    piece = cuts[:, 1:] > cuts[:, :-1]  # (C, K + 1) non-empty pieces
    mid = 0.5 * (cuts[:, 1:] + cuts[:, :-1])
    mx = (o[:, 0:1] + mid * dx)[:, :, None]  # (C, K + 1, 1) m
    my = (o[:, 1:2] + mid * dy)[:, :, None]
    q1x, q1y = q[:, None, :, 0], q[:, None, :, 1]  # (C, 1, K)
    q2x, q2y = q_next[:, None, :, 0], q_next[:, None, :, 1]
    ey = e[:, None, :, 1]
    # e x (m - q) = e x (o - q) + τ_m·(e x d), (C, K + 1, K): exactly 0 on every piece of a
    # run along an edge whenever that edge's parallelism and collinearity are exact.
    side = offset[:, None, :] - mid[:, :, None] * denom[:, None, :]
    # Even-odd rule, ray towards +x, half-open in y: the ray meets the edge iff the edge
    # straddles the midpoint's y and the midpoint lies on its left for an upward edge (right
    # for a downward one).
    straddle = (q1y > my) != (q2y > my)
    ray_hits = straddle & (side != 0.0) & ((side > 0.0) == (ey > 0.0))
    on_edge = (
        (side == 0.0)
        & (np.minimum(q1x, q2x) <= mx)
        & (mx <= np.maximum(q1x, q2x))
        & (np.minimum(q1y, q2y) <= my)
        & (my <= np.maximum(q1y, q2y))
    )
    inside = (np.count_nonzero(ray_hits, axis=2) % 2 == 1) & ~np.any(on_edge, axis=2)
    return np.asarray(np.any(inside & piece, axis=1))


def line_of_sight_reference(city: CityMap, uav_xyz: ArrayLike, target_xy: ArrayLike) -> bool:
    """Condition (a) of Eq. 45 for one ray, decided building by building and edge by edge.

    A deliberately plain implementation of the same boundary convention as
    :class:`VisibilityModel` (no range test here), for cross-checking and benchmarking it.
    Along the ray from the UAV (t = 0) to the target (t = 1) a building of height h can block
    only on t > t_h = 1 − h / z_u. The 2-D sub-segment from the target back to P(max(t_h, 0)),
    that is target + s·(UAV − target) for s up to 1 − max(t_h, 0) = min(h / z_u, 1), is
    intersected with every edge (in a point, or along a collinear edge), and the midpoint of
    each piece between intersections that does not run along an edge is tested for lying
    strictly inside the footprint.

    Args:
        city: the map.
        uav_xyz: (3,) UAV position, map frame, m; z > 0.
        target_xy: (2,) target ground point, m.

    Returns:
        True when no building's interior meets the segment.

    Raises:
        ValueError: wrong shapes, non-finite values or a UAV at or below the ground.
    """
    ux, uy, uz = (float(v) for v in np.asarray(uav_xyz, dtype=float).reshape(3))
    tx, ty = (float(v) for v in np.asarray(target_xy, dtype=float).reshape(2))
    if not all(math.isfinite(v) for v in (ux, uy, uz, tx, ty)):
        raise ValueError("uav_xyz and target_xy must be finite")
    if uz <= 0.0:
        raise ValueError(f"the UAV altitude must be > 0 m (above the ground), not {uz}")
    for building in city.buildings:
        reach = min(building.height / uz, 1.0)
        vertices = [(float(x), float(y)) for x, y in building.footprint]
        if _reference_segment_enters(tx, ty, ux - tx, uy - ty, reach, vertices):
            return False
    return True


def _reference_segment_enters(
    ax: float,
    ay: float,
    rx: float,
    ry: float,
    s_max: float,
    vertices: list[tuple[float, float]],
) -> bool:
    """Whether the 2-D segment a + s·r, 0 <= s <= s_max, meets the open polygon."""
    if rx == 0.0 and ry == 0.0:
        return _reference_strictly_inside(ax, ay, vertices)
    cuts = [0.0, s_max]  # parameters s where the segment meets an edge
    along = []  # (s_lo, s_hi) where it runs along a collinear edge
    for j, (px, py) in enumerate(vertices):
        qx, qy = vertices[(j + 1) % len(vertices)]
        sx, sy = qx - px, qy - py
        gx, gy = px - ax, py - ay
        denom = rx * sy - ry * sx
        if denom != 0.0:
            s = (gx * sy - gy * sx) / denom
            u = (gx * ry - gy * rx) / denom
            if 0.0 <= s <= s_max and 0.0 <= u <= 1.0:
                cuts.append(s)
        elif gx * ry - gy * rx == 0.0:  # collinear: the overlap ends at vertices or ends
            sp, sq = (
                ((px - ax) / rx, (qx - ax) / rx)
                if abs(rx) >= abs(ry)
                else ((py - ay) / ry, (qy - ay) / ry)
            )
            cuts.extend(s for s in (sp, sq) if 0.0 <= s <= s_max)
            along.append((min(sp, sq), max(sp, sq)))
    cuts.sort()
    for s0, s1 in pairwise(cuts):
        s = (s0 + s1) / 2.0
        if (
            s1 > s0
            and not any(lo <= s <= hi for lo, hi in along)
            and _reference_strictly_inside(ax + s * rx, ay + s * ry, vertices)
        ):
            return True
    return False


def _reference_strictly_inside(x: float, y: float, vertices: list[tuple[float, float]]) -> bool:
    """Even-odd ray casting; a point on an edge is not inside."""
    inside = False
    for j, (px, py) in enumerate(vertices):
        qx, qy = vertices[(j + 1) % len(vertices)]
        if (
            (qx - px) * (y - py) == (qy - py) * (x - px)
            and min(px, qx) <= x <= max(px, qx)
            and min(py, qy) <= y <= max(py, qy)
        ):
            return False
        if (py > y) != (qy > y):
            x_cross = px + (y - py) * (qx - px) / (qy - py)
            if x < x_cross:
                inside = not inside
    return inside
