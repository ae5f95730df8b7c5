"""``persense replay FILE.tlog``: a recorded flight, after the flight (docs/gcs.md).

Reads the run's tlog segments and the planner's side record beside them
(:mod:`gcs.flight_record`). Without options it prints a summary: the duration, the vehicles,
the mode changes by time, the commands sent by type, the detections, the planning steps,
the measured visibility (the fraction of steps in which a camera reported the target), the
mean predicted visibility and the track losses. ``--at T`` prints the state T seconds into the
log as JSON (the status document, the plan view, the last minute's commands and
detections); ``--json`` prints the summary as JSON. ``--http HOST:PORT`` serves the
operator's console over the record, with a time slider.
"""

from __future__ import annotations

import argparse
import json
import math
from typing import Any

from planner.errors import ConfigError

__all__ = ["add_parser", "run", "state_at"]

TRAIL_S = 60.0
"""The window of commands and detections ``--at`` gives, s (the console's trails)."""


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "replay", help="a recorded flight (gcs.tlog and its plan record): summary, state "
                       "at a time, or the console with a time slider",
        description="Reads FILE.tlog, its numbered segments and the planner's side record "
                    "beside each (FILE.tlog.plan.jsonl.gz), and prints what happened. A tlog "
                    "without a side record (an older run, another ground station) replays "
                    "the UAVs, commands and detections; give its map with --map.")
    p.add_argument("tlog", metavar="FILE.tlog", help="the run's first tlog segment")
    p.add_argument("--map", metavar="FILE",
                   help="the map, for a tlog without a side record (default: the side "
                        "record's map, else the configured one)")
    p.add_argument("--config", metavar="FILE",
                   help="configuration whose map a tlog without a side record is placed on")
    p.add_argument("--at", type=float, metavar="T",
                   help="print the state T seconds after the log's start as JSON")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--http", metavar="HOST:PORT",
                   help="serve the operator's console over the record, with a time slider")
    p.set_defaults(run=run)


def state_at(record: Any, t: float) -> dict[str, Any]:
    """What ``--at`` prints for Unix time ``t``: the status and plan view of then, the
    commands and detections of the last :data:`TRAIL_S` seconds."""
    return {
        "t": t - record.t_start, "time_unix": t,
        "status": record.status_at(t), "plan": record.plan_at(t),
        "commands": [{"t": round(c.t - record.t_start, 3), "type": c.type,
                      "command": c.command_name, "target_system": c.target_system,
                      "x": c.x, "y": c.y, "fields": c.fields}
                     for c in record.commands_between(t - TRAIL_S, t)],
        "detections": [{"t": round(d.t - record.t_start, 3), "t_vehicle": d.t_vehicle,
                        "sysid": d.sysid, "x": d.x, "y": d.y, "sigma": d.sigma}
                       for d in record.detections_between(t - TRAIL_S, t)],
        "notes": list(record.notes),
    }


def _text(doc: dict[str, Any]) -> str:
    def num(x: Any, fmt: str) -> str:
        return "n/a" if x is None else format(x, fmt)

    lines = [f"duration {doc['duration_s']:.1f} s (tlog clock)"]
    for v in doc["vehicles"]:
        lines.append(f"vehicle {v['sysid']}: vehicles' time {num(v['vehicle_t_first'], '.1f')}"
                     f" .. {num(v['vehicle_t_last'], '.1f')} s")
    lines.append("mode changes:")
    lines += [f"  {m['t']:9.1f} s  vehicle {m['sysid']}  {m['mode_name']}"
              for m in doc["mode_changes"]] or ["  none"]
    lines.append("commands sent:")
    lines += [f"  {n:6d}  {name}" for name, n in doc["commands"].items()] or ["  none"]
    for source, kinds in doc["commands_of_others"].items():
        lines.append(f"commands of system {source} (a forward's peer):")
        lines += [f"  {n:6d}  {name}" for name, n in kinds.items()]
    det = doc["detections"]
    lines.append(f"detections: {det['total']}"
                 + "".join(f", vehicle {k}: {n}" for k, n in det["by_sysid"].items()))
    if doc["plan_record"]:
        lines.append(f"planning steps: {doc['steps']}")
        lines.append(f"measured visibility {num(doc['measured_visibility'], '.3f')} (steps "
                     f"in which a camera reported the target), predicted visibility mean "
                     f"{num(doc['predicted_visibility_mean'], '.3f')}")
        lines.append(f"track losses: {doc['track_losses']}, the longest "
                     f"{num(doc['track_lost_longest_s'], '.1f')} s")
    for note in doc["notes"]:
        lines.append(f"note: {note}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from gcs.flight_files import load_flight_record
    from gcs.flight_record import summary
    from gcs.plan_record import side_path
    from gcs.settings import load_map, load_settings, read_map_file

    http = None
    if args.http is not None:
        from gcs.gcs_config import GcsSettings, HttpSettings, gcs_settings

        # The daemon's console settings (the token file of --config's gcs.http) and checks:
        # the address, and no address but loopback without a token file.
        configured = gcs_settings(load_settings(args.config)).http
        try:
            http = HttpSettings(bind=args.http, token_file=configured.token_file,
                                push_hz=configured.push_hz)
            GcsSettings(http=http)
        except ConfigError as exc:
            raise ConfigError("--http", exc.reason) from None
    city = None
    if args.map is not None:
        city = read_map_file(args.map)
    elif not side_path(args.tlog).exists():
        city = load_map(load_settings(args.config).map)  # a tlog alone: the configured map
    record = load_flight_record(args.tlog, city=city)
    if http is not None:
        return _serve(record, http)
    if args.at is not None:
        if not math.isfinite(args.at) or not 0.0 <= args.at <= record.t_end - record.t_start:
            raise ConfigError("--at", f"{args.at:g} s is not within the log's "
                                      f"{record.t_end - record.t_start:.1f} s")
        print(json.dumps(state_at(record, record.t_start + args.at), indent=1))
        return 0
    doc = summary(record)
    print(json.dumps(doc, indent=1) if args.json else _text(doc))
    return 0


def _serve(record: Any, http: Any) -> int:
    """The operator's console over ``record`` until SIGINT or SIGTERM."""
    import asyncio
    import contextlib
    import logging
    import signal
    import sys

    from gcs.console.replay import ReplaySource
    from gcs.console.server import ConsoleServer, console_token

    logging.basicConfig(level=logging.INFO, format="persense replay: %(message)s",
                        stream=sys.stderr)
    host, port = http.address()
    token, made = console_token(http.token_file)

    async def main() -> int:
        server = ConsoleServer(ReplaySource(record), host=host, port=port, token=token,
                               push_hz=http.push_hz)
        async with contextlib.AsyncExitStack() as stack:
            try:
                await stack.enter_async_context(server)
            except OSError as exc:
                raise ConfigError("--http", f"cannot listen on {host}:{port}: "
                                            f"{exc.strerror or exc}") from None
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            loop.add_signal_handler(signal.SIGTERM, stop.set)
            loop.add_signal_handler(signal.SIGINT, stop.set)
            logging.info("console: %s%s", server.url(with_token=made),
                         " (a token made for this run)" if made
                         else " (token from gcs.http.token_file)")
            async with asyncio.TaskGroup() as group:
                push = group.create_task(server.push(), name="console push")
                await stop.wait()
                push.cancel()
        return 0

    return asyncio.run(main())
