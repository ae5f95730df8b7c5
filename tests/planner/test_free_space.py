"""The free space of Eq. 16: the raster look-up answers exactly as the polygon test does."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner import _free_space
from planner._free_space import FreeSpace
from planner.citymap import Building, CityMap

Extent = tuple[float, float, float, float]


def exact_in_building(buildings: tuple[Building, ...], points: np.ndarray) -> np.ndarray:
    """(P,) the definition the fast test must reproduce, one building at a time: the point is
    in the footprint's closed bounding box and the even-odd rule (half-open crossings) says
    inside, with the crossing abscissa computed as the exact test computes it."""
    x, y = points[:, 0], points[:, 1]
    inside = np.zeros(len(points), dtype=bool)
    for b in buildings:
        fp = b.footprint
        lo, hi = fp.min(axis=0), fp.max(axis=0)
        count = np.zeros(len(points), dtype=np.int64)
        for k in range(len(fp)):
            (ax, ay), (bx, by) = fp[k], fp[(k + 1) % len(fp)]
            crosses = (ay > y) != (by > y)
            dy = np.where(crosses, by - ay, 1.0)
            xint = ax + (y - ay) * (bx - ax) / dy
            count += crosses & (x < xint)
        near = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])
        inside |= near & (count % 2 == 1)
    return inside


def exact_contains(
    buildings: tuple[Building, ...], extent: Extent, points: np.ndarray
) -> np.ndarray:
    x0, y0, x1, y1 = extent
    x, y = points[:, 0], points[:, 1]
    in_map = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
    return in_map & ~exact_in_building(buildings, points)


def boundary_points(buildings: tuple[Building, ...], extent: Extent, step: float,
                    rng: np.random.Generator) -> np.ndarray:
    """Points where rounding and the boundary conventions bite: every vertex, points along
    every edge (mid-edge and at random parameters), each moved by one ulp either way along
    both axes, bounding-box corners, raster cell corners next to the footprints, and the
    map's own corners and edges."""
    x0, y0, x1, y1 = extent
    t = rng.random(50)
    pts = [np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]),
           np.stack([x0 + t * (x1 - x0), np.full_like(t, y0)], axis=1),
           np.stack([np.full_like(t, x1), y0 + t * (y1 - y0)], axis=1)]
    for b in buildings:
        fp = b.footprint
        nxt = np.roll(fp, -1, axis=0)
        t = np.concatenate([[0.0, 0.5], rng.random(6)])
        pts.append((fp[:, None, :] + t[None, :, None] * (nxt - fp)[:, None, :]).reshape(-1, 2))
        lo, hi = fp.min(axis=0), fp.max(axis=0)
        pts.append(np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]))
        # The raster's own grid lines through and around the bounding box.
        gx = extent[0] + step * np.arange(math.floor((lo[0] - extent[0]) / step) - 1,
                                          math.ceil((hi[0] - extent[0]) / step) + 2)
        gy = extent[1] + step * np.arange(math.floor((lo[1] - extent[1]) / step) - 1,
                                          math.ceil((hi[1] - extent[1]) / step) + 2)
        grid = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
        pts.append(grid[rng.choice(len(grid), size=min(len(grid), 300), replace=False)])
    base = np.concatenate(pts)
    moved = [base]
    for axis in (0, 1):
        for toward in (-np.inf, np.inf):
            p = base.copy()
            p[:, axis] = np.nextafter(p[:, axis], toward)
            moved.append(p)
    return np.concatenate(moved)


def check_map(buildings: tuple[Building, ...], extent: Extent, seed: int) -> FreeSpace:
    free = FreeSpace.of(buildings, extent)
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = extent
    pad = 0.02 * max(x1 - x0, y1 - y0)
    uniform = rng.uniform((x0 - pad, y0 - pad), (x1 + pad, y1 + pad), (20000, 2))
    edges = boundary_points(buildings, extent, free.raster_step, rng)
    for pts in (uniform, edges):
        expected = exact_contains(buildings, extent, pts)
        np.testing.assert_array_equal(free.contains(pts), expected)
        x, y = pts[:, 0], pts[:, 1]
        on = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        np.testing.assert_array_equal(free.in_building(pts)[on], ~expected[on])
        # The module's own exact path gives the same answers.
        np.testing.assert_array_equal(free._in_building_on_grid(pts, on), on & ~expected)
    return free


def rect(x0: float, y0: float, x1: float, y1: float) -> Building:
    return Building(np.array([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]), 30.0)


def test_table1_city_every_raster_class(table1_city: CityMap) -> None:
    free = check_map(table1_city.buildings, table1_city.extent, seed=1)
    classes = np.bincount(free.raster, minlength=4)
    # A Manhattan city: free cells, cells inside buildings, cells on the edge of one
    # rectangle; none needs the polygon test.
    assert classes[_free_space._FREE] > 0 and classes[_free_space._BUILT] > 0
    assert classes[_free_space._RECT] > 0 and classes[_free_space._MIXED] == 0


def test_non_rectangular_and_overlapping_footprints() -> None:
    star = [(300 + (60 if k % 2 == 0 else 25) * math.cos(k * math.pi / 5),
             300 + (60 if k % 2 == 0 else 25) * math.sin(k * math.pi / 5)) for k in range(10)]
    buildings = (
        Building(np.array([(0, 0), (60, 0), (60, 20), (20, 20), (20, 60), (0, 60)], float), 50.0),
        Building(np.array(star), 60.0),
        Building(np.array([(50, 150), (100, 200), (50, 250), (0, 200)], float), 80.0),
        Building(np.array([(150, 200), (250, 180), (180, 260)], float), 20.0),
        # A rectangle given with a fifth vertex on its side, and one clockwise from a
        # different corner: the first takes the polygon test, the second the box test.
        Building(np.array([(0, 300), (40, 300), (80, 300), (80, 340), (0, 340)], float), 45.0),
        Building(np.array([(400.3, 100.7), (450.1, 100.7), (450.1, 0.2), (400.3, 0.2)]), 70.0),
        # Two overlapping rectangles, and one that reaches past the map's edge.
        rect(100.5, 50.25, 180.0, 120.0), rect(150.0, 90.0, 230.75, 140.0),
        rect(440.0, 420.0, 520.0, 470.0),
    )
    free = check_map(buildings, (-10.0, -10.0, 500.0, 500.0), seed=2)
    classes = np.bincount(free.raster, minlength=4)
    assert (classes > 0).all()


@pytest.mark.parametrize("extent", [(-2500.0, -1000.0, 2600.0, 4100.0),
                                    (0.3, 0.7, 123.45, 99.9)])
def test_coarse_and_unaligned_rasters(extent: Extent) -> None:
    """A map too large for 2 m cells gets coarser ones; an extent off the integer grid."""
    rng = np.random.default_rng(3)
    x0, y0, x1, y1 = extent
    buildings = []
    for _ in range(40):
        w, h = rng.uniform(0.05, 0.2, 2) * (x1 - x0)
        cx, cy = rng.uniform((x0, y0), (x1, y1))
        buildings.append(rect(cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2))
    free = check_map(tuple(buildings), extent, seed=4)
    assert free.raster_nx * free.raster_ny <= (_free_space._RASTER_MAX_CELLS + free.raster_nx
                                              + free.raster_ny + 1)
    assert free.raster_step >= _free_space._RASTER


def test_no_buildings() -> None:
    free = check_map((), (0.0, 0.0, 100.0, 50.0), seed=5)
    assert (free.raster == _free_space._FREE).all()
