"""The general road model on hand-made maps (tests/data/maps): junctions of any degree,
manoeuvres as classes of the turn angle, polylines, and the map format's version 2."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.citymap import (
    LEFT,
    RIGHT,
    STRAIGHT,
    UTURN,
    CityMap,
    bearing_of,
    manoeuvre_class,
    turn_angle,
)
from planner.config import PredictionParams, TargetParams
from planner.errors import MapError
from planner.mapformat import map_from_dict, map_from_json, map_to_dict
from planner.patterns import PatternAccuracies
from planner.prediction import Predictor, TargetEstimate

MAPS = Path(__file__).parents[1] / "data" / "maps"
NAMES = ("irregular", "diagonal", "curved")


def _doc(name: str) -> dict[str, Any]:
    return dict(json.loads((MAPS / f"{name}.json").read_text(encoding="utf-8")))


CITIES = {name: map_from_dict(_doc(name)) for name in NAMES}


def _arrival(city: CityMap, frm: int, to: int) -> int:
    """The directed segment driving from intersection id ``frm`` to ``to``."""
    roads = city.roads
    for k, s in enumerate(roads.segments):
        if (s.start, s.end) == (frm, to):
            return 2 * k
        if (s.end, s.start) == (frm, to):
            return 2 * k + 1
    raise AssertionError((frm, to))


def _classes(city: CityMap, frm: int, at: int) -> dict[int, int]:
    """{intersection the exit leads to: manoeuvre} for a target arriving at ``at`` from
    ``frm`` (ids are row indices on these maps)."""
    roads = city.roads
    d = _arrival(city, frm, at)
    return {int(roads.exit_node[at, slot]): int(c)
            for slot, c in zip(roads.turn_exit[d], roads.turn_class[d], strict=True)
            if slot >= 0}


def test_turn_angle_bands() -> None:
    assert [manoeuvre_class(a) for a in (0.0, 44.9, 45.0, 90.0, 135.0, 135.1, 180.0)] == [
        STRAIGHT, STRAIGHT, RIGHT, RIGHT, RIGHT, UTURN, UTURN]
    assert [manoeuvre_class(a) for a in (-44.9, -45.0, -90.0, -135.0, -135.1, -180.0)] == [
        STRAIGHT, LEFT, LEFT, LEFT, UTURN, UTURN]
    # Heading east, leaving north is a left turn; south a right one (ψ clockwise, Eq. 9).
    assert turn_angle(90.0, 0.0) == -90.0 and turn_angle(90.0, 180.0) == 90.0
    assert bearing_of(1.0, 1.0) == 45.0 and bearing_of(-1.0, 0.0) == 270.0
    # Rounding in a bearing does not move a turn across a band's edge.
    assert manoeuvre_class(45.0 - 1e-9) == RIGHT


@pytest.mark.parametrize("name", NAMES)
def test_each_map_loads_and_round_trips(name: str) -> None:
    city = CITIES[name]
    written = map_to_dict(city)
    assert written["version"] == 2
    assert map_to_dict(map_from_json(json.dumps(written))) == written
    assert city.roads.is_strongly_connected()


def test_the_maps_hold_what_they_are_for() -> None:
    degrees = {name: set((c.roads.exit_segment >= 0).sum(axis=1).tolist())
               for name, c in CITIES.items()}
    assert {3, 5, 6} <= degrees["diagonal"] and 3 in degrees["irregular"]
    diagonal = CITIES["diagonal"].roads
    assert any(math.isclose(b % 90.0, 45.0) for b in diagonal.exit_bearing[0] if b == b)
    curved = CITIES["curved"].roads
    assert sum(bool(s.points) for s in curved.segments) == 9
    irregular = CITIES["irregular"]
    assert len(set(irregular.roads.seg_width.tolist())) >= 5
    assert len({b.height for b in irregular.buildings}) >= 10
    assert any(len(b.footprint) >= 5 for b in irregular.buildings)
    xy = irregular.roads.node_xy
    assert not np.all(np.mod(xy, 10.0) == 0.0)  # off any lattice


def test_manoeuvres_at_the_diagonal_avenue() -> None:
    city = CITIES["diagonal"]
    # The avenue ends at the centre (node 40, degree 5), arriving north-east bound from 30:
    # north and west are left (bear, sharp), east and south right, back a U-turn.
    assert _classes(city, 30, 40) == {49: LEFT, 39: LEFT, 41: RIGHT, 31: RIGHT, 30: UTURN}
    # Through node 10 (degree 6): on along the avenue is straight on.
    assert _classes(city, 0, 10) == {20: STRAIGHT, 19: LEFT, 9: LEFT, 11: RIGHT, 1: RIGHT,
                                      0: UTURN}
    # Into the corner (degree 3) from the north: east and the avenue (north-east) are left.
    assert _classes(city, 9, 0) == {1: LEFT, 10: LEFT, 9: UTURN}
    # West along a street through that junction: the avenue is a 45° (north-east, bear
    # right) or 135° (south-west, sharp left) turn.
    assert _classes(city, 11, 10) == {9: STRAIGHT, 19: RIGHT, 20: RIGHT, 1: LEFT, 0: LEFT,
                                      11: UTURN}


def test_manoeuvres_on_the_curve() -> None:
    city = CITIES["curved"]
    # North along the arc through its apex (node 27): on round the curve is straight, the
    # street to the west a left turn, back the U-turn.
    assert _classes(city, 20, 27) == {34: STRAIGHT, 26: LEFT, 20: UTURN}
    # East along the row into the arc: north along it is left, south right.
    assert _classes(city, 26, 27) == {34: LEFT, 20: RIGHT, 26: UTURN}


def test_manoeuvres_on_the_askew_grid_are_the_grid_ones() -> None:
    city = CITIES["irregular"]
    roads = city.roads
    nx = 8

    def lattice_bearing(a: int, b: int) -> float:
        return bearing_of(b % nx - a % nx, b // nx - a // nx)

    checked = 0
    for d in range(2 * len(roads.segments)):
        frm, to = (int(v) for v in roads.seg_nodes[d >> 1][:: 1 if d % 2 == 0 else -1])
        heading = lattice_bearing(frm, to)
        for slot, c in zip(roads.turn_exit[d], roads.turn_class[d], strict=True):
            if slot < 0:
                continue
            far = int(roads.exit_node[to, slot])
            assert c == manoeuvre_class(turn_angle(heading, lattice_bearing(to, far))), (d, far)
            checked += 1
    assert checked > 300


TARGET = TargetParams()


def _predictor(name: str, level: str) -> Predictor:
    return Predictor(CITIES[name], params=PredictionParams(level=level, n_sim=200),
                     target=TARGET, dt=1.0)


PREDICTORS = {(name, level): _predictor(name, level)
              for name in NAMES for level in ("road", "dynamics", "all")}


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(NAMES), st.sampled_from(("road", "dynamics", "all")),
       st.floats(0.0, 30.0), st.lists(st.floats(0.0, 1.0), min_size=4, max_size=4),
       st.booleans(), st.integers(0, 10_000))
def test_intersection_pmfs_are_pmfs(name: str, level: str, speed: float, acc: list[float],
                                    slowing: bool, origin: int) -> None:
    pred = PREDICTORS[(name, level)]
    roads = CITIES[name].roads
    accuracies = PatternAccuracies(traffic_rules=acc[0], shortest_path=acc[1],
                                   decelerating=acc[2], high_turn_ratio=acc[3],
                                   slowing_down=slowing,
                                   origin_node=origin % len(roads.intersections))
    ctx = pred._context(level, accuracies, speed)
    arrival = np.arange(2 * len(roads.segments), dtype=np.int64)
    pmf, slots = ctx.intersection_pmf(arrival)
    assert pmf.shape == slots.shape == roads.turn_exit.shape
    np.testing.assert_allclose(pmf.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    assert np.all(pmf >= 0.0) and np.all(pmf[slots < 0] == 0.0)


@pytest.mark.parametrize("name", NAMES)
def test_a_class_is_shared_equally_among_its_exits(name: str) -> None:
    pred = PREDICTORS[(name, "dynamics")]
    roads = CITIES[name].roads
    ctx = pred._context("dynamics", PatternAccuracies(), 10.0)  # below V2: all four classes
    arrival = np.arange(2 * len(roads.segments), dtype=np.int64)
    pmf, _ = ctx.intersection_pmf(arrival)
    shared = 0
    for d in arrival.tolist():
        for c in range(4):
            mass = pmf[d][roads.turn_class[d] == c]
            assert np.all(mass == mass[0]) if mass.size else True
            shared += mass.size > 1
        present = {int(c) for c in roads.turn_class[d] if c >= 0}
        # Eq. 27 below V2 at an intersection: every manoeuvre present weighs the same.
        per_class = [float(pmf[d][roads.turn_class[d] == c].sum()) for c in sorted(present)]
        np.testing.assert_allclose(per_class, 1.0 / len(present), rtol=1e-12)
    if name == "diagonal":
        assert shared > 0


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("level", ["road", "all"])
def test_predicted_samples_stay_on_the_roads(name: str, level: str) -> None:
    city = CITIES[name]
    roads = city.roads
    pred = PREDICTORS[(name, level)]
    rng = np.random.default_rng(5)
    for k in (0, len(roads.segments) // 2, len(roads.segments) - 1):
        line = roads.seg_polyline(k)
        p = line[len(line) // 2 - 1] + 0.4 * (line[len(line) // 2] - line[len(line) // 2 - 1])
        v = 12.0 * (line[-1] - line[0]) / np.linalg.norm(line[-1] - line[0])
        pm = pred.predict(TargetEstimate(t=0.0, position=p, velocity=v, lost_for=3.0), rng)
        np.testing.assert_allclose(pm.prob.sum(axis=1), 1.0, atol=1e-12)
        samples = pm.samples.reshape(-1, 2)
        off = roads.point_to_segment_distance(samples).min(axis=1)
        assert np.all(off <= roads.seg_width.max() / 2.0 + 1e-6)
        assert np.all(city.cells.is_road[pm.cells[pm.cells >= 0]])


def test_cells_follow_the_curve() -> None:
    city = CITIES["curved"]
    roads = city.roads
    # The S-bend from (0, 600) to (100, 600) swings up to 26 m south of its chord; its
    # half-width is 6 m.
    k = next(k for k, s in enumerate(roads.segments) if len(s.points) == 3)
    line = roads.seg_polyline(k)
    cells = city.cells
    assert np.all(cells.is_road[cells.cell_of(line[1:-1])])  # its bends are on the road
    chord_mid = (line[0] + line[-1]) / 2.0
    assert float(roads.point_to_segment_distance(chord_mid[None])[0, k]) > 12.0
    assert not cells.is_road[cells.cell_of(chord_mid[None])[0]]  # the chord is not
    assert roads.seg_length[k] > float(np.linalg.norm(line[-1] - line[0])) + 10.0


# --- the map format, version 2 ---------------------------------------------------------------

def _v1_doc(city: CityMap) -> dict[str, Any]:
    doc = map_to_dict(city)
    doc["version"] = 1
    return doc


def test_a_version_1_file_loads_unchanged(table1_city: CityMap) -> None:
    v1 = _v1_doc(table1_city)
    again = map_from_dict(v1)
    assert map_to_dict(again) == map_to_dict(table1_city)
    for name in ("exit_segment", "allowed", "turn_exit", "turn_class"):
        np.testing.assert_array_equal(getattr(again.roads, name),
                                      getattr(table1_city.roads, name))
    np.testing.assert_array_equal(again.cells.is_road, table1_city.cells.is_road)


def test_version_2_refusals_name_the_element() -> None:
    base = _doc("curved")

    def refused(edit: Any, match: str) -> None:
        doc = copy.deepcopy(base)
        edit(doc)
        with pytest.raises(MapError, match=match):
            map_from_dict(doc)

    seg = next(i for i, s in enumerate(base["roads"]["segments"]) if "points" in s)

    def v1_points(d: dict[str, Any]) -> None:
        d["version"] = 1

    refused(v1_points, rf"roads.segments\[{seg}\].points: needs version 2")

    def repeated(d: dict[str, Any]) -> None:
        pts = d["roads"]["segments"][seg]["points"]
        pts.insert(1, list(pts[1]))

    refused(repeated, rf"roads.segments\[{seg}\].points: vertices 2 and 3 .* same place")

    def through_building(d: dict[str, Any]) -> None:
        d["roads"]["segments"][seg]["points"][1] = [250.0, 550.0]

    refused(through_building, rf"roads.segments\[{seg}\]: runs through buildings")

    def not_a_pair(d: dict[str, Any]) -> None:
        d["roads"]["segments"][seg]["points"][0] = [1.0]

    refused(not_a_pair, rf"roads.segments\[{seg}\].points\[0\]: must be a pair")

    def twin(d: dict[str, Any]) -> None:  # a second straight road between two junctions
        s = dict(d["roads"]["segments"][0])
        s["id"] = 999
        d["roads"]["segments"].append(s)

    n = len(base["roads"]["segments"])
    refused(twin, rf"roads.segments\[{n}\]: leaves intersection \d+ at bearing .* from "
                  r"segments\[0\].*at least 1° apart")


def test_d_is_checked_where_it_means_something() -> None:
    doc = _doc("diagonal")
    # Node 0 has roads N, E and NE: N and NE round to the same cardinal, so d has no meaning.
    doc["roads"]["intersections"][0]["d"] = [1, 1, 0, 0]
    with pytest.raises(MapError, match=r"intersections\[0\].d: is defined only where"):
        map_from_dict(doc)
    # Node 2 is a grid junction (N, E, W): a d that agrees loads, one that does not is named.
    written = map_to_dict(CITIES["diagonal"])
    assert "d" in written["roads"]["intersections"][2]
    assert "d" not in written["roads"]["intersections"][0]
    doc = _doc("diagonal")
    doc["roads"]["intersections"][2]["d"] = written["roads"]["intersections"][2]["d"]
    map_from_dict(doc)
    doc["roads"]["intersections"][2]["d"] = [0, 0, 0, 0]
    with pytest.raises(MapError, match=r"intersections\[2\].d: says"):
        map_from_dict(doc)


@pytest.mark.parametrize("name", NAMES)
def test_a_lost_target_prediction_carries_on_the_polylines(name: str) -> None:
    city = CITIES[name]
    roads = city.roads
    pred = Predictor(city, params=PredictionParams(level="all", n_sim=300, carry_after=0.0),
                     target=TARGET, dt=1.0)
    acc = PatternAccuracies(traffic_rules=0.8, shortest_path=1.0, high_turn_ratio=0.3,
                            origin_node=3)
    k = max(range(len(roads.segments)), key=lambda i: len(roads.segments[i].points))
    line = roads.seg_polyline(k)
    start = line[len(line) // 2]
    v = 10.0 * (line[-1] - line[0]) / np.linalg.norm(line[-1] - line[0])
    rng = np.random.default_rng(2)
    carry = None
    previous = None
    for lost in range(4):
        est = TargetEstimate(t=0.0, position=start, velocity=v, lost_for=float(lost))
        pm = pred.predict(est, rng, accuracies=acc, carry=carry)
        if previous is not None:  # Eq. 15's steps 2..k* of the previous map, one step on
            np.testing.assert_array_equal(pm.samples[:-1], previous.samples[1:])
        off = roads.point_to_segment_distance(pm.samples.reshape(-1, 2)).min(axis=1)
        assert np.all(off <= roads.seg_width.max() / 2.0 + 1e-6)
        carry, previous = pm.carry, pm
