"""The safety envelope: geofence polygon and minimum altitude."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.safety import Geofence
from planner.errors import ConfigError

SQUARE = np.array([[0.0, 0.0], [1000.0, 0.0], [1000.0, 1000.0], [0.0, 1000.0]])
V = {"speed": 29.0, "dt": 1.0}  # the UAV's speed, m/s, and the planner's ΔT, s


def test_contains_is_the_polygon_interior() -> None:
    fence = Geofence(SQUARE)
    inside = fence.contains(np.array([[500.0, 500.0], [-1.0, 500.0], [999.0, 1.0],
                                      [500.0, 1000.5]]))
    assert inside.tolist() == [True, False, True, False]
    assert fence.centroid == pytest.approx((500.0, 500.0))


def test_a_point_on_the_boundary_is_outside_on_every_edge_and_vertex() -> None:
    # The crossing count alone put the left and bottom edges in, the right and top out.
    for poly in (SQUARE, SQUARE[::-1], np.array([[0.0, 0.0], [1000.0, 0.0], [0.0, 1000.0]])):
        fence = Geofence(poly)
        edges = np.vstack([poly, (poly + np.roll(poly, -1, axis=0)) / 2])  # vertices, midpoints
        assert not fence.contains(edges).any(), poly
        assert fence.contains(np.array([[1e-9, 1e-9], [1.0, 500.0], [500.0, 1.0]])).all()
        assert not fence.contains(np.array([[-1e-9, 500.0], [500.0, -1e-9]])).any()


def test_a_path_inside_is_kept() -> None:
    fence = Geofence(SQUARE)
    path = np.array([[500.0, 500.0 + 29 * k, 100.0] for k in range(10)])
    assert fence.check_command(x=500.0, y=480.0, psi=0.0, bank=0.3, path=path, **V).bank == 0.3


def test_a_path_leaving_is_replaced_by_a_turn_back_inside() -> None:
    fence = Geofence(SQUARE, bank_limit=math.radians(45.0))
    path = np.array([[950.0 + 29 * k, 500.0, 100.0] for k in range(10)])  # flying east, out
    safe = fence.check_command(x=950.0, y=500.0, psi=math.pi / 2, bank=0.0, path=path, **V)
    assert safe.replaced and "leaves" in safe.reason
    # The centroid is to the west: from heading east, either turn is 180°; a left turn
    # (negative bank) is chosen for an exactly opposite heading, as copysign of -π gives.
    assert abs(safe.bank) == pytest.approx(math.radians(45.0))
    out = np.array([[500.0 + 29 * k, 1001.0, 100.0] for k in range(3)])
    north = fence.check_command(x=500.0, y=990.0, psi=math.radians(80.0), bank=0.0, path=out,
                                **V)
    assert north.replaced and north.bank > 0  # centroid is to the right of 80°: turn right


def test_minimum_altitude() -> None:
    fence = Geofence(SQUARE, min_altitude=60.0)
    fence.check_altitude(100.0, "x")
    with pytest.raises(ConfigError, match="below"):
        fence.check_altitude(50.0, "planner.uav.altitudes[0]")


def test_degenerate_polygon_is_refused() -> None:
    with pytest.raises(ConfigError):
        Geofence(np.array([[0.0, 0.0], [1.0, 1.0]]))


def test_a_path_inside_but_within_the_buffer_is_replaced() -> None:
    fence = Geofence(SQUARE, buffer=100.0)
    assert fence.boundary_distance(np.array([[500.0, 950.0], [20.0, 500.0]])).tolist() == \
        pytest.approx([50.0, 20.0])
    near_edge = np.array([[500.0, 880.0 + 5 * k, 100.0] for k in range(10)])  # to y = 925
    assert fence.check_command(x=500.0, y=870.0, psi=0.0, bank=0.0, path=near_edge, **V).replaced
    clear = np.array([[500.0, 500.0 + 5 * k, 100.0] for k in range(10)])
    # The UAV itself may be in the buffer (turning back); only its path is held to it.
    assert not Geofence(SQUARE, buffer=100.0).check_command(
        x=500.0, y=500.0, psi=0.0, bank=0.1, path=clear, **V).replaced
    assert not fence.check_command(x=500.0, y=960.0, psi=math.pi, bank=0.1,
                                   path=np.array([[500.0, 800.0, 100.0]]), **V).replaced


def test_a_kept_command_keeps_its_path_and_a_replacement_comes_with_its_own() -> None:
    fence = Geofence(SQUARE, bank_limit=math.radians(45.0))
    inside = np.array([[500.0, 500.0 + 29 * k, 100.0] for k in range(10)])
    kept = fence.check_command(x=500.0, y=480.0, psi=0.0, bank=0.3, path=inside, **V)
    np.testing.assert_array_equal(kept.path, inside)
    leaving = np.array([[950.0 + 29 * k, 500.0, 100.0] for k in range(7)])
    safe = fence.check_command(x=950.0, y=500.0, psi=math.pi / 2, bank=0.0, path=leaving, **V)
    assert safe.replaced and safe.path.shape == (7, 3)
    # Eq. 10 by hand: ψ̇ = g·tan φ / v, the first step on the old heading, then turning.
    rate = 9.80665 * math.tan(safe.bank) / 29.0
    assert safe.path[0].tolist() == pytest.approx([979.0, 500.0, 100.0])
    psi1 = math.pi / 2 + rate
    assert safe.path[1].tolist() == pytest.approx(
        [979.0 + 29.0 * math.sin(psi1), 500.0 + 29.0 * math.cos(psi1), 100.0])
    # Turning back: after k* = 7 s at 45° (136° of turn) it flies west, back inside.
    assert safe.path[-1, 0] < safe.path[-2, 0]


def test_a_setpoint_outside_or_in_the_buffer_is_moved_inside() -> None:
    fence = Geofence(SQUARE, buffer=100.0)
    assert fence.setpoint_inside(500.0, 600.0) == (500.0, 600.0, False)
    assert fence.setpoint_inside(100.0, 500.0) == (100.0, 500.0, False)  # exactly at the buffer
    # Towards the centroid (500, 500), to the first point 100 m inside, to 1 cm.
    for (x, y), expected in [((1300.0, 500.0), (900.0, 500.0)), ((950.0, 500.0), (900.0, 500.0)),
                             ((-400.0, -400.0), (100.0, 100.0)), ((500.0, 1010.0), (500.0, 900.0))]:
        mx, my, moved = fence.setpoint_inside(x, y)
        assert moved and math.dist((mx, my), expected) < 0.02
        assert fence.contains(np.array([[mx, my]]))[0]
        assert fence.boundary_distance(np.array([[mx, my]]))[0] >= 100.0


def test_setpoints_in_a_concave_area_are_moved_inside_it() -> None:
    # A U: the centroid (150, 135.7) lies in the notch, outside the area.
    u_shape = np.array([[0.0, 0.0], [300.0, 0.0], [300.0, 300.0], [200.0, 300.0],
                        [200.0, 100.0], [100.0, 100.0], [100.0, 300.0], [0.0, 300.0]])
    fence = Geofence(u_shape, buffer=20.0)
    assert not fence.contains(np.array([fence.centroid]))[0]
    rng = np.random.default_rng(5)
    for x, y in rng.uniform(-200.0, 500.0, size=(200, 2)):
        mx, my, moved = fence.setpoint_inside(float(x), float(y))
        p = np.array([[mx, my]])
        assert fence.contains(p)[0] and fence.boundary_distance(p)[0] >= 20.0 - 0.01
        if not moved:
            assert (mx, my) == (x, y)
