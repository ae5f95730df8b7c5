"""``persense sim``: MAVLink 2 multi-UAV simulator (ArduPlane GUIDED / PX4 OFFBOARD).

See docs/simulator.md. Command-line options override the ``sim:`` section of the
configuration file (``configs/sim.yaml``), which overrides the embedded defaults.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import logging
import math
import random
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs.backoff import Backoff
from gcs.commands.arguments import host_port, writable_file
from gcs.mavlink import (
    LinkUrlError,
    SigningConfig,
    SigningKeyError,
    SigningState,
    UdpInUrl,
    UdpOutUrl,
    parse_link_url,
    read_key_file,
)
from gcs.mqtt_client import BrokerAccount, MqttSession, check_topic_level
from gcs.settings import load_map, load_settings, read_map_file
from planner.config import dataclass_from_mapping
from planner.errors import ConfigError
from sim_bridge.faults import FaultSchedule, load_fault_schedule
from sim_bridge.mavlink_vehicle import Autopilot, StreamRates
from sim_bridge.sim_shell import (
    DetectionPublisher,
    SimOutput,
    SimRunResult,
    run_simulator,
)
from sim_bridge.simulator import CameraParams, SimConfig, Simulator
from sim_bridge.target import BEHAVIOURS

__all__ = ["SimMqttSection", "SimSection", "add_parser", "check_topic", "run"]


@dataclass(frozen=True, kw_only=True)
class SimMqttSection(BrokerAccount):
    """The ``sim.mqtt`` section: the broker the detections are published to (``host: null``
    and no ``--mqtt``: not published) and how the publisher authenticates (docs/security.md).

    Attributes:
        topic: ``{target_id}`` is replaced by the target's id; the default is the daemon's
            ``{prefix}/detections/{target}`` with its default prefix.
        qos: MQTT QoS of the detections.
        queue: detections kept while the broker is away (the oldest are dropped beyond).
        reconnect_initial, reconnect_max: the reconnect backoff, s.
        The account's fields are those of ``gcs.mqtt`` (:class:`gcs.mqtt_client.BrokerAccount`).
    """

    host: str | None = None
    port: int = 1883
    topic: str = "persense/detections/{target_id}"
    qos: int = 0
    queue: int = 1000
    reconnect_initial: float = 0.5
    reconnect_max: float = 10.0

    def __post_init__(self) -> None:
        if not 1 <= self.port <= 65535:
            raise ConfigError("sim.mqtt.port", "must be 1..65535")
        if self.qos not in (0, 1, 2):
            raise ConfigError("sim.mqtt.qos", f"must be 0, 1 or 2, not {self.qos}")
        if self.queue < 1:
            raise ConfigError("sim.mqtt.queue", f"must be >= 1, not {self.queue}")
        if not (0 < self.reconnect_initial <= self.reconnect_max
                and math.isfinite(self.reconnect_max)):
            raise ConfigError("sim.mqtt.reconnect_initial",
                              "needs 0 < reconnect_initial <= reconnect_max")
        check_topic(self.topic)
        self.check_account("sim.mqtt")


def check_topic(topic: str) -> str:
    """``topic`` with ``{target_id}`` put in (as 1), checked for a publisher as the daemon's
    prefix is (:func:`gcs.mqtt_client.check_topic_level`).

    Raises:
        ConfigError: naming ``sim.mqtt.topic`` and the reason.
    """
    try:
        text = topic.format(target_id=1)
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError("sim.mqtt.topic",
                          f"{topic!r}: only {{target_id}} may be substituted ({exc})") from None
    check_topic_level(text, "sim.mqtt.topic", levels=True)
    return text


@dataclass(frozen=True, kw_only=True)
class SimSection:
    """The ``sim:`` configuration section (every field is also a command-line option)."""

    uavs: int = 2
    behaviour: str = "traffic_rules"
    seed: int = 1
    autopilot: str = "ardupilot"
    # The daemon's input (gcs.mavlink's default), then the port QGroundControl and MAVProxy
    # listen on, so that a newcomer sees the vehicles beside the daemon (docs/simulator.md).
    mavlink: tuple[str, ...] = ("udpout:127.0.0.1:14551", "udpout:127.0.0.1:14550")
    speed: float = 1.0
    duration: float = 3600.0
    lockstep_timeout: float = 2.0
    mqtt: SimMqttSection = field(default_factory=SimMqttSection)
    initial_mode: int | None = None
    camera: CameraParams = field(default_factory=CameraParams)
    rates: StreamRates = field(default_factory=StreamRates)

    def __post_init__(self) -> None:
        if not 1 <= self.uavs <= 250:
            raise ConfigError("sim.uavs", f"must be 1..250, not {self.uavs}")
        if self.seed < 0:
            raise ConfigError("sim.seed", f"must be >= 0, not {self.seed}")
        autopilots = [a.value for a in Autopilot]
        if self.autopilot not in autopilots:
            raise ConfigError("sim.autopilot", f"one of {autopilots}, not {self.autopilot!r}")
        if not self.mavlink:
            raise ConfigError("sim.mavlink", "needs at least one output URL")
        for name in ("speed", "duration", "lockstep_timeout"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"sim.{name}", f"must be a finite number > 0, not {value}")
        if self.initial_mode is not None and not 0 <= self.initial_mode <= _UINT32_MAX:
            raise ConfigError("sim.initial_mode",
                              f"a MAVLink custom_mode is 0..{_UINT32_MAX}, not "
                              f"{self.initial_mode}")
        # StreamRates: 0 disables a message (its documented meaning), a negative, NaN or
        # infinite rate is an error.
        for f in dataclasses.fields(self.rates):
            hz = getattr(self.rates, f.name)
            if not (math.isfinite(hz) and hz >= 0):
                raise ConfigError(f"sim.rates.{f.name}",
                                  f"must be a finite rate >= 0 Hz (0 disables), not {hz}")


_UINT32_MAX = 2**32 - 1  # HEARTBEAT.custom_mode is a uint32_t


def add_parser(sub: Any) -> None:
    p = sub.add_parser("sim", help="MAVLink 2 simulator of N fixed-wing UAVs and a ground target")
    p.add_argument("--config", help="configuration file (e.g. configs/sim.yaml)")
    p.add_argument("--uavs", type=int, metavar="N",
                   help="UAVs, sysid 1..N (default sim.uavs, 2)")
    p.add_argument("--map", help="persense map JSON (default: the configured map)")
    p.add_argument("--behaviour", choices=BEHAVIOURS, metavar="KEY",
                   help="the target's behaviour set (default sim.behaviour, traffic_rules; "
                        f"{', '.join(BEHAVIOURS)})")
    p.add_argument("--seed", type=int, metavar="S",
                   help="scenario seed, the campaign's streams: the same seed and commands "
                        "give the campaign's truth (default sim.seed, 1)")
    p.add_argument("--mavlink", action="append", metavar="URL",
                   help="udpout:HOST:PORT or udpin:HOST:PORT; repeat for more outputs, "
                        "each with its own stream rates (default: udpout:127.0.0.1:14551, "
                        "where persense gcs listens, and udpout:127.0.0.1:14550, where "
                        "QGroundControl and MAVProxy listen)")
    p.add_argument("--port-per-vehicle", type=int, metavar="BASE",
                   help="vehicle i on its own port BASE+10*i (scheme and host of --mavlink)")
    p.add_argument("--autopilot", choices=[a.value for a in Autopilot],
                   help="ardupilot (ArduPlane GUIDED) or px4 (OFFBOARD) (default "
                        "sim.autopilot, ardupilot)")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--speed", type=float, metavar="X", help="simulated/wall time ratio")
    clock.add_argument("--lockstep", action="store_true", help="the lockstep handshake")
    p.add_argument("--signing-key", metavar="FILE", help="passphrase file (first line)")
    p.add_argument("--mqtt", metavar="HOST:PORT",
                   help="publish detections to this broker (replaces sim.mqtt host/port)")
    p.add_argument("--mqtt-topic", metavar="TOPIC",
                   help="topic of the detections, {target_id} substituted "
                        "(default persense/detections/{target_id})")
    p.add_argument("--mqtt-username", metavar="NAME", help="broker username")
    p.add_argument("--mqtt-password-file", metavar="FILE",
                   help="file whose first line is the broker password (needs --mqtt-username)")
    p.add_argument("--mqtt-tls-ca", metavar="FILE", help="CA certificate: connect with TLS")
    p.add_argument("--mqtt-tls-cert", metavar="FILE", help="client certificate (with its key)")
    p.add_argument("--mqtt-tls-key", metavar="FILE", help="client certificate's key")
    p.add_argument("--truth-log", metavar="FILE", help="truth CSV (the campaign's columns)")
    p.add_argument("--faults", metavar="FILE", help="fault schedule (YAML)")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds")
    p.add_argument("--done-file", metavar="FILE",
                   help="write the run's steps and simulated time here (JSON) once the "
                        "duration is over")
    p.add_argument("--hold", action="store_true",
                   help="once the duration is over, keep the links open and answered, the "
                        "world stopped, until SIGTERM/SIGINT: a ground station stopped then "
                        "has its exit commands acknowledged")
    p.add_argument("--initial-mode", type=int, metavar="MODE",
                   help="custom mode to start in (default LOITER; PX4 Hold)")
    p.add_argument("--cue", action="store_true",
                   help="send the target's true state at t=0 as FOLLOW_TARGET (the initial "
                        "detection by other means that starts a ground station's track)")
    p.add_argument("--verbose", "-v", action="store_true", help="log at DEBUG level")
    p.set_defaults(run=run)



def _outputs_spec(section: SimSection, args: argparse.Namespace) -> list[tuple[str, list[int]]]:
    """(URL, vehicle indices) of every output socket.

    Raises:
        ConfigError: naming ``--mavlink`` (or ``sim.mavlink``) or ``--port-per-vehicle``.
    """
    option = "--mavlink" if args.mavlink else "sim.mavlink"
    urls = list(args.mavlink or section.mavlink)
    everyone = list(range(section.uavs))
    parsed = []
    for url in urls:
        try:
            link = parse_link_url(url)
        except LinkUrlError as exc:
            raise ConfigError(option, str(exc)) from None
        if not isinstance(link, UdpInUrl | UdpOutUrl):
            raise ConfigError(option, f"{url!r}: the simulator speaks UDP (udpin/udpout)")
        parsed.append(link)
    if args.port_per_vehicle is None:
        return [(u, everyone) for u in urls]
    base, last = args.port_per_vehicle, args.port_per_vehicle + 10 * (section.uavs - 1)
    if base < 1 or last > 65535:
        raise ConfigError("--port-per-vehicle",
                          f"ports {base}..{last} (BASE+10*i for {section.uavs} vehicles) "
                          f"must lie in 1..65535")
    first = parsed[0]
    scheme = "udpin" if isinstance(first, UdpInUrl) else "udpout"
    return [(f"{scheme}:{first.host}:{base + 10 * i}", [i]) for i in everyone]


def _signing(path: str) -> SigningConfig:
    """The signing configuration of ``--signing-key`` (reads the file now)."""
    try:
        return SigningConfig(key=read_key_file(path))
    except OSError as exc:
        raise ConfigError("--signing-key", f"cannot read {path}: {exc.strerror or exc}"
                          ) from None
    except (SigningKeyError, UnicodeDecodeError) as exc:
        raise ConfigError("--signing-key", str(exc)) from None


def _check_truth_log(path: str) -> None:
    """Create (empty) the ``--truth-log`` file now, so that a path that cannot be written
    stops the simulator before it opens a socket."""
    try:
        with open(path, "w", encoding="utf-8"):
            pass
    except OSError as exc:
        raise ConfigError("--truth-log", f"cannot write {path}: {exc.strerror or exc}"
                          ) from None


def _publisher(cfg: SimMqttSection) -> DetectionPublisher | None:
    """The detection publisher of ``sim.mqtt``, or None without a broker. The password and
    the TLS files are read now, so that a wrong path stops the simulator before it flies."""
    if cfg.host is None:
        return None
    session = MqttSession(
        host=cfg.host, port=cfg.port, options=cfg.client_options("sim.mqtt"),
        backoff=Backoff(initial_s=cfg.reconnect_initial, max_s=cfg.reconnect_max),
        rng=random.Random(0))
    return DetectionPublisher(
        session, label=f"{cfg.host}:{cfg.port}{' (TLS)' if cfg.tls_ca else ''}", qos=cfg.qos,
        queue=cfg.queue)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="persense sim: %(message)s", stream=sys.stderr)
    settings = load_settings(args.config)
    try:
        section = dataclass_from_mapping(SimSection, settings.section("sim"), "sim")
    except ConfigError as exc:
        raise ConfigError(f"{settings.path or '<defaults>'}: {exc.field}", exc.reason
                          ) from None
    overrides = {k: getattr(args, k) for k in ("uavs", "behaviour", "seed", "autopilot",
                                               "speed", "duration", "initial_mode")
                 if getattr(args, k) is not None}
    try:
        section = dataclasses.replace(section, **overrides)
    except ConfigError as exc:
        option = exc.field.removeprefix("sim.").replace("_", "-")
        raise ConfigError(f"--{option}", exc.reason) from None
    broker = {k: getattr(args, f"mqtt_{k}") for k in ("topic", "username", "password_file",
                                                       "tls_ca", "tls_cert", "tls_key")
              if getattr(args, f"mqtt_{k}") is not None}
    if args.mqtt:
        broker["host"], broker["port"] = host_port(args.mqtt)
    if broker:
        section = dataclasses.replace(section, mqtt=dataclasses.replace(section.mqtt, **broker))
    city = read_map_file(args.map) if args.map else load_map(settings.map)
    faults = (load_fault_schedule(args.faults, n_uavs=section.uavs) if args.faults
              else FaultSchedule())
    signing = _signing(args.signing_key) if args.signing_key else None
    config = SimConfig(n_uavs=section.uavs, behaviour=section.behaviour, seed=section.seed,
                       autopilot=Autopilot(section.autopilot), lockstep=args.lockstep,
                       initial_mode=section.initial_mode, cue=args.cue,
                       camera=section.camera,
                       rates=section.rates)
    boot_unix_us = time.time_ns() // 1000
    spec = _outputs_spec(section, args)
    # Output k is MAVLink channel k: each vehicle keeps stream rates per channel.
    channels = [[k for k, (_, uavs) in enumerate(spec) if i in uavs]
                for i in range(section.uavs)]
    sim = Simulator(city, settings.planner, settings.vehicle, settings.scenario, config,
                    faults=faults, boot_unix_us=boot_unix_us, channels=channels)
    publisher = _publisher(section.mqtt)
    if args.truth_log:
        _check_truth_log(args.truth_log)
    if args.done_file:
        writable_file(args.done_file, option="--done-file")

    async def main() -> int:
        # One signing state for every output: one replay table, one signing clock.
        state = SigningState(signing) if signing is not None else None
        outputs = [SimOutput(url, uavs, sim, signing, signing_state=state, channel=k)
                   for k, (url, uavs) in enumerate(spec)]
        # SIGTERM (``docker stop``) and SIGINT (Ctrl-C) cancel the run, so the truth log is
        # flushed and closed, the MQTT publisher has its flush and the sockets are closed;
        # both log where the run stopped. A requested stop is a clean end: exit status 0, as
        # ``persense gcs``; Ctrl-C gives 130, as an interrupted command does.
        loop = asyncio.get_running_loop()
        stopped_by: signal.Signals | None = None
        running: asyncio.Task[SimRunResult] | None = None

        held = asyncio.Event()

        def terminate(signum: signal.Signals) -> None:
            nonlocal stopped_by
            stopped_by = signum
            held.set()
            if running is not None:
                running.cancel()

        def exit_status(signum: signal.Signals) -> int:
            return 130 if signum == signal.SIGINT else 0

        for signum in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(signum, terminate, signum)
        try:
            for out in outputs:
                await out.open()
                logging.info("%s carries sysid %s (local %s)", out.url,
                             ",".join(str(i + 1) for i in sorted(out.uavs)), out.local_address)
            if stopped_by is not None:
                logging.info("%s: stopped before the first step", stopped_by.name)
                return exit_status(stopped_by)
            running = asyncio.create_task(run_simulator(
                sim, outputs, duration=section.duration, speed=section.speed,
                lockstep=args.lockstep, lockstep_timeout_s=section.lockstep_timeout,
                truth_log=args.truth_log, mqtt=publisher, mqtt_topic=section.mqtt.topic,
                boot_unix_us=boot_unix_us), name="simulator")
            try:
                result = await running
            except asyncio.CancelledError:
                if stopped_by is None:
                    raise
                logging.info("%s: stopped after %d steps, %.1f s simulated",
                             stopped_by.name, sim.stats.steps, sim.t)
                return exit_status(stopped_by)
            if args.done_file:
                done = Path(args.done_file)
                tmp = done.with_name(done.name + ".tmp")
                tmp.write_text(json.dumps({"steps": result.steps, "sim_time": result.sim_time}),
                               encoding="utf-8")
                tmp.replace(done)  # whole or absent: a reader polls for it
            if args.hold:
                # The sockets' protocols answer on their own (COMMAND_ACK, mode changes):
                # no step, no telemetry, only replies, until the stop.
                logging.info("duration over after %d steps: holding the links open until "
                             "SIGTERM or SIGINT", result.steps)
                await held.wait()
        finally:
            for signum in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(signum)
            for out in outputs:
                out.close()
        # Lockstep timeouts exist only in lockstep mode (--speed runs on the wall clock).
        timeouts = f"{result.lockstep_timeouts} lockstep timeouts; " if args.lockstep else ""
        logging.info("done: %d steps, %.1f s simulated in %.2f s wall (x%.1f); %s"
                     "%d packets rejected", result.steps, result.sim_time, result.wall_time,
                     result.sim_time / max(result.wall_time, 1e-9), timeouts, result.rejected)
        if result.mqtt is not None:
            m = result.mqtt
            logging.info("MQTT: %d detections published, %d dropped; %d connections, "
                         "%d failed", m.published, m.dropped, m.connects, m.failures)
        # A held run ends on a signal: Ctrl-C still gives 130.
        return 0 if stopped_by is None else exit_status(stopped_by)

    return asyncio.run(main())
