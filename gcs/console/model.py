"""What the operator's console shows, kept from the documents the station produces.

Pure: no I/O, no clock, no web framework. :class:`ConsoleModel` is fed
``update(status, plan_view)`` (the daemon's status document,
docs/schemas/status.schema.json, and :func:`gcs.plan_view.plan_view`'s document of the last
planning step, or None when no new step came) and keeps what the page draws over time and
neither document holds: each UAV's trail over the last ``trail_s`` of vehicles' time, the
latest detections, and the measured visibility per planning step over the last
``history_s``. The live daemon feeds it from its station; a tlog replay feeds it the same
documents as they were recorded. Times are the vehicles' clock, s.

:func:`map_document` is the city as the page draws it.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

from planner.citymap import CityMap

from ..plan_view import step_seen

__all__ = ["MAP_VERSION", "ConsoleModel", "map_document"]

#: Bumped when a key of :func:`map_document` changes meaning.
MAP_VERSION = 1

# The status keys the page shows; the rest of the status document (tlog paths, wall clock)
# stays out of the frames pushed several times a second.
_STATUS_KEYS = ("vehicles_t", "paused", "level", "planner", "track", "predicted_visibility",
                "uavs", "latency_ms", "counters", "last_commands")
_UAV_KEYS = ("sysid", "live", "mode", "mode_name", "armed", "held", "profile", "x", "y", "z",
             "heading_deg", "airspeed", "t", "planned", "dropped", "uplink")
#: How many of the newest visibility points each plan message repeats, so that a page that
#: missed a step (a frame dropped to a slow browser) still plots it.
PLAN_HISTORY_TAIL = 16


def _r(x: Any, digits: int = 1) -> float | None:
    return round(float(x), digits) if isinstance(x, int | float) and math.isfinite(x) else None


class ConsoleModel:
    """The console's state between documents.

    Args:
        trail_s: how much of each UAV's track the trail keeps, s of vehicles' time.
        history_s: how far back the measured-visibility plot reaches, s.
        detections_s: how long a detection stays on the map after its time, s.

    Attributes:
        status: the last status document, as given (None before the first).
        plan: the last planning step's document, with ``seen`` added (None before the first).
        plan_seq: incremented with every new planning step (the server sends a plan only
            when it changes).
    """

    def __init__(self, *, trail_s: float = 60.0, history_s: float = 300.0,
                 detections_s: float = 20.0) -> None:
        self.trail_s = trail_s
        self.history_s = history_s
        self.detections_s = detections_s
        self.status: dict[str, Any] | None = None
        self.plan: dict[str, Any] | None = None
        self.plan_seq = 0
        self._trails: dict[int, deque[tuple[float, float, float]]] = {}
        # (t, seen, predicted visibility) per planning step, oldest first.
        self._visibility: deque[tuple[float, bool, float | None]] = deque()
        self._detections: deque[dict[str, Any]] = deque()

    # -- input -----------------------------------------------------------------------------

    def update(self, status: dict[str, Any], plan: dict[str, Any] | None = None) -> None:
        """One status document, and the planning step's document when a new step came.

        A clock that goes back (a simulator restarted, a replay sought backwards) empties
        the trails, the detections and the visibility history at and after the new time.
        """
        self.status = status
        now = status.get("vehicles_t")
        for uav in status.get("uavs", ()):
            t, x, y = uav.get("t"), uav.get("x"), uav.get("y")
            if not all(isinstance(v, int | float) and math.isfinite(v) for v in (t, x, y)):
                continue
            trail = self._trails.setdefault(int(uav["sysid"]), deque())
            if trail and t < trail[-1][0]:
                trail.clear()
            if not trail or t > trail[-1][0]:
                trail.append((float(t), float(x), float(y)))
            while trail and trail[0][0] < t - self.trail_s:
                trail.popleft()
        if plan is not None and (self.plan is None or plan.get("t") != self.plan.get("t")):
            self._new_step(plan)
        if isinstance(now, int | float):
            self._forget_before(float(now))

    def _new_step(self, plan: dict[str, Any]) -> None:
        t = float(plan["t"])
        while self._visibility and self._visibility[-1][0] >= t:
            self._visibility.pop()  # the clock went back
        while self._detections and self._detections[-1]["t"] > t:
            self._detections.pop()
        detections = plan.get("detections") or []
        seen = step_seen(plan)
        self._visibility.append((t, seen, plan.get("predicted_visibility")))
        self._detections.extend(detections)
        self.plan = {**plan, "seen": seen}
        self.plan_seq += 1

    def _forget_before(self, now: float) -> None:
        while self._visibility and self._visibility[0][0] < now - self.history_s:
            self._visibility.popleft()
        while self._detections and self._detections[0]["t"] < now - self.detections_s:
            self._detections.popleft()

    # -- output ----------------------------------------------------------------------------

    def trails(self) -> dict[str, list[list[float | None]]]:
        """Each UAV's trail, oldest first: ``{"sysid": [[t, x, y], ...]}``, s and m."""
        return {str(s): [[round(t, 2), _r(x), _r(y)] for t, x, y in trail]
                for s, trail in sorted(self._trails.items())}

    def visibility(self, tail: int | None = None) -> list[list[Any]]:
        """The measured visibility per step, oldest first: ``[t, seen (0/1), predicted
        visibility or None]``; the newest ``tail`` only when given."""
        points = list(self._visibility)
        if tail is not None:
            points = points[-tail:]
        return [[round(t, 2), int(seen), None if p is None else round(p, 4)]
                for t, seen, p in points]

    def measured_visibility(self) -> float | None:
        """The fraction of the kept steps in which the target was seen (None before one)."""
        if not self._visibility:
            return None
        return sum(seen for _, seen, _ in self._visibility) / len(self._visibility)

    def detections(self) -> list[dict[str, Any]]:
        """The detections of the last ``detections_s``, oldest first."""
        return list(self._detections)

    def state_message(self) -> dict[str, Any]:
        """What the page needs several times a second: the status it shows, without the
        plan (sent apart, once per step). ``plan_seq`` tells the page whether a plan is due.
        """
        st = self.status or {}
        out: dict[str, Any] = {k: st.get(k) for k in _STATUS_KEYS}
        out["uavs"] = [{k: u.get(k) for k in _UAV_KEYS} for u in st.get("uavs", ())]
        out["measured_visibility"] = self.measured_visibility()
        return {"type": "state", "plan_seq": self.plan_seq, "status": out}

    def plan_message(self) -> dict[str, Any]:
        """The last planning step, the newest visibility points and the kept detections."""
        return {"type": "plan", "plan_seq": self.plan_seq, "plan": self.plan,
                "visibility": self.visibility(tail=PLAN_HISTORY_TAIL),
                "detections": self.detections()}

    def snapshot(self) -> dict[str, Any]:
        """Everything a page that just connected (or a replay that just sought) needs to
        draw what came before it: the trails and the whole visibility history, with the
        current state and plan."""
        return {"type": "snapshot", "trails": self.trails(), "visibility": self.visibility(),
                "trail_s": self.trail_s, "history_s": self.history_s,
                "state": self.state_message(), "plan": self.plan_message()}


def map_document(city: CityMap) -> dict[str, Any]:
    """The city as the console draws it, map frame (x east, y north, m).

    Returns:
        ``{"version", "origin": {lat, lon, alt}, "bounds": [xmin, ymin, xmax, ymax],
        "cell_size", "max_height", "attribution", "buildings": [{"height", "footprint":
        [[x, y], ...]}], "roads": [{"id", "width", "oneway", "points": [[x, y], ...]}]}``
        (``attribution``: the credit the map's data asks for wherever it is shown; a one-way road
        is driven from its first point to its last). The origin is WGS-84 (the page turns a
        click into the latitude and longitude of a cue with the map's own ENU conversion,
        :class:`planner.geodesy.GeodeticOrigin`).
    """
    o = city.origin
    roads = city.roads
    return {
        "version": MAP_VERSION,
        "origin": {"lat": o.lat_deg, "lon": o.lon_deg, "alt": o.alt_m},
        "bounds": [_r(v) for v in city.extent],
        "cell_size": city.cell_size,
        "max_height": _r(city.max_building_height),
        "attribution": city.attribution,
        "buildings": [{"height": _r(b.height),
                       "footprint": [[_r(x), _r(y)] for x, y in b.footprint]}
                      for b in city.buildings],
        "roads": [{"id": seg.id, "width": _r(seg.width), "oneway": bool(seg.oneway),
                   "points": [[_r(x), _r(y)] for x, y in roads.seg_polyline(k)]}
                  for k, seg in enumerate(roads.segments)],
    }
