"""``persense cmd``: one operator command to the running daemon, and what became of it
(docs/gcs.md, "Operator commands").

The command is published on ``{prefix}/cmd`` (QoS 1, never retained) with a fresh ``id``,
through the broker of the daemon's configuration (``--config``: gcs.mqtt's host, port,
prefix, username, password file and TLS). Then the daemon's status (``{prefix}/status``) is
read until it shows the command's outcome under that id (``last_commands``) and its effect:

=============  ====================================================================
``pause``      the status paused (one vehicle: held by the operator), and each vehicle
               it loiters in LOITER
``resume``     not paused (one vehicle: no longer held)
``level``      the status's ``level``
``planner``    the status's ``planner``
``cue``        a track estimated after the cue: the cue itself (within 3 σ), or a
               track detections have updated since
=============  ====================================================================

Exit status: :data:`EXIT_CODES`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import secrets
import sys
import time
from dataclasses import dataclass, replace
from typing import Any

from gcs.commands.arguments import host_port
from gcs.gcs_config import MqttSettings, gcs_settings
from gcs.inputs import LEVELS, MAX_CUE_SIGMA, MAX_CUE_SPEED, InputRejected, parse_operator_command
from gcs.settings import load_settings
from planner.errors import ConfigError

__all__ = ["EXIT_CODES", "Verdict", "add_parser", "command_payload", "judge", "run"]

EXIT_DONE = 0
EXIT_REFUSED = 1
EXIT_UNREACHABLE = 3
EXIT_NOT_AUTHORISED = 4
EXIT_NO_DAEMON = 5
EXIT_TIMEOUT = 6
EXIT_CODES = {
    EXIT_DONE: "the command took effect",
    EXIT_REFUSED: "the daemon refused it (its reason is printed)",
    2: "bad arguments or configuration; nothing was sent",
    EXIT_UNREACHABLE: "the broker cannot be reached (or refused the connection, not for "
                      "the account)",
    EXIT_NOT_AUTHORISED: "the broker refused the account (username, password)",
    EXIT_NO_DAEMON: "no daemon: no status was published in --timeout (or the account may "
                    "not read it)",
    EXIT_TIMEOUT: "the daemon publishes its status but did not show the command's outcome "
                  "or its effect in --timeout",
}
"""What each exit status of ``persense cmd`` means."""

_EARTH_RADIUS_M = 6_371_008.8  # the mean radius (IUGG): for the cue-to-track distance only


def add_parser(sub: Any) -> None:
    codes = "; ".join(f"{code} {text}" for code, text in sorted(EXIT_CODES.items()))
    p = sub.add_parser(
        "cmd", help="send the running daemon an operator command and wait until it shows",
        description="Publishes one operator command on {prefix}/cmd through the daemon's "
                    "broker (its configuration's gcs.mqtt: host, port, prefix, account, "
                    "TLS) and waits until the daemon's status shows that it took effect, "
                    "or says why not.",
        epilog=f"Exit status: {codes}.")
    _broker_options(p, None)
    what = p.add_subparsers(dest="operator_cmd", required=True, metavar="COMMAND")
    for name, text in (("pause", "every UAV (or one) to LOITER where it is, out of planning"),
                       ("resume", "back to guidance: every UAV, including those a pilot "
                                  "took, or only one")):
        c = what.add_parser(name, help=text, description=text)
        c.add_argument("--vehicle", type=int, metavar="N",
                       help="only the UAV whose MAVLink system id is N (1 to 255)")
        _broker_options(c, argparse.SUPPRESS)
    c = what.add_parser("level", help="the planner's information level")
    c.add_argument("level", choices=LEVELS, metavar="LEVEL", help=" | ".join(LEVELS))
    _broker_options(c, argparse.SUPPRESS)
    c = what.add_parser("planner", help="the planner mode (e.g. cooperative)")
    c.add_argument("planner", metavar="NAME")
    _broker_options(c, argparse.SUPPRESS)
    c = what.add_parser("cue", help="start the track from a sighting by other means "
                                    "(paper 3.1)")
    c.add_argument("lat", type=float, metavar="LAT", help="WGS-84 latitude, degrees")
    c.add_argument("lon", type=float, metavar="LON", help="WGS-84 longitude, degrees")
    c.add_argument("--sigma", type=float, metavar="M",
                   help="the sighting's 1σ error per axis, m (default 10)")
    c.add_argument("--vn", type=float, metavar="V", help="velocity north, m/s (default 0)")
    c.add_argument("--ve", type=float, metavar="V", help="velocity east, m/s (default 0)")
    _broker_options(c, argparse.SUPPRESS)
    p.set_defaults(run=run)


def _broker_options(p: argparse.ArgumentParser, default: Any) -> None:
    """The broker options, before or after the command word (after it, ``default`` is
    SUPPRESS, so that an option given before is kept)."""
    def d(value: Any) -> Any:
        return value if default is None else default

    p.add_argument("--config", default=d(None),
                   help="the daemon's configuration file: its gcs.mqtt host, port, prefix, "
                        "username, password_file and TLS files")
    p.add_argument("--mqtt", metavar="HOST:PORT", default=d(None),
                   help="broker (replaces gcs.mqtt host/port)")
    p.add_argument("--username", default=d(None),
                   help="connect as this account (replaces gcs.mqtt.username), e.g. operator")
    p.add_argument("--password-file", metavar="FILE", default=d(None),
                   help="that account's password, first line (replaces "
                        "gcs.mqtt.password_file)")
    p.add_argument("--timeout", type=float, metavar="S", default=d(10.0),
                   help="how long to wait for the daemon to show the outcome, s (default 10)")


def command_payload(args: argparse.Namespace) -> dict[str, Any]:
    """The command's JSON document (docs/schemas/cmd.schema.json), without its id, checked
    here against the schema's limits.

    Raises:
        ConfigError: naming the argument that is out of its range.
    """
    cmd = args.operator_cmd
    doc: dict[str, Any] = {"cmd": cmd}
    match cmd:
        case "pause" | "resume":
            if args.vehicle is not None:
                if not 1 <= args.vehicle <= 255:
                    raise ConfigError("--vehicle", f"{args.vehicle} is not a MAVLink system "
                                                   "id, 1 to 255")
                doc["vehicle"] = args.vehicle
        case "level":
            doc["level"] = args.level
        case "planner":
            if not 1 <= len(args.planner) <= 64:
                raise ConfigError("NAME", "a planner name is 1 to 64 characters")
            doc["planner"] = args.planner
        case _:
            for name, value, lo, hi in (("LAT", args.lat, -90.0, 90.0),
                                        ("LON", args.lon, -180.0, 180.0),
                                        ("--vn", args.vn, -MAX_CUE_SPEED, MAX_CUE_SPEED),
                                        ("--ve", args.ve, -MAX_CUE_SPEED, MAX_CUE_SPEED)):
                if value is not None and not (math.isfinite(value) and lo <= value <= hi):
                    raise ConfigError(name, f"{value:g} outside [{lo:g}, {hi:g}]")
            if args.sigma is not None and not (math.isfinite(args.sigma)
                                               and 0.0 < args.sigma <= MAX_CUE_SIGMA):
                raise ConfigError("--sigma", f"{args.sigma:g} m outside (0, {MAX_CUE_SIGMA:g}]")
            doc.update(lat=args.lat, lon=args.lon)
            doc.update({k: v for k, v in (("sigma", args.sigma), ("vn", args.vn),
                                          ("ve", args.ve)) if v is not None})
    try:
        parse_operator_command(json.dumps(doc))  # the daemon's own check, as a last guard
    except InputRejected as exc:
        raise ConfigError(cmd, str(exc)) from None
    return doc


def _broker(args: argparse.Namespace) -> MqttSettings:
    """The daemon's gcs.mqtt with the command line's replacements.

    Raises:
        ConfigError: no broker, a bad account, or the daemon's own client id.
    """
    mqtt = gcs_settings(load_settings(args.config)).mqtt
    if args.mqtt:
        host, port = host_port(args.mqtt)
        mqtt = replace(mqtt, host=host, port=port)
    if mqtt.host is None:
        raise ConfigError("--mqtt", "no broker: give --mqtt HOST:PORT, or --config with "
                                    "gcs.mqtt.host")
    daemon_id = mqtt.client_id
    account = {k: v for k, v in (("username", args.username),
                                 ("password_file", args.password_file)) if v is not None}
    # A client id of our own (the client library's random one): connecting with the
    # daemon's would take its session over, and the broker would disconnect the daemon
    # (MQTT 3.1.1 section 3.1.4). A broker with use_username_as_clientid (persense keys)
    # makes the id the username: the daemon's account would do the same.
    mqtt = replace(mqtt, client_id=None, **account)
    if daemon_id is not None and mqtt.username == daemon_id:
        raise ConfigError("--username", f"{daemon_id!r} is the daemon's own client id: "
                                        "connecting as it would disconnect the daemon; give "
                                        "the operator's account (--username, "
                                        "--password-file)")
    mqtt.check_account("gcs.mqtt")
    return mqtt


@dataclass(frozen=True)
class Verdict:
    """How ``persense cmd`` ends: its exit status and the one line it prints."""

    code: int
    line: str


def _mode(uav: dict[str, Any]) -> str:
    return str(uav.get("mode_name") or uav.get("mode"))


def _loitering(uav: dict[str, Any]) -> bool:
    # ArduPlane LOITER (12); PX4 Hold is AUTO.LOITER, which pymavlink names LOITER.
    return "LOITER" in _mode(uav).upper()


def _distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Great-circle distance (haversine), m."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    a = (math.sin((p2 - p1) / 2) ** 2
         + math.cos(p1) * math.cos(p2) * math.sin(math.radians(lon2 - lon1) / 2) ** 2)
    return 2 * _EARTH_RADIUS_M * math.asin(min(1.0, math.sqrt(a)))


def judge(doc: dict[str, Any], command: dict[str, Any], outcome: dict[str, Any]
          ) -> tuple[Verdict | None, str]:
    """What a status document says of a command the daemon accepted (its ``outcome`` in
    ``last_commands``).

    Returns:
        The verdict when the effect shows (None while not yet), and what is still missing
        (for the line printed at the timeout).
    """
    cmd = command["cmd"]
    uavs = {u["sysid"]: u for u in doc.get("uavs", [])}
    vehicle = command.get("vehicle")
    if vehicle is not None and vehicle not in uavs:
        return None, f"vehicle {vehicle} is not in the status"
    match cmd:
        case "pause":
            if vehicle is not None:
                u = uavs[vehicle]
                ours = [u] if u["live"] else []
                held = u.get("held") == "operator"
            else:
                ours = [u for u in uavs.values() if u["live"] and u.get("held") != "pilot"]
                held = bool(doc["paused"])
            slow = [u for u in ours if not _loitering(u)]
            if held and not slow:
                modes = ", ".join(f"{u['sysid']} {_mode(u)}" for u in ours) or "none live"
                what = f"vehicle {vehicle}" if vehicle is not None else "every vehicle"
                return Verdict(EXIT_DONE, f"paused {what}: {modes}"), ""
            if not held:
                return None, "the status does not show the pause"
            return None, "not yet in LOITER: " + ", ".join(f"vehicle {u['sysid']} {_mode(u)}"
                                                           for u in slow)
        case "resume":
            done = (uavs[vehicle].get("held") is None if vehicle is not None
                    else not doc["paused"])
            if done:
                shown = [uavs[vehicle]] if vehicle is not None else list(uavs.values())
                modes = ", ".join(f"{u['sysid']} {_mode(u)}" for u in shown) or "none"
                return Verdict(EXIT_DONE, f"resumed: vehicles {modes}"), ""
            return None, "the status still shows the pause"
        case "level" | "planner":
            if doc.get(cmd) == command[cmd]:
                return Verdict(EXIT_DONE, f"{cmd} {command[cmd]}"), ""
            return None, f"the status's {cmd} is still {doc.get(cmd)}"
        case _:
            track = doc.get("track")
            t_cue = outcome.get("t")
            if track is None or (t_cue is not None and track["t"] < t_cue):
                return None, ("no planning step has shown the track since the cue "
                              "(is a vehicle in planning?)")
            d = _distance_m(command["lat"], command["lon"], track["lat"], track["lon"])
            line = (f"track at {track['lat']:.6f}, {track['lon']:.6f}, {d:.0f} m from the "
                    f"cue, σ {track['sigma']:.0f} m")
            if t_cue is not None and track["t"] > t_cue + 1e-3:
                # Fixes since the cue: the cameras' detections have moved it on.
                return Verdict(EXIT_DONE, f"cued; detections since: {line}"), ""
            if d <= 3.0 * max(float(track["sigma"]), float(command.get("sigma", 10.0))):
                return Verdict(EXIT_DONE, f"cued: {line}"), ""
            return None, f"the {line} (farther than 3 σ)"


async def send(mqtt: MqttSettings, options: dict[str, Any], command: dict[str, Any], *,
               timeout: float, command_id: str) -> Verdict:
    """Publish ``command`` under ``command_id`` and read the status until its outcome and
    effect show, or ``timeout`` s pass.

    Args:
        mqtt: the broker and prefix; options: its ``aiomqtt.Client`` account and TLS
            options (:meth:`gcs.mqtt_client.BrokerAccount.client_options`).
    """
    import aiomqtt
    from aiomqtt.exceptions import MqttConnectError

    host = mqtt.host
    assert host is not None
    where = f"{host}:{mqtt.port}"
    status_topic, cmd_topic = f"{mqtt.prefix}/status", f"{mqtt.prefix}/cmd"
    state = _Progress()

    async def exchange() -> Verdict:
        async with aiomqtt.Client(hostname=host, port=mqtt.port, keepalive=10,
                                  **options) as client:
            state.connected = True
            await client.subscribe(status_topic, qos=0)
            # The status is subscribed to first: every status published after the command
            # is read. QoS 1: the broker has it when publish returns.
            await client.publish(cmd_topic, json.dumps({**command, "id": command_id}),
                                 qos=1, retain=False)
            async for message in client.messages:
                payload = message.payload
                if not isinstance(payload, bytes | bytearray):
                    continue
                try:
                    doc = json.loads(payload)
                except ValueError:
                    continue
                if not isinstance(doc, dict):
                    continue
                if message.retain:
                    # Sent at the subscription: the status before the command, maybe of a
                    # daemon long stopped (MQTT 3.1.1 section 3.3.1.3).
                    state.retained = doc
                    continue
                state.live += 1
                outcome = next((o for o in reversed(doc.get("last_commands") or [])
                                if isinstance(o, dict) and o.get("id") == command_id), None)
                if outcome is None:
                    continue
                state.outcome = outcome
                if not outcome.get("ok"):
                    return Verdict(EXIT_REFUSED, f"refused: {outcome.get('reason')}")
                verdict, state.missing = judge(doc, command, outcome)
                if verdict is not None:
                    return verdict
        raise aiomqtt.MqttError("the broker closed the connection")

    try:
        async with asyncio.timeout(timeout):
            return await exchange()
    except MqttConnectError as exc:
        if _is_auth(exc.rc):
            return Verdict(EXIT_NOT_AUTHORISED, f"not authorised: the broker at {where} "
                                                f"refused the account ({exc})")
        return Verdict(EXIT_UNREACHABLE, f"broker {where} refused the connection: {exc}")
    except aiomqtt.MqttError as exc:
        return Verdict(EXIT_UNREACHABLE, f"broker {where} unreachable: {exc}")
    except TimeoutError:
        pass
    if not state.connected:
        return Verdict(EXIT_UNREACHABLE, f"broker {where} unreachable: no connection in "
                                         f"{timeout:g} s")
    if not state.live:
        last = ""
        old = state.retained
        if old is not None and isinstance(old.get("time_unix"), int | float):
            last = f"; its last status, retained, is {time.time() - old['time_unix']:.0f} s old"
        return Verdict(EXIT_NO_DAEMON, f"no daemon: no status on {status_topic} at {where} in "
                                       f"{timeout:g} s (is persense gcs running with this "
                                       f"broker and prefix, and may this account read "
                                       f"it?){last}")
    if state.outcome is None:
        return Verdict(EXIT_TIMEOUT, f"timeout: the daemon's status did not show command "
                                     f"{command_id} in {timeout:g} s: it did not receive it "
                                     f"(may this account publish on {cmd_topic}? a broker "
                                     "drops what its ACL forbids)")
    return Verdict(EXIT_TIMEOUT, f"timeout: {command['cmd']} accepted, but after {timeout:g} s "
                                 f"{state.missing}")


@dataclass
class _Progress:
    """How far :func:`send` got: what its timeout line says."""

    connected: bool = False
    live: int = 0  # status documents published since the subscription
    retained: dict[str, Any] | None = None  # the status the broker kept, from before
    outcome: dict[str, Any] | None = None  # the command's, once shown
    missing: str = ""  # what the newest status still lacks of the effect


def _is_auth(rc: Any) -> bool:
    """Whether a CONNACK refusal is about the account: MQTT 3.1.1's 4 (bad user name or
    password) and 5 (not authorised), MQTT 5's 0x86 and 0x87."""
    value = getattr(rc, "value", rc)
    return value in (4, 5, 0x86, 0x87)


def run(args: argparse.Namespace) -> int:
    command = command_payload(args)
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise ConfigError("--timeout", f"{args.timeout:g} must be > 0 s")
    mqtt = _broker(args)
    options = mqtt.client_options("gcs.mqtt")  # the password and TLS files read here
    verdict = asyncio.run(send(mqtt, options, command, timeout=args.timeout,
                               command_id=f"cmd-{secrets.token_hex(8)}"))
    print(verdict.line, file=sys.stdout if verdict.code == EXIT_DONE else sys.stderr,
          flush=True)
    return verdict.code
