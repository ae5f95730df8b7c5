"""A recorded flight as a console source with a timeline (``persense replay --http``).

Pure: no I/O, no clock. :class:`ReplaySource` answers the console from a
:class:`gcs.flight_record.FlightRecord`: the page shows the flight at the time sought on its
time slider, built by feeding :class:`gcs.console.model.ConsoleModel` the recorded status and
plan documents of before then, as the live daemon feeds it its own.
"""

from __future__ import annotations

import math
from typing import Any

from ..flight_record import FlightRecord
from .model import ConsoleModel, map_document
from .source import CommandRefused

__all__ = ["ReplaySource"]

#: The trail's samples per second of flight when a seek rebuilds it (the live console's
#: trails are at its push rate; 4 Hz is the tlog's GLOBAL_POSITION_INT rate).
TRAIL_HZ = 4.0


class ReplaySource:
    """A flight record, at the time sought (the end of the flight at first).

    Times on the timeline are seconds from the record's start (the tlog's clock).

    Args:
        record: the flight.
    """

    def __init__(self, record: FlightRecord) -> None:
        self.record = record
        self._map = map_document(record.city)
        self.model = ConsoleModel()
        self.t = 0.0
        self.seek(record.t_end - record.t_start)

    def map_document(self) -> dict[str, Any]:
        return self._map

    def state(self) -> ConsoleModel:
        return self.model

    def command(self, payload: bytes) -> None:
        raise CommandRefused("a replay takes no commands: it shows a recorded flight")

    def timeline(self) -> dict[str, float]:
        r = self.record
        return {"start": 0.0, "end": round(r.t_end - r.t_start, 3), "t": round(self.t, 3)}

    def seek(self, t: float) -> None:
        """Rebuild the model at ``t`` s into the flight: the planning steps of the
        visibility history, and the UAVs at :data:`TRAIL_HZ` over the trail's span, in
        time order.

        Raises:
            CommandRefused: ``t`` is not within the flight.
        """
        r = self.record
        span = r.t_end - r.t_start
        if not (math.isfinite(t) and 0.0 <= t <= span):
            raise CommandRefused(f"t: {t:g} s is not within the flight's {span:.1f} s")
        model = ConsoleModel()
        at = r.t_start + t
        steps = {s.t: s for s in r.steps_between(at - model.history_s, at)}
        n = math.floor(min(model.trail_s, t) * TRAIL_HZ)
        samples = {at - k / TRAIL_HZ for k in range(n, -1, -1)}
        for when in sorted(samples | set(steps)):
            step = steps.get(when)
            model.update(r.status_at(when), step.plan if step is not None else None)
        self.model, self.t = model, t
