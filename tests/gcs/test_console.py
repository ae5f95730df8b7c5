"""The operator's console in a real browser: ``persense sim`` and ``persense gcs --http`` as
processes, Chromium from the distribution driven by Playwright, and what the page shows and
does checked from the page itself (its SVG and the ``window.persense`` state it exposes),
the simulator's own HEARTBEATs and the daemon's status and log."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from pymavlink import mavutil

from gcs.flight_files import load_flight_record
from tests.gcs.browser import artefacts_dir, chromium, needs_chromium, until_page, wait_for
from tests.gcs.waiting import running

PERSENSE = [sys.executable, "-m", "gcs.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
TOKEN = "console-test-token-0123456789"
LOITER = 12
WAIT_S = 40.0
def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def console_daemon(out: Path, *, mavlink_port: int,
                   extra: tuple[str, ...] = ()) -> Iterator[tuple[str, Path]]:
    """``persense gcs --http 127.0.0.1:0`` with the token file ``TOKEN``; yields the page's
    base URL once the daemon is ready, and its status file."""
    token_file = out / "console.token"
    token_file.write_text(TOKEN + "\n", encoding="utf-8")
    config = out / "console.yaml"
    config.write_text(f"gcs:\n  mqtt:\n    status_hz: 5\n  http:\n    token_file: {token_file}\n",
                      encoding="utf-8")
    ready, status = out / "gcs.ready.json", out / "status.json"
    with running([*PERSENSE, "gcs", "--config", str(config), "--no-cache",
                  "--mavlink", f"udpin:127.0.0.1:{mavlink_port}", "--vehicles", "1,2",
                  "--http", "127.0.0.1:0", "--tlog", str(out / "gcs.tlog"),
                  "--status-file", str(status), "--ready-file", str(ready), *extra],
                 out / "gcs.log", env=ENV) as gcs:
        def is_ready() -> bool:
            assert gcs.poll() is None, (out / "gcs.log").read_text()
            return ready.exists()
        wait_for(is_ready, "the daemon's ready file")
        host, port = json.loads(ready.read_text())["http"]
        yield f"http://{host}:{port}", status


def _status(path: Path) -> dict[str, Any]:
    with contextlib.suppress(OSError, ValueError):
        doc: dict[str, Any] = json.loads(path.read_text())
        return doc
    return {}


def _sim_modes(watcher: Any, modes: dict[int, int], until: float) -> dict[int, int]:
    """The simulator's HEARTBEATs read until ``until`` (monotonic): its vehicles' modes."""
    while time.monotonic() < until:
        msg = watcher.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
        if msg is not None and msg.get_srcSystem() in (1, 2):
            modes[msg.get_srcSystem()] = msg.custom_mode
    return modes


@needs_chromium
def test_the_console_shows_the_flight_and_its_commands_reach_the_uavs(tmp_path: Path) -> None:
    port, watch_port = _free_udp_port(), _free_udp_port()
    # The simulator also sends to the test's own port: its HEARTBEATs are the vehicles' word.
    watcher = mavutil.mavlink_connection(f"udpin:127.0.0.1:{watch_port}", source_system=250)
    try:
        with console_daemon(tmp_path, mavlink_port=port) as (url, status), running(
                [*PERSENSE, "sim", "--duration", "300", "--speed", "2", "--seed", "3",
                 "--initial-mode", "15", "--cue", "--mavlink", f"udpout:127.0.0.1:{port}",
                 "--mavlink", f"udpout:127.0.0.1:{watch_port}",
                 "--truth-log", str(tmp_path / "truth.csv")], tmp_path / "sim.log",
                env=ENV), \
                chromium() as browser:
            page = browser.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.goto(f"{url}/#token={TOKEN}")
            js = page.evaluate

            # The UAV markers move.
            until_page(page, "persense.frames > 3 && document.querySelectorAll("
                                   "'#l-uavs .uav').length == 2", "two UAV markers")
            first = js("[...document.querySelectorAll('#l-uavs .uav')].map("
                       "u => [+u.dataset.x, +u.dataset.y])")
            page.wait_for_timeout(1500)
            then = js("[...document.querySelectorAll('#l-uavs .uav')].map("
                      "u => [+u.dataset.x, +u.dataset.y])")
            assert all(math.dist(a, b) > 5.0 for a, b in zip(first, then, strict=True))
            assert js("Object.values(persense.trails).every(t => t.length > 2)")
            assert page.is_hidden("#timeline")  # live: no time slider

            # The track and the probability layer appear once the target is seen.
            until_page(
                page,
                "persense.plan && persense.plan.detections.length > 0 && "
                "document.querySelector('#estimate') && "
                "document.querySelectorAll('#l-heat rect.heat').length > 0 && "
                "document.querySelectorAll('#l-paths .path').length == 2",
                "the track, the probability layer and both planned paths")
            estimate = js("[+document.querySelector('#estimate').dataset.x, "
                          "+document.querySelector('#estimate').dataset.y]")
            assert js("persense.state.track !== null")
            page.fill("#horizon-step", "4")
            page.dispatch_event("#horizon-step", "input")
            assert "m = 4 of" in (page.text_content("#horizon-label") or "")
            assert js("persense.visibility.length > 0")

            flight = artefacts_dir() / "console-flight.png"
            page.screenshot(path=str(flight))
            print(f"console screenshot: {flight}")

            # A click on the map cues the planner there.
            cue = (estimate[0] + 150.0, estimate[1] - 120.0)
            page.click("#cue-arm")
            cx, cy = js(f"persense.toClient({cue[0]}, {cue[1]})")
            page.mouse.click(cx, cy)
            until_page(page, "persense.commands.length == 1 && persense.commands[0].ok !== null",
                        "the cue's answer", 10.0)
            assert js("persense.commands[0]")["ok"] is True, js("persense.commands[0]")
            clicked = js("persense.lastCue")
            cue_line = re.compile(r"operator cue at t=[\d.]+: \(([-\d.]+), ([-\d.]+)\) m")
            line = wait_for(lambda: cue_line.search((tmp_path / "gcs.log").read_text()),
                            "the daemon's log of the cue", timeout=10.0)
            got = (float(line.group(1)), float(line.group(2)))
            # The page's WGS-84 conversion is the daemon's: the cue lands where clicked.
            assert math.dist(got, (clicked["x"], clicked["y"])) < 0.5
            # The planner's next step starts from it (σ 30 m; the target, 190 m away, is
            # gated out of the track for a while).
            until_page(page, f"persense.plan.estimate && Math.hypot(persense.plan.estimate.x"
                              f" - {got[0]}, persense.plan.estimate.y - {got[1]}) < 45",
                        "a plan from the cue", 10.0)
            assert wait_for(lambda: _status(status).get("counters", {}).get(
                "console_commands") == 1, "the status's console command count", timeout=10.0)

            # Pause: both vehicles in LOITER, which the simulator itself confirms.
            assert _sim_modes(watcher, {}, time.monotonic() + 2.0) == {1: 15, 2: 15}
            page.click("#pause-all")
            until_page(page, "persense.commands.length == 2 && persense.commands[1].ok === true",
                        "the pause's answer", 10.0)
            modes: dict[int, int] = {}
            deadline = time.monotonic() + 15.0
            while time.monotonic() < deadline and modes != {1: LOITER, 2: LOITER}:
                modes = _sim_modes(watcher, modes, time.monotonic() + 0.5)
            assert modes == {1: LOITER, 2: LOITER}
            until_page(page, "[...document.querySelectorAll('#uavs td[data-mode]')].every("
                              "td => td.dataset.mode.startsWith('LOITER')) && "
                              "persense.state.paused", "LOITER on the page", 10.0)
            # The panels are drawn a few times a second: wait for the badge, not a frame.
            until_page(page, "document.querySelector('#guidance').textContent == 'PAUSED'",
                        "the PAUSED badge", 10.0)
            # Only "Resume all" ends a pause of every vehicle: the per-vehicle buttons wait.
            assert page.locator("#uavs button").evaluate_all(
                "bs => bs.length == 2 && bs.every(b => b.disabled)")
            # The daemon's own record of the commands (status last_commands), newest first.
            until_page(page, "document.querySelectorAll('#log-all li').length == 2",
                        "the daemon's record of the two commands", 10.0)
            assert [t.split("\n")[1:] for t in page.locator("#log-all li").all_inner_texts()
                    ] == [["pause", "ok"], ["cue", "ok"]]
            shot = artefacts_dir() / "console.png"
            page.screenshot(path=str(shot))
            print(f"console screenshot: {shot}")
            assert errors == []
            final = _status(status)
            assert final["paused"] is True and final["counters"]["console_rejected"] == {}
    finally:
        watcher.close()
    _the_replay_shows_the_same_flight(tmp_path, paused_at=final["vehicles_t"])


def _the_replay_shows_the_same_flight(out: Path, *, paused_at: float) -> None:
    """``persense replay gcs.tlog --http`` serves the flight just flown on the same page,
    with a time slider."""
    with running([*PERSENSE, "replay", str(out / "gcs.tlog"), "--http", "127.0.0.1:0"],
                 out / "replay.log", env=ENV) as replay, chromium() as browser:
        def url() -> str | None:
            assert replay.poll() is None, (out / "replay.log").read_text()
            found = re.search(r"console: (http://127\.0\.0\.1:\d+/#token=\S+)",
                              (out / "replay.log").read_text())
            return found.group(1) if found else None
        page = browser.new_page()
        page.goto(wait_for(url, "the replay's console address"))
        until_page(page, "persense.frames > 0 && persense.timeline !== null && "
                          "document.querySelectorAll('#l-uavs .uav').length == 2",
                    "the replay's frames")
        assert page.is_visible("#timeline") and page.is_hidden("#pause-all")
        # At the end of the recording: the UAVs loiter (the tlog's HEARTBEATs; the record's
        # steps end at the pause), and the plan layers are there.
        modes = page.evaluate("persense.state.uavs.map(u => u.mode_name)")
        assert all(m.startswith("LOITER") for m in modes), modes
        # The pause is in the side record (the panels are drawn a few times a second).
        until_page(page, "document.querySelector('#guidance').textContent == 'PAUSED'",
                    "the replay's PAUSED badge", 10.0)
        assert page.evaluate("persense.state.vehicles_t") >= paused_at
        steps_at_end = page.evaluate("persense.visibility.length")
        assert steps_at_end > 5
        assert page.evaluate("!!document.querySelector('#estimate')")
        shot = artefacts_dir() / "console-replay.png"
        page.screenshot(path=str(shot))
        print(f"console screenshot: {shot}")
        # Back to the middle planning step of the recording (the tlog's clock): guided then,
        # with a shorter history. Where it falls depends on how soon the flight started.
        record = load_flight_record(out / "gcs.tlog")
        middle = record.steps[len(record.steps) // 2]
        at = f"{math.ceil((middle.t - record.t_start) * 10) / 10:.1f}"  # the slider's 0.1 s
        page.fill("#timeline-t", at)
        page.dispatch_event("#timeline-t", "change")
        until_page(page, f"persense.timeline.t == {at}", f"the replay at {at} s", 10.0)
        assert 0 < page.evaluate("persense.visibility.length") < steps_at_end
        assert page.evaluate("persense.state.vehicles_t") < paused_at
        modes = page.evaluate("persense.state.uavs.map(u => u.mode_name)")
        assert all(m.startswith("GUIDED") for m in modes), modes
