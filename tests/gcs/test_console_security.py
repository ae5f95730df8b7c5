"""The console's door: the token, the Origin, the size limit, the configuration that refuses
an exposed console without a token file, and a page too slow for its frames. A real daemon
serves the console on a loopback port; requests are real HTTP and WebSocket."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import os
import re
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import aiohttp
import jsonschema
import pytest

from gcs.console.server import console_token
from gcs.daemon import GcsDaemon
from gcs.gcs_config import GcsSettings, HttpSettings, gcs_settings, unprotected_inputs
from gcs.settings import load_map, load_settings
from planner.errors import ConfigError

TOKEN = "security-test-token-0123456789"
DOCS = Path(__file__).parents[2] / "docs"


@pytest.fixture(scope="module")
def world() -> tuple[Any, Any, GcsSettings]:
    s = load_settings(None)
    return s, load_map(s.map), gcs_settings(s)


@asynccontextmanager
async def _daemon(world: tuple[Any, Any, GcsSettings], tmp_path: Path, *,
                  token_file: Path | None) -> AsyncIterator[tuple[GcsDaemon, str]]:
    s, city, gcs = world
    http = HttpSettings(bind="127.0.0.1:0",
                        token_file=str(token_file) if token_file is not None else None)
    gcs = dataclasses.replace(gcs, mavlink=("udpin:127.0.0.1:0",), http=http)
    async with GcsDaemon(city, s.planner, gcs, tlog_path=tmp_path / "gcs.tlog") as daemon:
        host, port = daemon.console.address
        yield daemon, f"http://{host}:{port}"


def _token_file(tmp_path: Path) -> Path:
    path = tmp_path / "console.token"
    path.write_text(TOKEN + "\n", encoding="utf-8")
    return path


def test_a_request_without_the_right_token_gets_a_clear_error_and_changes_nothing(
        world: tuple[Any, Any, GcsSettings], tmp_path: Path) -> None:
    pause = json.dumps({"cmd": "pause"})
    good = {"Authorization": f"Bearer {TOKEN}"}

    async def main() -> None:
        async with _daemon(world, tmp_path, token_file=_token_file(tmp_path)) as (daemon, url), \
                aiohttp.ClientSession() as http:
            async def post(headers: dict[str, str], body: str = pause) -> tuple[int, Any]:
                async with http.post(f"{url}/api/command", data=body, headers=headers) as r:
                    return r.status, await r.json()

            status, doc = await post({})
            assert (status, doc["ok"], doc["reason"]) == (401, False, "no_token")
            assert "token" in doc["error"]
            status, doc = await post({"Authorization": "Bearer not-the-token-at-all"})
            assert (status, doc["reason"], doc["error"]) == (401, "bad_token", "wrong token")
            status, doc = await post({"Authorization": "Basic " + TOKEN})
            assert (status, doc["reason"]) == (401, "no_token")
            # The right token from another site's page (a browser sends its Origin).
            status, doc = await post({**good, "Origin": "http://evil.example"})
            assert (status, doc["reason"]) == (403, "origin")
            status, doc = await post(good, json.dumps({"cmd": "pause", "pad": "x" * 5000}))
            assert (status, doc["reason"]) == (413, "too_large")
            async with http.get(f"{url}/api/state") as r:
                assert r.status == 401
            # The WebSocket: no token, a wrong one, the right one from another origin.
            for protocols, headers, want in (
                    (("persense.v1",), {}, 401),
                    (("persense.v1", "persense.token.wrong-token-0123456789"), {}, 401),
                    (("persense.v1", f"persense.token.{TOKEN}"),
                     {"Origin": "http://evil.example"}, 403)):
                with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
                    await http.ws_connect(f"{url}/ws", protocols=protocols, headers=headers)
                assert refused.value.status == want
            # Nothing changed.
            doc = daemon.status()
            jsonschema.validate(json.loads(json.dumps(doc)), json.loads(
                (DOCS / "schemas" / "status.schema.json").read_text(encoding="utf-8")))
            assert doc["paused"] is False and doc["counters"]["operator_commands"] == 0
            assert doc["counters"]["console_rejected"] == {
                "no_token": 4, "bad_token": 2, "origin": 2, "too_large": 1}
            # The same command with the token from the console's own page is obeyed; a bad
            # one gets the daemon's reason.
            status, doc = await post({**good, "Origin": url})
            assert (status, doc) == (200, {"ok": True})
            assert daemon.status()["paused"] is True
            status, doc = await post(good, json.dumps({"cmd": "level", "level": "fast"}))
            assert status == 400 and doc["reason"] == "command" and "level" in doc["error"]
            async with http.ws_connect(f"{url}/ws", protocols=("persense.v1",
                                                               f"persense.token.{TOKEN}"),
                                       headers={"Origin": url}) as ws:
                assert ws.protocol == "persense.v1"
                first = json.loads((await ws.receive(timeout=10)).data)
                assert first["type"] == "map" and first["map"]["buildings"]

    asyncio.run(main())


def test_without_a_token_file_a_token_is_made_and_logged_once_in_the_url(
        world: tuple[Any, Any, GcsSettings], tmp_path: Path,
        caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        with caplog.at_level(logging.INFO, logger="persense.gcs"):
            async with _daemon(world, tmp_path, token_file=None) as (_, url), \
                    aiohttp.ClientSession() as http:
                lines = [r.getMessage() for r in caplog.records if "console:" in r.getMessage()]
                assert len(lines) == 1
                found = re.search(re.escape(url) + r"/#token=([A-Za-z0-9_-]{32})", lines[0])
                assert found, lines
                headers = {"Authorization": f"Bearer {found.group(1)}"}
                async with http.get(f"{url}/api/state", headers=headers) as r:
                    assert r.status == 200 and (await r.json())["type"] == "state"

    asyncio.run(main())


def test_a_page_that_does_not_take_its_frames_has_them_dropped_not_queued(
        world: tuple[Any, Any, GcsSettings], tmp_path: Path) -> None:
    async def main() -> None:
        async with _daemon(world, tmp_path, token_file=_token_file(tmp_path)) as (daemon, url), \
                aiohttp.ClientSession() as http, \
                http.ws_connect(f"{url}/ws", headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
            kinds = [json.loads((await ws.receive(timeout=10)).data)["type"] for _ in range(2)]
            assert kinds == ["map", "snapshot"]
            console = daemon.console
            before = console.frames_dropped
            # Frames faster than the page's writer runs: each replaces the one not yet sent;
            # the push itself never waits for the page.
            for _ in range(50):
                console.push_once()
            assert console.frames_dropped - before == 49
            frame = json.loads((await ws.receive(timeout=10)).data)
            while frame["type"] != "state":
                frame = json.loads((await ws.receive(timeout=10)).data)
            # The frame the page got is the newest (counted as it was encoded: 48 before it).
            assert frame["console"]["frames_dropped"] >= before + 48
            assert daemon.status()["counters"]["console_frames_dropped"] >= 49

    asyncio.run(main())


@pytest.mark.parametrize(("http", "field", "reason"), [
    ({"bind": "0.0.0.0:8080"}, "gcs.http.token_file", "not loopback"),
    ({"bind": "console.example:8080"}, "gcs.http.token_file", "not loopback"),
    ({"bind": "127.0.0.1:8080", "push_hz": 2}, "gcs.http.push_hz", "5..60"),
    ({"bind": "127.0.0.1:99999"}, "gcs.http.bind", "HOST:PORT"),
    ({"bind": ":8080"}, "gcs.http.bind", "HOST:PORT"),
])
def test_the_console_settings_refuse_an_exposed_console_without_a_token_file(
        http: dict[str, Any], field: str, reason: str) -> None:
    with pytest.raises(ConfigError) as refused:
        GcsSettings(http=HttpSettings(**http))
    assert refused.value.field == field and reason in refused.value.reason


def test_a_console_on_another_address_needs_a_token_file_and_is_named_unprotected(
        tmp_path: Path) -> None:
    gcs = GcsSettings(http=HttpSettings(bind="0.0.0.0:8080",
                                        token_file=str(_token_file(tmp_path))))
    assert any("plain HTTP" in w for w in unprotected_inputs(gcs))
    assert HttpSettings(bind="8080").address() == ("127.0.0.1", 8080)
    assert not any("console" in w for w in unprotected_inputs(GcsSettings(
        http=HttpSettings(bind="8080"))))


def test_the_token_file_is_read_as_the_broker_password_file_is(tmp_path: Path) -> None:
    assert console_token(str(_token_file(tmp_path))) == (TOKEN, False)
    made, generated = console_token(None)
    assert generated and len(made) == 32 and made != console_token(None)[0]
    short = tmp_path / "short"
    short.write_text("abc\n", encoding="utf-8")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for path, why in ((short, "16..256"), (fifo, "not a regular file"),
                      (tmp_path / "missing", "No such file")):
        with pytest.raises(ConfigError) as refused:
            console_token(str(path))
        assert refused.value.field == "gcs.http.token_file" and why in refused.value.reason


@pytest.mark.parametrize(("bind", "named"), [
    ("0.0.0.0:8080", "--http: needed to serve the console on 0.0.0.0"),
    ("nope", "--http: 'nope' is not HOST:PORT"),
])
def test_the_replay_s_console_is_refused_where_the_daemon_s_would_be(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], bind: str, named: str) -> None:
    from gcs.cli import main

    assert main(["replay", str(tmp_path / "gcs.tlog"), "--http", bind]) == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if "invalid" in line]
    assert len(lines) == 1 and named in lines[0], lines
