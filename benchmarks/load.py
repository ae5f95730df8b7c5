"""Load: ``persense gcs`` driven by N simulated UAVs at 10 Hz telemetry and 50 MQTT
detections/s, in real time, as separate processes (the simulator, the daemon, mosquitto).

    python benchmarks/load.py [--uavs 20] [--rate 50] [--duration 60]

Prints the daemon's planning-step latency (p50, p99: from the input that completed a step to
its setpoints leaving), messages dropped (UDP datagrams the kernel dropped on the daemon's
socket, MQTT detections published but never counted by the daemon), the daemon's CPU and
memory, and its backlog at the start and the end of the run: how far its vehicles' clock
lags the simulator's, and how many MQTT detections are in flight. A backlog that does not
grow is the pass criterion; the figures are printed, never asserted.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import shutil
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import aiomqtt

from gcs.settings import load_map, load_settings

TICK = os.sysconf("SC_CLK_TCK")


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK  # utime + stime


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _udp_drops(port: int) -> int:
    """Datagrams the kernel dropped on the socket bound to ``port`` (/proc/net/udp)."""
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        cols = line.split()
        if int(cols[1].split(":")[1], 16) == port:
            return int(cols[-1])
    return 0


def _status(path: Path) -> dict[str, Any]:
    with contextlib.suppress(OSError, ValueError):
        doc: dict[str, Any] = json.loads(path.read_text())
        return doc
    return {}


async def main(args: argparse.Namespace) -> None:
    exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    out = Path(tempfile.mkdtemp(prefix="persense-load-"))
    mqtt_port, udp_port = _free_port(socket.SOCK_STREAM), _free_port(socket.SOCK_DGRAM)
    (out / "mosquitto.conf").write_text(f"listener {mqtt_port} 127.0.0.1\n"
                                        "allow_anonymous true\npersistence false\n")
    config = out / "load.yaml"
    config.write_text(
        "sim:\n  rates:\n    ATTITUDE: 10.0\n    GLOBAL_POSITION_INT: 10.0\n"
        "gcs:\n  detection_sources: [mavlink, mqtt]\n  wait_for_camera: false\n"
        "  streams:\n    ATTITUDE: 10.0\n"
        "    GLOBAL_POSITION_INT: 10.0\n  detection_max_age: 5.0\n", encoding="utf-8")
    status = out / "status.json"
    ids = ",".join(str(i + 1) for i in range(args.uavs))
    persense = [sys.executable, "-m", "gcs.cli"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    procs: list[asyncio.subprocess.Process] = []
    logs = contextlib.ExitStack()

    async def start(name: str, cmd: list[str]) -> asyncio.subprocess.Process:
        log = logs.enter_context((out / f"{name}.log").open("wb"))
        proc = await asyncio.create_subprocess_exec(*cmd, stdout=log,
                                                    stderr=asyncio.subprocess.STDOUT, env=env)
        procs.append(proc)
        return proc

    try:
        await start("mosquitto", [exe, "-c", str(out / "mosquitto.conf")])
        await asyncio.sleep(0.5)
        gcs = await start("gcs", [*persense, "gcs", "--config", str(config), "--mavlink",
                                  f"udpin:127.0.0.1:{udp_port}", "--vehicles", ids,
                                  "--mqtt", f"127.0.0.1:{mqtt_port}",
                                  "--tlog", str(out / "gcs.tlog"), "--status-file", str(status)])
        await asyncio.sleep(1.5)
        sim_started = time.time()
        await start("sim", [*persense, "sim", "--config", str(config), "--uavs",
                            str(args.uavs), "--speed", "1", "--duration",
                            str(args.duration + 15), "--initial-mode", "15", "--cue",
                            "--mavlink", f"udpout:127.0.0.1:{udp_port}"])
        city = load_map(load_settings(None).map)
        x0, y0, x1, y1 = city.extent
        published = 0
        samples: list[dict[str, Any]] = []
        rng = random.Random(1)
        async with aiomqtt.Client("127.0.0.1", mqtt_port) as client:
            await asyncio.sleep(5.0)  # every vehicle discovered, streams requested
            cpu0, t0 = _cpu_s(gcs.pid), time.monotonic()
            drops0 = _udp_drops(udp_port)
            next_sample = t0
            period = 1.0 / args.rate
            while (now := time.monotonic()) < t0 + args.duration:
                doc = _status(status)
                track = doc.get("track") or {}
                lat, lon = track.get("lat"), track.get("lon")
                if lat is None:
                    lat, lon, _ = city.origin.to_geodetic(rng.uniform(x0, x1),
                                                          rng.uniform(y0, y1), 0.0)
                assert lat is not None and lon is not None
                det = {"target_id": 1, "time_unix_us": time.time_ns() // 1000,
                       "lat": float(lat) + rng.gauss(0, 2e-5),
                       "lon": float(lon) + rng.gauss(0, 2e-5), "h_acc": 3.0,
                       "source": {"sysid": rng.randint(1, args.uavs)}}
                await client.publish("persense/detections/1", json.dumps(det))
                published += 1
                if now >= next_sample:
                    counters = doc.get("counters", {})
                    received = (counters.get("detections_mqtt", 0)
                                + sum(counters.get("mqtt_rejected", {}).values()))
                    samples.append({"lag_s": (time.time() - sim_started)
                                    - float(doc.get("vehicles_t") or 0.0),
                                    "mqtt_in_flight": published - received,
                                    "rss_mb": _rss_mb(gcs.pid)})
                    next_sample += 1.0
                await asyncio.sleep(max(0.0, t0 + published * period - time.monotonic()))
            wall = time.monotonic() - t0
            cpu = _cpu_s(gcs.pid) - cpu0
            drops = _udp_drops(udp_port) - drops0
            await asyncio.sleep(2.5)  # the last detections counted, two more statuses
        doc = _status(status)
    finally:
        for proc in reversed(procs):
            if proc.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                async with asyncio.timeout(15.0):
                    await proc.wait()
            except TimeoutError:
                proc.kill()
                await proc.wait()
        logs.close()
    counters = doc["counters"]
    received = counters["detections_mqtt"] + sum(counters["mqtt_rejected"].values())
    lat_ms = doc["latency_ms"]
    live = sum(1 for u in doc["uavs"] if u["live"])
    first, last = samples[min(5, len(samples) - 1)], samples[-1]
    print(f"load: {args.uavs} UAVs ({live} live at the end), 10 Hz telemetry, "
          f"{args.rate:g} MQTT detections/s, {wall:.0f} s")
    print(f"  planning steps {counters['steps']} ({counters['steps_short']} short); latency "
          f"p50 {lat_ms['median']:.1f} ms, p99 {lat_ms['p99']:.1f} ms")
    print(f"  MAVLink packets received {counters['packets_received']}, sent "
          f"{counters['packets_sent']}; UDP datagrams dropped by the kernel {drops}")
    print(f"  MQTT detections published {published}, counted by the daemon {received} "
          f"(dropped {published - received}); accepted {counters['detections_mqtt']}, "
          f"rejected {counters['mqtt_rejected']}")
    print(f"  daemon CPU {100 * cpu / wall:.0f} % of one core; RSS {first['rss_mb']:.0f} MB "
          f"-> {last['rss_mb']:.0f} MB")
    print(f"  backlog: vehicles' clock lag {first['lag_s']:.2f} s -> {last['lag_s']:.2f} s; "
          f"MQTT in flight {first['mqtt_in_flight']} -> {last['mqtt_in_flight']}")
    print(f"  files: {out}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--uavs", type=int, default=20)
    parser.add_argument("--rate", type=float, default=50.0, help="MQTT detections per second")
    parser.add_argument("--duration", type=float, default=60.0, help="measured seconds")
    asyncio.run(main(parser.parse_args()))
