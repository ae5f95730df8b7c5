"""What the console's browser tests share: Chromium from the distribution driven by
Playwright (never a browser Playwright downloads), a bounded wait on the page's own state,
and where screenshots go."""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

WAIT_S = 40.0

CHROMIUM = Path("/usr/bin/chromium")
# No Playwright-downloaded browser: the distribution's, with everything that phones home off
# (this network refuses those connections, and a test must not depend on them).
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]
needs_chromium = pytest.mark.skipif(
    not CHROMIUM.exists(), reason="/usr/bin/chromium is missing (make test installs the "
                                  "Debian package chromium: make system-packages)")


def wait_for(pred: Callable[[], Any], what: str, timeout: float = WAIT_S) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def artefacts_dir() -> Path:
    """Where screenshots go: ``$PERSENSE_ARTEFACTS``, else ``artefacts/`` (gitignored)."""
    out = Path(os.environ.get("PERSENSE_ARTEFACTS", Path(__file__).parents[2] / "artefacts"))
    out.mkdir(parents=True, exist_ok=True)
    return out


@contextlib.contextmanager
def chromium() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        context = pw.chromium.launch_persistent_context(
            profile, executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True,
            viewport={"width": 1500, "height": 900})
        try:
            yield context
        finally:
            context.close()


def until_page(page: Any, expr: str, what: str, timeout: float = WAIT_S) -> None:
    """Poll the page's ``expr`` until it is true. (Playwright's wait_for_function evaluates a
    string the page's Content-Security-Policy forbids; evaluate() is the browser's own.)"""
    wait_for(lambda: page.evaluate(expr), what, timeout)
