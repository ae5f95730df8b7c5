"""``persense gcs``: the ground-control daemon (docs/gcs.md).

``--forward URL`` hands the vehicles' traffic to other ground stations and their commands
back (MAVProxy's ``--out``), for an operator on a single telemetry radio.

Signals: SIGTERM / SIGINT leave every UAV in LOITER and exit; SIGUSR1 pauses (the UAVs
loiter where they are), SIGUSR2 resumes. The same controls, and the information level and
planner, come over MQTT on ``{prefix}/cmd``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import datetime
import json
import logging
import math
import os
import signal
import sys
from pathlib import Path
from typing import Any

import numpy as np

from gcs.commands.arguments import host_port, writable_file
from gcs.daemon import Evaluation, GcsDaemon
from gcs.gcs_config import GcsSettings, check_planner_level, gcs_settings
from gcs.settings import load_map, load_settings, read_initial_record, read_map_file
from gcs.visibility_cache import VisibilityCache, default_cache_dir
from planner.citymap import CityMap
from planner.errors import ConfigError

__all__ = ["add_parser", "run"]


def add_parser(sub: Any) -> None:
    p = sub.add_parser("gcs", help="the ground-control daemon: MAVLink links, MQTT, guidance")
    p.add_argument("--config", help="configuration file (e.g. configs/gcs.yaml)")
    p.add_argument("--map", help="persense map JSON (default: the configured map)")
    p.add_argument("--mavlink", action="append", metavar="URL",
                   help="link URL (udpin:127.0.0.1:14551, the default; udpout:H:P, tcp:H:P, "
                        "/dev/ttyUSB0,57600)"
                        "; repeat for more links; replaces gcs.mavlink")
    p.add_argument("--forward", action="append", metavar="URL",
                   help="another ground station (QGroundControl, MAVProxy), e.g. "
                        "udpout:127.0.0.1:14550: it gets every vehicle frame and its "
                        "commands go to the vehicles; give it a system id other than 255 "
                        "(254); same URL forms as --mavlink; repeat for more; replaces "
                        "gcs.forward")
    p.add_argument("--profile", choices=("auto", "ardupilot", "px4", "position"),
                   help="guidance output per autopilot (replaces gcs.profile; auto picks by "
                        "HEARTBEAT.autopilot)")
    p.add_argument("--vehicles", metavar="IDS", help="expected system ids, e.g. 1,2 "
                                                     "(replaces gcs.vehicles)")
    p.add_argument("--mqtt", metavar="HOST:PORT", help="broker (replaces gcs.mqtt host/port)")
    p.add_argument("--http", metavar="HOST:PORT",
                   help="serve the operator's console here (replaces gcs.http.bind; PORT "
                        "alone is 127.0.0.1's, 0 picks a free one); the page's address, "
                        "with its token, is logged at start")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing passphrase file, first line (replaces "
                        "gcs.signing.key_file); unsigned packets are then refused")
    p.add_argument("--tlog", metavar="FILE",
                   help="telemetry log (default gcs.tlog_dir/gcs-<time>.tlog)")
    p.add_argument("--status-file", metavar="FILE", help="also write the status JSON here")
    p.add_argument("--ready-file", metavar="FILE",
                   help="write the links' local addresses here (JSON) once they are open")
    p.add_argument("--evaluation-seed", type=int, metavar="S",
                   help="evaluation only: the planner's seed stream of scenario S, as the "
                        "in-process campaign seeds it")
    p.add_argument("--initial-record", metavar="FILE",
                   help="the target's passages before the track starts (paper section 6), "
                        "JSON (docs/gcs.md); persense demo and the closed-loop runs write "
                        "the campaign's for the scenario")
    cache = p.add_mutually_exclusive_group()
    cache.add_argument("--cache", metavar="DIR",
                       help="directory of the per-map visibility tables kept across runs "
                            "(default: $PERSENSE_CACHE, else ~/.cache/persense)")
    cache.add_argument("--no-cache", action="store_true",
                       help="keep the visibility tables in memory only")
    p.add_argument("--verbose", "-v", action="store_true", help="log at DEBUG level")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="persense gcs: %(message)s", stream=sys.stderr)
    settings = load_settings(args.config)
    gcs = gcs_settings(settings)
    if args.mavlink:
        try:
            gcs = dataclasses.replace(gcs, mavlink=tuple(args.mavlink))
        except ConfigError as exc:
            raise ConfigError("--mavlink", exc.reason) from None  # the reason names the URL
    if args.forward:
        try:
            gcs = dataclasses.replace(gcs, forward=tuple(args.forward))
        except ConfigError as exc:
            raise ConfigError("--forward", exc.reason) from None  # the reason names the URL
    if args.vehicles:
        try:
            ids = tuple(int(v) for v in args.vehicles.split(","))
        except ValueError:
            raise ConfigError("--vehicles", f"{args.vehicles!r} is not a list of ids") from None
        try:
            gcs = dataclasses.replace(gcs, vehicles=ids)
        except ConfigError as exc:
            raise ConfigError("--vehicles", exc.reason) from None
    if args.profile:
        gcs = dataclasses.replace(gcs, profile=args.profile)
    if args.mqtt:
        host, port = host_port(args.mqtt)
        gcs = dataclasses.replace(gcs, mqtt=dataclasses.replace(gcs.mqtt, host=host, port=port))
    if args.http:
        try:
            gcs = dataclasses.replace(gcs, http=dataclasses.replace(gcs.http, bind=args.http))
        except ConfigError as exc:
            raise ConfigError("--http", exc.reason) from None
    if args.signing_key:
        gcs = dataclasses.replace(gcs, signing=dataclasses.replace(gcs.signing,
                                                                   key_file=args.signing_key))
    if gcs.mqtt.host is not None:
        # The password and TLS files are read now, as the simulator does: read by the
        # daemon's MQTT task, a missing file ended the daemon in a traceback.
        gcs.mqtt.client_options("gcs.mqtt")
    city = read_map_file(args.map) if args.map else load_map(settings.map)
    # A level the map cannot plan with would fail every planning step: refused here.
    check_planner_level(settings, city, args.map or settings.map.file)
    stamp = datetime.datetime.now().strftime("%Y%m%dT%H%M%S")
    tlog = Path(args.tlog) if args.tlog else Path(gcs.tlog_dir) / f"gcs-{stamp}.tlog"
    visibility_cache = (None if args.no_cache
                        else VisibilityCache(args.cache or default_cache_dir()))
    # A --tlog that is a directory was written as the file DIR-1 beside it (the daemon takes
    # the next free name when one is taken).
    for option, path in (("--tlog", args.tlog), ("--status-file", args.status_file),
                         ("--ready-file", args.ready_file)):
        if path is not None:
            writable_file(path, option=option)
    evaluation = None
    if args.evaluation_seed is not None:
        if args.evaluation_seed < 0:
            raise ConfigError("--evaluation-seed", f"{args.evaluation_seed} must be >= 0")
        evaluation = Evaluation(seed=args.evaluation_seed)
    initial_record = (read_initial_record(args.initial_record)
                      if args.initial_record is not None else ())

    async def main() -> int:
        loop = asyncio.get_running_loop()
        daemon = GcsDaemon(city, settings.planner, gcs, tlog_path=tlog,
                           evaluation=evaluation, initial_record=initial_record,
                           status_path=args.status_file,
                           vehicle_bank_limit=math.radians(settings.vehicle.bank_limit_deg),
                           visibility_cache=visibility_cache)
        async with contextlib.AsyncExitStack() as stack:
            try:
                await stack.enter_async_context(daemon)
            except ConfigError as exc:
                raise _as_option(exc, args) from None
            loop.add_signal_handler(signal.SIGTERM, daemon.request_stop)
            loop.add_signal_handler(signal.SIGINT, daemon.request_stop)
            loop.add_signal_handler(signal.SIGUSR1, daemon.pause)
            loop.add_signal_handler(signal.SIGUSR2, daemon.resume)
            logging.info("tlog %s", daemon.tlog_path)
            _log_operating_area(daemon, city, gcs)
            if args.ready_file:
                addresses = [list(a)[:2] if a else None for a in daemon.local_addresses]
                ready_doc: dict[str, Any] = {"mavlink": addresses}
                if daemon.console is not None:
                    ready_doc["http"] = list(daemon.console.address)
                ready = Path(args.ready_file)
                tmp = ready.with_name(ready.name + ".tmp")
                try:
                    # Renamed into place: whoever waits for the file never reads it half
                    # written (an empty file between its creation and the write).
                    tmp.write_text(json.dumps(ready_doc), encoding="utf-8")
                    os.replace(tmp, ready)
                except OSError as exc:  # e.g. an existing read-only file, which the check passes
                    raise ConfigError("--ready-file", f"cannot write {args.ready_file}: "
                                      f"{exc.strerror or exc}") from None
            await daemon.run()
        return 0

    return asyncio.run(main())


def _log_operating_area(daemon: GcsDaemon, city: CityMap, gcs: GcsSettings) -> None:
    """Where the daemon will fly, in the map frame and in WGS-84 (the map's origin), so that
    an operator can check it against the chart before the first command."""
    poly = daemon.station.fence.polygon
    lat, lon, _ = city.origin.to_geodetic(poly[:, 0], poly[:, 1], 0.0)
    source = ("gcs.geofence.polygon" if gcs.geofence.polygon is not None else
              f"the map's extent grown by gcs.geofence.margin {gcs.geofence.margin:g} m")
    (x0, y0), (x1, y1) = poly.min(axis=0), poly.max(axis=0)
    logging.info("operating area: %s, %d vertices, x %.1f..%.1f m, y %.1f..%.1f m; "
                 "lat %.6f..%.6f, lon %.6f..%.6f", source, len(poly), x0, x1, y0, y1,
                 float(np.min(lat)), float(np.max(lat)), float(np.min(lon)),
                 float(np.max(lon)))


def _as_option(exc: ConfigError, args: argparse.Namespace) -> ConfigError:
    """The daemon's start-up error named as the user gave the value: ``--tlog`` or
    ``gcs.tlog_dir`` for the tlog, ``--mavlink`` for a link given on the command line."""
    if exc.field == "tlog":
        return ConfigError("--tlog" if args.tlog else "gcs.tlog_dir", exc.reason)
    if args.mavlink and exc.field.startswith("gcs.mavlink["):
        return ConfigError("--mavlink", exc.reason)  # the reason names the URL
    if args.http and exc.field == "gcs.http.bind":
        return ConfigError("--http", exc.reason)
    if args.forward and exc.field.startswith("gcs.forward["):
        return ConfigError("--forward", exc.reason)
    return exc
