"""The safety envelope: geofence polygon and minimum altitude."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs.safety import Geofence
from planner.errors import ConfigError

SQUARE = np.array([[0.0, 0.0], [1000.0, 0.0], [1000.0, 1000.0], [0.0, 1000.0]])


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
    assert fence.check_command(x=500.0, y=480.0, psi=0.0, bank=0.3, path=path).bank == 0.3


def test_a_path_leaving_is_replaced_by_a_turn_back_inside() -> None:
    fence = Geofence(SQUARE, bank_limit=math.radians(45.0))
    path = np.array([[950.0 + 29 * k, 500.0, 100.0] for k in range(10)])  # flying east, out
    safe = fence.check_command(x=950.0, y=500.0, psi=math.pi / 2, bank=0.0, path=path)
    assert safe.replaced and "leaves" in safe.reason
    # The centroid is to the west: from heading east, either turn is 180°; a left turn
    # (negative bank) is chosen for an exactly opposite heading, as copysign of -π gives.
    assert abs(safe.bank) == pytest.approx(math.radians(45.0))
    north = fence.check_command(x=500.0, y=990.0, psi=math.radians(80.0), bank=0.0,
                                path=np.array([[500.0 + 29 * k, 1001.0, 100.0] for k in range(3)]))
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
    assert fence.check_command(x=500.0, y=870.0, psi=0.0, bank=0.0, path=near_edge).replaced
    clear = np.array([[500.0, 500.0 + 5 * k, 100.0] for k in range(10)])
    # The UAV itself may be in the buffer (turning back); only its path is held to it.
    assert not Geofence(SQUARE, buffer=100.0).check_command(
        x=500.0, y=500.0, psi=0.0, bank=0.1, path=clear).replaced
    assert not fence.check_command(x=500.0, y=960.0, psi=math.pi, bank=0.1,
                                   path=np.array([[500.0, 800.0, 100.0]])).replaced
