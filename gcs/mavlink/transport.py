"""asyncio shell around :class:`~gcs.mavlink.codec.MavlinkCodec`: UDP, TCP and serial links.

In the manner of websockets' ``asyncio/connection.py``: the transports only feed bytes to
the codec and write the bytes it returns. This module is also where clocks are read: the
wall clock (signing timestamps, telemetry log) through the ``clock`` argument, and the
event loop's monotonic clock for command retries and peer expiry.

Serial ports are driven with ``termios`` and ``loop.add_reader`` / ``add_writer`` on a
non-blocking file descriptor; no serial library is needed.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import fcntl
import logging
import os
import random
import socket
import termios
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Protocol, TypeAlias, cast

from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.backoff import Backoff
from gcs.mavlink.codec import DEFAULT_COMPONENT_ID, DEFAULT_SYSTEM_ID, CodecStats, MavlinkCodec
from gcs.mavlink.commands import (
    CommandAck,
    CommandKey,
    Expired,
    PendingCommands,
    Resend,
    RetryPolicy,
    Wait,
    command_params,
)
from gcs.mavlink.errors import CommandFailed, CommandTimeout, LinkClosed
from gcs.mavlink.events import Direction, Event, MessageReceived, PacketRejected
from gcs.mavlink.signing import SigningConfig, SigningState
from gcs.mavlink.urls import (
    LinkUrl,
    SerialUrl,
    TcpInUrl,
    TcpUrl,
    UdpInUrl,
    UdpOutUrl,
    parse_link_url,
)

__all__ = [
    "Clock",
    "LinkStats",
    "MavlinkLink",
    "PacketHook",
    "wall_clock_us",
]

logger = logging.getLogger(__name__)

PacketHook: TypeAlias = Callable[[Direction, bytes, int], None]
"""``on_packet(direction, raw, t_us)``: every frame delivered or sent, with its wall time."""
Clock: TypeAlias = Callable[[], int]
"""A wall clock in Unix microseconds."""

_ACCEPTED = int(dialect.MAV_RESULT_ACCEPTED)
_READ_SIZE = 4096
_CONNECT_TIMEOUT_S = 10.0
_WRITE_HIGH_WATER = 256 * 1024
"""Bytes queued for a TCP or serial peer beyond which new packets are dropped, not queued:
telemetry and commands are worthless once they are that late."""


def wall_clock_us() -> int:
    """Unix time in microseconds."""
    return time.time_ns() // 1_000


@dataclass(frozen=True, slots=True)
class LinkStats:
    """Counters of a link.

    Attributes:
        codec: the codec's counters (received, rejected by reason, sent).
        tx_dropped: packets not sent: no peer yet, disconnected, or the peer is not reading.
        events_dropped: events discarded, oldest first, because nobody consumed them.
        connections: TCP/serial connections established (reconnects included).
        hook_errors: exceptions raised by the ``on_packet`` hook (logged, not raised).
        send_errors: errors the socket reported for datagrams sent (ECONNREFUSED: nobody
            listens at a udpout address); the datagrams keep going.
    """

    codec: CodecStats
    tx_dropped: int
    events_dropped: int
    connections: int
    hook_errors: int
    send_errors: int = 0


class _Port(Protocol):
    def ready(self, target_system: int) -> bool: ...

    def write(self, frame: bytes, target_system: int) -> bool: ...

    def close(self) -> None: ...


# -- UDP ----------------------------------------------------------------------------------


UDP_RECEIVE_BUFFER = 4 * 1024 * 1024
"""SO_RCVBUF asked for on UDP sockets, bytes (the kernel caps it at net.core.rmem_max): a
burst of telemetry from many vehicles waits there while the event loop plans a step."""


def _grow_receive_buffer(transport: asyncio.BaseTransport) -> None:
    sock = transport.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER)


def _backlogged(transport: asyncio.DatagramTransport) -> bool:
    """True when the datagrams waiting for the socket exceed the high-water mark (asyncio
    queues them without bound when the kernel's send buffer is full)."""
    # The selector and proactor datagram transports have it; the DatagramTransport ABC not.
    size = getattr(transport, "get_write_buffer_size", None)
    return callable(size) and int(size()) > _WRITE_HIGH_WATER


class _UdpInPort(asyncio.DatagramProtocol):
    """udpin: reply to each peer at the address it last sent from.

    A packet addressed to a system (``target_system`` != 0) goes to the address that system
    was last heard from; everything else goes to every peer heard within ``peer_timeout_s``
    (at least the most recent one). Only accepted packets register a peer, so unsigned or
    forged traffic cannot divert replies.
    """

    def __init__(self, link: MavlinkLink, peer_timeout_s: float) -> None:
        self._link = link
        self._peer_timeout_s = peer_timeout_s
        self.transport: asyncio.DatagramTransport | None = None
        self._peers: dict[Any, float] = {}  # address -> loop time last heard
        self._systems: dict[int, Any] = {}  # system id -> address

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # Selector datagram transports do not subclass DatagramTransport, they implement it.
        self.transport = cast(asyncio.DatagramTransport, transport)
        _grow_receive_buffer(transport)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        sources = self._link._feed(data, datagram=True)
        if sources:
            self._peers.pop(addr, None)
            self._peers[addr] = self._link._loop.time()  # re-inserted: newest last
            for system_id in sources:
                self._systems[system_id] = addr
            self._link._set_ready(True)

    def error_received(self, exc: Exception) -> None:
        self._link._send_errors += 1
        logger.debug("%s: %s", self._link.url, exc)

    def destinations(self, target_system: int) -> list[Any]:
        now = self._link._loop.time()
        stale = [a for a, t in self._peers.items() if now - t > self._peer_timeout_s]
        for address in stale[: len(self._peers) - 1]:  # keep at least the newest peer
            del self._peers[address]
        self._systems = {s: a for s, a in self._systems.items() if a in self._peers}
        if target_system and target_system in self._systems:
            return [self._systems[target_system]]
        return list(self._peers)

    def ready(self, target_system: int) -> bool:
        return bool(self._peers)

    def write(self, frame: bytes, target_system: int) -> bool:
        destinations = self.destinations(target_system)
        if self.transport is None or not destinations or _backlogged(self.transport):
            return False
        for address in destinations:
            self.transport.sendto(frame, address)
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


class _UdpOutPort(asyncio.DatagramProtocol):
    """udpout: a UDP socket connected to one remote address."""

    def __init__(self, link: MavlinkLink) -> None:
        self._link = link
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # Selector datagram transports do not subclass DatagramTransport, they implement it.
        self.transport = cast(asyncio.DatagramTransport, transport)
        _grow_receive_buffer(transport)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self._link._feed(data, datagram=True)

    def error_received(self, exc: Exception) -> None:
        # ECONNREFUSED: nobody listens at the remote port (yet); datagrams keep going.
        self._link._send_errors += 1
        logger.debug("%s: %s", self._link.url, exc)

    def ready(self, target_system: int) -> bool:
        return self.transport is not None

    def write(self, frame: bytes, target_system: int) -> bool:
        if self.transport is None or _backlogged(self.transport):
            return False
        self.transport.sendto(frame)
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


# -- byte streams: TCP and serial ---------------------------------------------------------


class _Stream(Protocol):
    closed: asyncio.Future[None]
    delivered: bool

    def write(self, frame: bytes) -> bool: ...

    def close(self) -> None: ...


class _TcpStream(asyncio.Protocol):
    """One TCP connection; attaches itself to the link when made."""

    def __init__(self, link: MavlinkLink) -> None:
        self._link = link
        self.transport: asyncio.Transport | None = None
        self.closed: asyncio.Future[None] = link._loop.create_future()
        self.delivered = False

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self._link._attach_stream(self)

    def data_received(self, data: bytes) -> None:
        if self._link._feed(data, datagram=False, stream=self):
            self.delivered = True

    def connection_lost(self, exc: Exception | None) -> None:
        if exc is not None:
            logger.info("%s: connection lost: %s", self._link.url, exc)
        self._link._detach_stream(self)
        if not self.closed.done():
            self.closed.set_result(None)

    def write(self, frame: bytes) -> bool:
        transport = self.transport
        if transport is None or transport.is_closing():
            return False
        if transport.get_write_buffer_size() > _WRITE_HIGH_WATER:
            return False
        transport.write(frame)
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


def _configure_serial(fd: int, baud: int) -> None:
    """Raw 8N1, no flow control, at ``baud`` (what cfmakeraw does, plus CLOCAL/CREAD)."""
    speed = getattr(termios, f"B{baud}")
    iflag, oflag, cflag, lflag, _, _, cc = termios.tcgetattr(fd)
    iflag &= ~(
        termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP | termios.INLCR
        | termios.IGNCR | termios.ICRNL | termios.IXON | termios.IXOFF | termios.IXANY
    )  # fmt: skip
    oflag &= ~termios.OPOST
    lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | termios.CRTSCTS)
    cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
    cc[termios.VMIN] = 0
    cc[termios.VTIME] = 0
    termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])


class _SerialStream:
    """A serial device on a non-blocking fd, read with add_reader, written with add_writer."""

    def __init__(self, link: MavlinkLink, url: SerialUrl) -> None:
        self._link = link
        self._loop = link._loop
        self.closed: asyncio.Future[None] = self._loop.create_future()
        self.delivered = False
        self._out = bytearray()
        fd = os.open(url.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            fcntl.ioctl(fd, termios.TIOCEXCL)  # one process per radio
            _configure_serial(fd, url.baud)
        except termios.error as exc:  # not a terminal: report it like other open failures
            os.close(fd)
            raise OSError(errno.ENOTTY, f"{url.device}: cannot configure: {exc}") from exc
        except BaseException:
            os.close(fd)
            raise
        self._fd: int | None = fd
        self._loop.add_reader(fd, self._readable)
        link._attach_stream(self)

    def _readable(self) -> None:
        if self._fd is None:
            return
        try:
            data = os.read(self._fd, _READ_SIZE)
        except BlockingIOError:
            return
        except OSError as exc:  # EIO: device unplugged, pty master closed
            self._lose(exc)
            return
        if not data:
            self._lose(None)
            return
        if self._link._feed(data, datagram=False, stream=self):
            self.delivered = True

    def _writable(self) -> None:
        if self._fd is None:
            return
        try:
            written = os.write(self._fd, self._out)
        except BlockingIOError:
            return
        except OSError as exc:
            self._lose(exc)
            return
        del self._out[:written]
        if not self._out:
            self._loop.remove_writer(self._fd)

    def write(self, frame: bytes) -> bool:
        if self._fd is None or len(self._out) + len(frame) > _WRITE_HIGH_WATER:
            return False
        if self._out:
            self._out.extend(frame)
            return True
        try:
            written = os.write(self._fd, frame)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            self._lose(exc)
            return False
        if written < len(frame):
            self._out.extend(frame[written:])
            self._loop.add_writer(self._fd, self._writable)
        return True

    def _lose(self, exc: OSError | None) -> None:
        if exc is not None and exc.errno != errno.EIO:
            logger.info("%s: serial error: %s", self._link.url, exc)
        self.close()

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            self._loop.remove_reader(fd)
            self._loop.remove_writer(fd)
            os.close(fd)
            self._link._detach_stream(self)
        if not self.closed.done():
            self.closed.set_result(None)


class _StreamPort:
    """The link's port over byte streams: one for tcp/serial, the clients of a tcpin server.

    As on udpin, a packet addressed to a system goes to the stream that system was last
    heard on, anything else to every stream; only accepted packets teach the routes.
    """

    def __init__(self, max_streams: int) -> None:
        self.max_streams = max_streams
        self.streams: dict[_Stream, None] = {}  # insertion-ordered set
        self._systems: dict[int, _Stream] = {}

    def heard(self, stream: _Stream, sources: list[int]) -> None:
        for system_id in sources:
            self._systems[system_id] = stream

    def remove(self, stream: _Stream) -> None:
        self.streams.pop(stream, None)
        self._systems = {s: st for s, st in self._systems.items() if st is not stream}

    def ready(self, target_system: int) -> bool:
        return bool(self.streams)

    def write(self, frame: bytes, target_system: int) -> bool:
        routed = self._systems.get(target_system) if target_system else None
        destinations = [routed] if routed is not None else list(self.streams)
        sent = False
        for stream in destinations:
            sent = stream.write(frame) or sent
        return sent

    def close(self) -> None:
        for stream in list(self.streams):
            stream.close()


# -- the link -----------------------------------------------------------------------------

_CLOSED = object()


class MavlinkLink:
    """A MAVLink link: one URL, one codec, events in, messages out.

    Use as ``async with MavlinkLink("udpin:0.0.0.0:14550") as link:``. Receiving runs in the
    transport's callbacks; TCP-client and serial links keep a reconnect task in the link's
    TaskGroup. Packets sent while there is nobody to send to are dropped and counted. A
    tcpin link serves several clients at once, each with its own framing; all share one
    signing state, so a packet replayed on another connection is still a replay. Links
    given the same ``signing_state`` share it in the same way.

    Args:
        url: a link URL (see :mod:`gcs.mavlink.urls`), parsed or not.
        system_id: our MAVLink system id.
        component_id: our MAVLink component id.
        signing: signing key and rules, None for an unsigned link.
        signing_state: the process's replay table and outgoing signing clock, shared by
            all its links (None: this link's own), so that a frame accepted on one link is
            refused on every other.
        on_packet: called with (direction, raw frame, wall time µs) for every frame
            delivered or sent, e.g. ``TlogWriter.on_packet``. Its exceptions are logged.
        clock: the wall clock, Unix µs (a simulator passes its own).
        backoff: reconnect delays for TCP-client and serial links.
        rng: jitter source for ``backoff``; default a fresh ``random.Random()``.
        peer_timeout_s: udpin: a peer silent this long stops receiving broadcasts.
        max_tcp_clients: tcpin: connections served at once; further ones are closed.
        max_queued_events: events kept for :meth:`recv`; beyond that the oldest is dropped.
        command_policy: default retry policy of :meth:`command_long` / :meth:`command_int`.

    Raises:
        LinkUrlError: ``url`` is malformed (at construction).
        OSError: a UDP socket or TCP server cannot bind (on enter).
    """

    def __init__(
        self,
        url: LinkUrl | str,
        *,
        system_id: int = DEFAULT_SYSTEM_ID,
        component_id: int = DEFAULT_COMPONENT_ID,
        signing: SigningConfig | None = None,
        signing_state: SigningState | None = None,
        on_packet: PacketHook | None = None,
        clock: Clock = wall_clock_us,
        backoff: Backoff | None = None,
        rng: random.Random | None = None,
        peer_timeout_s: float = 30.0,
        max_tcp_clients: int = 8,
        max_queued_events: int = 10_000,
        command_policy: RetryPolicy | None = None,
    ) -> None:
        self._url = parse_link_url(url) if isinstance(url, str) else url
        self._codec = MavlinkCodec(system_id=system_id, component_id=component_id,
                                   signing=signing, signing_state=signing_state)
        self._on_packet = on_packet
        self._clock = clock
        self._backoff = backoff if backoff is not None else Backoff()
        self._rng = rng if rng is not None else random.Random()
        self._peer_timeout_s = peer_timeout_s
        self._max_tcp_clients = max_tcp_clients
        self._queue: asyncio.Queue[Event | object] = asyncio.Queue(maxsize=max_queued_events)
        self._command_policy = command_policy if command_policy is not None else RetryPolicy()
        self._commands = PendingCommands(system_id=system_id, component_id=component_id)
        self._waiters: dict[CommandKey, asyncio.Future[CommandAck]] = {}
        self._port: _Port | None = None
        self._streams: _StreamPort | None = None
        self._server: asyncio.Server | None = None
        self._task_group: asyncio.TaskGroup | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._ready = asyncio.Event()
        self._open = False
        self._tx_dropped = 0
        self._events_dropped = 0
        self._connections = 0
        self._hook_errors = 0
        self._send_errors = 0

    # -- properties --

    @property
    def url(self) -> LinkUrl:
        return self._url

    @property
    def codec(self) -> MavlinkCodec:
        return self._codec

    @property
    def stats(self) -> LinkStats:
        return LinkStats(
            codec=self._codec.stats,
            tx_dropped=self._tx_dropped,
            events_dropped=self._events_dropped,
            connections=self._connections,
            hook_errors=self._hook_errors,
            send_errors=self._send_errors,
        )

    @property
    def local_address(self) -> Any:
        """The bound socket address (host, port, ...), None for serial or unconnected TCP."""
        match self._port:
            case _UdpInPort() | _UdpOutPort() as port if port.transport is not None:
                return port.transport.get_extra_info("sockname")
        if self._server is not None and self._server.sockets:
            return self._server.sockets[0].getsockname()
        streams = list(self._streams.streams) if self._streams is not None else []
        if streams and isinstance(streams[0], _TcpStream) and streams[0].transport is not None:
            return streams[0].transport.get_extra_info("sockname")
        return None

    @property
    def ready(self) -> bool:
        """True when a send would reach someone (a peer heard, a connection up)."""
        return self._ready.is_set()

    @property
    def _loop(self) -> asyncio.AbstractEventLoop:
        return asyncio.get_running_loop()

    def _monotonic_us(self) -> int:
        return int(self._loop.time() * 1_000_000)

    # -- lifecycle --

    async def __aenter__(self) -> MavlinkLink:
        if self._open:
            raise RuntimeError("MavlinkLink is already open")
        loop = self._loop
        task_group = asyncio.TaskGroup()
        await task_group.__aenter__()
        self._task_group = task_group
        try:
            match self._url:
                case UdpInUrl(host=host, port=port):
                    _, udp_in = await loop.create_datagram_endpoint(
                        lambda: _UdpInPort(self, self._peer_timeout_s), local_addr=(host, port)
                    )
                    self._port = udp_in
                case UdpOutUrl(host=host, port=port):
                    _, udp_out = await loop.create_datagram_endpoint(
                        lambda: _UdpOutPort(self), remote_addr=(host, port)
                    )
                    self._port = udp_out
                    self._set_ready(True)
                case TcpInUrl(host=host, port=port):
                    self._port = self._streams = _StreamPort(self._max_tcp_clients)
                    self._server = await loop.create_server(lambda: _TcpStream(self), host, port)
                case TcpUrl(host=host, port=port):
                    self._port = self._streams = _StreamPort(1)
                    self._start_task(self._keep_connected(self._tcp_connector(host, port)), "tcp")
                case SerialUrl() as serial:
                    self._port = self._streams = _StreamPort(1)
                    self._start_task(self._keep_connected(self._serial_connector(serial)), "serial")
        except BaseException:
            await self._shutdown()
            raise
        self._open = True
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self._shutdown()

    async def _shutdown(self) -> None:
        self._open = False
        self._set_ready(False)
        if self._server is not None:
            self._server.close()
        if self._port is not None:
            self._port.close()
        for task in self._tasks:
            task.cancel()
        try:
            if self._task_group is not None:
                # The body's own exception is not the TaskGroup's business: passing it on
                # would wrap it in an ExceptionGroup. Only a failed background task raises.
                await self._task_group.__aexit__(None, None, None)
        finally:
            self._task_group = None
            self._tasks.clear()
            if self._server is not None:
                await self._server.wait_closed()
                self._server = None
            for future in self._waiters.values():
                if not future.done():
                    future.set_exception(LinkClosed(f"{self._url} closed"))
            self._enqueue(_CLOSED)

    def _start_task(self, coro: Coroutine[Any, Any, None], what: str) -> None:
        assert self._task_group is not None
        task = self._task_group.create_task(coro, name=f"mavlink {what} {self._url}")
        self._tasks.append(task)

    def _tcp_connector(self, host: str, port: int) -> Callable[[], Awaitable[_Stream]]:
        async def connect() -> _Stream:
            async with asyncio.timeout(_CONNECT_TIMEOUT_S):  # TimeoutError is an OSError
                _, stream = await self._loop.create_connection(
                    lambda: _TcpStream(self), host, port
                )
            return stream

        return connect

    def _serial_connector(self, url: SerialUrl) -> Callable[[], Awaitable[_Stream]]:
        async def connect() -> _Stream:
            return _SerialStream(self, url)

        return connect

    async def _keep_connected(self, connect: Callable[[], Awaitable[_Stream]]) -> None:
        """Connect, wait for the connection to end, back off, repeat (until cancelled).

        The backoff restarts from its first delay after a connection that delivered at
        least one message, so a server that accepts and drops at once is not hammered.
        """
        attempt = 0
        while True:
            try:
                stream = await connect()
            except OSError as exc:
                delay = self._backoff.delay(attempt, self._rng)
                attempt += 1
                logger.info("%s: cannot connect (%s); retry in %.2f s", self._url, exc, delay)
                await asyncio.sleep(delay)
                continue
            await stream.closed
            if stream.delivered:
                attempt = 0
            delay = self._backoff.delay(attempt, self._rng)
            attempt += 1
            logger.info("%s: disconnected; reconnect in %.2f s", self._url, delay)
            await asyncio.sleep(delay)

    def _attach_stream(self, stream: _Stream) -> None:
        assert self._streams is not None
        if len(self._streams.streams) >= self._streams.max_streams:
            limit = self._streams.max_streams
            logger.warning("%s: refusing a connection beyond %d", self._url, limit)
            stream.close()
            return
        self._streams.streams[stream] = None
        self._connections += 1
        self._set_ready(True)

    def _detach_stream(self, stream: _Stream) -> None:
        if self._streams is None or stream not in self._streams.streams:
            return
        self._streams.remove(stream)
        self._set_ready(bool(self._streams.streams))
        self._codec.receive_eof(stream=stream)
        self._drain()

    def _set_ready(self, ready: bool) -> None:
        if ready:
            self._ready.set()
        else:
            self._ready.clear()

    async def wait_ready(self) -> None:
        """Wait until a send would reach someone (see :attr:`ready`)."""
        await self._ready.wait()

    # -- receiving --

    def _feed(self, data: bytes, *, datagram: bool, stream: _Stream | None = None) -> list[int]:
        """Give received bytes to the codec; returns the source systems of accepted frames."""
        if stream is not None and (self._streams is None or stream not in self._streams.streams):
            return []  # a refused or closed connection's last bytes
        now = self._clock()
        if datagram:
            self._codec.receive_datagram(data, now_us=now)
        else:
            self._codec.receive_data(data, now_us=now, stream=stream)
        sources = self._drain(now)
        if stream is not None and sources and self._streams is not None:
            self._streams.heard(stream, sources)
        return sources

    def _drain(self, now_us: int | None = None) -> list[int]:
        sources: list[int] = []
        for event in self._codec.events_received():
            match event:
                case MessageReceived(msg=msg, raw=raw):
                    sources.append(msg.get_srcSystem())
                    self._call_hook(Direction.RX, raw, self._clock() if now_us is None else now_us)
                    if msg.get_type() == "COMMAND_ACK":
                        self._on_command_ack(msg)
                case PacketRejected(reason=reason, detail=detail):
                    logger.debug("%s: rejected %s: %s", self._url, reason, detail)
            self._enqueue(event)
        return sources

    def _enqueue(self, item: Event | object) -> None:
        if self._queue.full():
            self._queue.get_nowait()
            self._events_dropped += 1
        self._queue.put_nowait(item)

    def _call_hook(self, direction: Direction, raw: bytes, t_us: int) -> None:
        if self._on_packet is None:
            return
        try:
            self._on_packet(direction, raw, t_us)
        except Exception:
            self._hook_errors += 1
            if self._hook_errors == 1:
                logger.exception("%s: on_packet hook failed (further failures counted)", self._url)

    async def recv(self) -> Event:
        """The next event (message or rejection), in arrival order.

        Raises:
            LinkClosed: the link is closed and every event before the close was returned.
        """
        item = await self._queue.get()
        if item is _CLOSED:
            self._queue.put_nowait(_CLOSED)  # wake every other receiver too
            raise LinkClosed(f"{self._url} closed")
        assert isinstance(item, MessageReceived | PacketRejected)
        return item

    def __aiter__(self) -> AsyncIterator[Event]:
        return self._events()

    async def _events(self) -> AsyncIterator[Event]:
        while True:
            try:
                yield await self.recv()
            except LinkClosed:
                return

    # -- sending --

    def send(self, msg: Any) -> None:
        """Encode and send ``msg`` now; never blocks.

        A message with a non-zero ``target_system`` goes, on a udpin link, to the address
        that system was heard from; anything else to every peer. Dropped (and counted in
        :attr:`LinkStats.tx_dropped`) when nobody can receive it.

        Raises:
            LinkClosed: the link is not open.
            EncodeError: ``msg`` cannot be packed.
        """
        if not self._open or self._port is None:
            raise LinkClosed(f"{self._url} is not open")
        target_system = int(getattr(msg, "target_system", 0) or 0)
        if not self._port.ready(target_system):
            self._tx_dropped += 1
            return
        now = self._clock()
        frame = self._codec.encode(msg, now_us=now)
        try:
            sent = self._port.write(frame, target_system)
        except OSError as exc:
            logger.debug("%s: send failed: %s", self._url, exc)
            sent = False
        if sent:
            self._call_hook(Direction.TX, frame, now)
        else:
            self._tx_dropped += 1

    def send_frame(self, frame: bytes, *, target_system: int = 0) -> bool:
        """Send a frame another system encoded, byte for byte (MAVLink routing: a forwarded
        message is not re-packed, so its sequence number and MAVLink 2 signature stay
        valid); never blocks.

        ``target_system`` routes it as :meth:`send` routes a message. The ``on_packet`` hook
        is not called: the frame was recorded where it was received.

        Returns:
            True if it went to at least one peer; False (counted in
            :attr:`LinkStats.tx_dropped`) when nobody can receive it.

        Raises:
            LinkClosed: the link is not open.
        """
        if not self._open or self._port is None:
            raise LinkClosed(f"{self._url} is not open")
        sent = False
        if self._port.ready(target_system):
            try:
                sent = self._port.write(frame, target_system)
            except OSError as exc:
                logger.debug("%s: send failed: %s", self._url, exc)
        if not sent:
            self._tx_dropped += 1
        return sent

    # -- commands --

    def _on_command_ack(self, msg: Any) -> None:
        ack = self._commands.on_ack(msg, now_us=self._monotonic_us())
        if ack is None:
            logger.debug("%s: COMMAND_ACK nobody waits for: %s", self._url, msg)
            return
        future = self._waiters.get(ack.key)
        if ack.final and future is not None and not future.done():
            future.set_result(ack)

    async def command_long(
        self,
        target_system: int,
        target_component: int,
        command: int,
        params: Sequence[float] = (),
        *,
        policy: RetryPolicy | None = None,
    ) -> CommandAck:
        """Send COMMAND_LONG and wait for its final COMMAND_ACK, resending as needed.

        Args:
            target_system: the vehicle's system id.
            target_component: its component id (0 = every component).
            command: a MAV_CMD value.
            params: param1..param7 (missing ones are 0).
            policy: retry policy; default the link's ``command_policy``.

        Returns:
            The MAV_RESULT_ACCEPTED acknowledgement.

        Raises:
            CommandFailed: the ACK carried another MAV_RESULT.
            CommandTimeout: no final ACK after every attempt.
            CommandInFlight: the same command to the same component is already pending.
            LinkClosed: the link closed while waiting.
        """
        values = command_params(params, 7)

        def build(confirmation: int) -> Any:
            return dialect.MAVLink_command_long_message(
                target_system, target_component, command, confirmation, *values
            )

        key = CommandKey(target_system, target_component, command)
        return await self._run_command(key, build, policy)

    async def command_int(
        self,
        target_system: int,
        target_component: int,
        command: int,
        *,
        frame: int,
        params: Sequence[float] = (),
        x: int = 0,
        y: int = 0,
        z: float = 0.0,
        policy: RetryPolicy | None = None,
    ) -> CommandAck:
        """Send COMMAND_INT (positions as ``x``/``y`` in degE7) and wait for its ACK.

        COMMAND_INT has no confirmation field: retries are identical copies. Arguments,
        return value and errors as :meth:`command_long`; ``frame`` is a MAV_FRAME and
        ``params`` are param1..param4.
        """
        values = command_params(params, 4)

        def build(confirmation: int) -> Any:
            return dialect.MAVLink_command_int_message(
                target_system, target_component, frame, command, 0, 0, *values, x, y, z
            )

        key = CommandKey(target_system, target_component, command)
        return await self._run_command(key, build, policy)

    async def _run_command(
        self, key: CommandKey, build: Callable[[int], Any], policy: RetryPolicy | None
    ) -> CommandAck:
        self._commands.start(
            key, now_us=self._monotonic_us(), policy=policy or self._command_policy
        )
        future: asyncio.Future[CommandAck] = self._loop.create_future()
        self._waiters[key] = future
        try:
            self.send(build(0))
            while True:
                match self._commands.poll(key, now_us=self._monotonic_us()):
                    case Wait(deadline_us=deadline_us):
                        remaining_s = max(0.0, (deadline_us - self._monotonic_us()) / 1e6)
                        with contextlib.suppress(TimeoutError):
                            async with asyncio.timeout(remaining_s):
                                ack = await asyncio.shield(future)
                            return _accepted_or_raise(ack)
                    case Resend(confirmation=confirmation):
                        self.send(build(confirmation))
                    case Expired(attempts=attempts):
                        raise CommandTimeout(
                            key.command,
                            target_system=key.target_system,
                            target_component=key.target_component,
                            attempts=attempts,
                        )
        finally:
            self._commands.finish(key)
            del self._waiters[key]


def _accepted_or_raise(ack: CommandAck) -> CommandAck:
    if ack.result != _ACCEPTED:
        raise CommandFailed(
            ack.key.command,
            ack.result,
            target_system=ack.key.target_system,
            target_component=ack.key.target_component,
            result_param2=ack.result_param2,
        )
    return ack
