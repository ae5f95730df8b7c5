"""The city model, its JSON format and the Table 1 generator."""

from __future__ import annotations

import copy
import itertools
import json
import math

import numpy as np
import pytest

from planner.citymap import CityMap, cardinal_of
from planner.errors import MapError
from planner.manhattan import ManhattanSpec, generate_manhattan
from planner.mapformat import map_from_dict, map_from_json, map_to_dict, map_to_json


def test_table1_numbers(table1_city: CityMap) -> None:
    city = table1_city
    assert len(city.buildings) == 60  # 60 % of 10 x 10 lots
    assert all(b.height == 50.0 for b in city.buildings)
    # F_b = 80 % of an 80 m lot's side (docs/defaults.md): 64 m x 64 m, centred on the lot.
    assert all(math.isclose(b.area, 64.0 * 64.0) for b in city.buildings)
    assert len(city.roads.intersections) == 121
    assert len(city.roads.segments) == 220
    assert int(city.roads.seg_oneway.sum()) == 66  # 30 %
    assert city.roads.is_strongly_connected()
    assert city.cells.size == 10.0
    # Roads are 20 m wide on a 100 m pitch: 11 roads each way across 1020 m of grid.
    assert city.cells.nx == city.cells.ny == 102


def test_cells_and_roads(table1_city: CityMap) -> None:
    cells = table1_city.cells
    # A cell centre on a road centreline is a road cell; one in the middle of a lot is not.
    on_road = cells.cell_of(np.array([[55.0, 5.0]]))
    mid_lot = cells.cell_of(np.array([[55.0, 55.0]]))
    assert cells.is_road[on_road[0]]
    assert not cells.is_road[mid_lot[0]]
    np.testing.assert_allclose(cells.centres[on_road[0]], [55.0, 5.0])


def test_d_m_follows_one_way(table1_city: CityMap) -> None:
    roads = table1_city.roads
    for k, seg in enumerate(roads.segments):
        a, b = roads.seg_nodes[k]
        d_ab = cardinal_of(*(roads.node_xy[b] - roads.node_xy[a]))
        d_ba = (d_ab + 2) % 4
        assert roads.allowed[a, roads.exit_slot(a, 90.0 * d_ab)]
        assert roads.allowed[b, roads.exit_slot(b, 90.0 * d_ba)] == (not seg.oneway)
        assert map_to_dict(table1_city)["roads"]["intersections"][a]["d"][d_ab] == 1
    # Corner (0, 0) has exits only N and E, in ascending bearing.
    assert list(roads.exit_segment[0] >= 0) == [True, True, False, False]
    assert list(roads.exit_bearing[0, :2]) == [0.0, 90.0]


def test_road_distance_is_dijkstra(table1_city: CityMap) -> None:
    roads = table1_city.roads
    d = roads.road_distance
    assert d[0, 0] == 0.0
    assert np.all(np.isfinite(d))
    # Never shorter than the Manhattan distance on a grid, and routes add up.
    manhattan = np.abs(roads.node_xy[:, None] - roads.node_xy[None]).sum(-1)
    assert np.all(d >= manhattan - 1e-9)
    route = roads.shortest_route(0, 120)
    length = sum(d[a, b] for a, b in itertools.pairwise(route))
    assert math.isclose(length, d[0, 120])


def test_json_round_trip_is_unchanged(table1_city: CityMap) -> None:
    data = map_to_dict(table1_city)
    again = map_to_dict(map_from_json(json.dumps(data)))
    assert again == data
    assert map_from_json(map_to_json(table1_city)).content_hash == table1_city.content_hash


def test_generator_is_seeded() -> None:
    a = generate_manhattan(ManhattanSpec(), np.random.default_rng(1))
    b = generate_manhattan(ManhattanSpec(), np.random.default_rng(1))
    c = generate_manhattan(ManhattanSpec(), np.random.default_rng(2))
    assert a.content_hash == b.content_hash != c.content_hash


def test_generator_parameters() -> None:
    spec = ManhattanSpec(blocks_x=3, blocks_y=2, building_density=1.0, oneway_fraction=0.0)
    city = generate_manhattan(spec, np.random.default_rng(0))
    assert len(city.buildings) == 6
    assert not city.roads.seg_oneway.any()
    with pytest.raises(ValueError, match="map.occupancy"):
        ManhattanSpec(occupancy=1.5)


def _small() -> dict:  # type: ignore[type-arg]
    return map_to_dict(generate_manhattan(ManhattanSpec(blocks_x=2, blocks_y=2),
                                          np.random.default_rng(3)))


@pytest.mark.parametrize(
    ("mutate", "element"),
    [
        (lambda d: d["roads"]["segments"][0].__setitem__("to", 999), r"segments\[0\]\.to"),
        (lambda d: d["buildings"][0].__setitem__("height", float("nan")),
         r"buildings\[0\]\.height"),
        (lambda d: d["buildings"][0]["footprint"][1].__setitem__(0, float("inf")),
         r"buildings\[0\]\.footprint\[1\]\[0\]"),
        (lambda d: d.__setitem__("cell_size", -1), "cell_size"),
        (lambda d: d["origin"].__setitem__("lat", 123.0), "origin.lat"),
        (lambda d: d["roads"]["segments"][1].__setitem__("id", d["roads"]["segments"][0]["id"]),
         r"segments\[1\]\.id"),
        (lambda d: d["roads"]["intersections"][0].__setitem__("d", [0, 0, 0, 0]),
         r"intersections\[0\]\.d"),
        (lambda d: d.__setitem__("colour", "red"), "unknown key"),
        # Self-intersecting footprints: a bow tie whose signed area cancels, and a crossing.
        (lambda d: d["buildings"][0].__setitem__(
            "footprint", [[20.0, 20.0], [80.0, 80.0], [80.0, 20.0], [20.0, 80.0]]),
         r"buildings\[0\]\.footprint: is not a simple polygon: edge 0 .* meets edge 2"),
        (lambda d: d["buildings"][0].__setitem__(
            "footprint", [[20.0, 20.0], [80.0, 80.0], [80.0, 20.0], [20.0, 60.0]]),
         r"buildings\[0\]\.footprint: is not a simple polygon"),
        # A vertex on a non-neighbouring edge (the polygon touches itself).
        (lambda d: d["buildings"][0].__setitem__(
            "footprint", [[20.0, 20.0], [80.0, 20.0], [50.0, 50.0], [80.0, 80.0],
                          [20.0, 80.0], [50.0, 20.0]]),
         r"buildings\[0\]\.footprint: is not a simple polygon"),
        # A grid of billions of cells: a building far away, and a tiny cell size.
        (lambda d: d["buildings"][0].__setitem__(
            "footprint", [[5e6, 5e6], [5e6 + 50, 5e6], [5e6 + 50, 5e6 + 50], [5e6, 5e6 + 50]]),
         "cell_size: the buildings and roads span"),
        (lambda d: d.__setitem__("cell_size", 0.01), "cell_size: .* more than 2097152"),
    ],
)
def test_loader_names_the_offending_element(mutate, element) -> None:  # type: ignore[no-untyped-def]
    data = _small()
    mutate(data)
    with pytest.raises(MapError, match=element):
        map_from_dict(data)


def test_road_through_building_rejected() -> None:
    data = _small()
    # A building straddling the centreline of the road y = 0 between x = 0 and x = 100.
    data["buildings"].append({"footprint": [[40.0, -5.0], [60.0, -5.0], [60.0, 5.0], [40.0, 5.0]],
                              "height": 20.0})
    with pytest.raises(MapError, match=r"segments\[0\]: runs through buildings"):
        map_from_dict(data)


def test_building_touching_road_edge_rejected_but_clear_one_accepted() -> None:
    data = _small()
    # 20 m road centred on y = 0: its edge is y = 10. A building from y = 9 overlaps it.
    overlap = copy.deepcopy(data)
    overlap["buildings"].append(
        {"footprint": [[30.0, 9.0], [70.0, 9.0], [70.0, 40.0], [30.0, 40.0]], "height": 20.0})
    with pytest.raises(MapError, match="runs through"):
        map_from_dict(overlap)
    clear = copy.deepcopy(data)
    clear["buildings"] = [
        {"footprint": [[30.0, 11.0], [70.0, 11.0], [70.0, 40.0], [30.0, 40.0]], "height": 20.0}]
    map_from_dict(clear)


def test_not_strongly_connected_rejected() -> None:
    data = _small()
    # Make every segment leaving node 0 one-way into it: node 0 becomes a sink.
    for s in data["roads"]["segments"]:
        if 0 in (s["from"], s["to"]):
            s["from"], s["to"] = (s["to"], 0) if s["from"] == 0 else (s["from"], 0)
            s["oneway"] = True
    for n in data["roads"]["intersections"]:
        n.pop("d")
    with pytest.raises(MapError, match="not strongly connected"):
        map_from_dict(data)


def test_a_map_without_segments_is_refused_like_one_without_intersections() -> None:
    # A lone intersection is strongly connected: the road-graph test alone lets it through.
    roads: dict[str, list[object]] = {"intersections": [{"id": 1, "x": 0, "y": 0}],
                                      "segments": []}
    data = {"origin": {"lat": 47.0, "lon": 8.0}, "cell_size": 10, "buildings": [],
            "roads": roads}
    with pytest.raises(MapError) as err:
        map_from_dict(data)
    assert str(err.value) == ("invalid map: roads.segments: a map needs at least one segment "
                              "(the target drives on the roads)")
    roads["intersections"] = []
    with pytest.raises(MapError, match="roads.intersections: a map needs at least one"):
        map_from_dict(data)


def test_invalid_json_is_a_map_error() -> None:
    with pytest.raises(MapError, match="not valid JSON"):
        map_from_json("{")
    with pytest.raises(MapError, match="must be a finite number"):
        map_from_json(map_to_json(generate_manhattan(
            ManhattanSpec(blocks_x=1, blocks_y=1), np.random.default_rng(0))).replace(
            '"cell_size": 10.0', '"cell_size": NaN'))


def test_cardinal_of() -> None:
    assert [cardinal_of(0, 1), cardinal_of(1, 0), cardinal_of(0, -1), cardinal_of(-1, 0)] == [
        0, 1, 2, 3]
    assert cardinal_of(0.3, 1.0) == 0


def test_generated_map_matches_the_published_schema(table1_city: CityMap) -> None:
    import pathlib

    import jsonschema

    schema = json.loads(
        (pathlib.Path(__file__).parents[2] / "docs/schemas/map.schema.json").read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(map_to_dict(table1_city), schema)
    bad = map_to_dict(table1_city)
    bad["buildings"][0]["height"] = -1
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)


def test_distances_from_one_point_is_the_batch_row_bit_for_bit(table1_city: CityMap) -> None:
    roads = table1_city.roads
    rng = np.random.default_rng(4)
    lo, hi = roads.node_xy.min(axis=0) - 30.0, roads.node_xy.max(axis=0) + 30.0
    points = np.concatenate([rng.uniform(lo, hi, (200, 2)), roads.node_xy[:5]])
    batch = roads.point_to_segment_distance(points)
    for p, row in zip(points, batch, strict=True):
        assert roads.distances_from(float(p[0]), float(p[1])).tobytes() == row.tobytes()


def _reference_oneway(spec: ManhattanSpec, seed: int) -> list[tuple[int, int, bool]]:
    """The one-way assignment as a strong-components count of the whole graph after every
    flip (the plain form of the generator's rule): (from, to, oneway) per segment."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(seed)
    nx, ny = spec.blocks_x, spec.blocks_y
    ends = [(j * (nx + 1) + i, j * (nx + 1) + i + 1) for j in range(ny + 1) for i in range(nx)]
    ends += [(j * (nx + 1) + i, (j + 1) * (nx + 1) + i) for j in range(ny) for i in range(nx + 1)]
    rng.choice(nx * ny, size=round(spec.building_density * nx * ny), replace=False)
    n_nodes = (nx + 1) * (ny + 1)
    arr = np.array(ends)
    fwd = np.ones(len(ends), dtype=bool)
    bwd = np.ones(len(ends), dtype=bool)

    def connected() -> bool:
        rows = np.concatenate([arr[fwd, 0], arr[bwd, 1]])
        cols = np.concatenate([arr[fwd, 1], arr[bwd, 0]])
        g = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_nodes, n_nodes))
        return bool(connected_components(g, directed=True, connection="strong")[0] == 1)

    count = 0
    for k in rng.permutation(len(ends)):
        if count >= round(spec.oneway_fraction * len(ends)):
            break
        first = bool(rng.random() < 0.5)
        for forward in (first, not first):
            fwd[k], bwd[k] = forward, not forward
            if connected():
                count += 1
                break
        else:
            fwd[k] = bwd[k] = True
    return [(*(ends[k] if fwd[k] else ends[k][::-1]), not (fwd[k] and bwd[k]))
            for k in range(len(ends))]


@pytest.mark.parametrize(("spec", "seeds"), [
    (ManhattanSpec(), range(6)),
    (ManhattanSpec(blocks_x=3, blocks_y=5, oneway_fraction=1.0), range(10)),
    (ManhattanSpec(blocks_x=1, blocks_y=1, oneway_fraction=1.0), range(4)),
    (ManhattanSpec(blocks_x=7, blocks_y=2, oneway_fraction=0.6), range(10)),
])
def test_oneway_by_reachability_equals_strong_components(spec: ManhattanSpec,
                                                         seeds: range) -> None:
    # The generator tests one arc's removal by a reachability search; the answers, and so
    # the streets, must be those of counting the strong components after every flip.
    for seed in seeds:
        city = generate_manhattan(spec, np.random.default_rng(seed))
        got = [(s.start, s.end, s.oneway) for s in city.roads.segments]
        assert got == _reference_oneway(spec, seed)
        assert city.roads.is_strongly_connected()
