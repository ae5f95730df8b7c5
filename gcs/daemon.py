"""``persense gcs``: the asyncio shell around the ground station's cores.

The policy (when to plan, whom to plan, what a detection becomes, what a fault or an operator
changes) is :class:`gcs.station.GroundStation`, sans-I/O. :class:`GcsDaemon` only moves
bytes and time in and out of it: it owns the MAVLink links (:class:`gcs.mavlink.MavlinkLink`,
every packet to one tlog), the MQTT session (:class:`gcs.mqtt_client.MqttSession`), the
status file and the clocks. Its loops run in one ``asyncio.TaskGroup`` with named tasks: a
receiver per link (the vehicle links, and the forward links of other ground stations, routed
by :class:`gcs.forwarding.ForwardRouter`), the GCS heartbeat and uplink probe, the watchdog
(link loss, step grace, tlog flush), MQTT in, status out, and the commands awaiting their
COMMAND_ACK.

Only this module reads clocks: ``loop.time()`` is the station's ``now``, ``time.time_ns()``
stamps the TIMESYNC probe, ``time.perf_counter()`` measures the latency from the newest
input to each step's setpoints.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import random
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

from gcs.visibility_cache import VisibilityCache
from planner.behaviour import Passage
from planner.citymap import CityMap
from planner.config import PlannerConfig
from planner.errors import ConfigError

from .backoff import Backoff
from .forwarding import ForwardRefusal, ForwardRouter, Refused, Routed
from .gcs_config import GcsSettings, unprotected_inputs, vehicle_altitude
from .guidance_out import CommandRequest
from .mavlink import (
    CommandFailed,
    CommandInFlight,
    CommandTimeout,
    Direction,
    LinkClosed,
    MavlinkLink,
    MessageReceived,
    PacketRejected,
    RetryPolicy,
    SigningConfig,
    SigningKeyError,
    SigningState,
    TlogWriter,
    read_key_file,
    wall_clock_us,
)
from .mqtt_client import MqttSession
from .plan_record import PlanRecordWriter, header_record, side_path
from .station import (
    Evaluation,
    GroundStation,
    LeaveSafe,
    OperatorCommandError,
    RunCommands,
    SendMessages,
    StepPlanned,
    detection_from_json,
    gcs_heartbeat,
)

__all__ = ["Evaluation", "GcsDaemon", "OperatorCommandError", "detection_from_json",
           "signing_config"]

logger = logging.getLogger("persense.gcs")

STATUS_MIN_GAP_S = 0.1
"""The shortest time between two status documents, s (those an operator command brings
forward included)."""

FORWARD_QUEUE_EVENTS = 512
"""Frames of a forward peer waiting for the daemon; beyond that the oldest are dropped and
counted (``forward_refused_by_reason.overflow``): a flooding peer costs memory no more."""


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

    Attributes:
        station: the policy (:class:`gcs.station.GroundStation`).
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
        self.gcs = gcs
        self.signing = signing_config(gcs)
        self.station = GroundStation(city, planner, gcs, evaluation=evaluation,
                                     initial_record=initial_record,
                                     vehicle_bank_limit=vehicle_bank_limit,
                                     signed=self.signing is not None)
        self.visibility_cache = visibility_cache
        if visibility_cache is not None:
            loaded = visibility_cache.load(
                self.station.visibility,
                [vehicle_altitude(planner, i) for i in range(max(len(gcs.vehicles), 1))])
            logger.info("visibility cache %s: %d table rows loaded",
                        visibility_cache.directory, loaded)
        # MAVLink 2 signing: timestamp state per (sysid, compid, link id), one table for
        # every link of the daemon (as ArduPilot's signing_streams): a frame accepted on one
        # link is a replay on all the others.
        self.signing_state = SigningState(self.signing) if self.signing is not None else None
        self.tlog_path = Path(tlog_path)
        self.status_path = Path(status_path) if status_path is not None else None
        self._status_error: str | None = None  # the last status-file write's failure
        self.latencies_ms: deque[float] = deque(maxlen=100_000)
        self._links: list[MavlinkLink] = []
        self._forwards: list[MavlinkLink] = []  # other ground stations (gcs.forward)
        self.router = ForwardRouter(peers=len(gcs.forward), vehicle_links=len(gcs.mavlink),
                                    rate=gcs.forward_rate)
        self._forward_logged: set[tuple[int, str]] = set()  # (forward link, what) said once
        self._last_input: float = 0.0  # perf_counter of the newest input
        self._stop = asyncio.Event()
        self._status_due = asyncio.Event()  # publish the status now, not at the period
        self._tlog: TlogWriter | None = None
        self._plan_record: PlanRecordWriter | None = None
        self._city = city
        self._group: asyncio.TaskGroup | None = None
        self._mqtt: Any = None
        self._policy = RetryPolicy(timeout_us=round(gcs.command_timeout * 1e6),
                                   attempts=gcs.command_attempts)
        self._rng = random.Random()
        self._stack = contextlib.AsyncExitStack()
        self._tasks: list[asyncio.Task[Any]] = []
        self.console: Any = None  # the operator's console (gcs.console), when gcs.http.bind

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
        # The planner's side record, beside each tlog segment (docs/gcs.md, "Telemetry
        # log"): nothing is opened before the first step.
        self._plan_record = PlanRecordWriter(
            self.tlog_path,
            header_record(self._city, self.station.planner, vehicles=self.gcs.vehicles,
                          t_unix=time.time(), tlog=self.tlog_path.name, segment=0,
                          link_timeout=self.gcs.link_timeout),
            max_pending_bytes=self.gcs.tlog_buffer_bytes)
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
            for i, url in enumerate(self.gcs.forward):
                # No tlog hook: a peer's frames are written by _receive_forward once routed
                # (a refused one, e.g. with the daemon's own id, would read as the daemon's).
                # The signing rules are the vehicle links': with a key, a peer must sign.
                link = MavlinkLink(url, signing=self.signing, signing_state=self.signing_state,
                                   max_queued_events=FORWARD_QUEUE_EVENTS)
                try:
                    self._forwards.append(await stack.enter_async_context(link))
                except OSError as exc:
                    raise ConfigError(f"gcs.forward[{i}]", f"cannot open {url}: "
                                                           f"{exc.strerror or exc}") from None
            await self._open_console(stack)
        except BaseException:
            await stack.aclose()
            self._tlog.close()
            if self._tlog.records_written == 0:
                self.tlog_path.unlink(missing_ok=True)  # a run that never started
            raise
        self._group = asyncio.TaskGroup()
        await self._group.__aenter__()
        for i, link in enumerate(self._links):
            self._start(self._receive(i, link), f"mavlink rx {link.url}")
            logger.info("link %d: %s (local %s), %s", i, link.url, link.local_address,
                        "signed" if self.signing is not None else "unsigned")
        for i, link in enumerate(self._forwards):
            self._start(self._receive_forward(i, link), f"forward rx {link.url}")
            logger.info("forward %d: %s (local %s): every vehicle frame goes there; its "
                        "frames go on to the vehicles, its system id must not be %d",
                        i, link.url, link.local_address, self.router.own_system_id)
        for warning in unprotected_inputs(self.gcs):
            logger.warning("UNPROTECTED: %s", warning)
        self._start(self._heartbeat(), "gcs heartbeat")
        self._start(self._watchdog(), "watchdog")
        self._start(self._status_loop(), "status")
        if self.gcs.mqtt.host is not None:
            self._start(self._mqtt_loop(), "mqtt")
        if self.console is not None:
            self._start(self.console.push(), "console push")
        return self

    async def _open_console(self, stack: contextlib.AsyncExitStack) -> None:
        """The operator's console on ``gcs.http.bind``, if set (its token read or made).

        Raises:
            ConfigError: the token file cannot be read, or the address cannot be bound.
        """
        address = self.gcs.http.address()
        if address is None:
            return
        from .console.live import DaemonSource
        from .console.server import ConsoleServer, console_token

        token, made = console_token(self.gcs.http.token_file)
        server = ConsoleServer(DaemonSource(self), host=address[0], port=address[1],
                               token=token, push_hz=self.gcs.http.push_hz)
        try:
            self.console = await stack.enter_async_context(server)
        except OSError as exc:
            raise ConfigError("gcs.http.bind", f"cannot listen on {self.gcs.http.bind}: "
                                               f"{exc.strerror or exc}") from None
        if made:
            # Once, like Jupyter's: whoever reads this log can command the UAVs.
            logger.info("console: %s (a token made for this run; gcs.http.token_file sets "
                        "one)", self.console.url(with_token=True))
        else:
            logger.info("console: %s (token from gcs.http.token_file)",
                        self.console.url(with_token=False))

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            self.station.exit()
            clears = []
            for action in self.station.actions_to_do():
                if isinstance(action, LeaveSafe):
                    await self._leave_safe(action)  # waited for: the LOITERs go before exit
                elif isinstance(action, RunCommands):
                    clears.append(self._run_commands(action))  # the camera mounts' ROIs
            if clears:
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(self.gcs.command_timeout
                                               * self.gcs.command_attempts + 1.0):
                        await asyncio.gather(*clears)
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
                if self._plan_record is not None:
                    plan = self._plan_record
                    plan.close()
                    logger.info("plan record %s: %d steps (%d bytes), %d records dropped, "
                                "%d failed writes", side_path(self.tlog_path),
                                plan.steps_written, plan.bytes_written, plan.records_dropped,
                                plan.write_errors)
                if self.visibility_cache is not None:
                    self.visibility_cache.save(self.station.visibility)

    async def run(self) -> None:
        """Run until :meth:`request_stop`."""
        await self._stop.wait()

    def request_stop(self) -> None:
        logger.info("stopping")
        self._stop.set()

    @property
    def local_addresses(self) -> list[Any]:
        return [link.local_address for link in self._links]

    # -- operator controls (signals, tests) ------------------------------------------------

    def pause(self, vehicle: int | None = None) -> None:
        """:meth:`GroundStation.pause`, its LOITER requests sent."""
        self.station.pause(vehicle)
        self._act()

    def resume(self, vehicle: int | None = None) -> None:
        """:meth:`GroundStation.resume`, its mode requests sent."""
        self.station.resume(vehicle)
        self._act()

    def operator(self, payload: bytes | str) -> None:
        """:meth:`GroundStation.operator`, its requests sent.

        Raises:
            OperatorCommandError: malformed or unknown command, or an invalid value.
        """
        try:
            self.station.operator(payload)
        finally:
            self._act()

    # -- the station's actions ---------------------------------------------------------------

    def _act(self) -> None:
        """Carry out what the station asked for, in order, without waiting: messages go out
        now, commands and safe-mode requests run as tasks."""
        for action in self.station.actions_to_do():
            match action:
                case SendMessages(system_id=sysid, link=i, messages=messages,
                                  after_commands=after):
                    if after:
                        # Tasks start in the order they were created (loop.call_soon is
                        # FIFO): these go after the commands asked for before them.
                        self._spawn(self._send_soon(i, messages), f"setpoint {sysid}")
                    else:
                        self._send(i, messages)
                case RunCommands(system_id=sysid, requests=requests):
                    self._spawn(self._run_commands(action),
                                f"command {requests[0].command} to {sysid}")
                case LeaveSafe(why=why):
                    self._spawn(self._leave_safe(action), why)
                    # A pause plans no step: its state goes to the side record on its own
                    # (no plan view), so that a replay shows the pause.
                    self._record_step(plan=False)
                case StepPlanned():
                    self.latencies_ms.append((time.perf_counter() - self._last_input) * 1e3)
                    self._record_step()

    def _record_step(self, *, plan: bool = True) -> None:
        """The step just planned to the side record: the status and the plan view (or the
        status alone, ``plan`` false), beside the tlog segment being written (so that they
        rotate together)."""
        if self._plan_record is None or self._tlog is None or self._plan_record.closed:
            return
        self._plan_record.write_step(t_unix=time.time(), status=self.station.status(),
                                     plan=self.station.plan_view() if plan else None,
                                     segment=self._tlog.tail_segment)

    def _send(self, link: int, messages: Sequence[Any]) -> None:
        for msg in messages:
            with contextlib.suppress(LinkClosed):
                self._links[link].send(msg)

    async def _send_soon(self, link: int, messages: Sequence[Any]) -> None:
        self._send(link, messages)

    def _start(self, coro: Any, name: str) -> None:
        assert self._group is not None
        self._tasks.append(self._group.create_task(coro, name=name))

    def _spawn(self, coro: Any, name: str) -> None:
        if self._group is None or self._stop.is_set():
            coro.close()
            return
        self._group.create_task(coro, name=name)

    async def _run_command(self, sysid: int, component: int, request: CommandRequest,
                           policy: RetryPolicy | None = None) -> bool:
        """One request against its COMMAND_ACK; its result to the station."""
        i = self.station.link_of(sysid)
        if i is None:
            self.station.command_finished(sysid, request, sent=False)
            return False
        link = self._links[i]
        try:
            if request.as_int:
                await link.command_int(sysid, component, request.command,
                                       frame=request.frame, params=request.params,
                                       x=request.x, y=request.y, z=request.z, policy=policy)
            else:
                await link.command_long(sysid, component, request.command, request.params,
                                        policy=policy)
        except (CommandFailed, CommandTimeout, CommandInFlight) as exc:
            self.station.command_finished(sysid, request, error=str(exc))
            return False
        except LinkClosed:
            self.station.command_finished(sysid, request, sent=False)
            return False
        except BaseException:
            self.station.command_finished(sysid, request, sent=False)
            raise
        self.station.command_finished(sysid, request)
        return True

    async def _run_commands(self, action: RunCommands) -> None:
        for request in action.requests:
            await self._run_command(action.system_id, action.component_id, request)

    async def _leave_safe(self, action: LeaveSafe) -> None:
        """The safe-mode requests of ``action``, concurrently, with a short retry policy."""
        if not action.requests:
            return
        policy = RetryPolicy(timeout_us=round(self.gcs.command_timeout * 1e6 / 2), attempts=2)
        async with asyncio.timeout(self.gcs.command_timeout * 2 + 1.0):
            results = await asyncio.gather(*(
                self._run_command(sysid, component, request, policy)
                for sysid, component, request in action.requests))
        logger.info("%s: %d of %d UAVs left in %s", action.why, sum(results), len(results),
                    self.gcs.safe_mode.upper())

    # -- loops -----------------------------------------------------------------------------

    async def _receive(self, index: int, link: MavlinkLink) -> None:
        loop = asyncio.get_running_loop()
        with contextlib.suppress(LinkClosed):
            while True:
                event = await link.recv()
                if isinstance(event, PacketRejected):
                    # Counted by the codec (status: packets_rejected_by_reason).
                    self.station.packet_rejected(str(event.reason), event.detail)
                    continue
                if not isinstance(event, MessageReceived):
                    continue
                self._last_input = time.perf_counter()
                if self._forwards:
                    self._forward_to_peers(index, event)
                self.station.receive(event.msg, link=index, now=loop.time())
                self._act()

    def _forward_to_peers(self, index: int, event: MessageReceived) -> None:
        """A vehicle link's accepted frame to every forward peer, byte for byte (its MAVLink
        2 signature stays valid), and its source learnt for routing the peers' frames."""
        self.router.vehicle_heard(int(event.msg.get_srcSystem()), index)
        reached = 0
        for link in self._forwards:
            with contextlib.suppress(LinkClosed):
                reached += link.send_frame(event.raw)
        self.router.sent_to_peers(reached)

    async def _receive_forward(self, index: int, link: MavlinkLink) -> None:
        """A forward peer's frames: routed on to the vehicle links, unchanged, and written
        to the tlog; never given to the station (a second ground station's HEARTBEAT is not
        a vehicle). The vehicles' answers come back on the vehicle links, and so to every
        peer."""
        loop = asyncio.get_running_loop()
        with contextlib.suppress(LinkClosed):
            while True:
                event = await link.recv()
                if isinstance(event, PacketRejected):
                    # Malformed, unsigned or replayed: counted by the codec, reported in
                    # forward_refused_by_reason (status), logged once per reason.
                    self._forward_log_once(index, str(event.reason), logging.INFO,
                                           "forward %s: refused %s: %s (further ones "
                                           "counted)", link.url, event.reason, event.detail)
                    continue
                if not isinstance(event, MessageReceived):
                    continue
                match self.router.from_peer(index, event.msg, now=loop.time()):
                    case Refused(reason=ForwardRefusal.OWN_SYSTEM_ID, detail=detail):
                        self._forward_log_once(
                            index, "own_system_id", logging.WARNING,
                            "forward %s: refused %s: the peer uses the daemon's system id "
                            "%d; give that ground station another one (QGroundControl: "
                            "Application Settings > MAVLink > MAVLink system ID 254; "
                            "MAVProxy: --source-system 254). Further ones counted",
                            link.url, detail, self.router.own_system_id)
                    case Refused(reason=reason, detail=detail):
                        self._forward_log_once(index, str(reason), logging.INFO,
                                               "forward %s: refused %s: %s (further ones "
                                               "counted)", link.url, detail, reason)
                    case Routed(links=links, target_system=target):
                        if self._tlog is not None:
                            self._tlog.on_packet(Direction.RX, event.raw, wall_clock_us())
                        for i in links:
                            with contextlib.suppress(LinkClosed):
                                self._links[i].send_frame(event.raw, target_system=target)

    def _forward_log_once(self, index: int, what: str, level: int, fmt: str,
                          *args: Any) -> None:
        if (index, what) not in self._forward_logged:
            self._forward_logged.add((index, what))
            logger.log(level, fmt, *args)

    def _check_forward_sends(self) -> None:
        """A dead peer (nobody listening: ECONNREFUSED) never slows guidance, datagrams
        are not queued for it; said once per forward link, counted in forward_send_errors."""
        for i, link in enumerate(self._forwards):
            stats = link.stats
            if stats.send_errors + stats.tx_dropped:
                self._forward_log_once(i, "send", logging.WARNING,
                                       "forward %s: frames cannot reach the peer (nobody "
                                       "listening?); the vehicles are guided as before, "
                                       "errors counted in forward_send_errors", link.url)

    async def _heartbeat(self) -> None:
        """The GCS HEARTBEAT at ``heartbeat_hz`` and the uplink probe (TIMESYNC) on every
        link."""
        while not self._stop.is_set():
            probe = self.station.timesync_request(time.time_ns())
            for i in range(len(self._links)):
                self._send(i, (gcs_heartbeat(), probe))
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.0 / self.gcs.heartbeat_hz):
                    await self._stop.wait()

    async def _watchdog(self) -> None:
        """Link loss, the step grace deadline and the tlog flush, every 50 ms."""
        loop = asyncio.get_running_loop()
        while not self._stop.is_set():
            self.station.tick(loop.time())
            self._act()
            self._check_forward_sends()
            now_us = time.time_ns() // 1000
            if self._tlog is not None:
                self._tlog.flush_if_due(now_us)
            if self._plan_record is not None:
                self._plan_record.flush_if_due(now_us)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.05):
                    await self._stop.wait()

    # -- status ----------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """The status document (docs/schemas/status.schema.json): the station's, with the
        shell's clock, latency, link and tlog figures."""
        doc = self.station.status()
        lat_ms = sorted(self.latencies_ms)
        links = [link.stats for link in self._links]
        tlog = self._tlog
        plan = self._plan_record
        doc["counters"].update({
            "packets_received": sum(s.codec.messages_received for s in links),
            "packets_rejected": sum(s.codec.rejected_total for s in links),
            "packets_rejected_by_reason": _by_reason(links),
            "packets_sent": sum(s.codec.packets_sent for s in links),
            # A tlog that cannot be written (disk full) never stops guidance: failed
            # writes, records waiting in memory for space, and records lost.
            "tlog_write_errors": tlog.write_errors if tlog is not None else 0,
            "tlog_pending_bytes": tlog.pending_bytes if tlog is not None else 0,
            "tlog_records_dropped": tlog.records_dropped if tlog is not None else 0,
            **self._forward_counters(),
            # The planner's side record, under the same discipline.
            "plan_record_write_errors": plan.write_errors if plan is not None else 0,
            "plan_record_pending_bytes": plan.pending_bytes if plan is not None else 0,
            "plan_records_dropped": plan.records_dropped if plan is not None else 0,
        })
        if self.console is not None:
            console = self.console.counters()
            doc["counters"].update({
                "console_pages": console["pages"],
                "console_frames_sent": console["frames_sent"],
                "console_frames_dropped": console["frames_dropped"],
                "console_commands": console["commands"],
                # Refused console requests by reason: no_token, bad_token, origin, ...
                "console_rejected": console["rejected"],
            })
        return {
            "time_unix": time.time(),
            **doc,
            "latency_ms": {
                "samples": len(lat_ms),
                "median": float(np.median(lat_ms)) if lat_ms else None,
                "p99": float(np.percentile(lat_ms, 99)) if lat_ms else None,
            },
            "tlog": str(self.tlog_path),
            "tlog_error": tlog.error if tlog is not None else None,
            "plan_record_error": plan.error if plan is not None else None,
        }

    def _forward_counters(self) -> dict[str, Any]:
        """The forward links' figures (docs/gcs.md, "Watching alongside the daemon")."""
        stats = [link.stats for link in self._forwards]
        refused: dict[str, int] = dict(self.router.refused)
        for reason, n in _by_reason(stats).items():
            refused[reason] = refused.get(reason, 0) + n
        overflow = sum(s.events_dropped for s in stats)
        if overflow:
            refused["overflow"] = overflow
        return {
            "forward_packets_out": self.router.packets_out,
            "forward_packets_in": self.router.packets_in,
            "forward_refused_by_reason": refused,
            "forward_send_errors": sum(s.send_errors + s.tx_dropped for s in stats),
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
            self.station.counters.status_write_errors += 1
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
        """The status every period, and at once after an operator command (whoever sent
        it waits for its outcome), at most every :data:`STATUS_MIN_GAP_S`."""
        loop = asyncio.get_running_loop()
        period = 1.0 / self.gcs.mqtt.status_hz
        while not self._stop.is_set():
            sent = loop.time()
            self._write_status()
            if self._mqtt is not None:
                with contextlib.suppress(Exception):
                    await self._mqtt.publish(f"{self.gcs.mqtt.prefix}/status",
                                             json.dumps(self.status()), qos=0, retain=True)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(period):
                    await self._status_due.wait()  # __aexit__ cancels this task
            self._status_due.clear()
            # A flood of commands is not a flood of status documents.
            await asyncio.sleep(max(0.0, sent + STATUS_MIN_GAP_S - loop.time()))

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
            self.station.mqtt_connected()
            logger.info("MQTT %s:%d%s: %s and %s", cfg.host, cfg.port,
                        " (TLS)" if cfg.tls_ca else "", detections, commands)
            async for message in client.messages:
                payload = message.payload
                raw = (bytes(payload) if isinstance(payload, bytes | bytearray)
                       else str(payload).encode())
                self._on_mqtt(str(message.topic), raw, retained=bool(message.retain))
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


    def _on_mqtt(self, topic: str, payload: bytes, *, retained: bool = False) -> None:
        """One MQTT message to the station, and what it asks for carried out."""
        self._last_input = time.perf_counter()
        self.station.mqtt_received(topic, payload, retained=retained,
                                   now=asyncio.get_running_loop().time())
        self._act()
        if topic == f"{self.gcs.mqtt.prefix}/cmd":
            self._status_due.set()


def _by_reason(links: list[Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for stats in links:
        for reason, n in stats.codec.rejected.items():
            out[str(reason)] = out.get(str(reason), 0) + n
    return out
