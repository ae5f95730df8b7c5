"""Eq. 45 line of sight: known answers, kernel-vs-reference agreement, shapes and errors."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.citymap import Building, CityMap, Intersection, Segment
from planner.errors import ConfigError
from planner.geodesy import GeodeticOrigin
from planner.visibility import ShadowRows, VisibilityModel, line_of_sight_reference

ORIGIN = GeodeticOrigin(40.7484, -73.9857, 0.0)

# L-shaped footprint: the notch is the open square 20 < x < 60, 20 < y < 60.
L_SHAPE = [(0, 0), (60, 0), (60, 20), (20, 20), (20, 60), (0, 60)]
U_SHAPE = [(100, 0), (200, 0), (200, 100), (170, 100), (170, 30), (130, 30), (130, 100), (100, 100)]


def city_of(*buildings: Building) -> CityMap:
    """A map with the given buildings and one road (it does not matter to visibility)."""
    road = (Intersection(0, -300.0, -300.0), Intersection(1, 300.0, -300.0))
    return CityMap.build(
        buildings, road, (Segment(0, 0, 1, 20.0),), cell_size=10.0, origin=ORIGIN
    )


def prism(vertices: list[tuple[float, float]], height: float) -> Building:
    return Building(np.array(vertices, dtype=float), height)


def rectangle(x0: float, y0: float, x1: float, y1: float, height: float, *, shape: str) -> Building:
    """An axis-aligned rectangle, as 4 corners or with a 5th vertex mid-way along its south
    side: the same prism, taken down the kernel's rectangle path or its polygon path."""
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    if shape == "pentagon":
        corners.insert(1, ((x0 + x1) / 2, y0))
    return prism(corners, height)


LineOfSight = Callable[[CityMap, tuple[float, float, float], tuple[float, float]], bool]


def kernel_los(city: CityMap, uav: tuple[float, float, float], target: tuple[float, float]) -> bool:
    model = VisibilityModel.for_map(city, sensor_range=math.inf)
    return bool(model.visible(uav, target))


IMPLEMENTATIONS: dict[str, LineOfSight] = {
    "kernel": kernel_los,
    "reference": line_of_sight_reference,
}


@pytest.fixture(params=sorted(IMPLEMENTATIONS))
def los(request: pytest.FixtureRequest) -> LineOfSight:
    return IMPLEMENTATIONS[request.param]


@pytest.fixture(params=["rectangle", "pentagon"])
def shape(request: pytest.FixtureRequest) -> str:
    return str(request.param)


# --- known answers -----------------------------------------------------------------------


def test_empty_map_sees_within_range_only() -> None:
    model = VisibilityModel.for_map(city_of(), sensor_range=300.0)
    uav = (0.0, 0.0, 100.0)
    # Slant ranges: sqrt(200² + 100²) = 223.6 m, sqrt(282² + 100²) = 299.2 m,
    # sqrt(300² + 100²) = 316.2 m, sqrt(1000² + 100²) = 1005 m.
    targets = [(0.0, 200.0), (282.0, 0.0), (0.0, 300.0), (-1000.0, 0.0)]
    assert model.visible(uav, targets).tolist() == [True, True, False, False]
    assert all(line_of_sight_reference(city_of(), uav, t) for t in targets)


def test_range_cut_off_is_strict() -> None:
    # UAV 400 m up, target 300 m away on the ground: slant range exactly 500 m (3-4-5).
    model = VisibilityModel.for_map(city_of(), sensor_range=500.0)
    uav = (0.0, 0.0, 400.0)
    got = model.visible(uav, [(299.99, 0.0), (300.0, 0.0), (300.01, 0.0)])
    assert got.tolist() == [True, False, False]



@pytest.mark.parametrize("sensor_range", [150.0, 673.2655185893088, 500.0, 100.0 * math.sqrt(2)])
def test_range_test_rounds_like_the_square_root(sensor_range: float) -> None:
    # The broadcast path compares |r|² with a bound instead of |r| with R_C: the same
    # booleans as sqrt(wx² + wy² + z²) < R_C, also a few ulps either side of R_C (the first
    # two ranges have a bound one ulp below R_C², the others R_C² itself).
    model = VisibilityModel.for_map(city_of(), sensor_range=sensor_range)
    z = 0.6 * sensor_range
    xs = [math.sqrt(sensor_range**2 - z * z)]
    for _ in range(40):
        xs = [math.nextafter(xs[0], 0.0), *xs, math.nextafter(xs[-1], math.inf)]
    got = model.visible(np.array([[0.0, 0.0, z]]), np.c_[xs, np.zeros(len(xs))])
    want = [math.sqrt((-x) * (-x) + 0.0 + z * z) < sensor_range for x in xs]
    assert got.tolist() == want
    assert 0 < sum(want) < len(want)

def test_wall_between_uav_and_target(los: LineOfSight, shape: str) -> None:
    city = city_of(rectangle(40, -50, 60, 50, 50.0, shape=shape))
    # From (0, 0, z_u) to (100, 0) the ray leaves the far wall x = 60 at t = 0.6, at height
    # z_u·0.4: 40 m (< 50, inside the building) for z_u = 100, 80 m (over it) for z_u = 200.
    assert not los(city, (0.0, 0.0, 100.0), (100.0, 0.0))
    assert los(city, (0.0, 0.0, 200.0), (100.0, 0.0))
    # The same low UAV sees a target in front of the wall, or off to the side of it.
    assert los(city, (0.0, 0.0, 100.0), (30.0, 0.0))
    assert los(city, (0.0, 0.0, 100.0), (100.0, 150.0))


@pytest.mark.parametrize(
    ("height", "seen"),
    [(49.99, True), (50.0, True), (50.01, False)],
    ids=["1 cm over", "grazing", "1 cm under"],
)
def test_ray_over_roof_edge(los: LineOfSight, shape: str, height: float, seen: bool) -> None:
    # From (0, 0, 100) to (100, 0) the ray is at z = 100·(1 − x/100): 75 m over the near
    # wall x = 25, exactly 50 m over the far roof edge x = 50. A roof 1 cm lower clears it,
    # a roof 1 cm higher blocks it, and a ray grazing the edge is visible (convention).
    city = city_of(rectangle(25, -50, 50, 50, height, shape=shape))
    assert los(city, (0.0, 0.0, 100.0), (100.0, 0.0)) is seen


def test_uav_directly_overhead(los: LineOfSight, shape: str) -> None:
    city = city_of(rectangle(10, 10, 90, 90, 50.0, shape=shape))
    assert los(city, (0.0, 0.0, 100.0), (0.0, 0.0))  # on the road beside the building
    assert not los(city, (50.0, 50.0, 100.0), (50.0, 50.0))  # under the roof
    # Standing on a wall, seen straight down the wall's face: visible (convention).
    assert los(city, (10.0, 50.0, 100.0), (10.0, 50.0))


def test_uav_lower_than_building(los: LineOfSight, shape: str) -> None:
    # A UAV at 30 m is below the 50 m roof: the whole ray is at roof height or lower.
    city = city_of(rectangle(40, -50, 60, 50, 50.0, shape=shape))
    assert not los(city, (0.0, 0.0, 30.0), (100.0, 0.0))
    assert not los(city, (0.0, 0.0, 30.0), (100.0, 40.0))
    assert los(city, (0.0, 0.0, 30.0), (30.0, 0.0))
    assert los(city, (0.0, 0.0, 30.0), (0.0, 100.0))


def test_target_on_a_wall(los: LineOfSight, shape: str) -> None:
    city = city_of(rectangle(40, -50, 60, 50, 50.0, shape=shape))
    # On the west wall x = 40: from the west the ray stays outside, visible (convention);
    # from (100, 0, 100) it crosses the east wall x = 60 at z = 100·20/60 = 33 m, hidden.
    assert los(city, (0.0, 0.0, 100.0), (40.0, 0.0))
    assert not los(city, (100.0, 0.0, 100.0), (40.0, 0.0))
    # At a corner, from outside both walls: visible.
    assert los(city, (0.0, -100.0, 100.0), (40.0, -50.0))


def test_target_inside_a_footprint_is_hidden(los: LineOfSight, shape: str) -> None:
    city = city_of(rectangle(40, -50, 60, 50, 50.0, shape=shape))
    for uav in [(50.0, 0.0, 100.0), (0.0, 0.0, 300.0), (50.0, 200.0, 1000.0)]:
        assert not los(city, uav, (50.0, 1.0))


def test_l_shaped_building_notch(los: LineOfSight) -> None:
    city = city_of(prism(L_SHAPE, 50.0))
    target = (40.0, 40.0)  # in the notch, inside the L's bounding box
    # From the open side the ray stays in the notch: seen, though it runs inside the
    # building's bounding box all the way from x = 60.
    assert los(city, (100.0, 40.0, 60.0), target)
    assert los(city, (100.0, 100.0, 60.0), target)
    # From the west it crosses the arm 0 <= x <= 20; at the arm's inner wall x = 20 the ray
    # (from x = -20) is at z = z_u·20/60: 33 m < 50 for z_u = 100, 67 m > 50 for z_u = 200.
    assert not los(city, (-20.0, 40.0, 100.0), target)
    assert los(city, (-20.0, 40.0, 200.0), target)
    assert not los(city, (-60.0, 40.0, 60.0), target)
    # From the south, through the foot of the L.
    assert not los(city, (40.0, -40.0, 60.0), target)


def test_l_shaped_building_touching(los: LineOfSight) -> None:
    city = city_of(prism(L_SHAPE, 50.0))
    # A low ray from the notch to (80, 0) passes exactly through the convex corner (60, 20):
    # touching a corner is visible.
    assert los(city, (40.0, 40.0, 10.0), (80.0, 0.0))
    # From (90, -10) to (0, 80): through the corner (60, 20) at a third of the way, across
    # the notch, through the corner (20, 60) at two thirds. Visible.
    assert los(city, (0.0, 80.0, 10.0), (90.0, -10.0))
    assert not los(city, (0.0, 79.0, 10.0), (90.0, -10.0))
    # A low ray along the south wall y = 0: visible; 1 cm further north it is inside.
    assert los(city, (-20.0, 0.0, 10.0), (80.0, 0.0))
    assert not los(city, (-20.0, 0.01, 10.0), (80.0, 0.01))
    # The chord from the reflex corner (20, 20) to the outer corner (0, 0) is inside.
    assert not los(city, (20.0, 20.0, 10.0), (0.0, 0.0))


def test_u_shaped_building_courtyard_wall(los: LineOfSight) -> None:
    # A U open to the north; its courtyard is 130 < x < 170, 30 < y < 100.
    city = city_of(prism(U_SHAPE, 35.0))
    # A low ray running down the courtyard's east wall x = 170 is visible; 1 cm into the
    # wall it is hidden, 1 cm into the courtyard visible.
    assert los(city, (170.0, 150.0, 10.0), (170.0, 50.0))
    assert not los(city, (170.01, 150.0, 10.0), (170.01, 50.0))
    assert los(city, (169.99, 150.0, 10.0), (169.99, 50.0))
    # Over the courtyard from the north-west at 100 m: the ray reaches the 35 m roof height
    # at τ = 0.35 of the way from the target, still over the courtyard: seen.
    assert los(city, (100.0, 250.0, 100.0), (150.0, 50.0))


def test_uav_inside_a_building_is_blind(los: LineOfSight) -> None:
    city = city_of(prism(L_SHAPE, 50.0))
    assert not los(city, (10.0, 10.0, 30.0), (100.0, 100.0))


# --- kernel against the reference ----------------------------------------------------------


def stable_pairs(model: VisibilityModel, uav: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(P,) pairs whose answer a 1 µm move of either end cannot change (no exact ties)."""
    got = model.visible_pairs(uav, target)
    stable = np.abs(np.linalg.norm(np.c_[uav[:, :2] - target, uav[:, 2]], axis=1)
                    - model.sensor_range) > 1e-6
    step = 1e-6
    for axis in range(5):
        for sign in (-1.0, 1.0):
            du, dt = np.zeros(3), np.zeros(2)
            if axis < 3:
                du[axis] = sign * step
            else:
                dt[axis - 3] = sign * step
            stable &= model.visible_pairs(uav + du, target + dt) == got
    return stable


def assert_kernel_matches_reference(
    model: VisibilityModel, uav: np.ndarray, target: np.ndarray
) -> np.ndarray:
    got = model.visible_pairs(uav, target)
    for i in np.flatnonzero(stable_pairs(model, uav, target)):
        slant = math.dist((*uav[i, :2], uav[i, 2]), (*target[i], 0.0))
        expected = line_of_sight_reference(model.city, uav[i], target[i]) and (
            slant < model.sensor_range
        )
        assert got[i] == expected, (uav[i].tolist(), target[i].tolist())
    return got


coordinate = st.floats(-150.0, 1150.0, allow_nan=False)
altitude = st.floats(1.0, 250.0, allow_nan=False)
pair = st.tuples(coordinate, coordinate, altitude, coordinate, coordinate)


@settings(max_examples=60, deadline=None)
@given(pairs=st.lists(pair, min_size=1, max_size=40))
def test_kernel_matches_reference_on_table1_map(
    table1_city: CityMap, pairs: list[tuple[float, ...]]
) -> None:
    model = VisibilityModel.for_map(table1_city, sensor_range=450.0)
    arr = np.array(pairs, dtype=float)
    assert_kernel_matches_reference(model, arr[:, :3], arr[:, 3:])


def non_convex_city() -> CityMap:
    star = [
        (300 + (60 if k % 2 == 0 else 25) * math.cos(k * math.pi / 5),
         300 + (60 if k % 2 == 0 else 25) * math.sin(k * math.pi / 5))
        for k in range(10)
    ]
    return city_of(
        prism(L_SHAPE, 50.0),
        prism(U_SHAPE, 35.0),
        prism([(50, 150), (100, 200), (50, 250), (0, 200)], 80.0),  # a diamond
        prism(star, 60.0),
        prism([(150, 200), (250, 180), (180, 260)], 20.0),  # a triangle
        prism([(0, 300), (40, 300), (80, 300), (80, 340), (0, 340)], 45.0),  # a pentagon
        prism([(400, 0), (450, 0), (450, 100), (400, 100)], 70.0),  # a plain rectangle
    )


NON_CONVEX = non_convex_city()
local = st.floats(-50.0, 500.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(pairs=st.lists(st.tuples(local, local, altitude, local, local), min_size=1, max_size=40))
def test_kernel_matches_reference_on_non_convex_map(pairs: list[tuple[float, ...]]) -> None:
    model = VisibilityModel.for_map(NON_CONVEX, sensor_range=400.0)
    arr = np.array(pairs, dtype=float)
    assert_kernel_matches_reference(model, arr[:, :3], arr[:, 3:])


def test_kernel_matches_reference_at_exact_ties() -> None:
    # Exactly representable footprints; UAVs and targets on vertices, mid-edges and a 10 m
    # grid, altitudes at simple multiples of roof heights: rays through corners, along walls
    # and grazing roof edges. Both implementations apply the convention alike, unfiltered.
    city = city_of(*(b for b in NON_CONVEX.buildings if len(b.footprint) != 10))  # no star
    rng = np.random.default_rng(8)
    special = np.concatenate(
        [np.r_[b.footprint, (b.footprint + np.roll(b.footprint, -1, axis=0)) / 2]
         for b in city.buildings]
    )
    n = 3000

    def points() -> np.ndarray:
        grid = np.round(rng.uniform(-50.0, 460.0, (n, 2)) / 10.0) * 10.0
        return np.where(rng.random((n, 1)) < 0.6, special[rng.integers(len(special), size=n)],
                        grid)

    roofs = np.array([b.height for b in city.buildings])
    z = roofs[rng.integers(len(roofs), size=n)] * rng.choice([0.5, 1.0, 1.25, 2.0, 2.5, 4.0], n)
    uav, target = np.c_[points(), z], points()
    got = VisibilityModel.for_map(city, sensor_range=math.inf).visible_pairs(uav, target)
    expected = [line_of_sight_reference(city, u, t) for u, t in zip(uav, target, strict=True)]
    np.testing.assert_array_equal(got, expected)
    assert 0.2 < got.mean() < 0.8


@pytest.mark.parametrize("which", ["table1", "non-convex"])
def test_kernel_matches_reference_on_random_batch(table1_city: CityMap, which: str) -> None:
    city, hi = (table1_city, 1050.0) if which == "table1" else (NON_CONVEX, 480.0)
    rng = np.random.default_rng(3)
    n = 1500
    uav = np.c_[rng.uniform(-50.0, hi, (n, 2)), rng.uniform(5.0, 150.0, n)]
    target = rng.uniform(-50.0, hi, (n, 2))
    model = VisibilityModel.for_map(city, sensor_range=300.0)
    got = assert_kernel_matches_reference(model, uav, target)
    # The batch exercises both outcomes of both tests, not only the range cut.
    near = np.linalg.norm(np.c_[uav[:, :2] - target, uav[:, 2]], axis=1) < 300.0
    assert 0.2 * near.sum() < got.sum() < 0.95 * near.sum()


def test_large_batch_equals_small_batches(table1_city: CityMap) -> None:
    # 20 000 pairs span several of the kernel's chunks; small batches of 7 span none.
    rng = np.random.default_rng(5)
    n = 20_000
    target = rng.uniform(0.0, 1000.0, (n, 2))
    uav = np.c_[target + rng.uniform(-300.0, 300.0, (n, 2)), rng.uniform(20.0, 120.0, n)]
    model = VisibilityModel.for_map(table1_city, sensor_range=400.0)
    whole = model.visible_pairs(uav, target)
    parts = np.concatenate(
        [model.visible_pairs(uav[i : i + 7], target[i : i + 7]) for i in range(0, n, 7)]
    )
    np.testing.assert_array_equal(whole, parts)
    sample = rng.choice(n, 300, replace=False)
    assert_kernel_matches_reference(model, uav[sample], target[sample])


def test_few_pairs_path_equals_the_broadcast_path_at_exact_ties(table1_city: CityMap) -> None:
    # visible_pairs answers a handful of pairs off cell centres without the table look-up;
    # visible() on the same (P,) arrays takes the broadcast path with it. Targets and UAVs on
    # footprint vertices, mid-edges, a 10 m grid and cell centres; altitudes at simple
    # multiples of roof heights and near the tables' band edges.
    for city in (table1_city, city_of(*(b for b in NON_CONVEX.buildings
                                          if len(b.footprint) != 10))):
        rng = np.random.default_rng(12)
        special = np.concatenate(
            [np.r_[b.footprint, (b.footprint + np.roll(b.footprint, -1, axis=0)) / 2]
             for b in city.buildings]
        )
        centres = city.cells.centres
        n = 4000
        lo, hi = special.min(axis=0) - 50.0, special.max(axis=0) + 50.0

        def points(rng: np.random.Generator = rng, special: np.ndarray = special,
                   lo: np.ndarray = lo, hi: np.ndarray = hi,
                   centres: np.ndarray = centres, n: int = n) -> np.ndarray:
            grid = np.round(rng.uniform(lo, hi, (n, 2)) / 10.0) * 10.0
            pick = rng.random((n, 1))
            out = np.where(pick < 0.5, special[rng.integers(len(special), size=n)], grid)
            return np.where(pick > 0.9, centres[rng.integers(len(centres), size=n)], out)

        roofs = np.array([b.height for b in city.buildings])
        z = roofs[rng.integers(len(roofs), size=n)] * rng.choice([0.5, 1.0, 1.25, 2.0, 4.0], n)
        z = np.where(rng.random(n) < 0.3, rng.choice([99.5, 100.0, 100.5, 110.0], n), z)
        target = points()
        near = target + np.round(rng.uniform(-250.0, 250.0, (n, 2)) / 10.0) * 10.0
        uav = np.c_[np.where(rng.random((n, 1)) < 0.5, points(), near), z]
        few = VisibilityModel.for_map(city, sensor_range=400.0)
        broadcast = VisibilityModel.for_map(city, sensor_range=400.0)
        exact = VisibilityModel.for_map(city, sensor_range=400.0, shadow_bins=0)
        got, want = [], []
        at = 0
        while at < n:
            p = int(rng.integers(1, 17))
            u, t = uav[at : at + p], target[at : at + p]
            got.append(few.visible_pairs(u, t))
            want.append(broadcast.visible(u, t))
            at += p
        np.testing.assert_array_equal(np.concatenate(got), np.concatenate(want))
        np.testing.assert_array_equal(np.concatenate(got), exact.visible_pairs(uav, target))
        assert 0.1 < np.concatenate(got).mean() < 0.9
        # The same tables, created at the same altitudes, with the same rows.
        mine, theirs = few.shadow_rows(), broadcast.shadow_rows()
        assert [r.altitude for r in mine] == [r.altitude for r in theirs]
        for a, b in zip(mine, theirs, strict=True):
            np.testing.assert_array_equal(a.cells, b.cells)
            np.testing.assert_array_equal(a.lo, b.lo)



@pytest.mark.parametrize("which", ["table1", "non_convex", "one_box", "pentagon"])
def test_few_pairs_path_equals_the_kernel_off_the_map_and_at_bucket_edges(
    table1_city: CityMap, which: str
) -> None:
    # The few-pairs path takes its candidates from a grid of buckets over the buildings'
    # extent: pairs far off it, on bucket edges and with huge coordinates (answered by the
    # kernel instead) must get the kernel's answers. Batches of more than 16 pairs take the
    # kernel, so the whole batch at once is the reference.
    city = {
        "table1": table1_city,
        "non_convex": NON_CONVEX,
        "one_box": city_of(rectangle(10.0, 20.0, 70.0, 50.0, 40.0, shape="box")),
        "pentagon": city_of(rectangle(10.0, 20.0, 70.0, 50.0, 40.0, shape="pentagon")),
    }[which]
    model = VisibilityModel.for_map(city, sensor_range=5000.0)
    few = model._few
    rng = np.random.default_rng(7)
    n = 3000
    lo = np.array([few.x0, few.y0]) - 1500.0
    span = few.size * few.nx + 3000.0
    edges = np.array([few.x0, few.y0]) + few.size * rng.integers(-2, few.nx + 3, (n, 2))
    corners = np.concatenate([b.footprint for b in city.buildings])
    target = np.where(rng.random((n, 1)) < 0.3, edges, lo + span * rng.random((n, 2)))
    target = np.where(rng.random((n, 1)) < 0.2, corners[rng.integers(len(corners), size=n)],
                      target)
    near = target + rng.uniform(-300.0, 300.0, (n, 2))
    uav_xy = np.where(rng.random((n, 1)) < 0.3, edges[rng.permutation(n)], near)
    uav = np.c_[uav_xy, rng.choice([20.0, 40.0, 80.0, 100.0, 400.0], n)]
    uav[:5, :2] = [[1e101, 0.0], [0.0, -1e101], [3e100, 3e100], [0.0, 0.0], [1e99, 1.0]]
    want = model.visible_pairs(uav, target)
    got = []
    at = 0
    while at < n:
        p = int(rng.integers(1, 17))
        got.append(model.visible_pairs(uav[at : at + p], target[at : at + p]))
        at += p
    np.testing.assert_array_equal(np.concatenate(got), want)
    assert 0.05 < want.mean() < 0.95
    assert not want[:3].any()  # out of range
    for i in range(5, n, 97):  # and the reference (no range test), one ray at a time
        in_range = math.dist(uav[i], (*target[i], 0.0)) < 5000.0
        assert want[i] == (in_range and line_of_sight_reference(city, uav[i], target[i]))


# --- shapes and errors ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def model() -> VisibilityModel:
    return VisibilityModel.for_map(city_of(prism(L_SHAPE, 50.0)), sensor_range=150.0)


def test_broadcasting(model: VisibilityModel) -> None:
    rng = np.random.default_rng(11)
    uav = np.c_[rng.uniform(-50, 110, (4, 2)), rng.uniform(10, 100, 4)]
    target = rng.uniform(-50, 110, (5, 2))
    grid = model.visible(uav[:, None, :], target[None, :, :])
    assert grid.shape == (4, 5)
    assert grid.dtype == np.bool_
    pairs = model.visible_pairs(np.repeat(uav, 5, axis=0), np.tile(target, (4, 1)))
    np.testing.assert_array_equal(grid.ravel(), pairs)
    np.testing.assert_array_equal(model.visible(uav[2], target), grid[2])
    one = model.visible(uav[1], target[3])
    assert one.shape == ()
    assert bool(one) == grid[1, 3]
    # The guidance layer's layout: paths (N, A, k, 1, 3) against cells (1, 1, k, P, 2).
    paths = np.broadcast_to(uav[None, :, None, None, :], (2, 4, 3, 1, 3))
    cells = np.broadcast_to(target[None, None, None, :, :], (1, 1, 3, 5, 2))
    out = model.visible(paths, cells)
    assert out.shape == (2, 4, 3, 5)
    np.testing.assert_array_equal(out[1, :, 2], grid)
    assert model.visible(np.zeros((0, 3)), np.zeros((0, 2))).shape == (0,)


@pytest.mark.parametrize(
    ("uav", "target"),
    [
        (np.zeros((4, 2)), np.zeros((4, 2))),  # UAV without z
        (np.ones((4, 3)), np.zeros((4, 3))),  # target with z
        (np.ones((4, 3)), np.zeros((3, 2))),  # batch shapes do not broadcast
        (np.array([1.0, 2.0, 0.0]), np.zeros(2)),  # UAV on the ground
        (np.array([1.0, 2.0, -5.0]), np.zeros(2)),  # below it
        (np.array([1.0, np.nan, 50.0]), np.zeros(2)),
        (np.array([1.0, 2.0, 50.0]), np.array([np.inf, 0.0])),
    ],
)
def test_invalid_inputs(model: VisibilityModel, uav: np.ndarray, target: np.ndarray) -> None:
    with pytest.raises(ValueError):
        model.visible(uav, target)
    if uav.shape == (3,) and target.shape == (2,):
        with pytest.raises(ValueError):
            line_of_sight_reference(model.city, uav, target)


def test_visible_pairs_wants_flat_matching_arrays(model: VisibilityModel) -> None:
    with pytest.raises(ValueError):
        model.visible_pairs(np.ones((4, 3)), np.zeros((5, 2)))
    with pytest.raises(ValueError):
        model.visible_pairs(np.ones(3), np.zeros(2))


@pytest.mark.parametrize("sensor_range", [0.0, -1.0, math.nan])
def test_invalid_sensor_range(sensor_range: float) -> None:
    with pytest.raises(ConfigError, match="sensor_range"):
        VisibilityModel.for_map(city_of(), sensor_range=sensor_range)


# --- Shadow tables: the look-up must give the exact kernel's answer for every pair ---------


def cell_centre_pairs(
    city: CityMap, rng: np.random.Generator, n: int, altitudes: tuple[float, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """UAVs within R_C of cell centres (all cells: road, free, near and inside buildings)."""
    cells = rng.integers(city.cells.n_cells, size=n)
    target = city.cells.centres[cells]
    bearing = rng.uniform(0.0, 2.0 * math.pi, n)
    dist = 400.0 * np.sqrt(rng.random(n))
    uav_xy = target + dist[:, None] * np.c_[np.cos(bearing), np.sin(bearing)]
    return np.c_[uav_xy, rng.choice(altitudes, n)], target


@pytest.mark.parametrize("bins", [16, 256])
def test_shadow_tables_agree_with_the_exact_kernel_on_table1_map(
    table1_city: CityMap, bins: int
) -> None:
    uav, target = cell_centre_pairs(table1_city, np.random.default_rng(3), 60_000,
                                    (100.0, 110.0, 60.0, 30.0))
    exact = VisibilityModel.for_map(table1_city, sensor_range=400.0, shadow_bins=0)
    tabled = VisibilityModel.for_map(table1_city, sensor_range=400.0, shadow_bins=bins)
    expected = exact.visible_pairs(uav, target)
    assert 0.2 < expected.mean() < 0.8
    np.testing.assert_array_equal(tabled.visible_pairs(uav, target), expected)


def test_shadow_tables_decide_most_road_cell_pairs(table1_city: CityMap) -> None:
    # At the flight altitudes, over road cells, the look-up (not the exact kernel) decides
    # the great majority of pairs in range.
    rng = np.random.default_rng(6)
    road = table1_city.cells.road_cells
    cells = road[rng.integers(len(road), size=20_000)]
    target = table1_city.cells.centres[cells]
    bearing = rng.uniform(0.0, 2.0 * math.pi, len(cells))
    dist = 380.0 * np.sqrt(rng.random(len(cells)))
    uav = np.c_[target + dist[:, None] * np.c_[np.cos(bearing), np.sin(bearing)],
                rng.choice([100.0, 110.0], len(cells))]
    tabled = VisibilityModel.for_map(table1_city, sensor_range=400.0)
    key = tabled._table_keys(uav, target)
    assert key is not None
    w = uav[:, :2] - target
    h2 = w[:, 0] * w[:, 0] + w[:, 1] * w[:, 1]
    in_range = np.sqrt(h2 + uav[:, 2] * uav[:, 2]) < 400.0
    _, decided = tabled._shadow_decide(w[:, 0], w[:, 1], h2, key, in_range)
    assert in_range.mean() > 0.99
    assert np.mean(decided[in_range]) > 0.9


@pytest.mark.parametrize("bins", [0, 256])
def test_visible_on_strided_batches_equals_the_flat_pairs(
    table1_city: CityMap, bins: int
) -> None:
    # Batches in any memory layout (a fancy-indexed middle axis, a transposed array,
    # broadcast views) give the answers of the same pairs flattened, table look-up and exact
    # kernel alike: UAV points (4, 6, 5) at both flight altitudes over cell centres (5, 9).
    rng = np.random.default_rng(8)
    grid = table1_city.cells
    road = grid.centres[rng.choice(grid.road_cells, (5, 9))]
    uav = np.concatenate([road[:, :4].transpose(1, 0, 2)[:, None] + rng.uniform(
        -250.0, 250.0, (4, 6, 5, 2)), np.full((4, 6, 5, 1), 100.0)], axis=-1)
    uav[1::2, ..., 2] = 110.0
    strided = uav[:, :, [4, 0, 3, 1, 2], :][:, :, [1, 3, 4, 2, 0], :]  # same values, strides
    assert not strided[..., None, :].flags.c_contiguous
    model = VisibilityModel.for_map(table1_city, sensor_range=400.0, shadow_bins=bins)
    for u, cells in ((strided[..., None, :], road), (np.asfortranarray(uav)[..., None, :],
                                                     np.asfortranarray(road))):
        got = model.visible(u, cells[None, None])  # (4, 6, 5, 9)
        flat = model.visible_pairs(
            np.broadcast_to(u, (4, 6, 5, 9, 3)).reshape(-1, 3),
            np.broadcast_to(cells, (4, 6, 5, 9, 2)).reshape(-1, 2),
        )
        assert 0.1 < flat.mean() < 0.9
        np.testing.assert_array_equal(got.ravel(), flat)


def test_shadow_tables_agree_with_the_exact_kernel_on_non_convex_map() -> None:
    uav, target = cell_centre_pairs(NON_CONVEX, np.random.default_rng(4), 40_000,
                                    (100.0, 40.0, 15.0))
    exact = VisibilityModel.for_map(NON_CONVEX, sensor_range=400.0, shadow_bins=0)
    tabled = VisibilityModel.for_map(NON_CONVEX, sensor_range=400.0, shadow_bins=64)
    expected = exact.visible_pairs(uav, target)
    assert 0.05 < expected.mean() < 0.95
    np.testing.assert_array_equal(tabled.visible_pairs(uav, target), expected)


def test_shadow_tables_at_shadow_edges_and_altitude_band(table1_city: CityMap) -> None:
    # UAVs placed exactly on the rays through building corners, and at altitudes a little
    # off the first one seen (one table serves a band of altitudes).
    rng = np.random.default_rng(5)
    road = table1_city.cells.centres[table1_city.cells.road_cells]
    target = road[rng.integers(len(road), size=4000)]
    corners = np.concatenate([b.footprint for b in table1_city.buildings])
    corner = corners[rng.integers(len(corners), size=4000)]
    scale = rng.uniform(0.5, 6.0, 4000)
    uav_xy = target + scale[:, None] * (corner - target)
    z = 100.0 + rng.choice([0.0, 0.3, -0.4, 10.0], 4000)
    uav = np.c_[uav_xy, z]
    exact = VisibilityModel.for_map(table1_city, sensor_range=400.0, shadow_bins=0)
    tabled = VisibilityModel.for_map(table1_city, sensor_range=400.0)
    np.testing.assert_array_equal(tabled.visible_pairs(uav, target),
                                  exact.visible_pairs(uav, target))
    np.testing.assert_array_equal(tabled.visible(uav[:, None, :], target[None, :50, :]),
                                  exact.visible(uav[:, None, :], target[None, :50, :]))


def test_negative_shadow_bins_is_rejected(table1_city: CityMap) -> None:
    with pytest.raises(ConfigError, match="shadow_bins"):
        VisibilityModel.for_map(table1_city, sensor_range=400.0, shadow_bins=-1)


def test_precomputed_shadow_rows_give_the_same_answers(table1_city: CityMap) -> None:
    rng = np.random.default_rng(8)
    cells = rng.choice(table1_city.cells.road_cells, size=300, replace=False)
    target = table1_city.cells.centres[cells]
    uav = np.column_stack([target + rng.uniform(-200, 200, size=(300, 2)), np.full(300, 100.0)])
    source = VisibilityModel.for_map(table1_city, sensor_range=400.0)
    expected = source.visible_pairs(uav, target)
    (rows,) = source.shadow_rows()
    assert rows.altitude == 100.0 and len(rows.cells) > 0
    other = VisibilityModel.for_map(table1_city, sensor_range=400.0)
    assert other.add_shadow_rows(rows) == len(rows.cells)
    assert other.add_shadow_rows(rows) == 0  # already there
    np.testing.assert_array_equal(other.visible_pairs(uav, target), expected)
    assert len(other.shadow_rows()[0].cells) == len(rows.cells)  # nothing recomputed
    np.testing.assert_array_equal(
        expected,
        VisibilityModel.for_map(table1_city, sensor_range=400.0, shadow_bins=0)
        .visible_pairs(uav, target),
    )


def test_shadow_rows_that_do_not_fit_are_refused(table1_city: CityMap) -> None:
    model = VisibilityModel.for_map(table1_city, sensor_range=400.0)
    n = table1_city.cells.n_cells
    good = ShadowRows(altitude=100.0, cells=np.array([3, 5]), lo=np.ones((2, 256)),
                      hi=np.ones((2, 256)), exact_only=np.zeros(2, dtype=bool))
    for bad, message in [
        (dataclasses.replace(good, cells=np.array([5, 3])), "ascending"),
        (dataclasses.replace(good, cells=np.array([3, n])), "ascending"),
        (dataclasses.replace(good, lo=np.ones((2, 128))), "256 bins"),
        (dataclasses.replace(good, hi=np.full((2, 256), np.nan)), "NaN"),
        (dataclasses.replace(good, altitude=-1.0), "altitude"),
    ]:
        with pytest.raises(ValueError, match=message):
            model.add_shadow_rows(bad)
    assert model.add_shadow_rows(good) == 2
    with pytest.raises(ValueError, match="served by the table built at 100.0"):
        model.add_shadow_rows(dataclasses.replace(good, altitude=100.25))
    off = VisibilityModel.for_map(table1_city, sensor_range=400.0, shadow_bins=0)
    with pytest.raises(ValueError, match="shadow_bins=0"):
        off.add_shadow_rows(good)


@pytest.mark.parametrize("which", ["table1", "non_convex"])
def test_shadow_rows_do_not_depend_on_how_they_are_filled(
    table1_city: CityMap, which: str
) -> None:
    """Rows filled in small shuffled batches, for tables made one after the other (on the
    non-convex map every cell, so the row store grows past its reserve), are the rows of one
    batch for all tables, byte for byte; the cells are of every kind (road, free, next to
    and inside buildings)."""
    rng = np.random.default_rng(9)
    if which == "table1":
        city, bins = table1_city, 256
        cells = rng.choice(city.cells.n_cells, size=240, replace=False)
    else:
        city, bins = NON_CONVEX, 32
        cells = np.arange(city.cells.n_cells)
    centres = city.cells.centres[cells]
    x0, y0, x1, y1 = city.extent
    middle = [(x0 + x1) / 2, (y0 + y1) / 2]
    altitudes = (100.0, 110.0, 57.25)
    one = VisibilityModel.for_map(city, sensor_range=2000.0, shadow_bins=bins)
    uav = np.array([[*middle, z] for z in altitudes])
    one.visible(uav[:, None, :], centres[None, :, :])
    parts = VisibilityModel.for_map(city, sensor_range=2000.0, shadow_bins=bins)
    for z in altitudes:
        order = rng.permutation(len(cells))
        for chunk in np.array_split(order, 12):
            parts.visible(np.array([*middle, z]), centres[chunk])
    by_altitude = {r.altitude: r for r in parts.shadow_rows()}
    assert sorted(by_altitude) == sorted(altitudes)
    for a in one.shadow_rows():
        b = by_altitude[a.altitude]
        assert len(a.cells) == len(cells)
        for name in ("cells", "lo", "hi", "exact_only"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), name


@pytest.mark.parametrize("n_bins", [16, 100, 256])
def test_shadow_ray_directions_are_those_of_each_ray_alone(n_bins: int) -> None:
    """The per-bin-count table of ray directions gives the bits np.cos and np.sin give for
    each direction j·2π/n_bins computed on its own, so rows do not depend on it."""
    from planner._shadow_table import _ray_directions

    j = np.arange(-n_bins - 4, 2 * n_bins + 4)
    dx, dy = _ray_directions(j, n_bins)
    width = 2.0 * math.pi / n_bins
    for k in range(len(j)):
        theta = np.array([j[k]]) * width
        assert dx[k].tobytes() == np.cos(theta)[0].tobytes()
        assert dy[k].tobytes() == np.sin(theta)[0].tobytes()
    far = np.array([-3 * n_bins, 5 * n_bins])  # outside the table: computed directly
    fx, fy = _ray_directions(far, n_bins)
    np.testing.assert_array_equal(fx, np.cos(far * width))
    np.testing.assert_array_equal(fy, np.sin(far * width))


@pytest.mark.parametrize("n_bins", [16, 100, 256])
def test_shadow_parallel_rays_are_those_a_scan_finds(n_bins: int) -> None:
    """The rays exactly parallel to an axis, found per entry from the direction table, are
    those a scan of every ray's cos and sin finds (the slab test's special case), and a
    ray outside the table leaves them to the scan."""
    from planner._shadow_table import _parallel_rays, _ray_directions

    rng = np.random.default_rng(n_bins)
    j0 = rng.integers(-n_bins - 4, 2 * n_bins, 300)
    j1 = np.minimum(j0 + rng.integers(0, n_bins // 2 + 1, 300), 2 * n_bins + 2)
    n_rays = j1 - j0 + 2
    ray_start = np.cumsum(n_rays) - n_rays
    j = np.repeat(j0 - ray_start, n_rays) + np.arange(int(n_rays.sum()))
    dx, dy = _ray_directions(j, n_bins)
    found = _parallel_rays(j0, j1, ray_start, n_bins)
    assert found is not None
    assert np.flatnonzero(dy == 0.0).size > 0  # the rays through j = 0 occur
    for d, par in zip((dx, dy), found, strict=True):
        np.testing.assert_array_equal(np.sort(par), np.flatnonzero(d == 0.0))
    assert _parallel_rays(j0, j1 + 2 * n_bins, ray_start, n_bins) is None


def test_cell_centres_inside_rectangles_are_hidden_from_everywhere() -> None:
    """Targets at cell centres strictly inside a rectangular footprint are answered without
    the kernel (docs/research/performance-log.md, level none); the answers are the kernel's and the
    reference's, for UAVs overhead, inside the building, above its roof, beside it and far
    off; centres exactly on a wall and inside other footprints still take the kernel."""
    # Cells of 10 m from (−300, −300): centres at 5 + 10·k − 300; the rectangle's west wall
    # runs through the centres x = 405 − 300 + 300 = 405, its interior holds 415 ... 445.
    city = city_of(
        prism([(405, 0), (450, 0), (450, 100), (405, 100)], 70.0),
        prism([(100, 100), (200, 100), (150, 180)], 40.0),  # a triangle: kernel
    )
    tabled = VisibilityModel.for_map(city, sensor_range=400.0)
    exact = VisibilityModel.for_map(city, sensor_range=400.0, shadow_bins=0)
    centres = city.cells.centres
    x, y = centres[:, 0], centres[:, 1]
    near = (x > 380) & (x < 470) & (y > -20) & (y < 120) | (
        (x > 90) & (x < 210) & (y > 90) & (y < 190)
    )
    targets = centres[near]
    assert np.any((targets[:, 0] == 405.0) & (targets[:, 1] > 0) & (targets[:, 1] < 100))
    rng = np.random.default_rng(10)
    uav = np.concatenate([
        np.column_stack([targets[rng.integers(len(targets), size=20)], np.full(20, 90.0)]),
        [[425.0, 55.0, 30.0], [425.0, 55.0, 70.0], [425.0, 55.0, 71.0], [430.0, 150.0, 100.0],
         [300.0, 50.0, 20.0], [150.0, 140.0, 10.0], [150.0, 140.0, 100.0]],
        np.column_stack([rng.uniform(0, 600, (30, 2)), rng.uniform(5, 150, 30)]),
    ])
    got = tabled.visible(uav[:, None, :], targets[None, :, :])
    np.testing.assert_array_equal(got, exact.visible(uav[:, None, :], targets[None, :, :]))
    buried = (targets[:, 0] > 405) & (targets[:, 0] < 450) & (targets[:, 1] > 0) & (
        targets[:, 1] < 100
    )
    assert buried.any() and not got[:, buried].any()
    for i in range(0, len(uav), 5):
        for j in range(0, len(targets), 3):
            slant = math.dist(uav[i], (*targets[j], 0.0))
            expected = line_of_sight_reference(city, uav[i], targets[j]) and slant < 400.0
            assert got[i, j] == expected, (uav[i].tolist(), targets[j].tolist())
