"""The operator's console over HTTP and WebSocket (aiohttp), in the caller's event loop.

Routes:

- ``GET /``, ``/console.js``, ``/console.css``: the page (no data in it; no token needed).
- ``GET /ws``: the WebSocket the page draws from. The token comes as a subprotocol
  (``persense.token.<token>`` beside ``persense.v1``: a browser cannot set a header on a
  WebSocket) or as ``Authorization: Bearer <token>``; a browser's ``Origin`` must be this
  server's own. The server sends the map once, then a snapshot (trails, visibility history,
  the current plan), then a state frame ``push_hz`` times a second and a plan message when
  the planning step changes.
- ``GET /api/state``, ``GET /api/map``: the same documents, once.
- ``POST /api/command``: one operator command (docs/schemas/cmd.schema.json), with
  ``Authorization: Bearer <token>``. 200 ``{"ok": true}``, or 400 ``{"ok": false, "error":
  the daemon's reason}``.
- ``POST /api/seek``: ``{"t": s}``, for a source with a timeline (a replay).

Every refused request gets 400, 401, 403, 404 or 413 with ``{"ok": false, "error": ...}``,
changes nothing, and is counted (:attr:`ConsoleServer.rejected`, by reason).

A slow or stuck browser never slows guidance: the state is encoded once per frame for every
page, and each page has a slot for one frame; a frame not yet sent when the next comes is
replaced, and counted as dropped. Nothing in the push awaits a page: each page's frames are
written by its own task.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import re
import secrets
import socket
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from planner.errors import ConfigError

from ..files import read_regular_text
from .source import CommandRefused, ConsoleSource, TimelineSource

__all__ = [
    "MAX_REQUEST_BYTES",
    "CommandRefused",
    "ConsoleServer",
    "ConsoleSource",
    "TimelineSource",
    "console_token",
]

logger = logging.getLogger("persense.console")

#: The largest request body accepted, bytes: an operator command is well under it.
MAX_REQUEST_BYTES = 4096
#: How long one frame may take to reach a page before the page is dropped, s.
SEND_TIMEOUT_S = 10.0
#: The kernel's send buffer for each page's socket, bytes.
PAGE_SEND_BUFFER = 64 * 1024
SUBPROTOCOL = "persense.v1"
_TOKEN_PROTOCOL = "persense.token."
_TOKEN = re.compile(r"[A-Za-z0-9._~-]{16,256}")
_STATIC = Path(__file__).parent / "static"
_PAGES = {"/": ("index.html", "text/html"), "/console.js": ("console.js", "text/javascript"),
          "/console.css": ("console.css", "text/css")}
_HEADERS = {
    # The page loads nothing from elsewhere, and no other site may frame it.
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self'; "
                               "img-src 'self' data:; connect-src 'self'; "
                               "frame-ancestors 'none'; base-uri 'none'; form-action 'none'",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-store",
}


def console_token(token_file: str | None) -> tuple[str, bool]:
    """The console's token: the first line of ``token_file`` (read as the MQTT password
    file is: a regular file, UTF-8), or a random one when None.

    Returns:
        (token, made): ``made`` when it was generated here (then it is logged once).

    Raises:
        ConfigError: ``gcs.http.token_file`` cannot be read, or its token is shorter than 16
            characters or has one outside ``A-Z a-z 0-9 . _ ~ -`` (a WebSocket subprotocol).
    """
    if token_file is None:
        return secrets.token_urlsafe(24), True
    try:
        text = read_regular_text(token_file)
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise ConfigError("gcs.http.token_file", f"cannot read {token_file}: {reason}") from None
    token = text.split("\n", 1)[0].removesuffix("\r")
    if not _TOKEN.fullmatch(token):
        raise ConfigError("gcs.http.token_file",
                          f"{token_file}: the first line must be 16..256 characters of "
                          f"A-Z a-z 0-9 . _ ~ - (e.g. python3 -c 'import secrets; "
                          f"print(secrets.token_urlsafe(24))')")
    return token, False


class _Refused(Exception):
    def __init__(self, status: int, reason: str, error: str) -> None:
        super().__init__(error)
        self.status, self.reason, self.error = status, reason, error


@dataclass(eq=False)
class _Page:
    """One connected page: its slot for the next state frame, and its writer's wake-up."""

    ws: web.WebSocketResponse
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    pending: str | None = None
    plan_seq: int = -1
    snapshot_due: bool = True
    sent: int = 0
    dropped: int = 0


class ConsoleServer:
    """The console's HTTP server; an async context manager (the listening socket), whose
    :meth:`push` runs as a task of the caller's loop.

    Args:
        source: what it draws from.
        host, port: where it listens (port 0: one the system picks, :attr:`address`).
        token: what every API request and WebSocket must present (:func:`console_token`).
        push_hz: state frames per second to each page.

    Attributes:
        rejected: refused requests by reason (``no_token``, ``bad_token``, ``origin``,
            ``too_large``, ``bad_request``, ``not_found``, ``command``: refused by the daemon).
        commands: operator commands the source accepted.
        frames_sent, frames_dropped: state frames written to pages, and replaced before a
            slow page took them.
        errors: frames that failed to be made (logged; the push goes on).
    """

    def __init__(self, source: ConsoleSource, *, host: str, port: int, token: str,
                 push_hz: float = 10.0) -> None:
        self.source = source
        self.host, self.port = host, port
        self._token = token.encode()
        self.push_hz = push_hz
        self.rejected: dict[str, int] = {}
        self.commands = 0
        self.frames_sent = 0
        self.frames_dropped = 0
        self.errors = 0
        self._pages: set[_Page] = set()
        self._plan_seq = -1
        self._plan_text = ""
        self._map_text: str | None = None
        self._runner: web.AppRunner | None = None
        self.address: tuple[str, int] | None = None

    # -- lifecycle -------------------------------------------------------------------------

    async def __aenter__(self) -> ConsoleServer:
        """Listen.

        Raises:
            OSError: the address cannot be bound.
        """
        app = web.Application(client_max_size=MAX_REQUEST_BYTES,
                              middlewares=[self._errors])
        for path in _PAGES:
            app.router.add_get(path, self._page)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/api/state", self._state)
        app.router.add_get("/api/map", self._map)
        app.router.add_post("/api/command", self._command)
        app.router.add_post("/api/seek", self._seek)
        app.on_shutdown.append(self._close_pages)
        runner = web.AppRunner(app, access_log=None, shutdown_timeout=2.0)
        await runner.setup()
        try:
            site = web.TCPSite(runner, self.host, self.port)
            await site.start()
        except BaseException:
            await runner.cleanup()
            raise
        self._runner = runner
        server = site._server
        sockets = getattr(server, "sockets", None) or []
        name = sockets[0].getsockname() if sockets else (self.host, self.port)
        self.address = (str(name[0]), int(name[1]))
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    def url(self, *, with_token: bool) -> str:
        """The page's address; with the token in its fragment (never sent to a server, kept
        out of logs and Referer headers) when ``with_token``."""
        assert self.address is not None
        host, port = self.address
        host = f"[{host}]" if ":" in host else host
        base = f"http://{host}:{port}/"
        return f"{base}#token={self._token.decode()}" if with_token else base

    async def _close_pages(self, app: web.Application) -> None:
        for page in list(self._pages):
            with contextlib.suppress(Exception):
                await page.ws.close(code=1001, message=b"server stopping")

    # -- the push --------------------------------------------------------------------------

    async def push(self) -> None:
        """Bring the model up to date and hand every page the new frame, for ever: ``push_hz``
        times a second while a page is connected, twice a second otherwise (the trails keep
        growing for the next page). Never awaits a page."""
        loop = asyncio.get_running_loop()
        due = loop.time()
        while True:
            try:
                self.push_once()
            except Exception:
                # The console is a view of the daemon, never a reason to stop guiding.
                self.errors += 1
                if self.errors <= 10 or self.errors % 1000 == 0:
                    logger.exception("console frame #%d failed; the next one is tried",
                                     self.errors)
            # On a fixed schedule (push_hz frames a second, not push_hz plus the work).
            due = max(due + (1.0 / self.push_hz if self._pages else 0.5), loop.time())
            await asyncio.sleep(due - loop.time())

    def push_once(self) -> None:
        """One frame: the model updated, encoded once, put in every page's slot."""
        model = self.source.state()
        if not self._pages:
            return
        if model.plan_seq != self._plan_seq:
            self._plan_text = json.dumps(model.plan_message(), separators=(",", ":"))
            self._plan_seq = model.plan_seq
        message = model.state_message()
        message["console"] = self.counters()
        if isinstance(self.source, TimelineSource):
            message["timeline"] = self.source.timeline()
        text = json.dumps(message, separators=(",", ":"))
        for page in self._pages:
            if page.pending is not None:
                page.dropped += 1
                self.frames_dropped += 1
            page.pending = text
            page.wake.set()

    def counters(self) -> dict[str, Any]:
        """The console's figures for the status document and the page."""
        return {"pages": len(self._pages), "frames_sent": self.frames_sent,
                "frames_dropped": self.frames_dropped, "commands": self.commands,
                "rejected": dict(self.rejected)}

    def resnapshot(self) -> None:
        """Every page gets a new snapshot before its next frame (after a seek: the source's
        model may be a new one, whose ``plan_seq`` starts again)."""
        self._plan_seq, self._plan_text = -1, ""
        for page in self._pages:
            page.snapshot_due = True
            page.wake.set()

    async def _write(self, page: _Page) -> None:
        """One page's writer: the snapshot when due, the plan when it changed, the latest
        state frame. A page that takes more than SEND_TIMEOUT_S for one is closed."""
        ws = page.ws
        while not ws.closed:
            await page.wake.wait()
            page.wake.clear()
            async with asyncio.timeout(SEND_TIMEOUT_S):
                if page.snapshot_due:
                    page.snapshot_due = False
                    model = self.source.state()
                    snapshot = model.snapshot()
                    if isinstance(self.source, TimelineSource):
                        snapshot["timeline"] = self.source.timeline()
                    page.plan_seq = model.plan_seq
                    await ws.send_str(json.dumps(snapshot, separators=(",", ":")))
                if page.plan_seq < self._plan_seq and self._plan_text:
                    page.plan_seq = self._plan_seq
                    await ws.send_str(self._plan_text)
                text, page.pending = page.pending, None
                if text is not None:
                    await ws.send_str(text)
                    page.sent += 1
                    self.frames_sent += 1

    # -- requests --------------------------------------------------------------------------

    @web.middleware
    async def _errors(self, request: web.Request, handler: Any) -> web.StreamResponse:
        try:
            response: web.StreamResponse = await handler(request)
        except _Refused as exc:
            return self._refuse(exc)
        except web.HTTPRequestEntityTooLarge:
            return self._refuse(_Refused(413, "too_large",
                                         f"request body over {MAX_REQUEST_BYTES} bytes"))
        except web.HTTPNotFound:
            return self._refuse(_Refused(404, "not_found", f"no such page: {request.path}"))
        except web.HTTPMethodNotAllowed as exc:
            return self._refuse(_Refused(405, "bad_request",
                                         f"{request.method} is not allowed on {request.path}; "
                                         f"use {', '.join(sorted(exc.allowed_methods))}"))
        for k, v in _HEADERS.items():
            response.headers.setdefault(k, v)
        return response

    def _refuse(self, exc: _Refused) -> web.Response:
        self.rejected[exc.reason] = self.rejected.get(exc.reason, 0) + 1
        if self.rejected[exc.reason] <= 10 or self.rejected[exc.reason] % 1000 == 0:
            logger.warning("console request refused (%s, #%d): %s", exc.reason,
                           self.rejected[exc.reason], exc.error)
        headers = dict(_HEADERS)
        if exc.status == 401:
            headers["WWW-Authenticate"] = 'Bearer realm="persense console"'
        return web.json_response({"ok": False, "error": exc.error, "reason": exc.reason},
                                 status=exc.status, headers=headers)

    def _authorise(self, request: web.Request, *, websocket: bool = False) -> None:
        """Raise _Refused unless the request carries the token (compared in constant time)
        and, from a browser, comes from this server's own page (``Origin``)."""
        origin = request.headers.get("Origin")
        if origin is not None and urlsplit(origin).netloc.lower() != request.host.lower():
            # A page of another site (or a DNS-rebound name) talking to the console.
            raise _Refused(403, "origin", f"Origin {origin[:100]!r} is not this console's")
        presented: str | None = None
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            presented = auth[7:].strip()
        elif websocket:
            for proto in request.headers.get("Sec-WebSocket-Protocol", "").split(","):
                proto = proto.strip()
                if proto.startswith(_TOKEN_PROTOCOL):
                    presented = proto[len(_TOKEN_PROTOCOL):]
        if not presented:
            raise _Refused(401, "no_token", "this request needs the console's token "
                                            "(Authorization: Bearer TOKEN)")
        if not hmac.compare_digest(presented.encode(), self._token):
            raise _Refused(401, "bad_token", "wrong token")

    async def _page(self, request: web.Request) -> web.Response:
        name, content_type = _PAGES[request.path]
        return web.Response(body=(_STATIC / name).read_bytes(), content_type=content_type,
                            charset="utf-8")

    def _map_message(self) -> str:
        if self._map_text is None:
            doc = {"type": "map", "live": not isinstance(self.source, TimelineSource),
                   "push_hz": self.push_hz, "map": self.source.map_document()}
            self._map_text = json.dumps(doc, separators=(",", ":"))
        return self._map_text

    async def _map(self, request: web.Request) -> web.Response:
        self._authorise(request)
        return web.Response(text=self._map_message(), content_type="application/json")

    async def _state(self, request: web.Request) -> web.Response:
        self._authorise(request)
        message = self.source.state().state_message()
        message["console"] = self.counters()
        return web.json_response(message)

    async def _body(self, request: web.Request) -> bytes:
        if request.content_length is not None and request.content_length > MAX_REQUEST_BYTES:
            raise _Refused(413, "too_large", f"request body over {MAX_REQUEST_BYTES} bytes")
        return await request.read()

    async def _command(self, request: web.Request) -> web.Response:
        self._authorise(request)
        payload = await self._body(request)
        try:
            self.source.command(payload)
        except CommandRefused as exc:
            raise _Refused(400, "command", exc.reason) from None
        self.commands += 1
        return web.json_response({"ok": True})

    async def _seek(self, request: web.Request) -> web.Response:
        self._authorise(request)
        payload = await self._body(request)
        if not isinstance(self.source, TimelineSource):
            raise _Refused(400, "bad_request", "the live console has no timeline to seek")
        try:
            t = json.loads(payload)["t"]
            if not isinstance(t, int | float) or isinstance(t, bool):
                raise TypeError
        except (ValueError, KeyError, TypeError):
            raise _Refused(400, "bad_request", 'seek needs {"t": seconds}') from None
        try:
            self.source.seek(float(t))
        except CommandRefused as exc:
            raise _Refused(400, "bad_request", exc.reason) from None
        self.resnapshot()
        return web.json_response({"ok": True, "timeline": self.source.timeline()})

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        self._authorise(request, websocket=True)
        ws = web.WebSocketResponse(protocols=(SUBPROTOCOL,), heartbeat=10.0,
                                   max_msg_size=MAX_REQUEST_BYTES)
        sock = request.transport.get_extra_info("socket") if request.transport else None
        if sock is not None:
            # A small kernel send buffer per page: a page that stops reading is found within
            # seconds (its frames then dropped), and holds at most this much memory there.
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, PAGE_SEND_BUFFER)
        await ws.prepare(request)
        page = _Page(ws)
        writer = asyncio.create_task(self._first_then_write(page), name="console page")
        self._pages.add(page)
        page.wake.set()
        try:
            async for msg in ws:  # the page sends nothing; this reads pings and the close
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._pages.discard(page)
            writer.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await writer
        return ws

    async def _first_then_write(self, page: _Page) -> None:
        try:
            async with asyncio.timeout(SEND_TIMEOUT_S):
                await page.ws.send_str(self._map_message())
            await self._write(page)
        except (TimeoutError, ConnectionError) as exc:
            logger.warning("console page dropped: %s", type(exc).__name__)
            with contextlib.suppress(Exception):
                await page.ws.close(code=1008, message=b"too slow")
