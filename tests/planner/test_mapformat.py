"""The map loader's bounds on hostile JSON: every refusal is a one-line MapError naming the
element, never another exception, and valid maps load as before."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from planner.errors import MapError
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.mapformat import (
    MAX_EXTENT,
    MAX_FOOTPRINT_VERTICES,
    map_from_dict,
    map_from_json,
    map_to_dict,
    map_to_json,
)


def _text() -> str:
    city = generate_manhattan(ManhattanSpec(blocks_x=2, blocks_y=2), np.random.default_rng(3))
    return map_to_json(city)


def _with(mutate: Callable[[dict[str, Any]], None]) -> str:
    data = json.loads(_text())
    mutate(data)
    return json.dumps(data)


@pytest.mark.parametrize(
    ("text", "element", "reason"),
    [
        # json keeps the last of two equal keys; the first cell_size would vanish silently.
        (lambda: _text()[:-1] + ', "cell_size": 5.0}', "map", "duplicate key 'cell_size'"),
        (lambda: _text().replace('"lat":', '"lat": 1.0, "lat":'), "map",
         "duplicate key 'lat'"),
        # An integer beyond a double (float() raised OverflowError) and one beyond Python's
        # 4300-digit limit (json raised a bare ValueError).
        (lambda: _text().replace('"cell_size": 10.0', '"cell_size": 1' + "0" * 400),
         "cell_size", "must be a finite number"),
        (lambda: _text().replace('"cell_size": 10.0', '"cell_size": 1' + "0" * 5000), "map",
         "Exceeds the limit (4300 digits)"),
        (lambda: '{"origin": ' + "[" * 100_000 + "]" * 100_000 + "}", "map",
         "nested too deeply"),
        (lambda: _text().replace('"cell_size": 10.0', '"cell_size": NaN'), "cell_size",
         "must be a finite number"),
        # A huge cell grows the grid, aligned on multiples of the cell, to 2e9 m a side:
        # the free-space buckets of the first planning step never finished.
        (lambda: _with(lambda d: d.__setitem__("cell_size", 1e9)), "cell_size",
         f"more than {MAX_EXTENT:g} m"),
        (lambda: _with(lambda d: d.__setitem__("version", True)), "version",
         "unsupported version True"),
        (lambda: _with(lambda d: d.__setitem__("format", [1] * 100_000)), "format",
         "not [1, 1, 1, 1, ...]"),
    ],
)
def test_hostile_json_is_one_map_error(text: Callable[[], str], element: str,
                                       reason: str) -> None:
    with pytest.raises(MapError) as err:
        map_from_json(text())
    assert err.value.element == element and reason in err.value.reason
    assert "\n" not in str(err.value) and len(str(err.value)) < 300


def test_bounds_keep_valid_maps() -> None:
    text = _text()
    assert map_to_dict(map_from_json(text)) == json.loads(text)
    data = json.loads(text)
    data["cell_size"] = 100.0  # large cells on a small map: still a 2 km grid, loads
    assert map_from_dict(data).extent[2] - map_from_dict(data).extent[0] <= MAX_EXTENT


def _circle(n: int, cx: float, cy: float, r: float) -> list[list[float]]:
    return [[cx + r * math.cos(2 * math.pi * i / n), cy + r * math.sin(2 * math.pi * i / n)]
            for i in range(n)]


def test_footprint_vertices_are_bounded() -> None:
    data = json.loads(_text())
    # A round tower inside block (0, 0), whose buildings the generator put at 14..86 m.
    data["buildings"] = [{"footprint": _circle(MAX_FOOTPRINT_VERTICES, 50.0, 50.0, 30.0),
                          "height": 40.0}]
    assert len(map_from_dict(data).buildings[0].footprint) == MAX_FOOTPRINT_VERTICES
    data["buildings"][0]["footprint"] = _circle(MAX_FOOTPRINT_VERTICES + 1, 50.0, 50.0, 30.0)
    with pytest.raises(MapError) as err:
        map_from_dict(data)
    assert err.value.element == "buildings[0].footprint"
    assert err.value.reason == f"has 2001 vertices, more than {MAX_FOOTPRINT_VERTICES}"
