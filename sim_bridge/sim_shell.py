"""asyncio shell of ``persense sim``: UDP sockets, the clocks, the truth log and MQTT.

Detections go to the broker through :class:`DetectionPublisher`, which queues them while the
broker is away and reconnects with capped, jittered backoff, so the flight never waits for
MQTT and a broker restart loses only what overflows the queue.

The shell only moves bytes and time: datagrams go into :class:`gcs.mavlink.MavlinkCodec`
(the project's one MAVLink stack), decoded messages into
:meth:`sim_bridge.simulator.Simulator.deliver`, and the messages that come back are encoded
by the sending vehicle's own codec (its sysid, its sequence numbers, its signature).
``gcs.mavlink.MavlinkLink`` carries one system id per link; a simulator puts N vehicles on
one socket, so this shell keeps one codec per vehicle per socket and one for receiving.

Every output socket carries every vehicle (``--mavlink`` may repeat), or, with
``--port-per-vehicle``, vehicle i has its own. Replies go back through the socket (and, for
``udpin``, to the address) the request came from.
"""

from __future__ import annotations

import asyncio
import contextlib
import csv
import json
import logging
import time
import typing
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from gcs.mavlink import (
    MavlinkCodec,
    MessageReceived,
    SigningConfig,
    SigningState,
    UdpInUrl,
    UdpOutUrl,
    parse_link_url,
)
from gcs.mqtt_client import MqttSession

from .simulator import CameraReport, Outgoing, Simulator

__all__ = [
    "DetectionPublisher",
    "PublisherStats",
    "SimOutput",
    "SimRunResult",
    "detection_json",
    "run_simulator",
]

logger = logging.getLogger(__name__)


def _wall_us() -> int:
    return time.time_ns() // 1_000


class SimOutput(asyncio.DatagramProtocol):
    """One UDP socket carrying some of the simulator's vehicles.

    Args:
        url: ``udpout:HOST:PORT`` (send there, hear replies) or ``udpin:HOST:PORT`` (listen;
            send to whoever was heard).
        uavs: indices of the vehicles this socket carries.
        sim: the world.
        signing: the signing key and rules, None for an unsigned link.
        signing_state: the simulator's one replay table and signing clock, shared by every
            output (None: this output's own). ArduPilot keeps one ``signing_streams`` table
            for all its channels (GCS_Signing.cpp), and one signing timestamp, raised by
            every accepted frame: a frame accepted on one output is a replay on every other,
            and the vehicles' own timestamps follow the newest accepted one.
        channel: this output's MAVLink channel: the vehicles keep stream rates per
            channel, so what a client requests here changes only what this socket carries.
    """

    def __init__(
        self, url: str, uavs: Sequence[int], sim: Simulator, signing: SigningConfig | None,
        *, signing_state: SigningState | None = None, channel: int = 0,
    ) -> None:
        parsed = parse_link_url(url)
        if not isinstance(parsed, UdpInUrl | UdpOutUrl):
            raise ValueError(f"the simulator speaks UDP only, not {url!r}")
        self.url = parsed
        self.uavs = frozenset(uavs)
        self.channel = channel
        self.sim = sim
        if signing is not None and signing_state is None:
            signing_state = SigningState(signing)
        self.rx = MavlinkCodec(system_id=255, component_id=0, signing=signing,
                               signing_state=signing_state)
        self.tx = {
            i: MavlinkCodec(system_id=sim.vehicles[i].system_id,
                            component_id=sim.vehicles[i].component_id, signing=signing,
                            signing_state=signing_state)
            for i in uavs
        }
        self.transport: asyncio.DatagramTransport | None = None
        self.peers: dict[Any, None] = {}
        self.paused = False
        self.on_message: Any = None  # called after each delivered message (lockstep wake-up)

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        addr = (self.url.host, self.url.port)
        if isinstance(self.url, UdpOutUrl):
            await loop.create_datagram_endpoint(lambda: self, remote_addr=addr)
        else:
            await loop.create_datagram_endpoint(lambda: self, local_addr=addr)

    @property
    def local_address(self) -> Any:
        return self.transport.get_extra_info("sockname") if self.transport else None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # Python 3.11's selector datagram transport does not subclass DatagramTransport.
        self.transport = typing.cast(asyncio.DatagramTransport, transport)

    def error_received(self, exc: Exception) -> None:
        logger.debug("%s: %s", self.url, exc)  # ECONNREFUSED: nobody listens yet

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if self.paused:
            return
        self.rx.receive_datagram(data, now_us=_wall_us())
        for event in self.rx.events_received():
            if not isinstance(event, MessageReceived):
                continue  # rejected (bad CRC, unsigned, bad signature): counted by the codec
            if isinstance(self.url, UdpInUrl):
                self.peers[addr] = None
            replies = self.sim.deliver(event.msg, uavs=self.uavs, channel=self.channel)
            for i, reply, _ in replies:
                self._send(i, reply, addr)
            if self.on_message is not None:
                self.on_message()

    def send(self, uav: int, msg: Any) -> None:
        """Send ``msg`` from vehicle ``uav`` to this socket's peer(s)."""
        if uav in self.uavs:
            self._send(uav, msg, None)

    def _send(self, uav: int, msg: Any, addr: Any) -> None:
        if self.transport is None or not self.sim.sends(uav):
            return
        frame = self.tx[uav].encode(msg, now_us=_wall_us())  # signing follows the wall clock
        if isinstance(self.url, UdpOutUrl):
            self.transport.sendto(frame)
        elif addr is not None:
            self.transport.sendto(frame, addr)
        else:
            for peer in self.peers:
                self.transport.sendto(frame, peer)

    @property
    def rejected(self) -> int:
        return self.rx.stats.rejected_total

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


def detection_json(report: CameraReport, *, target_id: int, boot_unix_us: int) -> str:
    """The MQTT detection document (docs/schemas/detection.schema.json)."""
    doc = {
        "target_id": target_id,
        "time_unix_us": boot_unix_us + report.time_boot_ms * 1000,
        "time_boot_ms": report.time_boot_ms,
        "lat": report.lat,
        "lon": report.lon,
        "alt": report.alt,
        "velocity": {"north": report.vel_n, "east": report.vel_e, "down": report.vel_d},
        "h_acc": report.h_acc,
        "vel_acc": report.vel_acc,
        "source": {"sysid": report.uav + 1, "compid": 1},
    }
    return json.dumps(doc, separators=(",", ":"))


@dataclass
class PublisherStats:
    """What :class:`DetectionPublisher` did: messages published, dropped because the queue
    was full (or still queued when the run ended), connections made and lost."""

    published: int = 0
    dropped: int = 0
    connects: int = 0
    failures: int = 0


class DetectionPublisher:
    """Publishes the camera's detections to a broker, whatever the broker does.

    :meth:`put` never waits: messages go into a queue of ``queue`` entries (the oldest is
    dropped, and counted, when it is full); :meth:`run` keeps ``session`` up, publishes the
    queue in order and, when the connection fails, retries after the session's backoff. A
    message whose publication failed stays at the head of the queue and goes first after
    reconnecting.

    Args:
        session: the broker session (host, account, TLS, reconnect delays).
        label: how the broker is named in the log (``host:port``).
        qos: MQTT QoS of every message (0, 1 or 2).
        queue: messages kept while the broker is away.
    """

    def __init__(self, session: MqttSession, *, label: str, qos: int = 0,
                 queue: int = 1000) -> None:
        if qos not in (0, 1, 2):
            raise ValueError(f"qos must be 0, 1 or 2, not {qos}")
        if queue < 1:
            raise ValueError(f"queue must be >= 1, not {queue}")
        self._session = session
        self.label = label
        self.qos = qos
        self._queue: deque[tuple[str, str]] = deque(maxlen=queue)
        self._wake = asyncio.Event()
        self._closing = False
        self.connected = False
        self.stats = PublisherStats()

    @property
    def pending(self) -> int:
        """Messages queued and not yet published."""
        return len(self._queue)

    def put(self, topic: str, payload: str) -> None:
        """Queue one message (never waits)."""
        if len(self._queue) == self._queue.maxlen:
            self.stats.dropped += 1
        self._queue.append((topic, payload))
        self._wake.set()

    def close(self) -> None:
        """Let :meth:`run` return once the queue is empty."""
        self._closing = True
        self._wake.set()

    async def run(self) -> None:
        """Connect, publish, reconnect; returns after :meth:`close` with an empty queue."""
        await self._session.run(self._serve, stopped=lambda: False, lost=self._lost)

    async def _serve(self, client: Any) -> bool:
        import aiomqtt

        self.connected = True
        self.stats.connects += 1
        logger.info("MQTT %s: connected, publishing detections", self.label)
        # Nothing is subscribed: the message iterator ends only with the connection
        # (MqttError), which is noticed even while nothing is sent.
        watcher = asyncio.create_task(_until_disconnected(client))
        try:
            await self._publish_queue(client, watcher)
            return True
        finally:
            self.connected = False
            watcher.cancel()
            with contextlib.suppress(asyncio.CancelledError, aiomqtt.MqttError):
                await watcher

    async def _lost(self, exc: Exception, delay: float) -> bool:
        self.connected = False
        self.stats.failures += 1
        if self._closing:
            # Nothing more will come: what is queued cannot be delivered.
            self.stats.dropped += len(self._queue)
            self._queue.clear()
            return False
        logger.warning("MQTT %s: %s; %d detections queued; retry in %.2f s",
                       self.label, exc, len(self._queue), delay)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(delay):
                while not self._closing:
                    self._wake.clear()
                    await self._wake.wait()
        return True

    async def _publish_queue(self, client: Any, watcher: asyncio.Task[None]) -> None:
        """Publish the queue until :meth:`close` empties it; raises MqttError (from a
        publication or the ``watcher``) when the connection is lost."""
        while True:
            while self._queue:
                topic, payload = self._queue[0]
                await client.publish(topic, payload, qos=self.qos)
                self._queue.popleft()
                self.stats.published += 1
            if self._closing:
                return
            self._wake.clear()
            woken = asyncio.create_task(self._wake.wait())
            try:
                await asyncio.wait({woken, watcher}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                woken.cancel()
            if watcher.done():
                watcher.result()  # the connection's MqttError


async def _until_disconnected(client: Any) -> None:
    async for _ in client.messages:
        pass


@dataclass(frozen=True)
class SimRunResult:
    steps: int
    sim_time: float
    wall_time: float
    lockstep_timeouts: int
    rejected: int
    mqtt: PublisherStats | None = field(default=None)


async def run_simulator(
    sim: Simulator,
    outputs: Sequence[SimOutput],
    *,
    duration: float,
    speed: float = 1.0,
    lockstep: bool = False,
    lockstep_timeout_s: float = 2.0,
    truth_log: str | Path | None = None,
    mqtt: DetectionPublisher | None = None,
    mqtt_topic: str = "persense/detections/{target_id}",
    mqtt_flush_s: float = 2.0,
    boot_unix_us: int = 0,
    ready: asyncio.Event | None = None,
) -> SimRunResult:
    """Run the world for ``duration`` simulated seconds over already-opened ``outputs``.

    Real time: ticks are paced so that simulated time runs ``speed`` times the wall clock.
    Lockstep: each step waits until :meth:`Simulator.lockstep_ready`, or
    ``lockstep_timeout_s`` of wall clock (logged and counted).
    MQTT: every detection is handed to ``mqtt`` on ``mqtt_topic`` (``{target_id}`` replaced
    by the target's id); at the end the publisher has ``mqtt_flush_s`` of wall clock to
    deliver what is queued.
    """
    loop = asyncio.get_running_loop()
    wake = asyncio.Event()
    for out in outputs:
        out.on_message = wake.set
    started = loop.time()
    steps_total = round(duration / sim.dt)
    async with contextlib.AsyncExitStack() as stack:
        truth_file: IO[str] | None = None
        writer: Any = None
        if truth_log is not None:
            truth_file = stack.enter_context(
                Path(truth_log).open("w", newline="", encoding="utf-8"))  # noqa: SIM115
            writer = csv.writer(truth_file)
            writer.writerow(sim.columns)
        topic = mqtt_topic.format(target_id=sim.config.target_id)
        if mqtt is not None:
            publishing = asyncio.create_task(mqtt.run(), name="mqtt")
            stack.push_async_callback(_finish_publishing, mqtt, publishing, mqtt_flush_s)
        if ready is not None:
            ready.set()

        async def flush(messages: list[Outgoing]) -> None:
            for i, msg, channel in messages:
                for out in outputs:
                    if channel is None or channel == out.channel:
                        out.send(i, msg)
            if writer is not None:
                writer.writerows(sim.truth)
                # Every step reaches the file: a killed simulator loses none, and a
                # healthcheck sees the log grow (docker/compose.yaml).
                assert truth_file is not None
                truth_file.flush()
            sim.truth.clear()
            reports, sim.reports = sim.reports, []
            if mqtt is not None:
                for r in reports:
                    mqtt.put(topic, detection_json(r, target_id=sim.config.target_id,
                                                   boot_unix_us=boot_unix_us))

        async def pause_if_due(t0: float, t1: float) -> None:
            fault = sim.faults.pause_starting(t0, t1)
            if fault is None:
                return
            for out in outputs:
                out.paused = True
            await asyncio.sleep(fault.duration)
            for out in outputs:
                out.paused = False

        paused_wall = 0.0
        while sim.stats.steps < steps_total:
            t_step = sim.t
            if lockstep:
                await pause_if_due(t_step, t_step + sim.dt)
                wake.clear()
                await flush(sim.step_begin())
                deadline = loop.time() + lockstep_timeout_s
                while not sim.lockstep_ready():
                    remaining = deadline - loop.time()
                    if remaining <= 0:
                        sim.stats.lockstep_timeouts += 1
                        logger.warning("lockstep step %d: timed out after %.1f s; advancing",
                                       sim.k, lockstep_timeout_s)
                        break
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(remaining):
                            await wake.wait()
                    wake.clear()
                await flush(sim.step_end())
                await asyncio.sleep(0)
            else:
                before = loop.time()
                await pause_if_due(t_step, t_step + 1.0 / sim.physics_hz)
                paused_wall += loop.time() - before
                await flush(sim.tick())
                due = started + paused_wall + sim.t / speed
                delay = due - loop.time()
                await asyncio.sleep(max(0.0, delay))
    return SimRunResult(
        steps=sim.stats.steps, sim_time=sim.t, wall_time=loop.time() - started,
        lockstep_timeouts=sim.stats.lockstep_timeouts,
        rejected=sum(out.rejected for out in outputs),
        mqtt=mqtt.stats if mqtt is not None else None,
    )


async def _finish_publishing(publisher: DetectionPublisher, task: asyncio.Task[None],
                             flush_s: float) -> None:
    """Give ``publisher`` ``flush_s`` seconds to deliver its queue, then stop it; what is
    left is counted as dropped."""
    publisher.close()
    try:
        async with asyncio.timeout(flush_s):
            await asyncio.shield(task)
    except TimeoutError:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        publisher.stats.dropped += publisher.pending
        if publisher.pending:
            logger.warning("MQTT %s: %d detections not delivered", publisher.label,
                           publisher.pending)
