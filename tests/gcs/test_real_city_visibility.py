"""Eq. 45 on real and hand-made non-convex maps: the shadow tables' convex pieces
(planner._shadow_table._convex_pieces) lie in their footprints, the bounds they give hold, and
the look-up answers every pair as the exact kernel and the one-ray reference do."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import shapely

from gcs.map_import import import_map
from gcs.settings import read_map_file
from planner._shadow_table import ShadowGeometry, _convex_pieces, _is_convex, shadow_bounds
from planner.citymap import CityMap
from planner.mapformat import map_from_dict
from planner.visibility import VisibilityModel, line_of_sight_reference

DATA = Path(__file__).resolve().parents[1] / "data"
MAPS = ["helsinki", "curved.json", "diagonal.json", "irregular.json"]
R_C = 400.0


@pytest.fixture(scope="module")
def helsinki() -> CityMap:
    return map_from_dict(import_map(DATA / "osm" / "helsinki.osm.pbf").map)


@pytest.fixture(params=MAPS)
def city(request: pytest.FixtureRequest, helsinki: CityMap) -> CityMap:
    name = request.param
    return helsinki if name == "helsinki" else read_map_file(DATA / "maps" / name)


def test_the_convex_pieces_tile_each_non_convex_footprint(city: CityMap) -> None:
    # Each piece is convex, made of footprint vertices and covered by the footprint
    # (shapely's exact predicates); together they cover its whole area, so they do not overlap.
    non_convex = [b.footprint for b in city.buildings if not _is_convex(b.footprint)]
    for fp in non_convex:
        outline = shapely.Polygon(fp)
        pieces = _convex_pieces(fp)
        vertices = {(float(x), float(y)) for x, y in fp}
        for piece in pieces:
            poly = shapely.Polygon(piece)
            assert poly.is_valid and poly.area > 0.0
            assert {(float(x), float(y)) for x, y in piece} <= vertices
            assert shapely.equals(poly, poly.convex_hull)
            assert outline.covers(poly)
        total = sum(shapely.Polygon(p).area for p in pieces)
        assert total == pytest.approx(outline.area, rel=1e-9)


def test_the_pieces_bound_most_bins_of_helsinki_road_cells(helsinki: CityMap) -> None:
    # Before the pieces only convex footprints (a quarter of Helsinki's) gave an upper bound
    # hi, and 96 % of the road cells' bins in range had none.
    rng = np.random.default_rng(0)
    road = helsinki.cells.centres[helsinki.cells.road_cells]
    target = road[rng.integers(len(road), size=300)]
    _, hi, exact_only = shadow_bounds(ShadowGeometry.of(helsinki), target, z_lo=99.5,
                                      z_hi=100.5, reach=math.sqrt(R_C**2 - 99.5**2),
                                      n_bins=256)
    assert np.isfinite(hi[~exact_only]).mean() > 0.4


def test_the_bounds_hold_at_their_own_distances(city: CityMap) -> None:
    # UAVs just beyond hi are hidden and just inside lo are seen, by the one-ray reference,
    # at the band's two ends and on each bin's boundary rays and inside it.
    rng = np.random.default_rng(1)
    n_bins, z_lo, z_hi = 64, 99.5, 100.5
    cells = rng.integers(city.cells.n_cells, size=120)
    target = city.cells.centres[cells]
    lo, hi, exact_only = shadow_bounds(ShadowGeometry.of(city), target, z_lo=z_lo, z_hi=z_hi,
                                       reach=math.sqrt(R_C**2 - z_lo**2), n_bins=n_bins)
    width = 2.0 * math.pi / n_bins
    checked = {"hi": 0, "lo": 0}
    for c in np.flatnonzero(~exact_only):
        for j in rng.choice(n_bins, size=8, replace=False):
            theta = (j + rng.choice([0.0, 1e-12, 0.5, rng.random(), 1.0 - 1e-12])) * width
            d = np.array([math.cos(theta), math.sin(theta)])
            z = float(rng.choice([z_lo, z_hi]))
            for bound, factor, want in ((hi, 1.0 + 1e-6, False), (lo, 1.0 - 1e-6, True)):
                rho = float(bound[c, j]) * factor
                if not (math.isfinite(rho) and 0.0 < rho < 2.0 * R_C):
                    continue
                uav = (*(target[c] + rho * d), z)
                assert line_of_sight_reference(city, uav, target[c]) == want, (c, j, theta)
                checked["hi" if not want else "lo"] += 1
    assert min(checked.values()) > 100


def test_the_shadow_tables_answer_as_the_exact_kernel_and_the_reference(city: CityMap) -> None:
    # Cell centres of every kind (road, free, in and near buildings), UAVs within R_C at the
    # flight altitudes, a little off them (the tables' altitude band) and low ones.
    rng = np.random.default_rng(2)
    n = 40_000  # over 2,500 cells, which bounds the rows the tables fill
    cells = rng.choice(rng.integers(city.cells.n_cells, size=2_500), size=n)
    target = city.cells.centres[cells]
    bearing = rng.uniform(0.0, 2.0 * math.pi, n)
    dist = R_C * np.sqrt(rng.random(n))
    uav = np.c_[target + dist[:, None] * np.c_[np.cos(bearing), np.sin(bearing)],
                rng.choice([100.0, 100.4, 110.0, 60.0, 30.0], n)]
    exact = VisibilityModel.for_map(city, sensor_range=R_C, shadow_bins=0)
    expected = exact.visible_pairs(uav, target)
    assert 0.05 < expected.mean() < 0.95
    for bins in (64, 256):
        tabled = VisibilityModel.for_map(city, sensor_range=R_C, shadow_bins=bins)
        np.testing.assert_array_equal(tabled.visible_pairs(uav, target), expected)
    for i in range(0, n, 20):  # and one ray at a time, building by building
        in_range = math.dist(uav[i], (*target[i], 0.0)) < R_C
        assert expected[i] == (in_range and line_of_sight_reference(city, uav[i], target[i]))
