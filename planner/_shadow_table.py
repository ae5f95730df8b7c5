"""Per-cell shadow tables: Eq. 45 answered by a look-up for most pairs, exactly for the rest.

Fix a ground point T (a cell centre) and a band of UAV altitudes [z_lo, z_hi]. Seen from T, a
UAV at horizontal offset ρ·(cos θ, sin θ) and altitude z is hidden by a building b iff the 2-D
sub-segment from T of length s_b·ρ, s_b = min(h_b / z, 1) (planner.visibility's reduction to
2-D), meets the open footprint, that is iff s_b·ρ > a_b(θ), a_b(θ) being the distance from T to
where the ray of direction θ first enters the footprint's interior (∞ if it never does). So
the UAV sees T iff ρ ≤ ρ*(θ) = min_b a_b(θ) / s_b (and |r| < R_C).

The table splits the directions into ``n_bins`` equal bins (widened by ``_WIDEN`` rad) and
stores, per bin, a lower bound ``lo`` and an upper bound ``hi`` of ρ*(θ) over the bin, valid
for every altitude of the band:

* ``lo``: for every building near enough to matter, the smallest of a_b on the two rays
  bounding the bin, |v − T| for each footprint vertex v in the bin and the distance to the
  nearest point of each edge when that point is in the bin, divided by the largest s_b of the
  band. Between two of these directions a_b is the distance along θ to one edge's line, a
  convex function of θ whose minimum is at an end or at the nearest point, so this bounds
  a_b from below over the whole bin, for any simple polygon.
* ``hi``: for a convex footprint whose interior both bounding rays cross (then so does every
  ray between them), the largest of a_b on the two rays and |v − T| for the vertices in the
  bin, divided by the smallest s_b of the band; ∞ when no single convex footprint covers
  the bin. a_b is then continuous and convex between vertices, so this bounds it from above.
  A non-convex footprint bounds ``hi`` through its largest convex pieces (ShadowGeometry):
  a piece lies inside the footprint, so a_b(θ) <= a_piece(θ) and the piece's bound holds.

A pair with ρ ≤ lo is seen (range permitting), one with ρ > hi is hidden, and one in between
(a shadow's edge crosses the bin) goes to the exact kernel: the look-up never changes an
answer. Cells whose centre lies in or within ``_NEAR`` m of a building's bounding box are
left to the exact kernel altogether: there the boundary conventions decide.

Cost: a row is filled per (point, building near enough, bin the footprint spans), about 200
a point on a Table 1 city, each with its two boundary rays. Per-entry values are spread over
rays and rows by np.repeat, the two rays of every bin are paired by one minimum (maximum) over
adjacent rays, a band's rows are all reduced (those of another band's buildings with divisor
0, hence ∞), the slab test's rays parallel to an axis are found per entry, and a vertex's
second side is reduced only where it falls in another bin. Each of these gives the same
floating-point operations on the same values, so the rows are unchanged bit for bit.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
from numpy.typing import NDArray

from .citymap import CityMap

__all__ = ["SHADOW_TABLE_VERSION", "Band", "ShadowGeometry", "shadow_bounds", "shadow_bounds_bands"]

Float = NDArray[np.float64]
Int = NDArray[np.int64]
Bool = NDArray[np.bool_]

# The construction's version: rows kept outside the process (a disk cache) are valid only for
# the version that built them. Raise it whenever a change to this module changes any row.
SHADOW_TABLE_VERSION = 2

# Each bin is widened by this much on both sides, rad, so that a direction rounded into the
# neighbouring bin is still covered (atan2 and the bin arithmetic err by ~1e-15 rad).
_WIDEN = 1e-9
# A cell centre this close to a bounding box (m) is decided by the exact kernel only.
_NEAR = 1e-6
# The convex pieces of a non-convex footprint kept for ``hi``, the largest first: each piece
# adds an entry per near cell to the construction, and the small ones rarely cover a bin.
_MAX_PIECES = 4
# Entries (cell, building, bin) per vectorised pass: bounds the temporaries to a few MiB.
_CHUNK = 2**15


@dataclass(frozen=True, eq=False)
class ShadowGeometry:
    """Footprints padded to a common vertex count, for the table construction.

    Attributes:
        vertices: (B, K, 2) footprint vertices, the last one repeated as padding, m.
        box: (B, 4) bounding box xmin, ymin, xmax, ymax, m.
        height: (B,) m.
        convex: (B,) the footprint is convex (only those bound ``hi``).
        is_box: (B,) the footprint is an axis-aligned rectangle.
        n_vertices: (B,) the footprint's own vertex count (the rest of ``vertices`` pads).
        hi_only: (B,) the row is a convex piece of a non-convex footprint
            (:func:`_convex_pieces`), appended after the footprints: it bounds ``hi`` only.

    The pieces of a non-convex footprint lie inside it, so a ray that enters a piece's
    interior has entered the footprint's by then: a_b(θ) <= a_piece(θ), and a piece's upper
    bound on a_piece over a bin is one on a_b (with the footprint's height, the same s_b).
    """

    vertices: Float
    box: Float
    height: Float
    convex: Bool
    is_box: Bool
    n_vertices: Int
    hi_only: Bool

    @staticmethod
    def of(city: CityMap) -> ShadowGeometry:
        fps = [np.asarray(b.footprint, dtype=float) for b in city.buildings]
        heights = [b.height for b in city.buildings]
        n_real = len(fps)
        for i in range(n_real):
            if not _is_convex(fps[i]):
                pieces = _convex_pieces(fps[i])
                pieces.sort(key=_area, reverse=True)
                del pieces[_MAX_PIECES:]
                fps.extend(pieces)
                heights.extend([heights[i]] * len(pieces))
        k = max((len(fp) for fp in fps), default=3)
        vertices = np.zeros((len(fps), k, 2))
        for i, fp in enumerate(fps):
            vertices[i, : len(fp)] = fp
            vertices[i, len(fp) :] = fp[-1]
        box = np.array(
            [[*fp.min(axis=0), *fp.max(axis=0)] for fp in fps], dtype=float
        ).reshape(-1, 4)
        height = np.array(heights, dtype=float)
        hi_only = np.arange(len(fps)) >= n_real
        convex = np.array([_is_convex(fp) for fp in fps], dtype=bool) | hi_only
        is_box = np.array(
            [len(fp) == 4 and np.all(np.sum(fp == np.roll(fp, -1, axis=0), axis=1) == 1)
             for fp in fps], dtype=bool,
        )
        n_vertices = np.array([len(fp) for fp in fps], dtype=np.int64)
        return ShadowGeometry(vertices, box, height, convex, is_box, n_vertices, hi_only)


def _is_convex(fp: Float) -> bool:
    """Whether the simple polygon (K, 2) is convex (collinear vertices allowed)."""
    e = np.roll(fp, -1, axis=0) - fp
    cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    return bool(np.all(cross >= 0.0) or np.all(cross <= 0.0))


# Shewchuk's error bound for the floating-point 2-D orientation determinant: when |det| is
# above it, its sign is the exact one (J. R. Shewchuk, Adaptive precision floating-point
# arithmetic and fast robust geometric predicates, 1997, ccwerrboundA).
_ORIENT_BOUND = (3.0 + 16.0 * 2.0**-53) * 2.0**-53


def _orient(a: tuple[float, float], b: tuple[float, float], c: tuple[float, float]) -> int:
    """The exact sign of (b − a) × (c − a): 1 for a left turn, −1 right, 0 collinear."""
    left = (b[0] - a[0]) * (c[1] - a[1])
    right = (b[1] - a[1]) * (c[0] - a[0])
    det = left - right
    if abs(det) > _ORIENT_BOUND * (abs(left) + abs(right)):
        return 1 if det > 0.0 else -1
    fa = [Fraction(v) for v in a]
    exact = (Fraction(b[0]) - fa[0]) * (Fraction(c[1]) - fa[1]) - (
        Fraction(b[1]) - fa[1]) * (Fraction(c[0]) - fa[0])
    return (exact > 0) - (exact < 0)


def _convex_pieces(fp: Float) -> list[Float]:
    """Convex polygons (each (k, 2), counter-clockwise) with disjoint interiors inside the
    simple polygon ``fp`` (K, 2), made of its own vertices: a triangulation by ear clipping
    whose adjacent pieces are then merged while the union stays convex (Hertel and
    Mehlhorn). Every predicate is an exact orientation sign (:func:`_orient`), so every
    piece lies in the footprint whatever the rounding; where no ear is found (a degenerate
    outline) the part left is not covered, which only leaves ``hi`` looser there.
    """
    pts = [(float(x), float(y)) for x, y in fp]
    # The winding from the exact shoelace sum: a wrong sign would clip outside the outline.
    exact = [(Fraction(x), Fraction(y)) for x, y in pts]
    area = sum(p[0] * q[1] - p[1] * q[0] for p, q in zip(exact, exact[1:] + exact[:1],
                                                         strict=True))
    order = list(range(len(pts))) if area > 0 else list(range(len(pts)))[::-1]
    triangles: list[list[int]] = []
    diagonals: list[tuple[int, int]] = []  # (a, c): the edge c -> a of an ear, a -> c after
    while len(order) > 3:
        m = len(order)
        for i in range(m):
            a, b, c = order[i - 1], order[i], order[(i + 1) % m]
            if _orient(pts[a], pts[b], pts[c]) <= 0:
                continue  # not a strictly convex corner
            # An ear: no other vertex in the closed triangle (for a simple polygon the
            # diagonal a-c is then inside it, and so is the triangle). The bounding-box test
            # is exact too and spares most orientations.
            x0, x1 = min(pts[a][0], pts[b][0], pts[c][0]), max(pts[a][0], pts[b][0], pts[c][0])
            y0, y1 = min(pts[a][1], pts[b][1], pts[c][1]), max(pts[a][1], pts[b][1], pts[c][1])
            if any(
                x0 <= pts[p][0] <= x1 and y0 <= pts[p][1] <= y1
                and _orient(pts[a], pts[b], pts[p]) >= 0 and _orient(pts[b], pts[c], pts[p]) >= 0
                and _orient(pts[c], pts[a], pts[p]) >= 0
                for p in order if p not in (a, b, c)
            ):
                continue
            triangles.append([a, b, c])
            diagonals.append((a, c))
            del order[i]
            break
        else:
            break  # no ear (collinear runs): leave the rest uncovered
    if len(order) == 3 and _orient(pts[order[0]], pts[order[1]], pts[order[2]]) > 0:
        triangles.append(order)
    # Hertel-Mehlhorn: drop each diagonal whose two pieces form a convex union.
    pieces: list[list[int] | None] = list(triangles)
    owner: dict[tuple[int, int], int] = {}
    for i, piece in enumerate(triangles):
        for k in range(len(piece)):
            owner[piece[k], piece[(k + 1) % len(piece)]] = i
    for a, c in diagonals:
        pi, qi = owner.get((c, a)), owner.get((a, c))
        if pi is None or qi is None or pi == qi:
            continue
        p, q = pieces[pi], pieces[qi]
        union = None if p is None or q is None else _merge_at(pts, p, q, c, a)
        if union is None:
            continue
        pieces[pi], pieces[qi] = union, None
        del owner[c, a], owner[a, c]
        for k in range(len(union)):
            owner[union[k], union[(k + 1) % len(union)]] = pi
    return [np.array([pts[v] for v in piece]) for piece in pieces if piece is not None]


def _area(polygon: Float) -> float:
    """The area of a simple polygon (k, 2), m² (shoelace)."""
    x, y = polygon[:, 0], polygon[:, 1]
    return abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))) / 2.0


def _merge_at(
    pts: list[tuple[float, float]], p: list[int], q: list[int], u: int, v: int
) -> list[int] | None:
    """The union of the counter-clockwise convex pieces p (with the edge u -> v) and q (with
    v -> u) when it is convex (turns >= 0 at u and v, the only corners that change)."""
    s = p.index(v)
    pv = p[s:] + p[:s]  # v ... u
    t = q.index(u)
    qu = q[t:] + q[:t]  # u ... v
    union = pv + qu[1:-1]
    n = len(union)
    ends = (len(pv) - 1, 0)  # u and v in the union
    if all(_orient(pts[union[k - 1]], pts[union[k]], pts[union[(k + 1) % n]]) >= 0
           for k in ends):
        return union
    return None


def _box_distance(points: Float, box: Float) -> Float:
    """(C, B) distance from each point (C, 2) to each box (B, 4), 0 inside, m."""
    dx = np.maximum(np.maximum(box[None, :, 0] - points[:, None, 0],
                               points[:, None, 0] - box[None, :, 2]), 0.0)
    dy = np.maximum(np.maximum(box[None, :, 1] - points[:, None, 1],
                               points[:, None, 1] - box[None, :, 3]), 0.0)
    return np.asarray(np.hypot(dx, dy))


@dataclass(frozen=True)
class Band:
    """One table's altitude band for :func:`shadow_bounds_bands`.

    Attributes:
        z_lo, z_hi: the altitudes the bounds hold for, m, 0 < z_lo <= z_hi.
        reach: the largest horizontal UAV offset in range, m: sqrt(R_C² − z_lo²).
        wanted: (C,) bool, the ground points whose rows this band needs.
    """

    z_lo: float
    z_hi: float
    reach: float
    wanted: Bool


def shadow_bounds(
    geometry: ShadowGeometry,
    targets: Float,
    *,
    z_lo: float,
    z_hi: float,
    reach: float,
    n_bins: int,
) -> tuple[Float, Float, Bool]:
    """The ``lo`` and ``hi`` bounds of ρ*(θ) per bin for ground points ``targets``.

    Args:
        geometry: the map's footprints.
        targets: (C, 2) ground points, m (cell centres).
        z_lo, z_hi: the altitude band the bounds hold for, m, 0 < z_lo <= z_hi.
        reach: the largest horizontal UAV offset in range, m: sqrt(R_C² − z_lo²).
        n_bins: directions per full turn; bin j covers θ in [j, j + 1]·2π/n_bins.

    Returns:
        ``(lo (C, n_bins), hi (C, n_bins), exact_only (C,))``, m; ``exact_only`` marks the
        points too close to a building for the bounds (their rows are meaningless).
    """
    band = Band(z_lo, z_hi, reach, np.ones(len(targets), dtype=bool))
    return shadow_bounds_bands(geometry, targets, [band], n_bins=n_bins)[0]


def shadow_bounds_bands(
    geometry: ShadowGeometry, targets: Float, bands: Sequence[Band], *, n_bins: int
) -> list[tuple[Float, Float, Bool]]:
    """:func:`shadow_bounds` of several altitude bands at once, each for its wanted points.

    The rays, their entries into the footprints and the vertex terms do not depend on the
    altitude; they are found once per (point, building) that some band needs, and only the
    division by s_b and the choice of buildings are made per band. Every row is therefore
    the one :func:`shadow_bounds` gives for that band alone, bit for bit.

    Returns:
        Per band, ``(lo, hi, exact_only)`` of its wanted points, in ascending order.
    """
    n_cells = len(targets)
    out = [(np.full((int(np.count_nonzero(bd.wanted)), n_bins), np.inf),
            np.full((int(np.count_nonzero(bd.wanted)), n_bins), np.inf)) for bd in bands]
    n_b = len(geometry.height)
    if n_b == 0 or n_cells == 0:
        return [(lo, hi, np.zeros(len(lo), dtype=bool)) for lo, hi in out]
    s_max, s_min, near_of = [], [], []
    dist = _box_distance(targets, geometry.box)  # (C, B)
    exact_only = np.any(dist <= _NEAR, axis=1)
    for bd in bands:
        with np.errstate(divide="ignore"):
            s_max.append(np.minimum(geometry.height / bd.z_lo, 1.0))  # (B,) largest s_b
            s_min.append(np.minimum(geometry.height / bd.z_hi, 1.0))  # (B,) smallest
        # A building farther than s_b·reach cannot block any UAV in range.
        near_of.append((dist < s_max[-1][None, :] * bd.reach * (1.0 + 1e-6) + _NEAR)
                       & ~exact_only[:, None] & bd.wanted[:, None])
    near = functools.reduce(np.logical_or, near_of)
    cell, bld = np.nonzero(near)  # entries, (E,)
    if cell.size == 0:
        return [(lo, hi, exact_only[bd.wanted]) for (lo, hi), bd in zip(out, bands, strict=True)]
    t = targets[cell]  # (E, 2)
    v = geometry.vertices[bld] - t[:, None, :]  # (E, K, 2) relative to T
    box = geometry.box[bld]
    centre = np.arctan2(0.5 * (box[:, 1] + box[:, 3]) - t[:, 1],
                        0.5 * (box[:, 0] + box[:, 2]) - t[:, 0])  # (E,)
    # T is outside the bounding box, which therefore spans less than π as seen from T:
    # vertex directions relative to the centre's need no unwrapping beyond (−π, π].
    rel = np.arctan2(v[..., 1], v[..., 0]) - centre[:, None]
    rel = (rel + math.pi) % (2.0 * math.pi) - math.pi
    v_ang = centre[:, None] + rel  # (E, K) unwrapped vertex directions
    e = np.empty_like(v)  # (E, K, 2) edges, np.roll(v, -1, axis=1) - v
    np.subtract(v[:, 1:], v[:, :-1], out=e[:, :-1])
    np.subtract(v[:, 0], v[:, -1], out=e[:, -1])
    vx, vy, ex, ey = v[..., 0], v[..., 1], e[..., 0], e[..., 1]
    ee = ex * ex + ey * ey  # the sums over the last axis, written out
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(ee > 0.0, -(vx * ex + vy * ey) / ee, 0.0)
    u = np.minimum(np.maximum(u, 0.0), 1.0)
    foot = v + u[..., None] * e  # (E, K, 2) nearest point of each edge to T
    f_ang = centre[:, None] + (
        (np.arctan2(foot[..., 1], foot[..., 0]) - centre[:, None] + math.pi) % (2.0 * math.pi)
        - math.pi
    )
    v_dist = np.hypot(v[..., 0], v[..., 1])
    f_dist = np.hypot(foot[..., 0], foot[..., 1])
    width = 2.0 * math.pi / n_bins
    cols = [v_ang[:, k] for k in range(v_ang.shape[1])]  # min/max column by column
    j0 = np.floor((functools.reduce(np.minimum, cols) - 2 * _WIDEN) / width).astype(np.int64)
    j1 = np.floor((functools.reduce(np.maximum, cols) + 2 * _WIDEN) / width).astype(np.int64)
    count = j1 - j0 + 1  # bins each entry spans
    # Boundary rays: entry i has rays j0..j1 + 1, row i·(its count + 1) + q being the ray
    # at the low side of bin j0 + q; one per boundary (rounding of a direction, 1e-15 rad,
    # moves no answer: vertices within 2·_WIDEN of a boundary count on both of its sides,
    # and a ray that crosses a footprint by less than 1e-9 relative counts as missing it).
    n_rays = count + 1
    ray_start = np.cumsum(n_rays) - n_rays
    ent = np.repeat(np.arange(len(cell)), n_rays)  # (R,) entry of each ray
    # Per-entry values are spread over an entry's rays (or rows) by np.repeat, the same
    # values as gathering them by ``ent`` (or ``row_ent``) in fewer memory passes.
    # Ray q of entry i has direction j0 + q: its table entry is j0 + q + offset.
    offset, cos_t, sin_t = _direction_table(n_bins)
    j = np.repeat(j0 - ray_start + offset, n_rays)
    j += np.arange(len(ent))
    if int(j0.min()) >= -offset and int(j1.max()) + 1 < len(cos_t) - offset:
        dx, dy = cos_t[j], sin_t[j]  # (R,) each, cos and sin of the rays
    else:
        dx, dy = _ray_directions(j - offset, n_bins)
    boxed = geometry.is_box[bld]
    if boxed.all():
        x0, x1, y0, y1 = (np.repeat(side, n_rays) for side in _box_sides(box, t))
        near, first, crosses = _ray_entry_box(
            x0, x1, y0, y1, dx, dy, _parallel_rays(j0, j1, ray_start, n_bins)
        )
    else:
        near = np.empty(len(ent))
        first = np.empty(len(ent))
        crosses = np.empty(len(ent), dtype=bool)
        ray_boxed = boxed[ent]
        sel = np.flatnonzero(ray_boxed)
        if sel.size:
            es = ent[sel]
            x0, x1, y0, y1 = (side[es] for side in _box_sides(box, t))
            near[sel], first[sel], crosses[sel] = _ray_entry_box(
                x0, x1, y0, y1, dx[sel], dy[sel]
            )
        # By vertex count, rounded up to a power of two: the edges past a footprint's own
        # are its padding, of length 0, which no ray meets; the closing edge is the last.
        k_all = v.shape[1]
        width_of = np.minimum(2 ** np.ceil(np.log2(geometry.n_vertices[bld])), k_all - 1)
        ray_width = width_of.astype(np.int64)[ent]
        for k in np.unique(ray_width[~ray_boxed]).tolist():
            sel = np.flatnonzero(~ray_boxed & (ray_width == k))
            es = ent[sel]
            keep = np.r_[0:k, k_all - 1]
            near[sel], first[sel], crosses[sel] = _ray_entry_polygon(
                v[es][:, keep], e[es][:, keep], dx[sel], dy[sel]
            )
    # Per bin row: its two boundary rays, rays r and r + 1 of the same entry. The pairwise
    # minimum, maximum and conjunction are taken over every adjacent pair of rays at once
    # (the pairs that straddle two entries are left out by the gather).
    row_ent = np.repeat(np.arange(len(cell)), count)  # (EB,)
    low = np.arange(len(row_ent)) + row_ent  # the low ray of each row (one extra per entry)
    bin_start = np.cumsum(count) - count
    lo_c = np.minimum(near[:-1], near[1:])[low]
    crossed = (crosses[:-1] & crosses[1:])[low]
    if not geometry.convex.all():
        crossed &= np.repeat(geometry.convex[bld], count)
    # hi_c > 0 where crossed (T is outside the box): ∞ elsewhere makes hi_c / s_b ∞ for
    # every s_b >= 0, the ∞ the bound is where no convex footprint covers the bin.
    hi_c = np.where(crossed, np.maximum(first[:-1], first[1:])[low], np.inf)
    # Vertices and nearest edge points: each counts in the bin(s) its direction lies in.
    # A direction's two sides fall in different bins only within 2·_WIDEN of a boundary;
    # elsewhere the second side's row is the first's, where the minimum (maximum) has
    # nothing left to do, so only the directions whose rows differ are reduced again.
    for ang, dist_k, into_hi in ((v_ang, v_dist, True), (f_ang, f_dist, False)):
        rows = []
        for side in (-2 * _WIDEN, 2 * _WIDEN):
            jb = np.floor((ang + side) / width).astype(np.int64) - j0[:, None]  # (E, K)
            rows.append(bin_start[:, None] + np.minimum(np.maximum(jb, 0), count[:, None] - 1))
        row, dist_r = rows[0].ravel(), dist_k.ravel()
        np.minimum.at(lo_c, row, dist_r)
        if into_hi:
            np.maximum.at(hi_c, row, dist_r)
        other = np.flatnonzero(rows[1].ravel() != row)
        if other.size:
            row, dist_r = rows[1].ravel()[other], dist_r[other]
            np.minimum.at(lo_c, row, dist_r)
            if into_hi:
                np.maximum.at(hi_c, row, dist_r)
    if geometry.hi_only.any():  # a piece's entry into it bounds a_b from above only
        lo_c[np.repeat(geometry.hi_only[bld], count)] = np.inf
    col = np.repeat(j0 - bin_start, count) + np.arange(len(row_ent))  # the same integers
    col %= n_bins
    results = []
    for bd, (lo, hi), smax, smin, nb in zip(bands, out, s_max, s_min, near_of, strict=True):
        if len(lo) == 0:
            results.append((lo, hi, exact_only[bd.wanted]))
            continue
        slot = np.cumsum(bd.wanted) - 1  # row of each wanted point in this band's arrays
        mine = nb[cell, bld]  # (E,) the entries of this band's buildings
        # Every row is reduced; an entry not of this band gets divisors 0 (its lo_c > 0, T
        # being outside the box, gives lo = ∞; sm = 0 gives hi = ∞) and row 0 of the arrays,
        # so that its rows leave every minimum as it is.
        ent_at = np.where(mine, slot[cell], 0) * n_bins  # (E,) the entry's row start
        sx = np.repeat(np.where(mine, smax[bld], 0.0), count)  # (EB,) each row's largest s_b
        sm = np.repeat(np.where(mine, smin[bld], 0.0), count)  # and its smallest
        at = np.repeat(ent_at, count)
        at += col
        with np.errstate(divide="ignore", invalid="ignore"):
            lo_b = lo_c / sx
            hi_b = hi_c / sm  # ∞ where sm = 0 (hi_c > 0) or hi_c = ∞, as for no crossing
        undefined = np.isnan(lo_b)
        if undefined.any():
            lo_b[undefined] = np.inf
        # Reduce over the buildings of each point (a minimum: the order does not matter).
        np.minimum.at(lo.reshape(-1), at, lo_b)
        np.minimum.at(hi.reshape(-1), at, hi_b)
        results.append((lo, hi, exact_only[bd.wanted]))
    return results


def _box_sides(box: Float, t: Float) -> tuple[Float, Float, Float, Float]:
    """(E,) each: x0, x1, y0, y1 of the boxes (E, 4) relative to the points t (E, 2).

    Rounding is monotonic, so these are the extreme vertex coordinates of the footprint
    relative to t, bit for bit: min_k (v_k − t) = (min_k v_k) − t.
    """
    return (box[:, 0] - t[:, 0], box[:, 2] - t[:, 0], box[:, 1] - t[:, 1], box[:, 3] - t[:, 1])


@functools.lru_cache(maxsize=8)
def _direction_table(n_bins: int) -> tuple[int, Float, Float]:
    """``(offset, cos, sin)``: cos and sin of the ray directions j·2π/n_bins for
    j = −offset .. 2·n_bins + 3 (the unwrapped directions of the bin boundaries), entry
    j + offset. The same float products as ``j * width``, hence the same values."""
    offset = n_bins + 4
    theta = np.arange(-offset, 2 * n_bins + 4) * (2.0 * math.pi / n_bins)
    cos, sin = np.cos(theta), np.sin(theta)
    cos.setflags(write=False)
    sin.setflags(write=False)
    return offset, cos, sin


def _ray_directions(j: Int, n_bins: int) -> tuple[Float, Float]:
    """(n,) each: cos and sin of the ray directions j·2π/n_bins, j (n,) int, from
    :func:`_direction_table` (computed directly for j outside it, which does not occur)."""
    offset, cos, sin = _direction_table(n_bins)
    if j.size and (int(j.min()) < -offset or int(j.max()) >= len(cos) - offset):
        theta = j * (2.0 * math.pi / n_bins)
        return np.cos(theta), np.sin(theta)
    return cos[j + offset], sin[j + offset]


@functools.lru_cache(maxsize=8)
def _zero_directions(n_bins: int) -> tuple[Int, Int]:
    """The j of :func:`_direction_table` whose cos, and those whose sin, is exactly 0
    (for the bin counts in use only sin at j = 0)."""
    offset, cos, sin = _direction_table(n_bins)
    return np.flatnonzero(cos == 0.0) - offset, np.flatnonzero(sin == 0.0) - offset


def _parallel_rays(
    j0: Int, j1: Int, ray_start: Int, n_bins: int
) -> tuple[Int, Int] | None:
    """The rays (indices into the rays j0..j1 + 1 of each entry, entry i's first at
    ``ray_start[i]``) whose cos, and those whose sin, is exactly 0: found per entry from
    :func:`_zero_directions` rather than by scanning every ray. None when some ray lies
    outside the direction table (its directions are then computed directly)."""
    offset, cos, _ = _direction_table(n_bins)
    if j0.size and (int(j0.min()) < -offset or int(j1.max()) + 1 >= len(cos) - offset):
        return None
    found = []
    for zeros in _zero_directions(n_bins):
        at = [ray_start[i] + (z - j0[i])
              for z in zeros.tolist() for i in [np.flatnonzero((j0 <= z) & (z <= j1 + 1))]]
        found.append(np.concatenate(at) if at else np.zeros(0, dtype=np.int64))
    return found[0], found[1]


def _ray_entry_box(
    x0: Float, x1: Float, y0: Float, y1: Float, dx: Float, dy: Float,
    parallel: tuple[Int, Int] | None = None,
) -> tuple[Float, Float, Bool]:
    """:func:`_ray_entry_polygon` for axis-aligned rectangles, by the slab method.

    Args:
        x0, x1, y0, y1: (n,) the rectangle relative to T, m. dx, dy: (n,) cos and sin of
            the ray directions.
        parallel: the rays with dx = 0, and those with dy = 0, exactly, when the caller
            knows them (:func:`_parallel_rays`); found by a scan otherwise.

    The ray meets the closed box on [enter, leave] when enter <= leave; its first boundary
    point is then at ``enter`` (T is outside the box). A ray that misses by rounding is
    covered by the vertex candidates of its bin, so no tolerance is needed here.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        ax, bx = x0 / dx, x1 / dx
        ay, by = y0 / dy, y1 / dy
    lo_x, hi_x = np.minimum(ax, bx), np.maximum(ax, bx)
    lo_y, hi_y = np.minimum(ay, by), np.maximum(ay, by)
    # A ray parallel to an axis (d = 0 exactly) meets that slab everywhere or nowhere.
    for axis, (d, s0, s1, lo_s, hi_s) in enumerate(
        ((dx, x0, x1, lo_x, hi_x), (dy, y0, y1, lo_y, hi_y))
    ):
        par = np.flatnonzero(d == 0.0) if parallel is None else parallel[axis]
        if par.size:
            inside = (s0[par] < 0.0) & (s1[par] > 0.0)
            lo_s[par] = np.where(inside, -np.inf, np.inf)
            hi_s[par] = np.where(inside, np.inf, -np.inf)
    enter = np.maximum(lo_x, lo_y, out=lo_x)
    np.maximum(enter, 0.0, out=enter)
    leave = np.minimum(hi_x, hi_y, out=hi_x)
    meets = enter <= leave
    near = np.where(meets, enter, np.inf)
    # meets & (leave − enter > 1e-9·(1 + |leave|)), the same operations in place.
    tol = np.abs(leave)
    tol += 1.0
    tol *= 1e-9
    np.subtract(leave, enter, out=leave)
    crosses = meets & (leave > tol)
    return near, near, crosses


def _ray_entry_polygon(
    v: Float, e: Float, dx: Float, dy: Float
) -> tuple[Float, Float, Bool]:
    """Where rays from T first meet a footprint's boundary, and whether they cross it.

    Args:
        v: (n, K, 2) footprint vertices relative to T, m. e: (n, K, 2) the edges to the
            next vertex, m.
        dx, dy: (n,) cos and sin of the ray directions.

    Returns:
        ``(near, first, crosses)``, each (n,): ``near`` the distance to the first boundary
        point on the ray, counting points missed by rounding (∞ if none), a lower bound of
        the entry a_b(θ) for any polygon; ``first`` the same without them, a_b(θ) itself
        for a convex footprint the ray crosses; ``crosses`` whether the ray meets the
        boundary at two points farther apart than rounding, which for a convex footprint
        means that it crosses its interior.
    """
    near = np.full(len(dx), np.inf)
    first = np.full(len(dx), np.inf)
    last = np.full(len(dx), -np.inf)
    for k in range(v.shape[1]):
        vx, vy, ex, ey = v[:, k, 0], v[:, k, 1], e[:, k, 0], e[:, k, 1]
        denom = dx * ey - dy * ex  # d × e
        with np.errstate(divide="ignore", invalid="ignore"):
            r = (vx * ey - vy * ex) / denom  # (v × e) / (d × e), along the ray
            s = (vx * dy - vy * dx) / denom  # (v × d) / (d × e), along the edge
        # The lower bound takes edges the ray misses by rounding too; the crossing test only
        # edges it meets. A parallel edge on the ray begins at a vertex, counted elsewhere.
        hit = (denom != 0.0) & (r >= 0.0)
        near = np.minimum(near, np.where(hit & (s >= -1e-12) & (s <= 1.0 + 1e-12), r, np.inf))
        strict = hit & (s >= 0.0) & (s <= 1.0)
        first = np.minimum(first, np.where(strict, r, np.inf))
        last = np.maximum(last, np.where(strict, r, -np.inf))
    crosses = np.isfinite(first) & (last - first > 1e-9 * (1.0 + last))
    return near, first, crosses
