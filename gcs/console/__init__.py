"""The operator's console: a live map in the browser, served by the daemon in its event loop.

- :mod:`gcs.console.model`: what the page shows, kept from the station's status and plan
  documents (pure: no I/O, no clock);
- :mod:`gcs.console.server`: the aiohttp server (HTTP, WebSocket, the token) over a
  :class:`~gcs.console.server.ConsoleSource`;
- :mod:`gcs.console.live`: the running daemon as a source (a tlog replay is another);
- ``static/``: the page (plain SVG and JavaScript, nothing loaded from elsewhere).
"""
