"""``persense gcs``: the asyncio ground-control daemon (the thin shell around the cores).

One :class:`GcsDaemon` owns the MAVLink links (:class:`gcs.mavlink.MavlinkLink`, every
packet to one tlog), the vehicle sessions (:class:`gcs.vehicles.Fleet`), one setpoint
stream per vehicle (:class:`gcs.guidance_out.GuidanceOutput`), the safety envelope
(:class:`gcs.safety.Geofence`), the planner (:class:`planner.session.PlannerSession`) and
optionally an MQTT client (aiomqtt). Its loops run in one ``asyncio.TaskGroup`` with named
tasks: a receiver per link, the GCS heartbeat, the watchdog (link loss, step grace, tlog
flush), MQTT in, status out, and the commands awaiting their COMMAND_ACK.

The guidance loop runs on the vehicles' clock: a step at T = k·ΔT is planned once every
vehicle in planning has reported T (and, with ``wait_for_camera``, its camera frame of T), or
``step_grace`` s of shell clock after the first report of T. Only this module reads clocks.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import os
import random
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from gcs.visibility_cache import VisibilityCache
from planner.behaviour import Passage
from planner.citymap import CityMap
from planner.config import PlannerConfig
from planner.errors import ConfigError, PlannerError
from planner.seeds import ScenarioStreams
from planner.session import PlannerSession, PlanStep
from planner.tracking import Detection
from planner.visibility import VisibilityModel

from .backoff import Backoff
from .gcs_config import (
    GcsSettings,
    check_level_on_map,
    envelope_for,
    unprotected_inputs,
    vehicle_altitude,
)
from .guidance_out import (
    CommandRequest,
    GuidanceOutput,
    Profile,
    guidance_mode,
    profile_for,
    safe_mode,
    set_mode_request,
)
from .inputs import InputRejected, parse_detection, parse_operator_command
from .mavlink import (
    DEFAULT_COMPONENT_ID,
    DEFAULT_SYSTEM_ID,
    CommandFailed,
    CommandInFlight,
    CommandTimeout,
    LinkClosed,
    MavlinkLink,
    MessageReceived,
    PacketRejected,
    RetryPolicy,
    SigningConfig,
    SigningKeyError,
    SigningState,
    TlogWriter,
    dialect,
    read_key_file,
)
from .mqtt_client import MqttSession
from .resolution import TargetCue, ms_from_seconds, position_from_wire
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

__all__ = ["MQTT_SOURCE", "Evaluation", "GcsDaemon", "OperatorCommandError",
           "detection_from_json", "signing_config"]

logger = logging.getLogger("persense.gcs")
M = dialect
_EPS = 1e-6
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
    as the daemon's ``initial_record`` (``persense gcs --initial-record``), written by
    whoever drives the scenario: the daemon never runs the target simulator.
    """

    seed: int


class OperatorCommandError(PlannerError, ValueError):
    """An operator command (MQTT ``cmd`` payload) is malformed."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason

    def __str__(self) -> str:
        return f"operator command: {self.reason}"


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


def signing_config(gcs: GcsSettings) -> SigningConfig | None:
    """The links' signing configuration from ``gcs.signing`` (reads the key file).

    Raises:
        ConfigError: the key file cannot be read or holds no passphrase (names the field).
    """
    cfg = gcs.signing
    if cfg.key_file is None:
        return None
    try:
        key = read_key_file(cfg.key_file)
    except OSError as exc:
        raise ConfigError("gcs.signing.key_file",
                          f"cannot read {cfg.key_file}: {exc.strerror or exc}") from None
    except (SigningKeyError, UnicodeDecodeError) as exc:
        raise ConfigError("gcs.signing.key_file", str(exc)) from None
    return SigningConfig(key=key, link_id=cfg.link_id, accept_unsigned=cfg.accept_unsigned,
                         unsigned_message_ids=frozenset(cfg.unsigned_message_ids))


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
class _Counters:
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
    mqtt_rejected: dict[str, int] = dataclasses.field(default_factory=dict)
    camera_rejected: dict[str, int] = dataclasses.field(default_factory=dict)


class GcsDaemon:
    """The daemon; an async context manager. ``await daemon.run()`` until stopped.

    Args:
        city: the map (the simulator's).
        planner: the planner configuration.
        gcs: the ``gcs:`` section.
        tlog_path: the run's telemetry log (first segment).
        evaluation: evaluation-only inputs (the planner seed).
        initial_record: the target's passages before the track starts (paper section 6),
            oldest first: every planner session of the daemon starts from them.
        status_path: also write each status document to this file (atomically).
        vehicle_bank_limit: the UAVs' bank limit, rad (the envelope's turn back).
        visibility_cache: where the map's visibility shadow-table rows are kept across
            runs (gcs.visibility_cache): loaded for the vehicles' altitudes at
            start-up, saved on exit; None to keep them in memory only.
    """

    def __init__(
        self,
        city: CityMap,
        planner: PlannerConfig,
        gcs: GcsSettings,
        *,
        tlog_path: str | Path,
        evaluation: Evaluation | None = None,
        initial_record: Sequence[Passage] = (),
        status_path: str | Path | None = None,
        vehicle_bank_limit: float = math.radians(45.0),
        visibility_cache: VisibilityCache | None = None,
    ) -> None:
        self.city = city
        self.planner = planner
        self.gcs = gcs
        # One model for every session of this daemon: its tables are a memo of the map.
        self.visibility = VisibilityModel.for_map(city, sensor_range=planner.sensor.range)
        self.visibility_cache = visibility_cache
        if visibility_cache is not None:
            loaded = visibility_cache.load(
                self.visibility,
                [vehicle_altitude(planner, i) for i in range(max(len(gcs.vehicles), 1))])
            logger.info("visibility cache %s: %d table rows loaded",
                        visibility_cache.directory, loaded)
        self.fence = envelope_for(gcs, city, planner, bank_limit=vehicle_bank_limit)
        # A cue's bounds: no σ beyond the operating area's diagonal, no speed beyond twice
        # v_T,max (the sighting's own error on top of the fastest target).
        lo, hi = self.fence.polygon.min(axis=0), self.fence.polygon.max(axis=0)
        self.cue_max_sigma = float(np.hypot(*(hi - lo)))
        self.cue_max_speed = 2.0 * planner.target.v_max
        self.fleet = Fleet(city.origin, link_timeout_s=gcs.link_timeout)
        self.signing = signing_config(gcs)
        # MAVLink 2 signing: timestamp state per (sysid, compid, link id), one table for
        # every link of the daemon (as ArduPilot's signing_streams): a frame accepted on one
        # link is a replay on all the others.
        self.signing_state = SigningState(self.signing) if self.signing is not None else None
        self.evaluation = evaluation
        self.initial_record = tuple(initial_record)
        self.session = self._new_session()
        self.tlog_path = Path(tlog_path)
        self.status_path = Path(status_path) if status_path is not None else None
        self._status_error: str | None = None  # the last status-file write's failure
        self.counters = _Counters()
        self.latencies_ms: deque[float] = deque(maxlen=100_000)
        self.paused = False
        # Vehicles kept out of guidance until an operator resumes them: "pilot" (another
        # controller, a second ground station, an RC pilot or the autopilot, changed its
        # mode while it was guided and in contact) or "operator" (a pause of that vehicle
        # alone). The daemon never fights either.
        self._released: dict[int, str] = {}
        self._exiting = False
        self._links: list[MavlinkLink] = []
        self._vehicle_link: dict[int, MavlinkLink] = {}
        self._outputs: dict[int, GuidanceOutput] = {}
        self._order: list[int] = list(gcs.vehicles)  # sysids by altitude index
        self._in_flight: set[tuple[int, int]] = set()
        self._pending: list[Detection] = []
        self._next_k: int | None = None
        self._step_reached: float | None = None  # shell clock when the clock reached T
        self._last_input: float = 0.0  # perf_counter of the newest input
        self._last_plan: PlanStep | None = None
        self._stop = asyncio.Event()
        self._tlog: TlogWriter | None = None
        self._group: asyncio.TaskGroup | None = None
        self._mqtt: Any = None
        self._policy = RetryPolicy(timeout_us=round(gcs.command_timeout * 1e6),
                                   attempts=gcs.command_attempts)
        self._rng = random.Random()
        self._stack = contextlib.AsyncExitStack()
        self._tasks: list[asyncio.Task[Any]] = []
        self._reject_log = _RejectLog()
        self._last_cue: TargetCue | None = None
        # (source sysid, frame time in ms) -> how it came ("mavlink", "mqtt"), for the
        # sightings of the last detection_max_age: one that comes both ways is fused once.
        self._sightings: dict[tuple[int, int], tuple[str, Detection | None]] = {}
        # The uplink probe (TIMESYNC): the ts1 values of our recent requests, and per vehicle
        # the shell-clock time of its last answer and whether it is refusing our frames.
        self._probes: deque[int] = deque(maxlen=16)
        self._uplink_heard: dict[int, float] = {}
        self._uplink_refused: set[int] = set()
        # Guided vehicles whose last state was on the ground (relative_alt <= 0): held,
        # out of the planned set until airborne again (_step).
        self._grounded: set[int] = set()
        # Vehicles dropped from planning, with why (VehicleSession.down).
        self._down: dict[int, str] = {}

    def _new_session(self, config: PlannerConfig | None = None) -> PlannerSession:
        """A planner session as configured (and, for evaluation, as the campaign seeds it),
        with ``config`` instead of the start-up configuration when given."""
        seed: Any = self.gcs.planner_seed
        if self.evaluation is not None:
            seed = ScenarioStreams.of(self.evaluation.seed).planner
        return PlannerSession(self.city, config if config is not None else self.planner,
                              seed=seed, initial_record=self.initial_record,
                              visibility=self.visibility)

    # -- lifecycle -------------------------------------------------------------------------

    async def __aenter__(self) -> GcsDaemon:
        """Open the tlog and the links, and start the loops.

        Raises:
            ConfigError: the tlog cannot be created (field ``tlog``) or a link cannot be
                opened (``gcs.mavlink[i]``: address in use, not local, name unknown).
        """
        try:
            self.tlog_path.parent.mkdir(parents=True, exist_ok=True)
            # Never overwrite: a taken name (a restart, two daemons in the same second)
            # becomes the next free NAME-n.tlog (docs/gcs.md, "Telemetry log").
            self._tlog = TlogWriter(self.tlog_path, max_bytes=self.gcs.tlog_max_bytes,
                                    max_pending_bytes=self.gcs.tlog_buffer_bytes, unique=True)
        except OSError as exc:
            raise ConfigError("tlog", f"cannot create {self.tlog_path}: "
                                      f"{exc.strerror or exc}") from None
        self.tlog_path = self._tlog.base
        stack = self._stack
        try:
            for i, url in enumerate(self.gcs.mavlink):
                link = MavlinkLink(url, on_packet=self._tlog.on_packet,
                                   command_policy=self._policy, signing=self.signing,
                                   signing_state=self.signing_state)
                try:
                    self._links.append(await stack.enter_async_context(link))
                except OSError as exc:
                    raise ConfigError(f"gcs.mavlink[{i}]", f"cannot open {url}: "
                                                           f"{exc.strerror or exc}") from None
        except BaseException:
            await stack.aclose()
            self._tlog.close()
            if self._tlog.records_written == 0:
                self.tlog_path.unlink(missing_ok=True)  # a run that never started
            raise
        self._group = asyncio.TaskGroup()
        await self._group.__aenter__()
        for i, link in enumerate(self._links):
            self._start(self._receive(link), f"mavlink rx {link.url}")
            logger.info("link %d: %s (local %s), %s", i, link.url, link.local_address,
                        "signed" if self.signing is not None else "unsigned")
        for warning in unprotected_inputs(self.gcs):
            logger.warning("UNPROTECTED: %s", warning)
        self._start(self._heartbeat(), "gcs heartbeat")
        self._start(self._watchdog(), "watchdog")
        self._start(self._status_loop(), "status")
        if self.gcs.mqtt.host is not None:
            self._start(self._mqtt_loop(), "mqtt")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            self._exiting = True  # the LOITERs asked for now are the daemon's own
            await self._leave_safe("exit")
            self._write_status()
        finally:
            self._stop.set()
            assert self._group is not None
            for task in self._tasks:
                task.cancel()  # receivers and MQTT wait on their sockets, not on _stop
            try:
                await self._group.__aexit__(None, None, None)
            finally:
                await self._stack.aclose()
                if self._tlog is not None:
                    tlog = self._tlog
                    tlog.close()
                    logger.info("tlog %s: %d records, %d of them dropped, %d failed writes",
                                self.tlog_path, tlog.records_written, tlog.records_dropped,
                                tlog.write_errors)
                if self.visibility_cache is not None:
                    self.visibility_cache.save(self.visibility)

    async def run(self) -> None:
        """Run until :meth:`request_stop`."""
        await self._stop.wait()

    def request_stop(self) -> None:
        logger.info("stopping")
        self._stop.set()

    @property
    def local_addresses(self) -> list[Any]:
        return [link.local_address for link in self._links]

    # -- operator controls -----------------------------------------------------------------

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
            self._spawn(self._leave_safe("pause", only=vehicle), f"pause {vehicle}")
            return
        if self.paused:
            return
        self.paused = True
        logger.info("paused: UAVs to %s", self.gcs.safe_mode.upper())
        self._spawn(self._leave_safe("pause"), "pause")

    def resume(self, vehicle: int | None = None) -> None:
        """Guide again: every UAV (a pause ends, and vehicles another controller took or that
        were paused alone are handed back), or only ``vehicle``.

        Raises:
            OperatorCommandError: ``vehicle`` is not a known vehicle, or the whole daemon is
                paused (resume every vehicle first).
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

    def _known(self, vehicle: int) -> VehicleSession:
        v = self.fleet.vehicles.get(vehicle)
        if v is None:
            raise OperatorCommandError(f"vehicle: {vehicle} is not a known vehicle "
                                       f"(known: {sorted(self.fleet.vehicles)})")
        return v

    def operator(self, payload: bytes | str) -> None:
        """Apply one operator command: ``{"cmd": "pause" | "resume" | "level" | "planner" |
        "cue", ...}`` (docs/schemas/cmd.schema.json).

        Raises:
            OperatorCommandError: malformed or unknown command, or an invalid value.
        """
        try:
            command = parse_operator_command(payload, max_bytes=self.gcs.mqtt.max_payload,
                                             max_sigma=self.cue_max_sigma,
                                             max_speed=self.cue_max_speed)
        except InputRejected as exc:
            raise OperatorCommandError(str(exc)) from None
        self.counters.operator_commands += 1
        try:
            match command.cmd:
                case "pause":
                    self.pause(command.vehicle)
                case "resume":
                    self.resume(command.vehicle)
                case "level":
                    check_level_on_map(str(command.value), self.city, field="level",
                                       map_name="the daemon's map")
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
        except ConfigError as exc:
            raise OperatorCommandError(str(exc)) from None

    # -- receiving -------------------------------------------------------------------------

    async def _receive(self, link: MavlinkLink) -> None:
        loop = asyncio.get_running_loop()
        with contextlib.suppress(LinkClosed):
            while True:
                event = await link.recv()
                if isinstance(event, PacketRejected):
                    # Counted by the codec (status: packets_rejected_by_reason).
                    self._reject_log("MAVLink packet", str(event.reason), event.detail)
                    continue
                if not isinstance(event, MessageReceived):
                    continue
                msg = event.msg
                self._last_input = time.perf_counter()
                sysid = int(msg.get_srcSystem())
                if (msg.get_type() == "TIMESYNC" and int(msg.ts1) in self._probes
                        and self._from_the_autopilot(msg, link)):
                    self._uplink_answered(sysid, loop.time())
                for fleet_event in self.fleet.receive(msg, now=loop.time()):
                    self._vehicle_link.setdefault(sysid, link)
                    self._on_fleet_event(fleet_event)
                if sysid in self._vehicle_link and msg.get_type() in (
                        "GLOBAL_POSITION_INT", "ATTITUDE"):
                    self._vehicle_link[sysid] = link
                    self._keepalive(sysid)
                self._maybe_step(loop.time())

    def _from_the_autopilot(self, msg: Any, link: MavlinkLink) -> bool:
        """Whether ``msg`` comes from a known vehicle's autopilot component, on the link its
        setpoints go out on: a companion computer of the same system (MAVSDK, mavros answer
        TIMESYNC too), or the answer on another link, would hide an autopilot that refuses
        what the daemon sends."""
        v = self.fleet.vehicles.get(int(msg.get_srcSystem()))
        return (v is not None and int(msg.get_srcComponent()) == v.component_id
                and self._vehicle_link.get(v.system_id) is link)

    def _on_fleet_event(self, event: FleetEvent) -> None:
        match event:
            case VehicleDiscovered(system_id=sysid, autopilot=autopilot, custom_mode=mode):
                self._uplink_heard[sysid] = asyncio.get_running_loop().time()
                # Greet a new vehicle at once: on a udpin link the periodic heartbeat had
                # nowhere to go before the vehicle was first heard.
                if (greet := self._vehicle_link.get(sysid)) is not None:
                    self._send_heartbeat([greet])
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
                self._uplink_heard[sysid] = asyncio.get_running_loop().time()
                logger.warning("vehicle %d back after %.1f s; taken back into planning",
                               sysid, lost)
                v = self.fleet.vehicles[sysid]
                if not self.paused:
                    self._request_guidance_mode(v)
            case ModeChanged(system_id=sysid, old=old, new=new):
                autopilot = self.fleet.vehicles[sysid].autopilot
                logger.info("vehicle %d: mode %s -> %s", sysid, mode_name(autopilot, old),
                            mode_name(autopilot, new))
                out = self._outputs.get(sysid)
                v = self.fleet.vehicles[sysid]
                if (out is not None and new != guidance_mode(out.profile) and v.live
                        and not self.paused and not self._exiting
                        and sysid not in self._released):
                    # Not the daemon's doing: it asks only for the guidance mode, and for
                    # LOITER with a pause. Whether the vehicle was guided or not (a PX4
                    # pilot going from POSCTL to ALTCTL before OFFBOARD was ever reached),
                    # the daemon does not fight whoever did it, and waits for an operator's
                    # resume. (A mode changed while the link was lost, an autopilot
                    # failsafe, is met by the GUIDED request that greets the vehicle's
                    # return: the vehicle is not live until then.)
                    self._released[sysid] = "pilot"
                    self.counters.vehicles_taken += 1
                    logger.warning("vehicle %d taken out of %s by another controller (now "
                                   "%s): out of planning until resumed", sysid,
                                   mode_name(autopilot, old), mode_name(autopilot, new))
                if out is not None and new == guidance_mode(out.profile):
                    if self._released.get(sysid) == "pilot":
                        del self._released[sysid]
                        logger.info("vehicle %d put back in %s by another controller: "
                                    "taken back into planning", sysid,
                                    mode_name(autopilot, new))
                    out.altitude_lost()
                    if not self.paused:
                        self._request_altitude(sysid)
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

    def _set_up(self, sysid: int) -> Profile:
        """A (re)booted vehicle: its setpoint stream, telemetry rates, mode and altitude."""
        v = self.fleet.vehicles[sysid]
        if sysid not in self._order:
            self._order.append(sysid)
        altitude = vehicle_altitude(self.planner, self._order.index(sysid))
        self.fence.check_altitude(altitude, f"vehicle {sysid}")
        profile = profile_for(self.gcs.profile, v.autopilot)
        self._outputs[sysid] = GuidanceOutput(
            system_id=sysid, component_id=v.component_id, profile=profile,
            origin=self.city.origin, altitude=altitude, r_min=self.planner.uav.r_min,
            resend_s=self.gcs.setpoint_resend, stream_hz=self.gcs.px4_stream_hz,
            fence=self.fence, dt=self.planner.dt)
        self._spawn(self._request_streams(sysid), f"streams {sysid}")
        if not self.paused:
            self._request_guidance_mode(v)
            self._request_altitude(sysid)
        return profile

    def _reset_clock(self, clock: float) -> None:
        """The vehicles' clock went back (every vehicle rebooted, the simulator restarted):
        the track and plan belong to the old time base, so planning starts afresh, with the
        newest cue if it belongs to the new one. What the operator chose stays: the new
        session keeps the old one's configuration (its information level and planner mode,
        the only settings a command changes there; a pause is the daemon's own state)."""
        self.counters.clock_resets += 1
        config = self.session.config
        logger.warning("vehicles' clock went back to %.1f s: new planner session (level %s, "
                       "planner %s)", clock, config.prediction.level, config.guidance.planner)
        self.session = self._new_session(config)
        self._pending.clear()
        self._sightings.clear()
        self._next_k = None
        self._step_reached = None
        self._last_plan = None
        cue = self._last_cue
        if cue is not None and abs(cue.t - clock) <= self.gcs.detection_max_age:
            logger.info("target cue at t=%.1f: (%.1f, %.1f) m", cue.t, cue.x, cue.y)
            self._cue(cue)

    def _cue(self, cue: TargetCue) -> None:
        self.session.cue(cue.t, (cue.x, cue.y), (cue.vx, cue.vy), sigma=cue.sigma)

    # -- the guidance loop -----------------------------------------------------------------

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
        if self.paused:
            # No step while paused: the detections wait, as long as they are not too old.
            clock = self.fleet.clock_t()
            if clock > -math.inf:
                self._expire_pending(clock)
            return
        clock = self.fleet.clock_t()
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
        ready = [v for v in planned if v.state_t >= t_step - dt_tolerance(self.planner.dt)]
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
            # A planning step that fails must not end the daemon (its receive loop): the
            # step is skipped, every UAV holds its last setpoint, and the next step plans
            # again. Logged like an MQTT message that failed: the first few with their
            # traceback, then every ``every``-th.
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
        self._last_plan = plan
        self.counters.steps += 1
        for i, v in enumerate(ready):
            out = self._outputs[v.system_id]
            if plan.commands:
                cmd = plan.commands[i]
                speed = uavs[i].speed
                safe = self.fence.check_command(x=v.x, y=v.y, psi=v.psi, bank=cmd.bank_angle,
                                                path=cmd.path, speed=speed, dt=self.planner.dt)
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
            if commands:
                # A lockstep simulator advances on the step's setpoint, so it must come after
                # the step's command (DO_REPOSITION), whose task sends it when it first runs:
                # tasks start in the order they were created (loop.call_soon is FIFO).
                self._spawn(self._send_soon(v.system_id, messages), f"setpoint {v.system_id}")
            else:
                self._send(v.system_id, messages)
        self.latencies_ms.append((time.perf_counter() - self._last_input) * 1e3)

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

    # -- sending ---------------------------------------------------------------------------

    def _send(self, sysid: int, messages: list[Any]) -> None:
        link = self._vehicle_link.get(sysid)
        if link is None:
            return
        for msg in messages:
            with contextlib.suppress(LinkClosed):
                link.send(msg)

    async def _send_soon(self, sysid: int, messages: list[Any]) -> None:
        self._send(sysid, messages)

    def _start(self, coro: Any, name: str) -> None:
        assert self._group is not None
        self._tasks.append(self._group.create_task(coro, name=name))

    def _spawn(self, coro: Any, name: str) -> None:
        if self._group is None or self._stop.is_set():
            coro.close()
            return
        self._group.create_task(coro, name=name)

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

    def _command(self, sysid: int, request: CommandRequest) -> None:
        key = (sysid, request.command)
        if key in self._in_flight:
            return
        self._in_flight.add(key)
        self._spawn(self._run_command(sysid, request), f"command {request.command} to {sysid}")

    async def _run_command(self, sysid: int, request: CommandRequest,
                           policy: RetryPolicy | None = None) -> bool:
        link = self._vehicle_link.get(sysid)
        v = self.fleet.vehicles.get(sysid)
        key = (sysid, request.command)
        try:
            if link is None or v is None:
                return False
            if request.as_int:
                await link.command_int(sysid, v.component_id, request.command,
                                       frame=request.frame, params=request.params,
                                       x=request.x, y=request.y, z=request.z, policy=policy)
            else:
                await link.command_long(sysid, v.component_id, request.command,
                                        request.params, policy=policy)
            self.counters.commands_ok += 1
            return True
        except (CommandFailed, CommandTimeout, CommandInFlight) as exc:
            self.counters.commands_failed += 1
            logger.warning("vehicle %d, %s: %s", sysid, request.reason or "command", exc)
            if request.command == M.MAV_CMD_GUIDED_CHANGE_ALTITUDE:
                out = self._outputs.get(sysid)
                if out is not None:
                    out.altitude_lost()
            return False
        except LinkClosed:
            return False
        finally:
            self._in_flight.discard(key)

    async def _request_streams(self, sysid: int) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for every stream we need (param2 interval, µs)."""
        for field_ in dataclasses.fields(self.gcs.streams):
            hz = float(getattr(self.gcs.streams, field_.name))
            if hz <= 0:
                continue
            msg_id = int(getattr(M, f"MAVLINK_MSG_ID_{field_.name}"))
            request = CommandRequest(int(M.MAV_CMD_SET_MESSAGE_INTERVAL),
                                     (float(msg_id), 1e6 / hz), reason=f"{field_.name} stream")
            await self._run_command(sysid, request)

    async def _leave_safe(self, why: str, *, only: int | None = None) -> None:
        """Every live vehicle (or only the vehicle ``only``) to the safe mode (LOITER),
        concurrently."""
        policy = RetryPolicy(timeout_us=round(self.gcs.command_timeout * 1e6 / 2), attempts=2)
        jobs = []
        for v in self.fleet.live():
            if only is not None and v.system_id != only:
                continue
            if only is None and v.system_id in self._released:
                continue  # a held vehicle is its pilot's (or its own pause already loiters it)
            out = self._outputs.get(v.system_id)
            if out is None:
                continue
            request = set_mode_request(out.profile, safe_mode(out.profile), why)
            jobs.append(self._run_command(v.system_id, request, policy))
        if jobs:
            async with asyncio.timeout(self.gcs.command_timeout * 2 + 1.0):
                results = await asyncio.gather(*jobs)
            logger.info("%s: %d of %d UAVs left in %s", why, sum(results), len(results),
                        self.gcs.safe_mode.upper())

    # -- timers ----------------------------------------------------------------------------

    async def _heartbeat(self) -> None:
        """The GCS HEARTBEAT: MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, at ``heartbeat_hz``."""
        while not self._stop.is_set():
            self._send_heartbeat(self._links)
            self._send_probe()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.0 / self.gcs.heartbeat_hz):
                    await self._stop.wait()

    @staticmethod
    def _send_heartbeat(links: list[MavlinkLink]) -> None:
        msg = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                          M.MAV_STATE_ACTIVE, 3)
        for link in links:
            with contextlib.suppress(LinkClosed):
                link.send(msg)

    def _send_probe(self) -> None:
        """TIMESYNC request (tc1 = 0, ts1 = our time, ns) on every link: each vehicle that
        answers (ArduPilot's and PX4's handle_timesync echo ts1) shows that it still accepts
        our frames, which telemetry alone cannot show."""
        ts1 = time.time_ns()
        self._probes.append(ts1)
        msg = M.MAVLink_timesync_message(0, ts1)
        for link in self._links:
            with contextlib.suppress(LinkClosed):
                link.send(msg)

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
                     if self.signing is not None else
                     "does the vehicle require signed frames? (gcs.signing.key_file)")
            logger.error("vehicle %d REFUSES OUR FRAMES: telemetry arrives but no answer to "
                         "TIMESYNC for %.1f s, so setpoints and commands are not acted on; %s",
                         sysid, now - heard, cause)

    async def _watchdog(self) -> None:
        """Link loss, the step grace deadline and the tlog flush, every 50 ms."""
        loop = asyncio.get_running_loop()
        while not self._stop.is_set():
            for event in self.fleet.check_links(now=loop.time()):
                self._on_fleet_event(event)
            self._check_uplinks(loop.time())
            self._maybe_step(loop.time())
            if self._tlog is not None:
                self._tlog.flush_if_due(time.time_ns() // 1000)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.05):
                    await self._stop.wait()

    # -- status ----------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """The status document (docs/schemas/status.schema.json)."""
        plan = self._last_plan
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
        lat_ms = sorted(self.latencies_ms)
        links = [link.stats for link in self._links]
        tracker = self.session.tracker
        tlog = self._tlog
        return {
            "time_unix": time.time(),
            "vehicles_t": _finite(self.fleet.clock_t()),
            "paused": self.paused,
            "level": self.session.config.prediction.level,
            "planner": self.session.config.guidance.planner,
            "track": track,
            "predicted_visibility": (plan.guidance.predicted_visibility
                                     if plan is not None and plan.guidance is not None else None),
            "uavs": uavs,
            "latency_ms": {
                "samples": len(lat_ms),
                "median": float(np.median(lat_ms)) if lat_ms else None,
                "p99": float(np.percentile(lat_ms, 99)) if lat_ms else None,
            },
            "counters": {
                **dataclasses.asdict(self.counters),
                "detections_accepted": tracker.accepted,
                "detections_rejected": dict(tracker.rejected),
                "track_resets": tracker.resets,
                "packets_received": sum(s.codec.messages_received for s in links),
                "packets_rejected": sum(s.codec.rejected_total for s in links),
                "packets_rejected_by_reason": _by_reason(links),
                "packets_sent": sum(s.codec.packets_sent for s in links),
                # A tlog that cannot be written (disk full) never stops guidance: failed
                # writes, records waiting in memory for space, and records lost.
                "tlog_write_errors": tlog.write_errors if tlog is not None else 0,
                "tlog_pending_bytes": tlog.pending_bytes if tlog is not None else 0,
                "tlog_records_dropped": tlog.records_dropped if tlog is not None else 0,
            },
            "tlog": str(self.tlog_path),
            "tlog_error": tlog.error if tlog is not None else None,
        }

    def _write_status(self) -> None:
        """The status document to ``status_path``, atomically (a temporary file renamed
        over it). A write that fails (disk full, the path taken by a directory) is logged
        once per distinct reason, counted, and tried again at the next period: the status
        file is a view of the daemon, never a reason to stop guiding the UAVs."""
        if self.status_path is None:
            return
        tmp = self.status_path.with_suffix(".tmp")
        try:
            tmp.write_text(json.dumps(self.status()), encoding="utf-8")
            os.replace(tmp, self.status_path)
        except OSError as exc:
            self.counters.status_write_errors += 1
            reason = f"{type(exc).__name__}: {exc.strerror or exc}"
            if reason != self._status_error:
                logger.warning("status file %s: cannot write it (%s); trying again every "
                               "period", self.status_path, reason)
            self._status_error = reason
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
            return
        if self._status_error is not None:
            logger.info("status file %s: written again", self.status_path)
            self._status_error = None

    async def _status_loop(self) -> None:
        period = 1.0 / self.gcs.mqtt.status_hz
        while not self._stop.is_set():
            self._write_status()
            if self._mqtt is not None:
                with contextlib.suppress(Exception):
                    await self._mqtt.publish(f"{self.gcs.mqtt.prefix}/status",
                                             json.dumps(self.status()), qos=0, retain=True)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(period):
                    await self._stop.wait()

    # -- MQTT ------------------------------------------------------------------------------

    async def _mqtt_loop(self) -> None:
        """Detections and operator commands in, through one :class:`MqttSession`
        (username/password and TLS when configured; capped, jittered reconnects)."""
        cfg = self.gcs.mqtt
        assert cfg.host is not None
        session = MqttSession(
            host=cfg.host, port=cfg.port, options=cfg.client_options("gcs.mqtt"),
            backoff=Backoff(initial_s=cfg.reconnect_initial, max_s=cfg.reconnect_max),
            rng=self._rng)
        detections = f"{cfg.prefix}/detections/{cfg.target}"
        commands = f"{cfg.prefix}/cmd"

        async def serve(client: Any) -> bool:
            await client.subscribe(detections)
            await client.subscribe(commands)
            self._mqtt = client
            self.counters.mqtt_connects += 1
            logger.info("MQTT %s:%d%s: %s and %s", cfg.host, cfg.port,
                        " (TLS)" if cfg.tls_ca else "", detections, commands)
            async for message in client.messages:
                self._on_mqtt_message(message)
            return False

        async def lost(exc: Exception, delay: float) -> bool:
            self._mqtt = None
            logger.warning("MQTT %s:%d: %s; retry in %.2f s", cfg.host, cfg.port, exc, delay)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(delay):
                    await self._stop.wait()
            return True

        await session.run(serve, stopped=self._stop.is_set, lost=lost)
        self._mqtt = None

    def _mqtt_reject(self, what: str, exc: InputRejected) -> None:
        reasons = self.counters.mqtt_rejected
        reasons[exc.reason] = reasons.get(exc.reason, 0) + 1
        self._reject_log(what, exc.reason, exc.detail)

    def _on_mqtt_message(self, message: Any) -> None:
        """One aiomqtt message. Nothing in it may stop the daemon (docs/security.md): a
        failure nobody foresaw is logged with the topic and counted (``mqtt_errors``), and
        the next message is read."""
        topic = str(message.topic)
        payload = message.payload
        raw = bytes(payload) if isinstance(payload, bytes | bytearray) else str(payload).encode()
        try:
            self._on_mqtt(topic, raw, retained=bool(message.retain))
        except Exception:
            self.counters.mqtt_errors += 1
            n = self.counters.mqtt_errors
            if self._reject_log.logs(n):
                logger.exception("MQTT message on %s (#%d) could not be handled; ignored",
                                 topic[:80], n)

    def _on_mqtt(self, topic: str, payload: bytes, *, retained: bool = False) -> None:
        self._last_input = time.perf_counter()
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
        self._maybe_step(asyncio.get_running_loop().time())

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


def dt_tolerance(dt: float) -> float:
    """How stale a vehicle's state may be and still be planned with at a step, s."""
    return dt


def _by_reason(links: list[Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for stats in links:
        for reason, n in stats.codec.rejected.items():
            out[str(reason)] = out.get(str(reason), 0) + n
    return out


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None
