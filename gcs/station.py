"""The ground station's policy, sans-I/O: what ``persense gcs`` decides, without a socket.

:class:`GroundStation` follows the shape of the MAVLink codec (and of websockets'
``protocol.py``): events go in, actions come out, and nothing here reads a clock, opens a
socket or awaits.

- **In:** decoded MAVLink messages with the index of the link they came on
  (:meth:`~GroundStation.receive`), MQTT messages (:meth:`~GroundStation.mqtt_received`),
  operator commands (:meth:`~GroundStation.operator`, :meth:`~GroundStation.pause`,
  :meth:`~GroundStation.resume`), the results of the commands it asked for
  (:meth:`~GroundStation.command_finished`) and the passing of time
  (:meth:`~GroundStation.tick`). Every time is a value the shell passes: ``now`` is the
  shell's monotonic clock (link loss, the step grace), the vehicles' clock comes in their
  messages.
- **Out:** :meth:`~GroundStation.actions_to_do` drains, in order, the messages to send
  to a vehicle (:class:`SendMessages`), the commands to run against their COMMAND_ACK
  (:class:`RunCommands`), the requests to leave every vehicle in its safe mode
  (:class:`LeaveSafe`) and each step planned (:class:`StepPlanned`). The status document
  comes from :meth:`~GroundStation.status`; log events go to the ``persense.gcs`` logger,
  as websockets' protocol logs to its own.

The daemon (:mod:`gcs.daemon`) moves bytes and time in and out of it; the in-memory closed
loop (:mod:`sim_bridge.memory_loop`) drives the same object against the simulator's core, so
that there is one implementation of the policy.

The guidance loop runs on the vehicles' clock: a step at T = k·ΔT is planned once every
vehicle in planning has reported T (and, with ``wait_for_camera``, its camera frame of T), or
``step_grace`` s of shell clock after the first report of T.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeAlias

import numpy as np

from planner.behaviour import Passage
from planner.citymap import CityMap
from planner.config import PlannerConfig
from planner.errors import ConfigError, PlannerError
from planner.seeds import ScenarioStreams
from planner.session import PlannerSession, PlanStep
from planner.tracking import Detection, TrackUpdate
from planner.visibility import VisibilityModel

from .gcs_config import GcsSettings, check_level_on_map, envelope_for, vehicle_altitude
from .guidance_out import (
    CommandRequest,
    GuidanceOutput,
    Profile,
    guidance_mode,
    profile_for,
    safe_mode,
    set_mode_request,
)
from .inputs import (
    InputRejected,
    OperatorCommand,
    operator_command_id,
    parse_detection,
    parse_operator_command,
)
from .mavlink import DEFAULT_COMPONENT_ID, DEFAULT_SYSTEM_ID, dialect
from .plan_view import plan_view
from .resolution import TargetCue, ms_from_seconds, position_from_wire, position_to_wire
from .safety import Geofence
from .vehicles import (
    REBOOT_S,
    CameraReport,
    CueReceived,
    Fleet,
    FleetEvent,
    ModeChanged,
    VehicleDiscovered,
    VehicleLost,
    VehicleRebooted,
    VehicleReturned,
    VehicleSession,
    mode_name,
)

__all__ = [
    "MQTT_SOURCE",
    "Action",
    "Evaluation",
    "GroundStation",
    "LeaveSafe",
    "OperatorCommandError",
    "RunCommands",
    "SendMessages",
    "StepPlanned",
    "detection_from_json",
    "gcs_heartbeat",
]

logger = logging.getLogger("persense.gcs")
M = dialect
_EPS = 1e-6
ROI_MOVE_M = 10.0
"""The camera's region of interest is asked for again once the estimate moved this far, m."""
ROI_REFRESH_S = 10.0
"""... or this long after the last request (vehicles' clock, s), and no sooner after a
refusal, so that an autopilot without a mount is asked once every ROI_REFRESH_S."""
_ROI_COMMANDS = frozenset({int(M.MAV_CMD_DO_SET_ROI_LOCATION), int(M.MAV_CMD_DO_SET_ROI_NONE)})
MQTT_SOURCE = 0
"""The track estimator's source id of every MQTT detection. MQTT does not tell a subscriber
who published a message, so a detection's ``source.sysid`` is only what its publisher
claims: one compromised pipeline could claim two UAVs and re-initialise the track alone.
The MQTT feed is therefore one source, whatever ids it names; each MAVLink camera (its
vehicle's system id, 1..255, authenticated when the links are signed) is another. MAVLink
system id 0 is the broadcast address, never a vehicle's."""


@dataclass(frozen=True, kw_only=True)
class Evaluation:
    """Evaluation-only inputs, so that a run can be compared with the in-process campaign.

    The planner seed is the scenario stream ``planner`` of ``seed``
    (:class:`planner.seeds.ScenarioStreams`), as the simulator draws the target from
    ``target``; the initial behavioural record the campaign draws from ``record`` comes in
    as the station's ``initial_record`` (``persense gcs --initial-record``), written by
    whoever drives the scenario: the ground station never runs the target simulator.
    """

    seed: int | np.random.SeedSequence


class OperatorCommandError(PlannerError, ValueError):
    """An operator command (MQTT ``cmd`` payload) is malformed."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason

    def __str__(self) -> str:
        return f"operator command: {self.reason}"


# -- actions ---------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SendMessages:
    """Messages to a vehicle, on the link its telemetry last came on.

    ``after_commands``: send them only after the commands asked for before them have gone
    out (a lockstep simulator advances on a step's setpoint, so the step's DO_REPOSITION
    must reach it first)."""

    system_id: int
    link: int
    messages: tuple[Any, ...]
    after_commands: bool = False


@dataclass(frozen=True, slots=True)
class RunCommands:
    """Commands to send to a vehicle, one after another, each matched to its COMMAND_ACK
    with the configured retries; each result goes back through
    :meth:`GroundStation.command_finished`."""

    system_id: int
    component_id: int
    requests: tuple[CommandRequest, ...]


@dataclass(frozen=True, slots=True)
class LeaveSafe:
    """Put vehicles in their safe mode (LOITER), concurrently, with a short retry policy:
    ``requests`` are (system id, component id, SET_MODE request)."""

    why: str
    requests: tuple[tuple[int, int, CommandRequest], ...]


@dataclass(frozen=True, slots=True)
class StepPlanned:
    """A guidance step at vehicles' time ``t`` was planned and its setpoints sent (the
    shell measures the latency from the newest input to here)."""

    t: float


Action: TypeAlias = SendMessages | RunCommands | LeaveSafe | StepPlanned


def gcs_heartbeat() -> Any:
    """The GCS HEARTBEAT: MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE."""
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                       M.MAV_STATE_ACTIVE, 3)


def detection_from_json(
    payload: bytes | str, fleet: Fleet, *, max_age: float, max_future: float = 2.0,
    fence: Geofence | None = None, max_bytes: int = 4096, target_id: int | None = None,
) -> Detection:
    """An MQTT detection (docs/schemas/detection.schema.json) in the map frame.

    The payload is checked by :func:`gcs.inputs.parse_detection` (size, schema, finite
    numbers, WGS-84 ranges). The time is Unix time on the vehicles' clock (``time_unix_us``);
    it is turned into time since boot with the source vehicle's SYSTEM_TIME epoch (any
    vehicle's when the source is unknown). Age and lead are judged against the newest
    telemetry time, not the shell's clock, so they hold under ``--speed`` and in lockstep.

    Args:
        max_age: older than this behind the vehicles' clock is ``stale``, s.
        max_future: further ahead of it than this is ``future``, s.
        fence: the operating area; a detection outside it is ``outside_area``.
        max_bytes: the payload size limit.
        target_id: the tracked target; a detection of another is ``other_target``.

    Returns:
        The detection, its ``source`` the sysid the payload names.

    Raises:
        InputRejected: with the reason (one of ``gcs.inputs.REJECT_REASONS``).
    """
    doc = parse_detection(payload, max_bytes=max_bytes)
    if target_id is not None and doc.target_id != target_id:
        raise InputRejected("other_target", f"target_id {doc.target_id} is not the tracked "
                                            f"target {target_id}")
    vehicle = fleet.vehicles.get(doc.sysid)
    epochs = [v.boot_unix_us for v in fleet.vehicles.values() if v.boot_unix_us is not None]
    epoch = vehicle.boot_unix_us if vehicle is not None and vehicle.boot_unix_us else (
        epochs[0] if epochs else None)
    clock = fleet.clock_t()
    if epoch is None or clock == -math.inf:
        raise InputRejected("no_clock", "no SYSTEM_TIME and telemetry heard yet")
    t = (doc.time_unix_us - epoch) / 1e6
    if t < clock - max_age:
        raise InputRejected("stale", f"t={t:.3f} s is over {max_age} s behind {clock:.3f} s")
    if t > clock + max_future:
        raise InputRejected("future", f"t={t:.3f} s is over {max_future} s ahead of "
                                      f"{clock:.3f} s")
    x, y, _ = position_from_wire(fleet.origin, round(doc.lat * 1e7), round(doc.lon * 1e7), 0)
    if fence is not None and not fence.contains(np.array([[x, y]]))[0]:
        raise InputRejected("outside_area", f"({x:.0f}, {y:.0f}) m is outside the "
                                            "operating area")
    vy, vx = doc.velocity if doc.velocity is not None else (None, None)
    sigma = doc.h_acc if doc.h_acc is not None and doc.h_acc > 0 else 3.0
    return Detection(t=t, x=x, y=y, sigma=sigma, vx=vx, vy=vy, source=doc.sysid)


@dataclass
class _Pointing:
    """The last region of interest asked of a vehicle's camera mount."""

    x: float  # map frame, m
    y: float
    t: float  # vehicles' clock, s
    refused: bool = False


class _RejectLog:
    """Logs rejected input with its reason: the first few of each reason, then every
    ``every``-th, so that a flood cannot fill the disk while every reason is still seen."""

    def __init__(self, first: int = 10, every: int = 1000) -> None:
        self.first, self.every = first, every
        self.counts: dict[str, int] = {}

    def __call__(self, what: str, reason: str, detail: str) -> None:
        n = self.counts.get(reason, 0) + 1
        self.counts[reason] = n
        if self.logs(n):
            logger.warning("%s rejected (%s, #%d): %s", what, reason, n, detail)

    def logs(self, n: int) -> bool:
        """Whether the ``n``-th of a kind is logged: the first few, then every ``every``-th."""
        return n <= self.first or n % self.every == 0


@dataclass
class Counters:
    """The status document's ``counters`` that the policy keeps."""

    steps: int = 0
    steps_short: int = 0  # planned at the grace deadline without every report
    detections_mavlink: int = 0
    detections_mqtt: int = 0
    detections_dropped: int = 0
    detections_duplicate: int = 0  # a sighting that came both by MAVLink and MQTT: fused once
    replacements: int = 0
    setpoints_moved: int = 0  # position setpoints moved inside the operating area
    commands_ok: int = 0
    commands_failed: int = 0
    vehicles_lost: int = 0
    vehicles_returned: int = 0
    vehicles_taken: int = 0  # times another controller took a vehicle out of its guidance mode
    operator_commands: int = 0
    operator_rejected: int = 0
    operator_retained: int = 0  # retained commands, ignored
    mqtt_cleared: int = 0  # empty payloads (a retained message being cleared), ignored
    mqtt_errors: int = 0  # messages whose handling failed unexpectedly
    plan_errors: int = 0  # planning steps that raised (skipped, the UAVs held)
    vehicles_grounded: int = 0  # times a guided vehicle was found not above the ground: held
    vehicles_dropped: int = 0  # times a vehicle went down (disarmed, landed, emergency)
    detections_expired: int = 0  # kept through steps without a ready vehicle, then too old
    status_write_errors: int = 0  # status-file writes that failed (retried each period)
    clock_resets: int = 0
    uplinks_refused: int = 0  # times a vehicle stopped answering while its telemetry came
    mqtt_connects: int = 0
    roi_ok: int = 0  # camera-pointing commands (DO_SET_ROI_LOCATION / _NONE) accepted
    roi_refused: int = 0  # ... refused or unanswered: guidance goes on, the camera unpointed
    mqtt_rejected: dict[str, int] = dataclasses.field(default_factory=dict)
    camera_rejected: dict[str, int] = dataclasses.field(default_factory=dict)


LAST_COMMANDS = 8
"""How many operator commands' outcomes the status keeps (``last_commands``)."""


class GroundStation:
    """The ground station's policy (sans-I/O): see the module docstring.

    Args:
        city: the map (the simulator's).
        planner: the planner configuration.
        gcs: the ``gcs:`` section.
        evaluation: evaluation-only inputs (the planner seed).
        initial_record: the target's passages before the track starts (paper section 6),
            oldest first: every planner session starts from them.
        vehicle_bank_limit: the UAVs' bank limit, rad (the envelope's turn back).
        visibility: the map's visibility model (its tables are a memo of the map, shared
            by every planner session); None builds one.
        signed: whether the links are signed (only for what a refused uplink is blamed on).
    """

    def __init__(
        self,
        city: CityMap,
        planner: PlannerConfig,
        gcs: GcsSettings,
        *,
        evaluation: Evaluation | None = None,
        initial_record: Sequence[Passage] = (),
        vehicle_bank_limit: float = math.radians(45.0),
        visibility: VisibilityModel | None = None,
        signed: bool = False,
    ) -> None:
        self.city = city
        self.planner = planner
        self.gcs = gcs
        self.visibility = visibility if visibility is not None else VisibilityModel.for_map(
            city, sensor_range=planner.sensor.range)
        self.fence = envelope_for(gcs, city, planner, bank_limit=vehicle_bank_limit)
        # A cue's bounds: no σ beyond the operating area's diagonal, no speed beyond twice
        # v_T,max (the sighting's own error on top of the fastest target).
        lo, hi = self.fence.polygon.min(axis=0), self.fence.polygon.max(axis=0)
        self.cue_max_sigma = float(np.hypot(*(hi - lo)))
        self.cue_max_speed = 2.0 * planner.target.v_max
        self.fleet = Fleet(city.origin, link_timeout_s=gcs.link_timeout)
        self.signed = signed
        self.evaluation = evaluation
        self.initial_record = tuple(initial_record)
        self.session = self._new_session()
        self.counters = Counters()
        self.paused = False
        self.last_plan: PlanStep | None = None
        self._last_view: tuple[tuple[int, ...], Any, tuple[tuple[Detection, TrackUpdate],
                                                          ...]] | None = None
        # Vehicles kept out of guidance until an operator resumes them: "pilot" (another
        # controller, a second ground station, an RC pilot or the autopilot, changed its
        # mode while it was guided and in contact) or "operator" (a pause of that vehicle
        # alone). The station never fights either.
        self._released: dict[int, str] = {}
        self._exiting = False
        self._vehicle_link: dict[int, int] = {}
        self._outputs: dict[int, GuidanceOutput] = {}
        self._order: list[int] = list(gcs.vehicles)  # sysids by altitude index
        self._in_flight: set[tuple[int, int]] = set()
        self._pending: list[Detection] = []
        self._next_k: int | None = None
        self._step_reached: float | None = None  # shell clock when the clock reached T
        self._actions: list[Action] = []
        self._reject_log = _RejectLog()
        self._last_cue: TargetCue | None = None
        # (source sysid, frame time in ms) -> how it came ("mavlink", "mqtt"), for the
        # sightings of the last detection_max_age: one that comes both ways is fused once.
        self._sightings: dict[tuple[int, int], tuple[str, Detection | None]] = {}
        # The uplink probe (TIMESYNC): the ts1 values of our recent requests, and per vehicle
        # the shell-clock time of its last answer and whether it is refusing our frames.
        self._probes: list[int] = []
        self._uplink_heard: dict[int, float] = {}
        self._uplink_refused: set[int] = set()
        # Guided vehicles whose last state was on the ground (relative_alt <= 0): held,
        # out of the planned set until airborne again (_step).
        self._grounded: set[int] = set()
        # Vehicles dropped from planning, with why (VehicleSession.down).
        self._down: dict[int, str] = {}
        # The outcomes of the newest operator commands, oldest first (status last_commands):
        # how a client (persense cmd) learns whether its command took, and if not why.
        self.last_commands: deque[dict[str, Any]] = deque(maxlen=LAST_COMMANDS)
        # Vehicles whose camera mount we pointed: the last ROI asked for (map frame x, y,
        # m; vehicles' time, s; refused), and those whose refusal was logged.
        self._pointing: dict[int, _Pointing] = {}
        self._roi_refusal_logged: set[int] = set()

    def _new_session(self, config: PlannerConfig | None = None) -> PlannerSession:
        """A planner session as configured (and, for evaluation, as the campaign seeds it),
        with ``config`` instead of the start-up configuration when given."""
        seed: Any = self.gcs.planner_seed
        if self.evaluation is not None:
            seed = ScenarioStreams.of(self.evaluation.seed).planner
        return PlannerSession(self.city, config if config is not None else self.planner,
                              seed=seed, initial_record=self.initial_record,
                              visibility=self.visibility)

    # -- what comes out ----------------------------------------------------------------------

    def actions_to_do(self) -> list[Action]:
        """The actions asked for since the last call, oldest first (drains them)."""
        actions, self._actions = self._actions, []
        return actions

    def link_of(self, sysid: int) -> int | None:
        """The index of the link ``sysid``'s telemetry last came on (None: never heard)."""
        return self._vehicle_link.get(sysid)

    def _send(self, sysid: int, messages: list[Any], *, after_commands: bool = False) -> None:
        link = self._vehicle_link.get(sysid)
        if link is not None and messages:
            self._actions.append(SendMessages(sysid, link, tuple(messages), after_commands))

    def _command(self, sysid: int, request: CommandRequest) -> None:
        """Ask for ``request`` unless the same command to the same vehicle is in flight."""
        key = (sysid, request.command)
        v = self.fleet.vehicles.get(sysid)
        if key in self._in_flight or v is None:
            return
        self._in_flight.add(key)
        self._actions.append(RunCommands(sysid, v.component_id, (request,)))

    def command_finished(self, sysid: int, request: CommandRequest, *,
                         error: str | None = None, sent: bool = True) -> None:
        """The result of one request of a :class:`RunCommands`: acknowledged with
        MAV_RESULT_ACCEPTED (``error`` None), or failed with ``error`` (refused, no
        COMMAND_ACK, in flight elsewhere); ``sent`` False: never sent (no link, link closed),
        counted as neither."""
        self._in_flight.discard((sysid, request.command))
        if request.command in _ROI_COMMANDS:
            self._roi_finished(sysid, request, error=error, sent=sent)
            return
        if not sent:
            return
        if error is None:
            self.counters.commands_ok += 1
            return
        self.counters.commands_failed += 1
        logger.warning("vehicle %d, %s: %s", sysid, request.reason or "command", error)
        if request.command == M.MAV_CMD_GUIDED_CHANGE_ALTITUDE:
            out = self._outputs.get(sysid)
            if out is not None:
                out.altitude_lost()

    # -- camera pointing ---------------------------------------------------------------------

    def _point_camera(self, v: VehicleSession, plan: PlanStep, t: float) -> bool:
        """Point ``v``'s camera mount at the track estimate (``gcs.point_camera``): ask for
        MAV_CMD_DO_SET_ROI_LOCATION when the estimate moved over ROI_MOVE_M from the last
        one asked for, or ROI_REFRESH_S after it, never while one is in flight. Returns
        whether it was asked for."""
        e = plan.estimate
        sysid = v.system_id
        if (not self.gcs.point_camera or e is None
                or (sysid, int(M.MAV_CMD_DO_SET_ROI_LOCATION)) in self._in_flight):
            return False
        x, y = float(e.position[0]), float(e.position[1])
        last = self._pointing.get(sysid)
        if last is not None:
            due = t - last.t >= ROI_REFRESH_S - _EPS
            if not due and (last.refused or math.hypot(x - last.x, y - last.y) <= ROI_MOVE_M):
                return False
        self._pointing[sysid] = _Pointing(x, y, t)
        self._command(sysid, self._roi_request(x, y))
        return True

    def _roi_request(self, x: float, y: float) -> CommandRequest:
        """MAV_CMD_DO_SET_ROI_LOCATION at map point (x, y) on the ground, as COMMAND_INT:
        param1 0 (every gimbal of the vehicle), lat/lon degE7 in x/y, z the altitude above
        mean sea level in MAV_FRAME_GLOBAL, home's (the map is flat at its origin's height).
        ArduPilot takes any Location frame (location_from_command_t); PX4's navigator reads
        the altitude as above mean sea level whatever the frame: GLOBAL means the same to
        both."""
        wire = position_to_wire(self.city.origin, x, y, 0.0)
        return CommandRequest(int(M.MAV_CMD_DO_SET_ROI_LOCATION), (0.0, 0.0, 0.0, 0.0),
                              as_int=True, frame=int(M.MAV_FRAME_GLOBAL), x=wire.lat_e7,
                              y=wire.lon_e7, z=float(self.city.origin.alt_m),
                              reason="camera at the target estimate")

    def _clear_roi(self, only: int | None = None) -> None:
        """MAV_CMD_DO_SET_ROI_NONE to each live vehicle whose mount we pointed (or only to
        ``only``). ArduPilot's mount stays on its last ROI (MAV_MOUNT_MODE_GPS_POINT, no
        timeout) until cleared, and a mount in GPS_POINT ignores the pilot's RC gimbal
        input: clearing it puts the mount back in its default mode (RC targeting) for
        whoever flies the UAV next. PX4's navigator clears its vehicle_roi alike."""
        for v in self.fleet.live():
            sysid = v.system_id
            if (only is not None and sysid != only) or self._pointing.pop(sysid, None) is None:
                continue
            self._command(sysid, CommandRequest(int(M.MAV_CMD_DO_SET_ROI_NONE), (0.0,),
                                                as_int=True, frame=int(M.MAV_FRAME_GLOBAL),
                                                reason="camera back to its default"))

    def _roi_finished(self, sysid: int, request: CommandRequest, *, error: str | None,
                      sent: bool) -> None:
        """A camera-pointing command's result: counted (``roi_ok``, ``roi_refused``), the
        first refusal of each vehicle logged. Guidance never depends on it."""
        pointing = self._pointing.get(sysid)
        locate = request.command == M.MAV_CMD_DO_SET_ROI_LOCATION
        if not sent:
            if locate and pointing is not None:
                del self._pointing[sysid]  # never went out: asked again at the next step
            return
        if error is None:
            self.counters.roi_ok += 1
            return
        self.counters.roi_refused += 1
        if locate and pointing is not None:
            pointing.refused = True
        if sysid not in self._roi_refusal_logged:
            self._roi_refusal_logged.add(sysid)
            logger.warning("vehicle %d: %s: %s; guidance goes on without camera pointing (asked "
                           "again every %.0f s, refusals counted in roi_refused)", sysid,
                           request.reason, error, ROI_REFRESH_S)

    # -- MAVLink in --------------------------------------------------------------------------

    def receive(self, msg: Any, *, link: int, now: float) -> None:
        """One decoded message from link ``link`` at shell time ``now``, s."""
        sysid = int(msg.get_srcSystem())
        if (msg.get_type() == "TIMESYNC" and int(msg.ts1) in self._probes
                and self._from_the_autopilot(msg, link)):
            self._uplink_answered(sysid, now)
        for fleet_event in self.fleet.receive(msg, now=now):
            self._vehicle_link.setdefault(sysid, link)
            self._on_fleet_event(fleet_event, now)
        if sysid in self._vehicle_link and msg.get_type() in ("GLOBAL_POSITION_INT",
                                                               "ATTITUDE"):
            self._vehicle_link[sysid] = link
            self._keepalive(sysid)
        self._maybe_step(now)

    def packet_rejected(self, reason: str, detail: str) -> None:
        """A packet the codec refused (it counts them: status ``packets_rejected_by_reason``):
        logged, the first few of each reason, then every thousandth."""
        self._reject_log("MAVLink packet", reason, detail)

    def timesync_request(self, ts1: int) -> Any:
        """The uplink probe: TIMESYNC (tc1 = 0, ts1 = the shell's time, ns), to send on every
        link. Each vehicle that answers (ArduPilot's and PX4's handle_timesync echo ts1)
        shows that it still accepts our frames, which telemetry alone cannot show."""
        self._probes = [*self._probes[-15:], ts1]
        return M.MAVLink_timesync_message(0, ts1)

    def _from_the_autopilot(self, msg: Any, link: int) -> bool:
        """Whether ``msg`` comes from a known vehicle's autopilot component, on the link its
        setpoints go out on: a companion computer of the same system (MAVSDK, mavros answer
        TIMESYNC too), or the answer on another link, would hide an autopilot that refuses
        what the station sends."""
        v = self.fleet.vehicles.get(int(msg.get_srcSystem()))
        return (v is not None and int(msg.get_srcComponent()) == v.component_id
                and self._vehicle_link.get(v.system_id) == link)

    def _on_fleet_event(self, event: FleetEvent, now: float) -> None:
        match event:
            case VehicleDiscovered(system_id=sysid, autopilot=autopilot, custom_mode=mode):
                self._uplink_heard[sysid] = now
                # Greet a new vehicle at once: on a udpin link the periodic heartbeat had
                # nowhere to go before the vehicle was first heard.
                self._send(sysid, [gcs_heartbeat()])
                profile = self._set_up(sysid)
                logger.info("vehicle %d discovered: autopilot %d, mode %s, profile %s, "
                            "altitude %.0f m", sysid, autopilot, mode_name(autopilot, mode),
                            profile, self._outputs[sysid].altitude)
            case VehicleRebooted(system_id=sysid, old_t=old_t, new_t=new_t):
                # A new boot: its streams, mode and GUIDED altitude are the autopilot's
                # defaults again, and the setpoint stream starts on its new clock.
                logger.warning("vehicle %d rebooted: clock %.1f s -> %.1f s", sysid, old_t,
                               new_t)
                self._set_up(sysid)
            case VehicleLost(system_id=sysid, silent_s=silent):
                self.counters.vehicles_lost += 1
                logger.warning("vehicle %d lost: silent for %.1f s; out of planning",
                               sysid, silent)
            case VehicleReturned(system_id=sysid, lost_s=lost):
                self.counters.vehicles_returned += 1
                self._uplink_heard[sysid] = now
                logger.warning("vehicle %d back after %.1f s; taken back into planning",
                               sysid, lost)
                if not self.paused:
                    self._request_guidance_mode(self.fleet.vehicles[sysid])
            case ModeChanged(system_id=sysid, old=old, new=new):
                self._mode_changed(sysid, old, new)
            case CameraReport(system_id=sysid, detection=det) if det is not None:
                if not self.fence.contains(np.array([[det.x, det.y]]))[0]:
                    reasons = self.counters.camera_rejected
                    reasons["outside_area"] = reasons.get("outside_area", 0) + 1
                    self._reject_log("CAMERA_TRACKING_GEO_STATUS", "outside_area",
                                     f"vehicle {sysid}: ({det.x:.0f}, {det.y:.0f}) m")
                    return
                self.counters.detections_mavlink += 1
                if "mavlink" in self.gcs.detection_sources and self._first_sighting(
                        det, "mavlink"):
                    self._pending.append(det)
            case CameraReport():
                pass
            case CueReceived(system_id=sysid, cue=cue):
                if not self.fence.contains(np.array([[cue.x, cue.y]]))[0]:
                    self._reject_log("FOLLOW_TARGET", "outside_area", f"from {sysid}")
                    return
                self._last_cue = cue
                if not self.session.tracker.initialised:
                    logger.info("target cue from %d at t=%.1f: (%.1f, %.1f) m", sysid, cue.t,
                                cue.x, cue.y)
                    self._cue(cue)

    def _mode_changed(self, sysid: int, old: int, new: int) -> None:
        v = self.fleet.vehicles[sysid]
        autopilot = v.autopilot
        logger.info("vehicle %d: mode %s -> %s", sysid, mode_name(autopilot, old),
                    mode_name(autopilot, new))
        out = self._outputs.get(sysid)
        if (out is not None and new != guidance_mode(out.profile) and v.live
                and not self.paused and not self._exiting and sysid not in self._released):
            # Not the station's doing: it asks only for the guidance mode, and for LOITER
            # with a pause. Whether the vehicle was guided or not (a PX4 pilot going from
            # POSCTL to ALTCTL before OFFBOARD was ever reached), the station does not
            # fight whoever did it, and waits for an operator's resume. (A mode changed
            # while the link was lost, an autopilot failsafe, is met by the GUIDED request
            # that greets the vehicle's return: the vehicle is not live until then.)
            self._released[sysid] = "pilot"
            self.counters.vehicles_taken += 1
            self._clear_roi(only=sysid)
            logger.warning("vehicle %d taken out of %s by another controller (now %s): out "
                           "of planning until resumed", sysid, mode_name(autopilot, old),
                           mode_name(autopilot, new))
        if out is not None and new == guidance_mode(out.profile):
            if self._released.get(sysid) == "pilot":
                del self._released[sysid]
                logger.info("vehicle %d put back in %s by another controller: taken back "
                            "into planning", sysid, mode_name(autopilot, new))
            out.altitude_lost()
            if not self.paused:
                self._request_altitude(sysid)

    def _set_up(self, sysid: int) -> Profile:
        """A (re)booted vehicle: its setpoint stream, telemetry rates, mode and altitude."""
        v = self.fleet.vehicles[sysid]
        if sysid not in self._order:
            self._order.append(sysid)
        altitude = vehicle_altitude(self.planner, self._order.index(sysid))
        self.fence.check_altitude(altitude, f"vehicle {sysid}")
        profile = profile_for(self.gcs.profile, v.autopilot)
        self._pointing.pop(sysid, None)  # a new boot's mount is in its default mode
        self._outputs[sysid] = GuidanceOutput(
            system_id=sysid, component_id=v.component_id, profile=profile,
            origin=self.city.origin, altitude=altitude, r_min=self.planner.uav.r_min,
            resend_s=self.gcs.setpoint_resend, stream_hz=self.gcs.px4_stream_hz,
            fence=self.fence, dt=self.planner.dt)
        streams = self._stream_requests()
        if streams:
            self._actions.append(RunCommands(sysid, v.component_id, streams))
        if not self.paused:
            self._request_guidance_mode(v)
            self._request_altitude(sysid)
        return profile

    def _stream_requests(self) -> tuple[CommandRequest, ...]:
        """MAV_CMD_SET_MESSAGE_INTERVAL for every stream we need (param2 interval, µs)."""
        out = []
        for field_ in dataclasses.fields(self.gcs.streams):
            hz = float(getattr(self.gcs.streams, field_.name))
            if hz <= 0:
                continue
            msg_id = int(getattr(M, f"MAVLINK_MSG_ID_{field_.name}"))
            out.append(CommandRequest(int(M.MAV_CMD_SET_MESSAGE_INTERVAL),
                                      (float(msg_id), 1e6 / hz), reason=f"{field_.name} stream"))
        return tuple(out)

    def _request_guidance_mode(self, v: VehicleSession) -> None:
        out = self._outputs.get(v.system_id)
        if out is None or out.profile is Profile.PX4 or v.system_id in self._released:
            return  # PX4: requested by the stream once it has run long enough
        request = out.mode_request(v.clock_t, v.custom_mode)
        if request is not None:
            self._command(v.system_id, request)

    def _request_altitude(self, sysid: int) -> None:
        out = self._outputs[sysid]
        v = self.fleet.vehicles[sysid]
        if v.custom_mode != guidance_mode(out.profile):
            return  # GUIDED_CHANGE_ALTITUDE is refused outside GUIDED; sent on entry
        request = out.altitude_request()
        if request is not None:
            self._command(sysid, request)

    def _keepalive(self, sysid: int) -> None:
        out = self._outputs.get(sysid)
        v = self.fleet.vehicles.get(sysid)
        if (out is None or v is None or self.paused or not v.live or sysid in self._released
                or self._check_down(v)):
            return
        if out.profile is not Profile.PX4 and v.custom_mode != guidance_mode(out.profile):
            return
        self._send(sysid, out.keepalive(v.clock_t))
        request = out.mode_request(v.clock_t, v.custom_mode)
        if request is not None and out.profile is Profile.PX4:
            self._command(sysid, request)

    # -- time --------------------------------------------------------------------------------

    def tick(self, now: float) -> None:
        """The passing of shell time: link loss, refused uplinks, the step grace deadline."""
        for event in self.fleet.check_links(now=now):
            self._on_fleet_event(event, now)
        self._check_uplinks(now)
        self._maybe_step(now)

    def _uplink_answered(self, sysid: int, now: float) -> None:
        self._uplink_heard[sysid] = now
        if sysid in self._uplink_refused:
            self._uplink_refused.discard(sysid)
            logger.warning("vehicle %d accepts our frames again (it answers TIMESYNC)", sysid)

    def _check_uplinks(self, now: float) -> None:
        """A vehicle whose telemetry comes but which has answered no TIMESYNC for
        ``link_timeout`` plus a heartbeat period refuses what we send: our setpoints and
        commands are dropped while its status looks guided. Said loudly, once per episode,
        in the log and in the status (``uplink``, ``uplinks_refused``). With signing, the
        usual cause is a frame stamped ahead of our clock from our own (sysid, compid,
        link id), e.g. another ground station using our system id: our timestamp follows the
        vehicle's own signed frames past it (SigningState), which ends the lockout when the
        vehicle's clock moved with it, as ArduPilot's does."""
        limit = self.gcs.link_timeout + 1.0 / self.gcs.heartbeat_hz
        for v in self.fleet.live():
            sysid = v.system_id
            heard = self._uplink_heard.get(sysid)
            if heard is None or sysid in self._uplink_refused or now - heard <= limit:
                continue
            self._uplink_refused.add(sysid)
            self.counters.uplinks_refused += 1
            cause = (f"a frame from our ids ({DEFAULT_SYSTEM_ID}/{DEFAULT_COMPONENT_ID}) stamped "
                     "ahead of our clock may have locked our signing stream (another ground "
                     "station with our system id?); our timestamp follows the vehicle's"
                     if self.signed else
                     "does the vehicle require signed frames? (gcs.signing.key_file)")
            logger.error("vehicle %d REFUSES OUR FRAMES: telemetry arrives but no answer to "
                         "TIMESYNC for %.1f s, so setpoints and commands are not acted on; %s",
                         sysid, now - heard, cause)

    # -- operator controls -------------------------------------------------------------------

    def pause(self, vehicle: int | None = None) -> None:
        """Stop guiding: every UAV, or only ``vehicle`` (a MAVLink system id), loiters where
        it is.

        Raises:
            OperatorCommandError: ``vehicle`` is not a known vehicle.
        """
        if vehicle is not None:
            self._known(vehicle)
            if self._released.get(vehicle) == "operator":
                return
            self._released[vehicle] = "operator"
            logger.info("vehicle %d paused: to %s, out of planning", vehicle,
                        self.gcs.safe_mode.upper())
            self._leave_safe("pause", only=vehicle)
            self._clear_roi(only=vehicle)
            return
        if self.paused:
            return
        self.paused = True
        logger.info("paused: UAVs to %s", self.gcs.safe_mode.upper())
        self._leave_safe("pause")
        self._clear_roi()

    def resume(self, vehicle: int | None = None) -> None:
        """Guide again: every UAV (a pause ends, and vehicles another controller took or that
        were paused alone are handed back), or only ``vehicle``.

        Raises:
            OperatorCommandError: ``vehicle`` is not a known vehicle, or the whole station
                is paused (resume every vehicle first).
        """
        if vehicle is not None:
            v = self._known(vehicle)
            if self.paused:
                raise OperatorCommandError(f"vehicle: every vehicle is paused; resume them all "
                                           f"before resuming vehicle {vehicle} alone")
            held = self._released.pop(vehicle, None)
            logger.info("vehicle %d resumed%s", vehicle,
                        f" (held by the {held})" if held else "")
            self._request_guidance_mode(v)
            return
        handed_back = sorted(self._released)
        self._released.clear()
        if self.paused:
            self.paused = False
            self._next_k = None
        logger.info("resumed%s",
                    f" (handed back: vehicles {handed_back})" if handed_back else "")
        for v in self.fleet.live():
            self._request_guidance_mode(v)

    def exit(self) -> None:
        """The shell is stopping: every live vehicle not held by its pilot to its safe mode
        (the LOITERs asked for from now on are the station's own, not a take-over)."""
        self._exiting = True
        self._leave_safe("exit")
        self._clear_roi()

    def _leave_safe(self, why: str, *, only: int | None = None) -> None:
        """Every live vehicle (or only the vehicle ``only``) to the safe mode (LOITER)."""
        requests = []
        for v in self.fleet.live():
            if only is not None and v.system_id != only:
                continue
            if only is None and v.system_id in self._released:
                continue  # a held vehicle is its pilot's (or its own pause already loiters it)
            out = self._outputs.get(v.system_id)
            if out is None:
                continue
            requests.append((v.system_id, v.component_id,
                             set_mode_request(out.profile, safe_mode(out.profile), why)))
        self._actions.append(LeaveSafe(why, tuple(requests)))

    def _known(self, vehicle: int) -> VehicleSession:
        v = self.fleet.vehicles.get(vehicle)
        if v is None:
            raise OperatorCommandError(f"vehicle: {vehicle} is not a known vehicle "
                                       f"(known: {sorted(self.fleet.vehicles)})")
        return v

    def operator(self, payload: bytes | str) -> None:
        """Apply one operator command: ``{"cmd": "pause" | "resume" | "level" | "planner" |
        "cue", ...}`` (docs/schemas/cmd.schema.json). Its outcome, accepted or refused with
        why, is kept for the status (``last_commands``) under the command's ``id``.

        Raises:
            OperatorCommandError: malformed or unknown command, or an invalid value.
        """
        try:
            command = parse_operator_command(payload, max_bytes=self.gcs.mqtt.max_payload,
                                             max_sigma=self.cue_max_sigma,
                                             max_speed=self.cue_max_speed)
        except InputRejected as exc:
            error = OperatorCommandError(str(exc))
            self._outcome(operator_command_id(payload, max_bytes=self.gcs.mqtt.max_payload),
                          None, error.reason)
            raise error from None
        self.counters.operator_commands += 1
        try:
            t = self._apply(command)
        except OperatorCommandError as exc:
            self._outcome(command.id, command.cmd, exc.reason)
            raise
        self._outcome(command.id, command.cmd, None, t=t)

    def _outcome(self, command_id: str | None, cmd: str | None, refused: str | None, *,
                 t: float | None = None) -> None:
        """One operator command's outcome to ``last_commands``: ``t`` the vehicles' clock
        it took effect at (now, unless given)."""
        self.last_commands.append({
            "id": command_id, "cmd": cmd, "ok": refused is None, "reason": refused,
            "t": t if t is not None else _finite(self.fleet.clock_t()),
        })

    def _apply(self, command: OperatorCommand) -> float | None:
        """Carry out a command that passed its schema; a cue's time (vehicles' clock), else
        None.

        Raises:
            OperatorCommandError: an invalid value for the station's state.
        """
        try:
            match command.cmd:
                case "pause":
                    self.pause(command.vehicle)
                case "resume":
                    self.resume(command.vehicle)
                case "level":
                    check_level_on_map(str(command.value), self.city, field="level",
                                       map_name="the station's map")
                    self.session.set_level(str(command.value))
                    logger.info("information level: %s", command.value)
                case "planner":
                    self.session.set_planner(str(command.value))
                    logger.info("planner: %s", command.value)
                case "cue":
                    x, y, _ = position_from_wire(self.city.origin, round(command.lat * 1e7),
                                                 round(command.lon * 1e7), 0)
                    if not self.fence.contains(np.array([[x, y]]))[0]:
                        raise OperatorCommandError(
                            f"cue: ({x:.0f}, {y:.0f}) m is outside the operating area")
                    t = self.fleet.clock_t()
                    cue = TargetCue(t=t if t > -math.inf else 0.0, x=x, y=y,
                                    vx=command.ve, vy=command.vn, sigma=command.sigma)
                    self._last_cue = cue
                    self._cue(cue)
                    logger.info("operator cue at t=%.1f: (%.1f, %.1f) m, velocity (%.1f, "
                                "%.1f) m/s, sigma %.1f m", cue.t, cue.x, cue.y, cue.vx,
                                cue.vy, cue.sigma)
                    return cue.t
        except ConfigError as exc:
            raise OperatorCommandError(str(exc)) from None
        return None

    # -- MQTT in -----------------------------------------------------------------------------

    def mqtt_received(self, topic: str, payload: bytes, *, retained: bool = False,
                      now: float) -> None:
        """One MQTT message: a detection or an operator command. Nothing in it may stop the
        station (docs/security.md): a failure nobody foresaw is logged with the topic and
        counted (``mqtt_errors``), and the next message is read."""
        try:
            self._on_mqtt(topic, payload, retained=retained, now=now)
        except Exception:
            self.counters.mqtt_errors += 1
            n = self.counters.mqtt_errors
            if self._reject_log.logs(n):
                logger.exception("MQTT message on %s (#%d) could not be handled; ignored",
                                 topic[:80], n)

    def mqtt_connected(self) -> None:
        """The shell's MQTT session (re)connected and subscribed."""
        self.counters.mqtt_connects += 1

    def _mqtt_reject(self, what: str, exc: InputRejected) -> None:
        reasons = self.counters.mqtt_rejected
        reasons[exc.reason] = reasons.get(exc.reason, 0) + 1
        self._reject_log(what, exc.reason, exc.detail)

    def _on_mqtt(self, topic: str, payload: bytes, *, retained: bool, now: float) -> None:
        if not payload:
            # An empty message is how MQTT clears a retained one (3.1.1 section 3.3.1.3); the
            # broker forwards it to the subscribers. Nothing to obey or fuse.
            self.counters.mqtt_cleared += 1
            return
        if topic == f"{self.gcs.mqtt.prefix}/cmd":
            if retained:
                # A retained command is an old one, replayed by the broker at every
                # (re)connect: obeying it would pause (or re-cue) at each reconnect.
                self.counters.operator_retained += 1
                self._reject_log(f"operator command on {topic}", "retained",
                                 "retained commands are ignored; publish without retain")
                self._outcome(operator_command_id(payload,
                                                  max_bytes=self.gcs.mqtt.max_payload),
                              None, "retained: retained commands are ignored; publish "
                                    "without retain")
                return
            try:
                self.operator(payload)
            except OperatorCommandError as exc:
                self.counters.operator_rejected += 1
                self._reject_log(f"operator command on {topic}", "operator", str(exc))
            return
        if "mqtt" not in self.gcs.detection_sources:
            return
        try:
            level = topic.rsplit("/", 1)[-1]
            if level != str(self.gcs.target_id):
                # The topic names another target than the one tracked (the subscription is
                # {prefix}/detections/+ by default), whatever the payload says.
                raise InputRejected("other_target", f"topic {topic[:80]!r} is not of the "
                                                    f"tracked target {self.gcs.target_id}")
            det = detection_from_json(payload, self.fleet, max_age=self.gcs.detection_max_age,
                                      max_future=self.gcs.detection_max_future,
                                      fence=self.fence, max_bytes=self.gcs.mqtt.max_payload,
                                      target_id=self.gcs.target_id)
        except InputRejected as exc:
            self.counters.detections_dropped += 1
            self._mqtt_reject(f"detection on {topic[:80]}", exc)
            return
        self.counters.detections_mqtt += 1
        fused = dataclasses.replace(det, source=MQTT_SOURCE)
        if self._first_sighting(det, "mqtt", pending=fused):
            self._pending.append(fused)
        self._maybe_step(now)

    def _first_sighting(self, det: Detection, way: str, *,
                        pending: Detection | None = None) -> bool:
        """Whether ``det`` (its ``source`` the sysid it names) is to be fused: not a
        sighting already heard the other way. A camera that reports by
        CAMERA_TRACKING_GEO_STATUS and over MQTT (``persense sim --mqtt``) would otherwise
        be fused twice, its σ² halved. The same source and frame time (ms) is the same
        sighting. The camera's own MAVLink report always wins: an MQTT copy heard first is
        taken back from the pending detections (``pending``: the object queued for it), so
        that a vision account publishing a camera's frame times with another position
        cannot silence the camera. The first duplicate is logged as a warning; each is
        counted in ``detections_duplicate``."""
        if len(self.gcs.detection_sources) < 2:
            return True
        key = (det.source, round(det.t * 1000))
        seen = self._sightings.get(key)
        if seen is not None and seen[0] != way:
            self.counters.detections_duplicate += 1
            if self.counters.detections_duplicate == 1:
                logger.warning("vehicle %d's sighting of t=%.3f came by %s and by %s: fused "
                               "once, the MAVLink report; list one of "
                               "gcs.detection_sources (counted in detections_duplicate)",
                               det.source, det.t, seen[0], way)
            if way != "mavlink":
                return False
            copy = seen[1]
            self._pending = [d for d in self._pending if d is not copy]
        self._sightings[key] = (way, pending)
        if len(self._sightings) > 4096:
            horizon = round((det.t - self.gcs.detection_max_age) * 1000)
            self._sightings = {k: v for k, v in self._sightings.items() if k[1] >= horizon}
        return True

    # -- the guidance loop -------------------------------------------------------------------

    def _reset_clock(self, clock: float) -> None:
        """The vehicles' clock went back (every vehicle rebooted, the simulator restarted):
        the track and plan belong to the old time base, so planning starts afresh, with the
        newest cue if it belongs to the new one. What the operator chose stays: the new
        session keeps the old one's configuration (its information level and planner mode,
        the only settings a command changes there; a pause is the station's own state)."""
        self.counters.clock_resets += 1
        config = self.session.config
        logger.warning("vehicles' clock went back to %.1f s: new planner session (level %s, "
                       "planner %s)", clock, config.prediction.level, config.guidance.planner)
        self.session = self._new_session(config)
        self._pending.clear()
        self._sightings.clear()
        self._next_k = None
        self._step_reached = None
        self.last_plan = None
        self._last_view = None
        cue = self._last_cue
        if cue is not None and abs(cue.t - clock) <= self.gcs.detection_max_age:
            logger.info("target cue at t=%.1f: (%.1f, %.1f) m", cue.t, cue.x, cue.y)
            self._cue(cue)

    def _cue(self, cue: TargetCue) -> None:
        self.session.cue(cue.t, (cue.x, cue.y), (cue.vx, cue.vy), sigma=cue.sigma)

    def _guided(self) -> list[VehicleSession]:
        """Vehicles in planning: live, in their guidance mode (GUIDED, OFFBOARD), and not
        down (disarmed, on the ground, in emergency: :meth:`_check_down`)."""
        out = []
        for v in self.fleet.live():
            g = self._outputs.get(v.system_id)
            down = self._check_down(v)
            if v.system_id in self._released:
                continue
            if g is not None and v.custom_mode == guidance_mode(g.profile) and not down:
                out.append(v)
        return out

    def _check_down(self, v: VehicleSession) -> bool:
        """Whether ``v`` is down (:attr:`VehicleSession.down`): dropped from planning, the
        others planned without it. Each change is logged once and shown in status
        (``uavs[].dropped``); each drop counts in ``vehicles_dropped``."""
        sysid = v.system_id
        reason = v.down
        if reason != self._down.get(sysid):
            if reason is None:
                del self._down[sysid]
                logger.warning("vehicle %d: armed and flying again; back in planning", sysid)
            else:
                first = sysid not in self._down
                if first:
                    self.counters.vehicles_dropped += 1
                self._down[sysid] = reason
                logger.warning("vehicle %d %s: %s (landed_state %s, system_status %s)", sysid,
                               "dropped from planning" if first else "still out of planning",
                               reason, v.landed_state, v.system_status)
        return reason is not None

    def _expire_pending(self, t: float) -> None:
        """Drop the pending detections older than ``detection_max_age`` at vehicles' time
        ``t`` (kept through steps that planned no one, or a pause), counting them."""
        horizon = t - self.gcs.detection_max_age
        kept = [d for d in self._pending if d.t >= horizon]
        self.counters.detections_expired += len(self._pending) - len(kept)
        self._pending = kept

    def _maybe_step(self, now: float) -> None:
        clock = self.fleet.clock_t()
        if self.paused:
            # No step while paused: the detections wait, as long as they are not too old.
            if clock > -math.inf:
                self._expire_pending(clock)
            return
        if clock == -math.inf:
            return
        dt = self.planner.dt
        if self._next_k is not None and clock < (self._next_k - 2) * dt - _EPS:
            self._reset_clock(clock)
        if self._next_k is None:
            self._next_k = math.ceil(clock / dt - _EPS)
        t_step = self._next_k * dt
        if clock < t_step - _EPS:
            return
        if self._step_reached is None:
            self._step_reached = now
        # Every live vehicle in its guidance mode reports step T (a vehicle discovered in
        # this very step may not have sent its state yet); planned are those that did.
        guided = self._guided()
        wait_camera = self.gcs.wait_for_camera
        complete = bool(guided) and all(
            v.has_state and v.state_t >= t_step - _EPS
            and (not wait_camera or not v.camera_every_frame or v.camera_t >= t_step - _EPS)
            for v in guided)
        planned = [v for v in guided if v.has_state]
        # Awaited as well: vehicles not yet discovered, and, after a clock reset, those
        # still on the old clock (lost when their simulator stopped, not yet heard again).
        expected = [s for s in self.gcs.vehicles if s not in self.fleet.vehicles
                    or self.fleet.vehicles[s].clock_t > clock + REBOOT_S]
        if (not complete or expected) and now - self._step_reached < self.gcs.step_grace:
            return
        if not complete or expected:
            self.counters.steps_short += 1
            if wait_camera:
                self._sightings_only(guided, t_step)
        self._step(t_step, planned)
        self._step_reached = None
        self._next_k = max(self._next_k + 1, math.floor(clock / dt + _EPS))

    def _sightings_only(self, guided: list[VehicleSession], t_step: float) -> None:
        """Vehicles whose state of ``t_step`` came but not its camera frame, after the whole
        grace: their cameras report sightings only (CAMERA_TRACKING_GEO_STATUS is "sent
        while in active tracking"; IDLE frames are a lockstep simulator's), so the next steps
        do not wait for their frames, until an IDLE frame shows they report every frame."""
        for v in guided:
            if (v.camera_every_frame and v.has_state and v.state_t >= t_step - _EPS
                    and v.camera_t < t_step - _EPS):
                v.camera_every_frame = False
                logger.info("vehicle %d: no camera frame with its state of t=%.1f; steps "
                            "no longer wait for its frames (a camera reporting sightings "
                            "only)", v.system_id, t_step)

    def _step(self, t_step: float, planned: list[VehicleSession]) -> None:
        ms = ms_from_seconds(t_step)
        # How stale a vehicle's state may be and still be planned with: one step.
        ready = [v for v in planned if v.state_t >= t_step - self.planner.dt]
        ready = self._airborne(ready, t_step, ms)
        if not ready:
            # Nobody to plan for (every vehicle grounded, out of GUIDED/OFFBOARD or late):
            # the detections wait for the next planned step, which fuses them in time order,
            # as long as they are no older than detection_max_age; the older ones are dropped
            # and counted. Fusing them here would run a prediction for no one.
            self._expire_pending(t_step)
            return
        detections = [d for d in self._pending if d.t <= t_step + _EPS]
        self._pending = [d for d in self._pending if d.t > t_step + _EPS]
        uavs = [v.uav_state(default_speed=self.planner.uav.speed) for v in ready]
        try:
            plan = self.session.step(t_step, uavs, detections)
        except Exception as exc:
            # A planning step that fails must not end the station: the step is skipped,
            # every UAV holds its last setpoint, and the next step plans again. Logged like
            # an MQTT message that failed: the first few with their traceback, then every
            # ``every``-th.
            self.counters.plan_errors += 1
            n = self.counters.plan_errors
            if n <= self._reject_log.first:
                logger.exception("t=%.1f: planning step failed (#%d); UAVs hold their last "
                                 "setpoint", t_step, n)
            elif self._reject_log.logs(n):
                logger.warning("t=%.1f: planning step failed (#%d): %s: %s; UAVs hold their "
                               "last setpoint", t_step, n, type(exc).__name__, exc)
            for v in ready:
                self._send(v.system_id, self._outputs[v.system_id].hold(t_step, ms))
            return
        self.last_plan = plan
        self._last_view = (tuple(v.system_id for v in ready),
                           (self.session.tracker.position_covariance
                            if self.session.tracker.initialised else None),
                           # The session fuses them in time order (a stable sort).
                           tuple(zip(sorted(detections, key=lambda d: d.t), plan.detections,
                                     strict=True)))
        self.counters.steps += 1
        for i, v in enumerate(ready):
            out = self._outputs[v.system_id]
            # Asked for before the step's setpoint, which goes after it: a lockstep
            # simulator points the camera before the step the setpoint releases.
            pointed = self._point_camera(v, plan, t_step)
            if plan.commands:
                cmd = plan.commands[i]
                safe = self.fence.check_command(x=v.x, y=v.y, psi=v.psi, bank=cmd.bank_angle,
                                                path=cmd.path, speed=uavs[i].speed,
                                                dt=self.planner.dt)
                if safe.replaced:
                    self.counters.replacements += 1
                    logger.warning("t=%.1f vehicle %d: command replaced: %s", t_step,
                                   v.system_id, safe.reason)
                # The setpoint follows the command flown: the replacement's own path.
                messages, commands = out.plan(t_step, ms, bank=safe.bank,
                                              position=(v.x, v.y), path=safe.path)
                if out.setpoint_moved:
                    self.counters.setpoints_moved += 1
                    n = self.counters.setpoints_moved
                    if self._reject_log.logs(n):
                        logger.warning("t=%.1f vehicle %d: position setpoint moved inside "
                                       "the operating area (#%d)", t_step, v.system_id, n)
            else:
                messages, commands = out.hold(t_step, ms), []
            for request in commands:
                self._command(v.system_id, request)
            self._send(v.system_id, messages, after_commands=bool(commands) or pointed)
        self._actions.append(StepPlanned(t_step))

    def _airborne(self, ready: list[VehicleSession], t_step: float,
                  ms: int) -> list[VehicleSession]:
        """The vehicles of ``ready`` above the ground; the others are held.

        The visibility model (Eq. 45) needs every UAV above the ground, so a guided vehicle
        reporting ``relative_alt`` <= 0 (on the runway, before its climb) would fail the
        whole team's step: it is left out of the step and answered as a step without a
        plan, and the others are planned. Each change (grounded, airborne again) is logged
        once per vehicle; each time a guided vehicle is found on the ground (first seen on
        the runway, or landed) counts in ``vehicles_grounded``.
        """
        airborne = []
        for v in ready:
            sysid = v.system_id
            if v.z > 0.0:
                airborne.append(v)
                if sysid in self._grounded:
                    self._grounded.discard(sysid)
                    logger.info("t=%.1f vehicle %d airborne again (%.1f m): planned",
                                t_step, sysid, v.z)
                continue
            if sysid not in self._grounded:
                self._grounded.add(sysid)
                self.counters.vehicles_grounded += 1
                logger.warning("t=%.1f vehicle %d not above the ground (relative_alt %.1f m): "
                               "held, not planned until it is", t_step, sysid, v.z)
            self._send(sysid, self._outputs[sysid].hold(t_step, ms))
        return airborne

    # -- status ------------------------------------------------------------------------------

    def plan_view(self) -> dict[str, Any] | None:
        """The last planning step for the console and the flight record
        (:func:`gcs.plan_view.plan_view`), or None before the first."""
        if self.last_plan is None or self._last_view is None:
            return None
        vehicles, cov, detections = self._last_view
        return plan_view(self.last_plan, vehicles=vehicles, covariance=cov,
                         detections=detections, cell_size=self.city.cell_size,
                         dt=self.planner.dt)

    def status(self) -> dict[str, Any]:
        """The policy's part of the status document (docs/schemas/status.schema.json): the
        shell adds its clock, latency, link and tlog figures."""
        plan = self.last_plan
        track: dict[str, Any] | None = None
        if plan is not None and plan.estimate is not None:
            e = plan.estimate
            lat, lon, _ = self.city.origin.to_geodetic(float(e.position[0]),
                                                       float(e.position[1]), 0.0)
            track = {"t": e.t, "x": float(e.position[0]), "y": float(e.position[1]),
                     "vx": float(e.velocity[0]), "vy": float(e.velocity[1]),
                     "lat": float(lat), "lon": float(lon), "sigma": e.position_sigma,
                     "lost_for": e.lost_for}
        uavs = []
        for sysid, v in sorted(self.fleet.vehicles.items()):
            out = self._outputs.get(sysid)
            uavs.append({
                "sysid": sysid, "live": v.live, "mode": v.custom_mode,
                "mode_name": mode_name(v.autopilot, v.custom_mode), "armed": v.armed,
                "held": self._released.get(sysid),
                "profile": str(out.profile) if out else None,
                "altitude_cmd": out.altitude if out else None,
                "x": _finite(v.x), "y": _finite(v.y), "z": _finite(v.z),
                "heading_deg": _finite(math.degrees(v.psi)), "airspeed": v.airspeed,
                "t": _finite(v.clock_t),
                "planned": (v.live and out is not None and not self.paused
                            and v.custom_mode == guidance_mode(out.profile)
                            and sysid not in self._down and sysid not in self._grounded
                            and sysid not in self._released),
                "dropped": self._down.get(sysid),
                "system_status": v.system_status, "landed_state": v.landed_state,
                "uplink": "refused" if sysid in self._uplink_refused else "ok",
            })
        tracker = self.session.tracker
        return {
            "vehicles_t": _finite(self.fleet.clock_t()),
            "paused": self.paused,
            "level": self.session.config.prediction.level,
            "planner": self.session.config.guidance.planner,
            "track": track,
            "predicted_visibility": (plan.guidance.predicted_visibility
                                     if plan is not None and plan.guidance is not None else None),
            "uavs": uavs,
            "last_commands": list(self.last_commands),
            "counters": {
                **dataclasses.asdict(self.counters),
                "detections_accepted": tracker.accepted,
                "detections_rejected": dict(tracker.rejected),
                "track_resets": tracker.resets,
            },
        }


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None
