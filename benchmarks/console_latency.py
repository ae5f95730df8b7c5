"""Does the operator's console slow guidance? The daemon's step latency with and without a
page, and the page's update rate.

Runs ``persense sim`` (real time at ``--speed``) and ``persense gcs`` as processes, the same
scenario four times: without ``--http``; with ``--http`` and no page; with a page open in
Chromium (Playwright, /usr/bin/chromium); with that page and a second client that opens the
WebSocket and never reads it (a stuck browser); and, to tell the server's cost from the
browser's CPU on the same machine, with a Python client reading the WebSocket instead.
Prints for each the daemon's own step latency (status ``latency_ms``: the newest input to
the step's last setpoint) as median and p99, and for the page the state frames it received
per second and the frames the daemon dropped.

    .venv/bin/python benchmarks/console_latency.py [--duration 120] [--speed 4] [--seed 1]
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp

from sim_bridge.closed_loop_run import ClosedLoopSpec, gcs_command, sim_command

TOKEN = "console-benchmark-token-0123456789"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _process(argv: list[str], log: Path) -> Iterator[subprocess.Popen[bytes]]:
    with log.open("wb") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, env=ENV)
        try:
            yield proc
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def _stuck_client(host: str, port: int) -> socket.socket:
    """A WebSocket client that completes the handshake and never reads again."""
    s = socket.create_connection((host, port))
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall((f"GET /ws HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
               f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
               f"Sec-WebSocket-Version: 13\r\nAuthorization: Bearer {TOKEN}\r\n\r\n").encode())
    return s


def _reader(host: str, port: int, stop: threading.Event, frames: list[float]) -> None:
    """A WebSocket client that reads every frame (the server's own cost, without a
    browser's): the arrival time of each state frame in ``frames``."""
    async def main() -> None:
        async with aiohttp.ClientSession() as http, http.ws_connect(
                f"http://{host}:{port}/ws", headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
            while not stop.is_set():
                with contextlib.suppress(TimeoutError):
                    msg = await ws.receive(timeout=0.5)
                    if msg.type == aiohttp.WSMsgType.TEXT and '"type":"state"' in msg.data[:20]:
                        frames.append(time.monotonic())
    asyncio.run(main())


def run_case(out: Path, spec: ClosedLoopSpec, *, http: bool, page: bool,
             stuck: bool, reader: bool = False) -> dict[str, Any]:
    out.mkdir(parents=True)
    token_file = out / "token"
    token_file.write_text(TOKEN + "\n", encoding="utf-8")
    config = out / "gcs.yaml"
    config.write_text(f"gcs:\n  http:\n    token_file: {token_file}\n", encoding="utf-8")
    port = _free_udp_port()
    ready, status = out / "ready.json", out / "status.json"
    extra = ["--config", str(config), "--no-cache"] + (["--http", "127.0.0.1:0"] if http else [])
    gcs = gcs_command(spec, mavlink=f"udpin:127.0.0.1:{port}", tlog=out / "gcs.tlog",
                      status=status, ready=ready) + extra
    sim = sim_command(spec, mavlink=f"udpout:127.0.0.1:{port}", truth_log=out / "truth.csv")
    result: dict[str, Any] = {}
    with _process(gcs, out / "gcs.log"):
        deadline = time.monotonic() + 60
        while not ready.exists():
            if time.monotonic() > deadline:
                raise SystemExit((out / "gcs.log").read_text())
            time.sleep(0.05)
        address = json.loads(ready.read_text()).get("http")
        with contextlib.ExitStack() as stack:
            stack.enter_context(_process(sim, out / "sim.log"))
            if stuck:
                stack.callback(_stuck_client(*address).close)
            wall = spec.duration / spec.speed
            if reader:
                stop, frames = threading.Event(), []
                thread = threading.Thread(target=_reader, args=(*address, stop, frames))
                thread.start()
                time.sleep(wall - 2.0)
                stop.set()
                thread.join(timeout=10)
                span = frames[-1] - frames[0] if len(frames) > 1 else float("nan")
                result["page_hz"] = (len(frames) - 1) / span
                result["page_plans"] = "-"
            elif page:
                from playwright.sync_api import sync_playwright

                pw = stack.enter_context(sync_playwright())
                profile = stack.enter_context(tempfile.TemporaryDirectory())
                browser = pw.chromium.launch_persistent_context(
                    profile, executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS,
                    headless=True, viewport={"width": 1400, "height": 900})
                stack.callback(browser.close)
                tab = browser.new_page()
                tab.goto(f"http://{address[0]}:{address[1]}/#token={TOKEN}")
                time.sleep(3.0)
                f0, t0 = tab.evaluate("persense.frames"), time.monotonic()
                time.sleep(max(wall - 8.0, 5.0))
                f1, t1 = tab.evaluate("persense.frames"), time.monotonic()
                result["page_hz"] = (f1 - f0) / (t1 - t0)
                result["page_plans"] = tab.evaluate("persense.plans")
            else:
                time.sleep(wall - 2.0)
            doc = json.loads(status.read_text())
    result["latency"] = doc["latency_ms"]
    result["steps"] = doc["counters"]["steps"]
    result["dropped"] = doc["counters"].get("console_frames_dropped")
    result["sent"] = doc["counters"].get("console_frames_sent")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=120.0, help="simulated s per case")
    parser.add_argument("--speed", type=float, default=4.0, help="simulated / wall time")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    spec = ClosedLoopSpec(seed=args.seed, duration=args.duration, lockstep=False,
                          speed=args.speed)
    cases = [("no console", False, False, False, False),
             ("console, no page", True, False, False, False),
             ("console + Python WebSocket reader", True, False, False, True),
             ("console + Chromium page", True, True, False, False),
             ("console + page + stuck client", True, True, True, False)]
    with tempfile.TemporaryDirectory() as tmp:
        for i, (name, http, page, stuck, reader) in enumerate(cases):
            r = run_case(Path(tmp) / str(i), spec, http=http, page=page, stuck=stuck,
                         reader=reader)
            page = page or reader
            lat = r["latency"]
            line = (f"{name:34s} steps {r['steps']:4d}  step latency median "
                    f"{lat['median']:6.2f} ms  p99 {lat['p99']:6.2f} ms")
            if page:
                line += (f"  page {r['page_hz']:5.2f} frames/s, {r['page_plans']} plans; "
                         f"daemon sent {r['sent']}, dropped {r['dropped']}")
            print(line, flush=True)


if __name__ == "__main__":
    sys.exit(main())
