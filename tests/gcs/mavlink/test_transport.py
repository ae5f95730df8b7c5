"""MavlinkLink over real loopback UDP and TCP sockets and a real pseudo-terminal.

Every test runs under asyncio.timeout; none asserts how long anything took.
"""

from __future__ import annotations

import asyncio
import os
import random
import socket
import termios
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any, TypeVar

import pytest
from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.backoff import Backoff
from gcs.mavlink.codec import MavlinkCodec
from gcs.mavlink.commands import RetryPolicy
from gcs.mavlink.errors import CommandFailed, CommandTimeout, LinkClosed
from gcs.mavlink.events import Direction, Event, MessageReceived, PacketRejected, RejectReason
from gcs.mavlink.signing import SigningConfig, key_from_passphrase
from gcs.mavlink.transport import MavlinkLink, wall_clock_us

from .helpers import NOW_US, heartbeat

T = TypeVar("T")
TIMEOUT_S = 5.0
FAST_BACKOFF = Backoff(initial_s=0.01, max_s=0.05)
FAST_COMMANDS = RetryPolicy(timeout_us=50_000, attempts=3)
KEY = key_from_passphrase("transport")
ARM = int(dialect.MAV_CMD_COMPONENT_ARM_DISARM)


def run(coro: Coroutine[Any, Any, T]) -> T:
    async def bounded() -> T:
        async with asyncio.timeout(TIMEOUT_S):
            return await coro

    return asyncio.run(bounded())


def gcs_link(url: str = "udpin:127.0.0.1:0", **options: Any) -> MavlinkLink:
    return MavlinkLink(url, backoff=FAST_BACKOFF, command_policy=FAST_COMMANDS, **options)


def vehicle_link(url: str, system_id: int = 1, **options: Any) -> MavlinkLink:
    return MavlinkLink(url, system_id=system_id, component_id=1, backoff=FAST_BACKOFF, **options)


async def next_message(link: MavlinkLink, kind: str | None = None) -> Any:
    """The next delivered message (of type ``kind``), skipping rejections and other types."""
    while True:
        event = await link.recv()
        if isinstance(event, MessageReceived) and kind in (None, event.msg.get_type()):
            return event.msg


async def next_rejection(link: MavlinkLink) -> PacketRejected:
    while True:
        event = await link.recv()
        if isinstance(event, PacketRejected):
            return event


def port_of(link: MavlinkLink) -> int:
    return int(link.local_address[1])


async def until(condition: Callable[[], bool]) -> None:
    while not condition():
        await asyncio.sleep(0.005)


# -- UDP ----------------------------------------------------------------------------------


def test_udpin_replies_to_the_peer_it_heard_and_hooks_see_both_directions() -> None:
    recorded: list[tuple[Direction, bytes, int]] = []

    async def scenario() -> None:
        async with gcs_link(on_packet=lambda d, raw, t: recorded.append((d, raw, t))) as gcs:
            assert not gcs.ready
            url = f"udpout:127.0.0.1:{port_of(gcs)}"
            async with vehicle_link(url) as vehicle:
                vehicle.send(heartbeat(custom_mode=5))
                msg = await next_message(gcs)
                assert (msg.get_type(), msg.custom_mode, msg.get_srcSystem()) == ("HEARTBEAT", 5, 1)
                assert gcs.ready
                gcs.send(heartbeat(custom_mode=6))
                reply = await next_message(vehicle)
                assert (reply.custom_mode, reply.get_srcSystem()) == (6, 255)

    run(scenario())
    assert [d for d, _, _ in recorded] == [Direction.RX, Direction.TX]
    assert recorded[0][1][5] == 1 and recorded[1][1][5] == 255  # source system bytes
    assert all(t > NOW_US for _, _, t in recorded)  # the wall clock, read by the shell


def test_udpin_drops_what_it_cannot_address_yet() -> None:
    async def scenario() -> None:
        async with gcs_link() as gcs:
            gcs.send(heartbeat())
            assert gcs.stats.tx_dropped == 1
            assert gcs.stats.codec.packets_sent == 0

    run(scenario())


def test_udpin_routes_targeted_messages_to_their_system_and_broadcasts_the_rest() -> None:
    async def scenario() -> None:
        async with gcs_link() as gcs:
            url = f"udpout:127.0.0.1:{port_of(gcs)}"
            async with vehicle_link(url, 1) as one, vehicle_link(url, 2) as two:
                one.send(heartbeat())
                two.send(heartbeat())
                heard = {(await next_message(gcs)).get_srcSystem() for _ in range(2)}
                assert heard == {1, 2}

                gcs.send(dialect.MAVLink_command_long_message(2, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
                gcs.send(heartbeat(custom_mode=9))  # target-less: everyone

                assert (await next_message(two)).get_type() == "COMMAND_LONG"
                assert (await next_message(two)).get_type() == "HEARTBEAT"
                # System 1 never saw the command: its first message is the broadcast.
                first = await next_message(one)
                assert (first.get_type(), first.custom_mode) == ("HEARTBEAT", 9)

    run(scenario())


def test_signed_udp_link_accepts_its_key_and_reports_others() -> None:
    async def scenario() -> None:
        async with gcs_link(signing=SigningConfig(KEY)) as gcs:
            url = f"udpout:127.0.0.1:{port_of(gcs)}"
            signer = vehicle_link(url, 1, signing=SigningConfig(KEY))
            stranger = vehicle_link(url, 2, signing=SigningConfig(key_from_passphrase("x")))
            async with signer, stranger:
                stranger.send(heartbeat())
                rejected = await next_rejection(gcs)
                assert rejected.reason is RejectReason.BAD_SIGNATURE
                signer.send(heartbeat())
                event = await gcs.recv()
                assert isinstance(event, MessageReceived)
                assert event.signed and event.msg.get_srcSystem() == 1
                # The stranger was never accepted, so it is not a peer: replies go to 1 only.
                gcs.send(heartbeat(custom_mode=3))
                assert (await next_message(signer)).custom_mode == 3
            assert gcs.stats.codec.rejected == {RejectReason.BAD_SIGNATURE: 1}

    run(scenario())


# -- TCP ----------------------------------------------------------------------------------


def test_tcp_client_and_tcpin_server_exchange_both_ways() -> None:
    async def scenario() -> None:
        async with (
            vehicle_link("tcpin:127.0.0.1:0") as vehicle,
            gcs_link(f"tcp:127.0.0.1:{port_of(vehicle)}") as gcs,
        ):
            await gcs.wait_ready()
            await vehicle.wait_ready()
            gcs.send(heartbeat(custom_mode=1))
            assert (await next_message(vehicle)).custom_mode == 1
            vehicle.send(heartbeat(custom_mode=2))
            assert (await next_message(gcs)).custom_mode == 2

    run(scenario())


def test_tcp_client_reconnects_after_the_server_drops_it() -> None:
    codec = MavlinkCodec(system_id=1, component_id=1)
    connections: list[asyncio.StreamWriter] = []

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        connections.append(writer)
        writer.write(codec.encode(heartbeat(custom_mode=len(connections)), now_us=NOW_US))
        await writer.drain()
        if len(connections) == 1:
            writer.close()  # the first connection is dropped at once

    async def scenario() -> None:
        server = await asyncio.start_server(serve, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        async with server, gcs_link(f"tcp:127.0.0.1:{port}") as gcs:
            assert (await next_message(gcs)).custom_mode == 1
            assert (await next_message(gcs)).custom_mode == 2
            assert gcs.stats.connections == 2
            for writer in connections:
                writer.close()

    run(scenario())


def test_tcp_client_waits_for_a_server_that_starts_late() -> None:
    async def scenario() -> None:
        with socket.socket() as probe:  # find a free port, then leave it closed for a while
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        async with gcs_link(f"tcp:127.0.0.1:{port}") as gcs:
            await asyncio.sleep(0.05)  # a few refused attempts
            assert not gcs.ready
            async with vehicle_link(f"tcpin:127.0.0.1:{port}") as vehicle:
                await gcs.wait_ready()
                await vehicle.wait_ready()
                vehicle.send(heartbeat(custom_mode=4))
                assert (await next_message(gcs)).custom_mode == 4

    run(scenario())


def test_tcpin_serves_several_clients_and_routes_by_system() -> None:
    async def scenario() -> None:
        async with vehicle_link("tcpin:127.0.0.1:0") as vehicle:
            url = f"tcp:127.0.0.1:{port_of(vehicle)}"
            async with gcs_link(url, system_id=254) as a, gcs_link(url, system_id=253) as b:
                await a.wait_ready()
                await b.wait_ready()
                a.send(heartbeat(custom_mode=1))
                b.send(heartbeat(custom_mode=2))
                heard = {(await next_message(vehicle)).get_srcSystem() for _ in range(2)}
                assert heard == {253, 254}
                assert vehicle.stats.connections == 2

                ack = dialect.MAVLink_command_ack_message(ARM, 0, 0, 0, 253, 190)
                vehicle.send(ack)  # addressed to system 253 only
                vehicle.send(heartbeat(custom_mode=7))  # to everyone
                assert (await next_message(b)).get_type() == "COMMAND_ACK"
                first = await next_message(a)
                assert (first.get_type(), first.custom_mode) == ("HEARTBEAT", 7)

    run(scenario())


def test_tcpin_replay_on_another_connection_is_still_a_replay() -> None:
    frame = MavlinkCodec(system_id=1, component_id=1, signing=SigningConfig(KEY)).encode(
        heartbeat(custom_mode=3), now_us=wall_clock_us()
    )

    async def scenario() -> None:
        async with gcs_link("tcpin:127.0.0.1:0", signing=SigningConfig(KEY)) as gcs:
            _, first = await asyncio.open_connection("127.0.0.1", port_of(gcs))
            first.write(frame)
            assert (await next_message(gcs)).custom_mode == 3
            _, second = await asyncio.open_connection("127.0.0.1", port_of(gcs))
            second.write(frame)  # recorded on one connection, replayed on another
            assert (await next_rejection(gcs)).reason is RejectReason.REPLAYED
            for writer in (first, second):
                writer.close()

    run(scenario())


def test_tcpin_closes_connections_beyond_its_limit() -> None:
    async def scenario() -> None:
        async with vehicle_link("tcpin:127.0.0.1:0", max_tcp_clients=1) as vehicle:
            port = port_of(vehicle)
            async with gcs_link(f"tcp:127.0.0.1:{port}") as first:
                await first.wait_ready()
                await until(lambda: vehicle.stats.connections == 1)
                reader, writer = await asyncio.open_connection("127.0.0.1", port)
                assert await reader.read() == b""  # closed by the server at once
                writer.close()
                vehicle.send(heartbeat(custom_mode=5))
                assert (await next_message(first)).custom_mode == 5
                assert vehicle.stats.connections == 1

    run(scenario())


# -- serial -------------------------------------------------------------------------------


def test_serial_link_over_a_pseudo_terminal() -> None:
    master, slave = os.openpty()
    device = os.ttyname(slave)
    os.set_blocking(master, False)
    vehicle = MavlinkCodec(system_id=1, component_id=1)

    async def read_master(loop: asyncio.AbstractEventLoop) -> bytes:
        ready: asyncio.Future[None] = loop.create_future()
        loop.add_reader(master, lambda: ready.done() or ready.set_result(None))
        try:
            await ready
            return os.read(master, 4096)
        finally:
            loop.remove_reader(master)

    async def scenario() -> None:
        loop = asyncio.get_running_loop()
        async with gcs_link(f"{device},57600") as gcs:
            await gcs.wait_ready()
            attrs = termios.tcgetattr(slave)
            assert attrs[4] == attrs[5] == termios.B57600
            assert not attrs[3] & termios.ICANON  # raw mode: bytes, not lines

            frame = vehicle.encode(heartbeat(custom_mode=11), now_us=NOW_US)
            os.write(master, frame[:5])
            os.write(master, frame[5:])
            assert (await next_message(gcs)).custom_mode == 11

            gcs.send(heartbeat(custom_mode=12))
            received = b""
            while not (msgs := _decode(received)):
                received += await read_master(loop)
            assert msgs[0].custom_mode == 12

    try:
        run(scenario())
    finally:
        os.close(master)
        os.close(slave)


def _decode(data: bytes) -> list[Any]:
    codec = MavlinkCodec()
    codec.receive_data(data, now_us=NOW_US)
    return [e.msg for e in codec.events_received() if isinstance(e, MessageReceived)]


# -- commands -----------------------------------------------------------------------------


async def serve_commands(vehicle: MavlinkLink, answer: Callable[[Any], int | None]) -> list[int]:
    """Answer COMMAND_LONGs with ``answer(cmd)`` (None: stay silent); return confirmations."""
    confirmations: list[int] = []
    async for event in vehicle:
        if isinstance(event, MessageReceived) and event.msg.get_type() == "COMMAND_LONG":
            cmd = event.msg
            confirmations.append(cmd.confirmation)
            result = answer(cmd)
            if result is not None:
                ack = dialect.MAVLink_command_ack_message(cmd.command, result, 0, 0, 255, 190)
                vehicle.send(ack)
    return confirmations


async def with_vehicle(
    answer: Callable[[Any], int | None], body: Callable[[MavlinkLink], Awaitable[None]]
) -> list[int]:
    async with gcs_link() as gcs:
        async with vehicle_link(f"udpout:127.0.0.1:{port_of(gcs)}") as vehicle:
            vehicle.send(heartbeat())
            await gcs.wait_ready()
            server = asyncio.create_task(serve_commands(vehicle, answer))
            await body(gcs)
        return await server  # ends when the vehicle link closes


def test_command_is_resent_with_rising_confirmation_until_acknowledged() -> None:
    acks: list[Any] = []

    async def body(gcs: MavlinkLink) -> None:
        acks.append(await gcs.command_long(1, 1, ARM, [1.0]))

    def answer(cmd: Any) -> int | None:
        return int(dialect.MAV_RESULT_ACCEPTED) if cmd.confirmation >= 1 else None

    confirmations = run(with_vehicle(answer, body))
    assert confirmations == [0, 1]
    assert acks[0].result == dialect.MAV_RESULT_ACCEPTED
    assert acks[0].key.command == ARM


def test_denied_command_raises_command_failed_naming_it() -> None:
    async def body(gcs: MavlinkLink) -> None:
        with pytest.raises(CommandFailed) as caught:
            await gcs.command_long(1, 1, ARM, [1.0])
        assert caught.value.result == dialect.MAV_RESULT_DENIED
        assert "MAV_CMD_COMPONENT_ARM_DISARM" in str(caught.value)
        assert "MAV_RESULT_DENIED" in str(caught.value)

    confirmations = run(with_vehicle(lambda cmd: int(dialect.MAV_RESULT_DENIED), body))
    assert confirmations == [0]


def test_unanswered_command_times_out_after_every_attempt() -> None:
    async def body(gcs: MavlinkLink) -> None:
        with pytest.raises(CommandTimeout) as caught:
            await gcs.command_long(1, 1, ARM, [1.0])
        assert caught.value.attempts == 3

    confirmations = run(with_vehicle(lambda cmd: None, body))
    assert confirmations == [0, 1, 2]


def test_in_progress_then_accepted() -> None:
    answers = iter([int(dialect.MAV_RESULT_IN_PROGRESS), int(dialect.MAV_RESULT_ACCEPTED)])

    async def body(gcs: MavlinkLink) -> None:
        ack = await gcs.command_long(1, 1, ARM, [1.0])
        assert ack.result == dialect.MAV_RESULT_ACCEPTED

    def answer(cmd: Any) -> int | None:
        first = next(answers)
        if first == dialect.MAV_RESULT_IN_PROGRESS:
            asyncio.get_running_loop().call_later(0.08, _send_final_ack, cmd)
        return first

    vehicles: list[MavlinkLink] = []

    def _send_final_ack(cmd: Any) -> None:
        vehicles[0].send(
            dialect.MAVLink_command_ack_message(cmd.command, next(answers), 100, 0, 255, 190)
        )

    async def scenario() -> list[int]:
        async with gcs_link() as gcs:
            async with vehicle_link(f"udpout:127.0.0.1:{port_of(gcs)}") as vehicle:
                vehicles.append(vehicle)
                vehicle.send(heartbeat())
                await gcs.wait_ready()
                server = asyncio.create_task(serve_commands(vehicle, answer))
                await body(gcs)
            return await server

    # The final ACK comes after the retry timeout: IN_PROGRESS must have stopped resending.
    assert run(scenario()) == [0]


# -- lifecycle ----------------------------------------------------------------------------


def test_closed_link_refuses_to_send_and_ends_iteration() -> None:
    async def scenario() -> None:
        link = gcs_link()
        with pytest.raises(LinkClosed):
            link.send(heartbeat())
        async with link:
            pass
        with pytest.raises(LinkClosed):
            link.send(heartbeat())
        with pytest.raises(LinkClosed):
            await link.recv()
        events: list[Event] = [event async for event in link]
        assert events == []

    run(scenario())


def test_failing_hook_is_counted_and_traffic_continues() -> None:
    def broken_hook(direction: Direction, raw: bytes, t_us: int) -> None:
        raise OSError("disk full")

    async def scenario() -> None:
        async with (
            gcs_link(on_packet=broken_hook) as gcs,
            vehicle_link(f"udpout:127.0.0.1:{port_of(gcs)}") as vehicle,
        ):
            vehicle.send(heartbeat(1))
            vehicle.send(heartbeat(2))
            assert [(await next_message(gcs)).custom_mode for _ in range(2)] == [1, 2]
            assert gcs.stats.hook_errors == 2

    run(scenario())


def test_bind_failure_is_raised_on_enter() -> None:
    async def scenario() -> None:
        async with gcs_link() as first:
            with pytest.raises(OSError):
                async with gcs_link(f"udpin:127.0.0.1:{port_of(first)}"):
                    pass

    run(scenario())


# -- backoff (pure) -----------------------------------------------------------------------


def test_backoff_grows_to_its_cap_with_bounded_jitter() -> None:
    backoff = Backoff(initial_s=0.5, max_s=10.0, multiplier=2.0, jitter=0.5)
    rng = random.Random(7)
    delays = [[backoff.delay(n, rng) for _ in range(200)] for n in range(8)]
    for n, samples in enumerate(delays):
        ceiling = min(10.0, 0.5 * 2**n)
        assert all(ceiling / 2 <= d <= ceiling for d in samples)
        assert len(set(samples)) > 100  # jittered, not constant
    assert backoff.delay(10_000, rng) <= 10.0  # no overflow for a link down for days


def test_backoff_without_jitter_is_exact() -> None:
    backoff = Backoff(initial_s=1.0, max_s=5.0, jitter=0.0)
    assert [backoff.delay(n, random.Random(0)) for n in range(5)] == [1.0, 2.0, 4.0, 5.0, 5.0]


@pytest.mark.parametrize(
    "options",
    [{"initial_s": 0.0}, {"initial_s": 2.0, "max_s": 1.0}, {"multiplier": 0.5}, {"jitter": 2.0}],
)
def test_backoff_validation(options: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="Backoff"):
        Backoff(**options)
