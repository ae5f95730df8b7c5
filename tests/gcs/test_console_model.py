"""The console's pure part: the model fed status and plan documents, and the map document."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np

from gcs.console.model import PLAN_HISTORY_TAIL, ConsoleModel, map_document
from gcs.plan_view import step_seen
from planner.citymap import Building, CityMap, Intersection, Segment
from planner.geodesy import GeodeticOrigin


def _status(t: float, uavs: dict[int, tuple[float, float]], **extra: Any) -> dict[str, Any]:
    return {"vehicles_t": t, "paused": False, "level": "all", "planner": "paper", "track": None,
            "predicted_visibility": None, "counters": {"steps": 0}, "latency_ms": {},
            "tlog": "/not/for/the/page.tlog", "time_unix": 1.0e9,
            "uavs": [{"sysid": s, "x": x, "y": y, "t": t, "heading_deg": 90.0, "live": True,
                      "mode_name": "GUIDED (15)"} for s, (x, y) in uavs.items()], **extra}


def _plan(t: float, *, seen: bool, predicted: float = 0.5) -> dict[str, Any]:
    dets = [{"t": t, "x": 10.0, "y": 20.0, "sigma": 3.0, "source": 1, "accepted": True,
             "reason": None}] if seen else []
    return {"version": 1, "t": t, "estimate": None, "detections": dets, "paths": {},
            "predicted_visibility": predicted, "prediction": None}


def test_a_trail_keeps_the_last_60_s_of_each_uav_and_a_clock_going_back_clears_it() -> None:
    model = ConsoleModel(trail_s=60.0)
    for k in range(0, 200):  # 0.5 s apart: 100 s of flight
        t = 0.5 * k
        model.update(_status(t, {1: (t, 0.0), 2: (0.0, -t)}))
    trails = model.trails()
    assert set(trails) == {"1", "2"}
    times = [p[0] for p in trails["1"]]
    assert times[0] == 39.5 and times[-1] == 99.5 and len(times) == 121
    assert trails["2"][-1] == [99.5, 0.0, -99.5]
    # The same time twice adds no point; a restarted simulator's clock starts a new trail.
    model.update(_status(99.5, {1: (5.0, 5.0)}))
    assert len(model.trails()["1"]) == 121
    model.update(_status(3.0, {1: (1.0, 2.0)}))
    assert model.trails()["1"] == [[3.0, 1.0, 2.0]]


def test_the_measured_visibility_is_one_point_per_planning_step_over_the_history() -> None:
    model = ConsoleModel(history_s=10.0)
    for k in range(20):
        t = float(k)
        # Each step's plan comes with several status documents: one point per step.
        for _ in range(3):
            model.update(_status(t, {}), _plan(t, seen=k % 4 != 0, predicted=0.25 * (k % 4)))
    points = model.visibility()
    assert [p[0] for p in points] == [float(k) for k in range(9, 20)]
    assert [p[1] for p in points] == [int(k % 4 != 0) for k in range(9, 20)]
    assert points[-1][2] == 0.75
    assert model.plan_seq == 20 and model.plan is not None and model.plan["seen"] is True
    assert model.measured_visibility() == 9 / 11  # steps 12 and 16 unseen
    assert model.plan_message()["visibility"] == points[-PLAN_HISTORY_TAIL:]


def test_the_latest_detections_are_kept_for_a_while_then_forgotten() -> None:
    model = ConsoleModel(detections_s=5.0)
    model.update(_status(1.0, {}), _plan(1.0, seen=True))
    model.update(_status(2.0, {}), _plan(2.0, seen=False))
    assert [d["t"] for d in model.detections()] == [1.0]  # a step without one keeps it
    model.update(_status(7.0, {}), _plan(7.0, seen=False))
    assert model.detections() == []


def test_the_state_message_is_the_status_the_page_shows_and_no_more() -> None:
    model = ConsoleModel()
    status = _status(4.0, {1: (1.0, 2.0)})
    status["uavs"][0]["system_status"] = 4
    status["last_commands"] = [{"id": "a1", "cmd": "pause", "ok": True, "reason": None,
                                "t": 3.5}]
    model.update(status)
    msg = model.state_message()
    assert msg["type"] == "state" and msg["plan_seq"] == 0
    assert msg["status"]["last_commands"] == status["last_commands"]  # every operator's
    assert "tlog" not in msg["status"] and "time_unix" not in msg["status"]
    assert msg["status"]["uavs"][0]["x"] == 1.0 and "system_status" not in msg["status"]["uavs"][0]
    snapshot = model.snapshot()
    assert snapshot["trails"] == {"1": [[4.0, 1.0, 2.0]]} and snapshot["plan"]["plan"] is None
    json.dumps(snapshot, allow_nan=False)  # what is sent is strict JSON


def _town() -> CityMap:
    nodes = (Intersection(0, 0.0, 0.0), Intersection(1, 400.0, 0.0), Intersection(2, 400.0, 300.0))
    segments = (Segment(0, 0, 1, 12.0, oneway=True),
                Segment(1, 1, 2, 8.0, points=((420.0, 150.0),)))
    buildings = (Building(np.array([[20.0, 20.0], [120.0, 20.0], [120.0, 90.0], [20.0, 90.0]]),
                          35.0),
                 Building(np.array([[200.0, 30.0], [260.0, 30.0], [230.0, 80.0]]), 12.5))
    return CityMap.build(buildings, nodes, segments, cell_size=10.0,
                         origin=GeodeticOrigin(60.1699, 24.9384, 15.0))


def test_the_map_document_holds_buildings_roads_origin_and_bounds() -> None:
    city = _town()
    doc = map_document(city)
    json.dumps(doc, allow_nan=False)
    assert doc["origin"] == {"lat": 60.1699, "lon": 24.9384, "alt": 15.0}
    assert doc["bounds"] == [round(v, 1) for v in city.extent] and doc["cell_size"] == 10.0
    assert doc["max_height"] == 35.0
    assert [b["height"] for b in doc["buildings"]] == [35.0, 12.5]
    assert doc["buildings"][1]["footprint"] == [[200.0, 30.0], [260.0, 30.0], [230.0, 80.0]]
    one_way, bent = doc["roads"]
    assert one_way == {"id": 0, "width": 12.0, "oneway": True,
                       "points": [[0.0, 0.0], [400.0, 0.0]]}
    assert bent["oneway"] is False and bent["width"] == 8.0
    assert bent["points"] == [[400.0, 0.0], [420.0, 150.0], [400.0, 300.0]]
    # The credit the map's data asks for wherever it is shown travels to the page.
    assert doc["attribution"] == ""
    credited = dataclasses.replace(city, attribution="© OpenStreetMap contributors")
    assert map_document(credited)["attribution"] == "© OpenStreetMap contributors"



def test_a_sighting_the_track_filter_refused_is_still_a_sighting() -> None:
    # The console and persense replay's summary count a step as seen alike (step_seen):
    # when a camera reported the target, whatever the track filter did with the report.
    gated = _plan(1.0, seen=True)
    gated["detections"][0].update(accepted=False, reason="gated")
    model = ConsoleModel()
    model.update(_status(1.0, {}), gated)
    model.update(_status(2.0, {}), _plan(2.0, seen=False))
    assert step_seen(gated) and not step_seen(_plan(2.0, seen=False))
    assert model.measured_visibility() == 0.5
