"""A recorded flight, for ``persense replay``: the tlog and the planner's side record.

:class:`FlightRecord` is pure: it parses bytes given to it (:func:`gcs.mavlink.tlog.parse_tlog`
for the frames, :func:`gcs.plan_record.decode_members` for the side record) and answers for
any Unix time ``t`` of the flight:

- each UAV's state, as the daemon saw it: the tlog's HEARTBEAT, GLOBAL_POSITION_INT,
  ATTITUDE, VFR_HUD ... through the station's own :class:`gcs.vehicles.Fleet` (map frame,
  heading, mode, live: silent for ``gcs.link_timeout`` of the tlog's clock);
- the commands the daemon sent up to ``t`` (COMMAND_LONG/INT, SET_MODE,
  SET_ATTITUDE_TARGET and SET_POSITION_TARGET_* setpoints: the frames whose source is not a
  vehicle, the tlog holding both directions);
- the detections (CAMERA_TRACKING_GEO_STATUS, ACTIVE, with a position);
- the status document and the plan view (:mod:`gcs.plan_view`) of the last planning step at
  or before ``t``, from the side record.

:meth:`FlightRecord.status_at` gives a document with the status schema's keys
(docs/schemas/status.schema.json), :meth:`FlightRecord.plan_at` the plan view, so that the
console's model can be fed from a replay as from the daemon. A tlog without a side record
(an older run, another ground station) still replays the UAVs, the commands and the
detections; the plan layers are then absent and :attr:`FlightRecord.notes` says so.
:func:`gcs.flight_files.load_flight_record` is the thin loader that reads a run's files.
"""

from __future__ import annotations

import bisect
import json
import math
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as M

from planner.citymap import CityMap
from planner.errors import MapError, PlannerError
from planner.mapformat import map_from_dict, map_to_dict

from .mavlink.codec import DEFAULT_SYSTEM_ID
from .mavlink.tlog import TlogRecord, parse_tlog
from .plan_record import FORMAT, VERSION, decode_members
from .plan_view import VIEW_VERSION, step_seen
from .resolution import position_from_wire
from .vehicles import (
    CameraReport,
    Fleet,
    ModeChanged,
    VehicleDiscovered,
    VehicleLost,
    VehicleReturned,
    mode_name,
)

__all__ = [
    "CommandSent",
    "DetectionSeen",
    "FlightRecord",
    "FlightRecordError",
    "ModeChange",
    "PlanStepRecord",
    "UavSample",
    "summary",
]

COMMAND_TYPES = frozenset({
    "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "SET_ATTITUDE_TARGET",
    "SET_POSITION_TARGET_GLOBAL_INT", "SET_POSITION_TARGET_LOCAL_NED",
})
"""What a ground station sends to steer a vehicle (the frames replay lists as commands)."""

_STATE_TYPES = frozenset({"HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "VFR_HUD",
                          "EXTENDED_SYS_STATE"})
# How far outside its map's extent a tlog's vehicles may fly before the map is taken to be
# another's, m: a fixed wing's loiter and the operating area's margin are hundreds of metres.
MAP_MARGIN = 5_000.0


class FlightRecordError(PlannerError, ValueError):
    """A recorded flight cannot be replayed: ``what`` names the file or part, ``reason``
    says why."""

    def __init__(self, what: str, reason: str) -> None:
        super().__init__(what, reason)
        self.what = what
        self.reason = reason

    def __str__(self) -> str:
        return f"{self.what}: {self.reason}"


@dataclass(frozen=True, slots=True)
class UavSample:
    """One UAV's state after a tlog record (t: the record's Unix time, s; the map frame,
    m; heading from north, clockwise, degrees; t_vehicle: its newest time_boot_ms, s)."""

    t: float
    sysid: int
    x: float | None
    y: float | None
    z: float | None
    heading_deg: float | None
    mode: int
    mode_name: str
    armed: bool
    live: bool
    airspeed: float | None
    system_status: int | None
    landed_state: int | None
    t_vehicle: float | None


@dataclass(frozen=True, slots=True)
class CommandSent:
    """A command or setpoint the ground station sent (t: the tlog's Unix time, s).

    ``command`` is the MAV_CMD of COMMAND_LONG/INT (None for the others); ``fields`` the
    message's fields; ``x``, ``y`` the map-frame position of a SET_POSITION_TARGET_GLOBAL_INT
    or a COMMAND_INT in a global frame."""

    t: float
    source: int
    target_system: int
    type: str
    command: int | None
    command_name: str | None
    fields: dict[str, Any]
    x: float | None = None
    y: float | None = None


@dataclass(frozen=True, slots=True)
class DetectionSeen:
    """A camera's detection (CAMERA_TRACKING_GEO_STATUS, ACTIVE): t the tlog's Unix time,
    t_vehicle the vehicles' time it belongs to, the map-frame position, m."""

    t: float
    t_vehicle: float
    sysid: int
    x: float
    y: float
    sigma: float


@dataclass(frozen=True, slots=True)
class ModeChange:
    """A vehicle heard first in, or changed to, a mode (t: Unix time, s)."""

    t: float
    sysid: int
    mode: int
    mode_name: str


@dataclass(frozen=True, slots=True)
class PlanStepRecord:
    """One planning step of the side record: the daemon's Unix time, its status document
    and plan view (None before the planner's first step)."""

    t: float
    status: dict[str, Any]
    plan: dict[str, Any] | None


@dataclass(slots=True)
class _Parsed:
    samples: dict[int, list[UavSample]] = field(default_factory=dict)
    commands: list[CommandSent] = field(default_factory=list)
    detections: list[DetectionSeen] = field(default_factory=list)
    modes: list[ModeChange] = field(default_factory=list)
    t_start: float = math.inf
    t_end: float = -math.inf


class FlightRecord:
    """A recorded flight (pure: bytes in); see the module docstring.

    Use :meth:`parse`. Times are Unix seconds (the tlog's clock).

    Attributes:
        city: the map the flight's positions are in.
        header: the side record's header, or None (a tlog alone).
        notes: what the replay lacks or skipped, one sentence each (a truncated tlog, a
            damaged side record, no side record).
        skipped: how many damaged records were skipped (frames and side records).
    """

    def __init__(self, city: CityMap, header: dict[str, Any] | None, parsed: _Parsed,
                 steps: list[PlanStepRecord], notes: list[str], skipped: int) -> None:
        self.city = city
        self.header = header
        self.notes = notes
        self.skipped = skipped
        self._p = parsed
        self._samples = parsed.samples
        self._sample_t = {s: [x.t for x in v] for s, v in parsed.samples.items()}
        self.steps = steps
        self._step_t = [s.t for s in steps]
        self._command_t = [c.t for c in parsed.commands]
        self._detection_t = [d.t for d in parsed.detections]

    # -- parsing -----------------------------------------------------------------------------

    @classmethod
    def parse(cls, tlogs: Sequence[tuple[str, bytes]],
              sides: Sequence[tuple[str, bytes]] = (), *,
              city: CityMap | None = None) -> FlightRecord:
        """A flight from its tlog segments and side records, each ``(name, bytes)`` in
        write order.

        Args:
            tlogs: the tlog segments (at least one).
            sides: the side records that exist (none: the plan layers are absent).
            city: the map, when the side record does not give it (a tlog alone); with a
                side record, a different map is refused.

        Raises:
            FlightRecordError: no MAVLink record at all, a side record of another format or
                version or map, neither a side record nor ``city`` to place positions in,
                positions far outside the map (a tlog of another map), a side record of
                another run.
        """
        notes: list[str] = []
        skipped = 0
        header, steps, side_skipped = _parse_sides(sides, notes)
        skipped += side_skipped
        if header is not None:
            try:
                recorded = map_from_dict(header["map"])
            except MapError as exc:
                raise FlightRecordError(f"{header['_name']} header", str(exc)) from None
            if city is not None and (json.dumps(map_to_dict(city), sort_keys=True)
                                     != json.dumps(header["map"], sort_keys=True)):
                raise FlightRecordError("--map", "the flight was recorded over another map "
                                        "(its side record holds it: give no --map)")
            city = recorded
        if city is None:
            raise FlightRecordError(tlogs[0][0] if tlogs else "tlog",
                                    "no side record gives the map: give it (--map)")
        records: list[TlogRecord] = []
        for name, data in tlogs:
            parse = parse_tlog(data)
            records += parse.records
            skipped += parse.skipped
            if parse.skipped:
                notes.append(f"{name}: {parse.skipped} undecodable frames skipped")
            if parse.stopped is not None:
                notes.append(f"{name}: {parse.stopped}, the rest of the segment is unread")
        if not records:
            raise FlightRecordError(tlogs[0][0] if tlogs else "tlog",
                                    "no MAVLink record in it (not a tlog, or empty)")
        link_timeout = 3.0
        if header is not None and isinstance(header.get("link_timeout"), int | float):
            link_timeout = float(header["link_timeout"])
        parsed = _replay_frames(records, city, link_timeout)
        _check_map(parsed, city, tlogs[0][0])
        if steps and not (parsed.t_start - 3600.0 <= steps[-1].t
                          and steps[0].t <= parsed.t_end + 3600.0):
            raise FlightRecordError(header["_name"] if header else "side record",
                                    "its steps are not within the tlog's time: the side "
                                    "record of another run")
        if header is None:
            notes.append("no side record: the plan layers (track, probability map, planned "
                         "paths, steps) are absent")
        return cls(city, header, parsed, steps, notes, skipped)

    # -- the timeline ------------------------------------------------------------------------

    @property
    def t_start(self) -> float:
        """Unix time of the first tlog record, s."""
        return self._p.t_start

    @property
    def t_end(self) -> float:
        """Unix time of the last tlog record, s."""
        return self._p.t_end

    @property
    def vehicles(self) -> list[int]:
        """The system ids of the vehicles heard, in order."""
        return sorted(self._samples)

    @property
    def gcs_system_id(self) -> int:
        """The ground station's system id: the side record's, else MAVLink's usual 255."""
        sysid = self.header.get("gcs_system_id") if self.header is not None else None
        return sysid if isinstance(sysid, int) else DEFAULT_SYSTEM_ID

    @property
    def has_plan(self) -> bool:
        """Whether the side record's layers are there."""
        return self.header is not None

    @property
    def commands(self) -> list[CommandSent]:
        return list(self._p.commands)

    @property
    def detections(self) -> list[DetectionSeen]:
        return list(self._p.detections)

    @property
    def mode_changes(self) -> list[ModeChange]:
        return list(self._p.modes)

    def uav_at(self, sysid: int, t: float) -> UavSample | None:
        """The UAV's last state at or before ``t`` (None before it was heard)."""
        times = self._sample_t.get(sysid)
        if not times:
            return None
        i = bisect.bisect_right(times, t)
        return self._samples[sysid][i - 1] if i else None

    def samples_between(self, sysid: int, t0: float, t1: float) -> list[UavSample]:
        """The UAV's states in (t0, t1], oldest first (a trail)."""
        times = self._sample_t.get(sysid, [])
        lo, hi = bisect.bisect_right(times, t0), bisect.bisect_right(times, t1)
        return self._samples[sysid][lo:hi]

    def commands_between(self, t0: float, t1: float) -> list[CommandSent]:
        """The commands sent in (t0, t1] (``t0 = -inf``: up to ``t1``)."""
        lo = bisect.bisect_right(self._command_t, t0)
        return self._p.commands[lo:bisect.bisect_right(self._command_t, t1)]

    def detections_between(self, t0: float, t1: float) -> list[DetectionSeen]:
        """The detections in (t0, t1]."""
        lo = bisect.bisect_right(self._detection_t, t0)
        return self._p.detections[lo:bisect.bisect_right(self._detection_t, t1)]

    def steps_between(self, t0: float, t1: float) -> Iterator[PlanStepRecord]:
        """The planning steps in (t0, t1], oldest first."""
        lo = bisect.bisect_right(self._step_t, t0)
        yield from self.steps[lo:bisect.bisect_right(self._step_t, t1)]

    def step_at(self, t: float) -> PlanStepRecord | None:
        """The last planning step at or before ``t``."""
        i = bisect.bisect_right(self._step_t, t)
        return self.steps[i - 1] if i else None

    def plan_at(self, t: float) -> dict[str, Any] | None:
        """The plan view (gcs.plan_view) of the last step at or before ``t`` that has one
        (a pause is recorded as the status alone), or None."""
        i = bisect.bisect_right(self._step_t, t)
        while i > 0 and self.steps[i - 1].plan is None:
            i -= 1
        return self.steps[i - 1].plan if i else None

    def status_at(self, t: float) -> dict[str, Any]:
        """A status document at ``t`` (docs/schemas/status.schema.json's keys): the UAVs
        from the tlog, the track, level, planner, paused and counters from the last step at
        or before ``t`` (None, or empty, without a side record)."""
        step = self.step_at(t)
        recorded = step.status if step is not None else {}
        policy = {u.get("sysid"): u for u in recorded.get("uavs", []) if isinstance(u, dict)}
        uavs = []
        for sysid in self.vehicles:
            s = self.uav_at(sysid, t)
            if s is None:
                continue
            extra = policy.get(sysid, {})
            uavs.append({
                "sysid": sysid, "live": s.live, "mode": s.mode, "mode_name": s.mode_name,
                "armed": s.armed, "held": extra.get("held"), "profile": extra.get("profile"),
                "altitude_cmd": extra.get("altitude_cmd"), "x": s.x, "y": s.y, "z": s.z,
                "heading_deg": s.heading_deg, "airspeed": s.airspeed, "t": s.t_vehicle,
                "planned": extra.get("planned", False), "dropped": extra.get("dropped"),
                "system_status": s.system_status, "landed_state": s.landed_state,
                "uplink": extra.get("uplink", "ok"),
            })
        vehicles_t = [u["t"] for u in uavs if u["live"] and u["t"] is not None]
        return {
            "time_unix": t,
            "vehicles_t": max(vehicles_t, default=None),
            "paused": recorded.get("paused", False),
            "level": recorded.get("level"),
            "planner": recorded.get("planner"),
            "track": recorded.get("track"),
            "predicted_visibility": recorded.get("predicted_visibility"),
            "uavs": uavs,
            "counters": recorded.get("counters", {}),
        }


def _parse_sides(sides: Sequence[tuple[str, bytes]],
                 notes: list[str]) -> tuple[dict[str, Any] | None, list[PlanStepRecord], int]:
    """The first header and every step of the side records; damaged records are skipped
    (counted, each stretch noted)."""
    header: dict[str, Any] | None = None
    steps: list[PlanStepRecord] = []
    skipped = 0
    for name, data in sides:
        members, problems = decode_members(data)
        skipped += len(problems)
        notes += [f"{name}: {p}" for p in problems]
        bad = 0
        for content in members:
            try:
                doc = json.loads(content)
            except ValueError:
                bad += 1
                continue
            if not isinstance(doc, dict):
                bad += 1
                continue
            if doc.get("record") == "header":
                if doc.get("format") != FORMAT:
                    raise FlightRecordError(name, f"not a side record ({doc.get('format')!r}, "
                                                  f"not {FORMAT!r})")
                if doc.get("version") != VERSION or doc.get("view_version") != VIEW_VERSION:
                    raise FlightRecordError(name, f"a side record of version "
                                                  f"{doc.get('version')}/{doc.get('view_version')}"
                                                  f"; this persense reads {VERSION}/"
                                                  f"{VIEW_VERSION}")
                if header is None:
                    header = {**doc, "_name": name}
                continue
            status, t = doc.get("status"), doc.get("t_unix")
            plan = doc.get("plan")
            if (doc.get("record") != "step" or not isinstance(status, dict)
                    or isinstance(t, bool) or not isinstance(t, int | float)
                    or not (plan is None or isinstance(plan, dict))):
                bad += 1
                continue
            if header is None:
                bad += 1  # a step before any header: of which map and version?
                continue
            steps.append(PlanStepRecord(float(t), status, plan))
        if bad:
            skipped += bad
            notes.append(f"{name}: {bad} records skipped (not a step record)")
        if members and header is None:
            raise FlightRecordError(name, "no header in the side record")
    steps.sort(key=lambda s: s.t)
    return header, steps, skipped


def _replay_frames(records: list[TlogRecord], city: CityMap, link_timeout: float) -> _Parsed:
    """Feed the frames through the station's own vehicle sessions, in file order."""
    fleet = Fleet(city.origin, link_timeout_s=link_timeout)
    p = _Parsed()
    for record in records:
        t = record.t_us / 1e6
        msg = record.message
        p.t_start, p.t_end = min(p.t_start, t), max(p.t_end, t)
        changed: set[int] = set()
        for event in fleet.check_links(now=t):
            if isinstance(event, VehicleLost):
                changed.add(event.system_id)
        name = msg.get_type()
        sysid = int(msg.get_srcSystem())
        if sysid not in fleet.vehicles and name in COMMAND_TYPES:
            p.commands.append(_command(t, msg, city))
        try:
            events = fleet.receive(msg, now=t)
        except (AttributeError, TypeError, ValueError):
            events = []  # an UNKNOWN_ message or a payload pymavlink could not fill
        for event in events:
            match event:
                case VehicleDiscovered(system_id=sid, autopilot=ap, custom_mode=mode):
                    p.modes.append(ModeChange(t, sid, mode, mode_name(ap, mode)))
                case ModeChanged(system_id=sid, new=mode):
                    v = fleet.vehicles[sid]
                    p.modes.append(ModeChange(t, sid, mode, mode_name(v.autopilot, mode)))
                case VehicleReturned(system_id=sid):
                    changed.add(sid)
                case CameraReport(system_id=sid, detection=det) if det is not None:
                    p.detections.append(DetectionSeen(t, det.t, sid, det.x, det.y, det.sigma))
        if sysid in fleet.vehicles and name in _STATE_TYPES:
            changed.add(sysid)
        for sid in changed:
            v = fleet.vehicles[sid]
            p.samples.setdefault(sid, []).append(UavSample(
                t=t, sysid=sid, x=_finite(v.x), y=_finite(v.y), z=_finite(v.z),
                heading_deg=_finite(math.degrees(v.psi)), mode=v.custom_mode,
                mode_name=mode_name(v.autopilot, v.custom_mode), armed=v.armed, live=v.live,
                airspeed=v.airspeed, system_status=v.system_status,
                landed_state=v.landed_state, t_vehicle=_finite(v.clock_t)))
    return p


def _command(t: float, msg: Any, city: CityMap) -> CommandSent:
    fields = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
    name = msg.get_type()
    command = int(msg.command) if name in ("COMMAND_LONG", "COMMAND_INT") else None
    command_name = None
    if command is not None:
        entry = M.enums["MAV_CMD"].get(command)
        command_name = entry.name if entry is not None else f"MAV_CMD {command}"
    x = y = None
    lat_lon: tuple[int, int] | None = None
    if name == "SET_POSITION_TARGET_GLOBAL_INT":
        lat_lon = (int(msg.lat_int), int(msg.lon_int))
    elif name == "COMMAND_INT" and msg.frame in (M.MAV_FRAME_GLOBAL_INT,
                                                 M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
        lat_lon = (int(msg.x), int(msg.y))
    if lat_lon is not None and abs(lat_lon[0]) <= 900_000_000 and abs(lat_lon[1]) <= 1_800_000_000:
        x, y, _ = position_from_wire(city.origin, lat_lon[0], lat_lon[1], 0)
    return CommandSent(t=t, source=int(msg.get_srcSystem()),
                       target_system=int(getattr(msg, "target_system", 0)), type=name,
                       command=command, command_name=command_name, fields=fields, x=x, y=y)


def _check_map(parsed: _Parsed, city: CityMap, name: str) -> None:
    """Refuse a tlog whose vehicles fly far from the map's extent (another map's)."""
    xmin, ymin, xmax, ymax = city.extent
    far = []
    for samples in parsed.samples.values():
        xs = [s for s in samples if s.x is not None and s.y is not None]
        if not xs:
            continue
        mid = xs[len(xs) // 2]
        assert mid.x is not None and mid.y is not None
        dx = max(xmin - mid.x, 0.0, mid.x - xmax)
        dy = max(ymin - mid.y, 0.0, mid.y - ymax)
        far.append(math.hypot(dx, dy))
    if far and min(far) > MAP_MARGIN:
        raise FlightRecordError(name, f"its vehicles fly {min(far) / 1000:.0f} km from the "
                                      "map's extent: a tlog of another map (give it with --map)")


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


# -- the summary -------------------------------------------------------------------------------


def summary(record: FlightRecord) -> dict[str, Any]:
    """What ``persense replay`` prints: duration, vehicles, mode changes by time, commands
    by type, detections, steps, measured and predicted visibility, track losses."""
    t0 = record.t_start
    by_type: Counter[str] = Counter()
    others: dict[str, Counter[str]] = {}  # a forward peer's (docs/gcs.md), by its system id
    for c in record.commands:
        if c.source == record.gcs_system_id:
            by_type[c.command_name or c.type] += 1
        else:
            others.setdefault(str(c.source), Counter())[c.command_name or c.type] += 1
    detections: Counter[int] = Counter(d.sysid for d in record.detections)
    vehicles = []
    for sysid in record.vehicles:
        clock = [s.t_vehicle for s in record.samples_between(sysid, -math.inf, math.inf)
                 if s.t_vehicle is not None]
        vehicles.append({"sysid": sysid, "vehicle_t_first": min(clock, default=None),
                         "vehicle_t_last": max(clock, default=None)})
    doc: dict[str, Any] = {
        "t_start": t0, "t_end": record.t_end, "duration_s": record.t_end - t0,
        "vehicles": vehicles,
        "mode_changes": [{"t": round(m.t - t0, 3), "sysid": m.sysid, "mode_name": m.mode_name}
                         for m in record.mode_changes],
        "commands": dict(sorted(by_type.items())),
        "commands_of_others": {k: dict(sorted(v.items())) for k, v in sorted(others.items())},
        "detections": {"total": sum(detections.values()),
                       "by_sysid": {str(k): v for k, v in sorted(detections.items())}},
        "plan_record": record.has_plan,
        "steps": sum(1 for s in record.steps if s.plan is not None),
        "skipped": record.skipped,
        "notes": list(record.notes),
    }
    if record.has_plan:
        plans = [s.plan for s in record.steps if s.plan is not None]
        seen = [step_seen(p) for p in plans]
        predicted = [p["predicted_visibility"] for p in plans
                     if isinstance(p.get("predicted_visibility"), int | float)]
        lost = [p["estimate"]["lost_for"] for p in plans if isinstance(p.get("estimate"), dict)
                and isinstance(p["estimate"].get("lost_for"), int | float)]
        losses = sum(1 for a, b in zip([True, *seen], seen, strict=False) if a and not b)
        doc.update({
            "measured_visibility": sum(seen) / len(seen) if seen else None,
            "predicted_visibility_mean": sum(predicted) / len(predicted) if predicted else None,
            "track_losses": losses,
            "track_lost_longest_s": max(lost, default=None),
        })
    else:
        doc.update({"measured_visibility": None, "predicted_visibility_mean": None,
                    "track_losses": None, "track_lost_longest_s": None})
    return doc
