"""The live console's source: the running daemon's status and plan, and its operator
commands (:class:`gcs.console.server.ConsoleSource`)."""

from __future__ import annotations

from typing import Any, Protocol

from ..station import GroundStation, OperatorCommandError
from .model import ConsoleModel, map_document
from .server import CommandRefused

__all__ = ["DaemonSource"]


class _Daemon(Protocol):
    station: GroundStation

    def status(self) -> dict[str, Any]: ...

    def operator(self, payload: bytes | str) -> None: ...


class DaemonSource:
    """The daemon as a console source.

    The plan document is built only when the station planned a new step (it holds the
    horizon's probability map: the dearest part of a frame), and the status document at
    each frame.

    Args:
        daemon: the daemon (:class:`gcs.daemon.GcsDaemon`).
    """

    def __init__(self, daemon: _Daemon) -> None:
        self.daemon = daemon
        self.model = ConsoleModel()
        self._map = map_document(daemon.station.city)
        self._last_plan: object = None

    def map_document(self) -> dict[str, Any]:
        return self._map

    def state(self) -> ConsoleModel:
        station = self.daemon.station
        plan = None
        if station.last_plan is not self._last_plan:
            self._last_plan = station.last_plan
            plan = station.plan_view()
        self.model.update(self.daemon.status(), plan)
        return self.model

    def command(self, payload: bytes) -> None:
        try:
            self.daemon.operator(payload)
        except OperatorCommandError as exc:
            raise CommandRefused(str(exc)) from None
