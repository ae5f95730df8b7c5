"""What the daemon tests share: a bounded wait on the event loop, and the daemon's default
settings pointed at a loopback MAVLink listener and the test's broker."""

from __future__ import annotations

import asyncio
import dataclasses
from collections.abc import Callable

from gcs.gcs_config import GcsSettings, gcs_settings
from gcs.settings import Settings, load_settings


async def until(pred: Callable[[], bool], what: str = "the condition", *,
                timeout: float = 20.0, poll: float = 0.02) -> None:
    """Poll ``pred`` until it holds; AssertionError naming ``what`` after ``timeout`` s."""
    try:
        async with asyncio.timeout(timeout):
            while not pred():
                await asyncio.sleep(poll)
    except TimeoutError:
        raise AssertionError(f"timed out waiting for {what}") from None


def broker_settings(host: str, port: int) -> tuple[Settings, GcsSettings]:
    """The embedded defaults, and their ``gcs`` section listening for MAVLink on a free
    loopback port and using the MQTT broker at ``host:port``."""
    settings = load_settings(None)
    base = gcs_settings(settings)
    gcs = dataclasses.replace(base, mavlink=("udpin:127.0.0.1:0",),
                              mqtt=dataclasses.replace(base.mqtt, host=host, port=port))
    return settings, gcs
