"""The console's page against a source in this process, in Chromium: a source with a
timeline (what a tlog replay is) gets a time slider, seeking rebuilds what the page draws,
commands get the source's refusal; a page with a wrong token shows the 401 and asks for the
token. The source here plays status and plan documents kept in memory through the same
ConsoleModel."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pytest

from gcs.console.model import ConsoleModel, map_document
from gcs.console.server import CommandRefused, ConsoleServer, TimelineSource
from gcs.settings import load_map, load_settings
from tests.gcs.browser import chromium, needs_chromium, until_page

TOKEN = "timeline-test-token-0123456789"


class RecordedSource:
    """Status and plan documents of a recorded flight, one per second, shown at the time
    sought (the end of the recording at first)."""

    def __init__(self, docs: list[tuple[dict[str, Any], dict[str, Any]]]) -> None:
        self.docs = docs
        self.city_doc = map_document(load_map(load_settings(None).map))
        self.model = ConsoleModel()
        self.seek(docs[-1][0]["vehicles_t"])

    def map_document(self) -> dict[str, Any]:
        return self.city_doc

    def state(self) -> ConsoleModel:
        return self.model

    def command(self, payload: bytes) -> None:
        raise CommandRefused("a replay takes no commands")

    def timeline(self) -> dict[str, float]:
        return {"start": self.docs[0][0]["vehicles_t"], "end": self.docs[-1][0]["vehicles_t"],
                "t": self.model.status["vehicles_t"] if self.model.status else 0.0}

    def seek(self, t: float) -> None:
        if not self.docs[0][0]["vehicles_t"] <= t <= self.docs[-1][0]["vehicles_t"]:
            raise CommandRefused(f"t {t} is outside the recording")
        self.model = ConsoleModel()
        for status, plan in self.docs:
            if status["vehicles_t"] > t:
                break
            self.model.update(status, plan)


def _recording(n: int) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    docs = []
    for k in range(n):
        t = float(k)
        uavs = [{"sysid": 1, "x": 100.0 + 10 * k, "y": 200.0, "t": t, "heading_deg": 90.0,
                 "live": True, "mode_name": "GUIDED (15)", "z": 100.0, "held": None,
                 "uplink": "ok"}]
        status = {"vehicles_t": t, "paused": False, "level": "all", "planner": "paper",
                  "track": None, "predicted_visibility": 0.5, "uavs": uavs,
                  "counters": {"steps": k}, "latency_ms": {"median": 1.0, "p99": 2.0}}
        plan = {"version": 1, "t": t, "estimate": None, "detections": [], "paths": {},
                "predicted_visibility": 0.5, "prediction": None}
        docs.append((status, plan))
    return docs


@contextmanager
def _serving(source: RecordedSource) -> Iterator[str]:
    """The console server on a loopback port, in its own event loop thread."""
    loop = asyncio.new_event_loop()
    started = threading.Event()
    server = ConsoleServer(source, host="127.0.0.1", port=0, token=TOKEN, push_hz=10.0)
    stop = asyncio.Event()

    async def main() -> None:
        async with server:
            started.set()
            push = asyncio.create_task(server.push())
            await stop.wait()
            push.cancel()

    thread = threading.Thread(target=loop.run_until_complete, args=(main(),))
    thread.start()
    try:
        assert started.wait(20.0)
        assert server.address is not None
        yield f"http://{server.address[0]}:{server.address[1]}"
    finally:
        loop.call_soon_threadsafe(stop.set)
        thread.join(20.0)
        loop.close()


def test_a_recorded_source_is_a_console_source_with_a_timeline() -> None:
    assert isinstance(RecordedSource(_recording(3)), TimelineSource)


@needs_chromium
def test_the_page_shows_a_time_slider_for_a_timeline_and_seeks_with_it() -> None:
    source = RecordedSource(_recording(600))
    source.city_doc = {**source.city_doc, "attribution": "© the survey office"}
    with _serving(source) as url, chromium() as browser:
        page = browser.new_page()
        page.goto(f"{url}/#token={TOKEN}")
        until_page(page, "persense.frames > 3 && persense.timeline !== null", "replay frames")
        assert page.is_visible("#attribution")  # the map's credit, in its corner
        assert page.text_content("#attribution") == "© the survey office"
        assert page.evaluate("persense.trails[1].length") == 61  # the last 60 s of 600
        assert page.is_visible("#timeline")
        assert page.get_attribute("#timeline-t", "max") == "599"
        assert page.text_content("#conn") == "replay"
        # Seek back to t = 5 s: the page gets a new snapshot from there.
        page.fill("#timeline-t", "5")
        page.dispatch_event("#timeline-t", "change")
        until_page(page, "persense.state.vehicles_t == 5", "the page at the sought time", 10.0)
        # The trail and the visibility plot start again from the recording's first 5 s.
        assert page.evaluate("persense.trails[1].length") == 6
        assert page.evaluate("persense.visibility.length") == 6
        # A replay has no command controls; a command sent anyway gets the source's reason.
        assert page.is_hidden("#pause-all") and page.is_hidden("#cue-arm")
        page.evaluate("persense.send({cmd: 'pause'})")
        until_page(page, "persense.commands.length == 1 && persense.commands[0].ok === false",
                    "the refusal", 10.0)
        assert "a replay takes no commands" in page.evaluate("persense.commands[0].result")


@pytest.mark.parametrize("body", ['{"t": 1e6}', '{"x": 1}', "not json"])
def test_a_seek_outside_the_recording_or_malformed_is_refused(body: str) -> None:
    import aiohttp

    async def main(url: str) -> None:
        async with aiohttp.ClientSession() as http, http.post(
                f"{url}/api/seek", data=body,
                headers={"Authorization": f"Bearer {TOKEN}"}) as r:
            assert r.status == 400
            assert (await r.json())["reason"] == "bad_request"

    source = RecordedSource(_recording(10))
    with _serving(source) as url:
        asyncio.run(main(url))


@needs_chromium
def test_a_page_with_a_wrong_token_shows_the_refusal_and_asks_for_the_token() -> None:
    source = RecordedSource(_recording(20))
    with _serving(source) as url, chromium() as browser:
        page = browser.new_page()
        page.goto(f"{url}/#token=not-the-token-0123456789")
        assert page.evaluate("persense.frames") == 0
        page.click("#pause-all")
        until_page(page, "persense.commands.length == 1 && persense.commands[0].ok === false",
                    "the refusal", 10.0)
        assert page.evaluate("persense.commands[0].result") == "401: wrong token"
        assert page.is_visible("#login") and page.evaluate("persense.frames") == 0
        page.fill("#login-token", TOKEN)
        page.click("#login button")
        until_page(page, "persense.frames > 0", "frames with the right token", 20.0)
        assert page.is_hidden("#login")
