"""What the console draws from (pure): the protocol a live daemon and a replay both meet."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

from .model import ConsoleModel

__all__ = ["CommandRefused", "ConsoleSource", "TimelineSource"]


class CommandRefused(Exception):
    """The source refused an operator command; ``reason`` is shown on the page."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason

    def __str__(self) -> str:
        return self.reason


@runtime_checkable
class ConsoleSource(Protocol):
    """What the console draws from: the live daemon, or a tlog replay."""

    def map_document(self) -> dict[str, Any]:
        """The city (:func:`gcs.console.model.map_document`)."""

    def state(self) -> ConsoleModel:
        """The model, brought up to date (called ``push_hz`` times a second while a page is
        connected, twice a second otherwise)."""

    def command(self, payload: bytes) -> None:
        """Apply one operator command.

        Raises:
            CommandRefused: with the reason the page shows.
        """


@runtime_checkable
class TimelineSource(ConsoleSource, Protocol):
    """A source with a timeline (a replay): the page shows a time slider."""

    def timeline(self) -> dict[str, float]:
        """``{"start", "end", "t"}``: the recorded span and the current time, s."""

    def seek(self, t: float) -> None:
        """Go to time ``t`` (the model is rebuilt; every page gets a new snapshot).

        Raises:
            CommandRefused: ``t`` is outside the timeline.
        """
