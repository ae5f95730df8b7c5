"""The shared WGS-84 <-> local ENU conversion."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from planner.errors import ConfigError
from planner.geodesy import GeodeticOrigin

ORIGIN = GeodeticOrigin(40.7484, -73.9857, 10.0)


def test_origin_maps_to_zero() -> None:
    x, y, z = ORIGIN.to_enu(40.7484, -73.9857, 10.0)
    assert abs(x) < 1e-6 and abs(y) < 1e-6 and abs(z) < 1e-6


def test_known_offsets() -> None:
    # One arc-second of latitude is about 30.87 m here; of longitude, 30.87·cos(lat) m.
    x, y, _ = ORIGIN.to_enu(40.7484 + 1 / 3600, -73.9857, 10.0)
    assert abs(float(x)) < 1e-3
    assert y == pytest.approx(30.86, abs=0.05)
    x, y, _ = ORIGIN.to_enu(40.7484, -73.9857 + 1 / 3600, 10.0)
    assert x == pytest.approx(30.92 * math.cos(math.radians(40.7484)) * 1.0, rel=3e-3)


@given(
    st.floats(-5000, 5000), st.floats(-5000, 5000), st.floats(-100, 3000),
)
def test_round_trip(x: float, y: float, z: float) -> None:
    lat, lon, alt = ORIGIN.to_geodetic(x, y, z)
    x2, y2, z2 = ORIGIN.to_enu(lat, lon, alt)
    np.testing.assert_allclose([x2, y2, z2], [x, y, z], atol=1e-6)


def test_vectorised_shapes() -> None:
    lat, lon, alt = ORIGIN.to_geodetic(np.zeros((3, 2)), np.ones((3, 2)), 100.0)
    assert lat.shape == lon.shape == alt.shape == (3, 2)


def test_invalid_origin() -> None:
    with pytest.raises(ConfigError, match="origin.lat_deg"):
        GeodeticOrigin(91.0, 0.0)
    with pytest.raises(ConfigError, match="origin.lon_deg"):
        GeodeticOrigin(0.0, float("nan"))
