"""The live console's source: the running daemon's status and plan, and its operator
commands (:class:`gcs.console.server.ConsoleSource`)."""

from __future__ import annotations

from typing import Any, Protocol

from ..station import GroundStation, OperatorCommandError
from .model import ConsoleModel, map_document
from .source import CommandRefused

__all__ = ["DaemonSource"]


class _Daemon(Protocol):
    station: GroundStation

    def status(self) -> dict[str, Any]: ...

    def operator(self, payload: bytes | str) -> None: ...


#: Frames between two full status documents (the shell's figures: latency percentiles over
#: up to 100 000 steps, link and tlog counters); the frames between take the station's
#: status, which holds the UAVs and the track, with the last full one's shell figures.
FULL_STATUS_EVERY = 10


class DaemonSource:
    """The daemon as a console source.

    The plan document is built only when the station planned a new step (it holds the
    horizon's probability map: the dearest part of a frame); the station's status at each
    frame, the daemon's whole status document every ``FULL_STATUS_EVERY`` frames.

    Args:
        daemon: the daemon (:class:`gcs.daemon.GcsDaemon`).
    """

    def __init__(self, daemon: _Daemon) -> None:
        self.daemon = daemon
        self.model = ConsoleModel()
        self._map = map_document(daemon.station.city)
        self._last_plan: object = None
        self._full: dict[str, Any] | None = None
        self._frames = 0

    def map_document(self) -> dict[str, Any]:
        return self._map

    def state(self) -> ConsoleModel:
        station = self.daemon.station
        plan = None
        if station.last_plan is not self._last_plan:
            self._last_plan = station.last_plan
            plan = station.plan_view()
        if self._full is None or self._frames % FULL_STATUS_EVERY == 0:
            self._full = status = self.daemon.status()
        else:
            status = {**self._full, **station.status()}
            status["counters"] = {**self._full["counters"], **status["counters"]}
        self._frames += 1
        self.model.update(status, plan)
        return self.model

    def command(self, payload: bytes) -> None:
        try:
            self.daemon.operator(payload)
        except OperatorCommandError as exc:
            raise CommandRefused(str(exc)) from None
