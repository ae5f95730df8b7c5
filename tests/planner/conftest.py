"""Shared fixtures for the planner tests: the paper's Table 1 city, generated once."""

from __future__ import annotations

import numpy as np
import pytest

from planner.citymap import CityMap
from planner.manhattan import ManhattanSpec, generate_manhattan


@pytest.fixture(scope="session")
def table1_city() -> CityMap:
    return generate_manhattan(ManhattanSpec(), np.random.default_rng(7))
