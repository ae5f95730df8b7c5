"""Fixtures for the simulator tests: the simulator on real loopback UDP, a GCS client, a broker.

:class:`SimWorld` drives the sans-I/O world (``Simulator``) with bytes alone on its own
clock, for the protocol's exact answers. :class:`SimHarness` runs
``sim_bridge.sim_shell.run_simulator`` on its own event loop in a thread, with one
``udpout`` output aimed at the client's socket; the client is a plain blocking UDP socket
with the project's codec, so every test talks MAVLink bytes.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import random
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gcs.backoff import Backoff
from gcs.mavlink import MavlinkCodec, MessageReceived, SigningConfig, dialect
from gcs.mqtt_client import MqttSession
from gcs.settings import load_map, load_settings
from planner.citymap import CityMap
from sim_bridge.faults import FaultSchedule
from sim_bridge.sim_shell import DetectionPublisher, SimOutput, run_simulator
from sim_bridge.simulator import SimConfig, Simulator

M = dialect
WAIT_S = 10.0  # wall-clock bound on every wait in these tests


@pytest.fixture(scope="session")
def city() -> CityMap:
    return load_map(load_settings(None).map)


def _wall_us() -> int:
    return time.time_ns() // 1000


def _publisher(host: str, port: int) -> DetectionPublisher:
    session = MqttSession(host=host, port=port, options={}, backoff=Backoff(),
                          rng=random.Random(0))
    return DetectionPublisher(session, label=f"{host}:{port}")


class SimHarness:
    """A running simulator and a GCS client socket (sysid 255) talking to it."""

    def __init__(
        self,
        city: CityMap,
        config: SimConfig,
        *,
        speed: float = 10.0,
        duration: float = 600.0,
        faults: FaultSchedule | None = None,
        signing: SigningConfig | None = None,
        client_signing: SigningConfig | None = None,
        mqtt: tuple[str, int] | None = None,
        truth_log: Path | None = None,
    ) -> None:
        s = load_settings(None)
        self.sim = Simulator(city, s.planner, s.vehicle, s.scenario, config, faults=faults,
                             boot_unix_us=_wall_us())
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.codec = MavlinkCodec(system_id=255, component_id=190, signing=client_signing)
        self.peer: Any = None
        self.received: list[Any] = []
        self.rejected = 0
        self.publisher = _publisher(*mqtt) if mqtt is not None else None
        self._args: dict[str, Any] = dict(speed=speed, duration=duration, lockstep=config.lockstep,
                          lockstep_timeout_s=2.0, mqtt=self.publisher, truth_log=truth_log)
        self._signing = signing
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self.done = threading.Event()
        self.result: Any = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._stop: asyncio.Event | None = None

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main())
        except BaseException as exc:  # reported by the test through .error
            self.error = exc
        finally:
            self._loop.run_until_complete(self._loop.shutdown_asyncgens())
            self._loop.close()
            self.done.set()
            self._ready.set()

    async def _main(self) -> None:
        self._stop = asyncio.Event()
        out = SimOutput(f"udpout:127.0.0.1:{self.port}", range(len(self.sim.vehicles)),
                        self.sim, self._signing)
        self.output = out
        await out.open()
        try:
            ready = asyncio.Event()
            task = asyncio.create_task(run_simulator(self.sim, [out], ready=ready, **self._args))
            ready_wait = asyncio.create_task(ready.wait())
            await asyncio.wait({task, ready_wait}, return_when=asyncio.FIRST_COMPLETED)
            ready_wait.cancel()
            self._ready.set()
            stop = asyncio.create_task(self._stop.wait())
            await asyncio.wait({task, stop}, return_when=asyncio.FIRST_COMPLETED)
            stop.cancel()
            if task.done():
                self.result = task.result()
            else:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        finally:
            out.close()
            await asyncio.sleep(0.01)  # let the transport finish closing its socket

    def start(self) -> SimHarness:
        self._thread.start()
        assert self._ready.wait(WAIT_S)
        if self.error:
            raise self.error
        return self

    def close(self) -> None:
        if self._stop is not None and not self.done.is_set():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(WAIT_S)
        self.sock.close()

    # -- client side ---------------------------------------------------------------------

    def _pump(self) -> list[Any]:
        try:
            data, addr = self.sock.recvfrom(65536)
        except TimeoutError:
            return []
        self.peer = addr
        self.codec.receive_datagram(data, now_us=_wall_us())
        got = []
        for ev in self.codec.events_received():
            if isinstance(ev, MessageReceived):
                got.append(ev.msg)
            else:
                self.rejected += 1
        self.received += got
        return got

    def now_us(self) -> int:
        return _wall_us()

    def send(self, msg: Any) -> None:
        deadline = time.monotonic() + WAIT_S
        while self.peer is None:  # the simulator's address comes with its first packet
            self._pump()
            assert time.monotonic() < deadline, "no packet from the simulator"
        self.sock.sendto(self.codec.encode(msg, now_us=_wall_us()), self.peer)

    def wait_for(self, pred: Callable[[Any], bool], timeout: float = WAIT_S) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for m in self._pump():
                if pred(m):
                    return m
        raise AssertionError("timed out waiting for a message")

    def collect(self, pred: Callable[[Any], bool], wall_s: float) -> list[Any]:
        deadline = time.monotonic() + wall_s
        out = []
        while time.monotonic() < deadline:
            out += [m for m in self._pump() if pred(m)]
        return out

    def of(self, name: str, sysid: int = 1) -> Callable[[Any], bool]:
        return lambda m: m.get_type() == name and m.get_srcSystem() == sysid

    def command_long(self, command: int, *params: float, sysid: int = 1) -> int:
        p = [*params, *[0.0] * (7 - len(params))]
        self.send(M.MAVLink_command_long_message(sysid, 1, command, 0, *p))
        return self._ack(command, sysid)

    def command_int(self, command: int, *, frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                    params: tuple[float, ...] = (), x: int = 0, y: int = 0, z: float = 0.0,
                    sysid: int = 1) -> int:
        p = [*params, *[0.0] * (4 - len(params))]
        self.send(M.MAVLink_command_int_message(sysid, 1, frame, command, 0, 0, *p, x, y, z))
        return self._ack(command, sysid)

    def _ack(self, command: int, sysid: int) -> int:
        ack = self.wait_for(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command
                            and m.get_srcSystem() == sysid)
        return int(ack.result)

    def set_mode(self, mode: int, sysid: int = 1) -> int:
        return self.command_long(M.MAV_CMD_DO_SET_MODE,
                                 M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, sysid=sysid)

    def wait_mode(self, mode: int, sysid: int = 1) -> Any:
        return self.wait_for(lambda m: self.of("HEARTBEAT", sysid)(m) and m.custom_mode == mode)

    def bank(self, phi: float, sysid: int = 1, time_boot_ms: int = 0,
             type_mask: int = 0b11000110) -> None:
        q = [math.cos(phi / 2), math.sin(phi / 2), 0.0, 0.0]
        self.send(M.MAVLink_set_attitude_target_message(
            time_boot_ms, sysid, 1, type_mask, q, 0.0, 0.0, 0.0, 0.5))


class SimWorld:
    """The simulator's sans-I/O world driven by bytes alone, on the simulated clock.

    A GCS codec (sysid 255) encodes each request; the world's receiving codec decodes it
    into :meth:`Simulator.deliver`; replies and telemetry are encoded by each vehicle's own
    codec and decoded by the GCS codec. Time passes only in :meth:`run`.
    """

    def __init__(self, city: CityMap, config: SimConfig) -> None:
        s = load_settings(None)
        self.sim = Simulator(city, s.planner, s.vehicle, s.scenario, config)
        self.gcs = MavlinkCodec(system_id=255, component_id=190)
        self.rx = MavlinkCodec(system_id=255, component_id=0)
        self.tx = [MavlinkCodec(system_id=v.system_id, component_id=v.component_id)
                   for v in self.sim.vehicles]
        self.received: list[Any] = []

    def _to_gcs(self, out: list[tuple[int, Any]]) -> list[Any]:
        got = []
        for i, msg, _channel in out:
            self.gcs.receive_datagram(self.tx[i].encode(msg, now_us=0), now_us=0)
            got += [ev.msg for ev in self.gcs.events_received()
                    if isinstance(ev, MessageReceived)]
        self.received += got
        return got

    def send(self, msg: Any) -> list[Any]:
        """Deliver one message now; return the decoded replies."""
        self.rx.receive_datagram(self.gcs.encode(msg, now_us=0), now_us=0)
        replies: list[tuple[int, Any]] = []
        for ev in self.rx.events_received():
            assert isinstance(ev, MessageReceived)
            replies += self.sim.deliver(ev.msg)
        return self._to_gcs(replies)

    def command_long(self, command: int, *params: float, sysid: int = 1) -> int:
        p = [*params, *[0.0] * (7 - len(params))]
        return self._result(self.send(M.MAVLink_command_long_message(sysid, 1, command, 0, *p)),
                            command)

    def command_int(self, command: int, *, frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                    params: tuple[float, ...] = (), x: int = 0, y: int = 0, z: float = 0.0,
                    sysid: int = 1) -> int:
        p = [*params, *[0.0] * (4 - len(params))]
        return self._result(self.send(M.MAVLink_command_int_message(
            sysid, 1, frame, command, 0, 0, *p, x, y, z)), command)

    @staticmethod
    def _result(replies: list[Any], command: int) -> int:
        acks = [m for m in replies if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1 and acks[0].command == command
        return int(acks[0].result)

    def set_mode(self, mode: int, sysid: int = 1) -> int:
        return self.command_long(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                 mode, sysid=sysid)

    def attitude_target(self, q: list[float], *, type_mask: int, thrust: float = 0.5,
                        sysid: int = 1) -> list[Any]:
        return self.send(M.MAVLink_set_attitude_target_message(
            self.sim.step_time_ms, sysid, 1, type_mask, q, 0.0, 0.0, 0.0, thrust))

    def run(self, seconds: float) -> list[Any]:
        """Advance ``seconds`` of simulated time; return the telemetry sent meanwhile."""
        got = []
        for _ in range(round(seconds * self.sim.physics_hz)):
            got += self._to_gcs(self.sim.tick())
        return got

    @property
    def t(self) -> float:
        return self.sim.t

    def of(self, name: str, sysid: int = 1) -> Callable[[Any], bool]:
        return lambda m: m.get_type() == name and m.get_srcSystem() == sysid


@pytest.fixture
def world(city: CityMap) -> Callable[..., SimWorld]:
    def make(config: SimConfig | None = None, *, home_alt: float | None = None) -> SimWorld:
        """``home_alt``: move home (the map origin) to this height above mean sea level, m,
        so that frames above home and above sea level differ."""
        where = city
        if home_alt is not None:
            where = dataclasses.replace(
                city, origin=dataclasses.replace(city.origin, alt_m=home_alt))
        return SimWorld(where, config or SimConfig(n_uavs=1))

    return make


@pytest.fixture
def harness(city: CityMap) -> Iterator[Callable[..., SimHarness]]:
    made: list[SimHarness] = []

    def make(config: SimConfig | None = None, **kw: Any) -> SimHarness:
        h = SimHarness(city, config or SimConfig(n_uavs=2), **kw).start()
        made.append(h)
        return h

    yield make
    for h in made:
        h.close()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def angle_diff(a: float, b: float) -> float:
    return float((a - b + np.pi) % (2 * np.pi) - np.pi)
