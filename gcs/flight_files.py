"""The thin loader of a recorded flight: a run's tlog segments and the side records beside
them read from disk for :meth:`gcs.flight_record.FlightRecord.parse` (the only I/O of replay
besides printing)."""

from __future__ import annotations

from pathlib import Path

from planner.citymap import CityMap

from .flight_record import FlightRecord, FlightRecordError
from .mavlink.tlog import tlog_segments
from .plan_record import side_path

__all__ = ["load_flight_record"]


def load_flight_record(path: str | Path, *, city: CityMap | None = None) -> FlightRecord:
    """Read a run's tlog segments (``NAME.tlog``, ``NAME.1.tlog``, ...) and the side records
    beside them, and parse them (:meth:`FlightRecord.parse`).

    Raises:
        FlightRecordError: a file cannot be read, or :meth:`FlightRecord.parse` refuses it.
    """
    path = Path(path)
    if path.is_dir():
        raise FlightRecordError(str(path), "is a directory (give the run's first .tlog)")
    segments = tlog_segments(path)
    if not segments:
        raise FlightRecordError(str(path), "no such file")
    tlogs: list[tuple[str, bytes]] = []
    sides: list[tuple[str, bytes]] = []
    try:
        for segment in segments:
            tlogs.append((segment.name, segment.read_bytes()))
            side = side_path(segment)
            if side.exists():
                sides.append((side.name, side.read_bytes()))
    except OSError as exc:
        raise FlightRecordError(str(exc.filename or path),
                                f"cannot read it: {exc.strerror or exc}") from None
    return FlightRecord.parse(tlogs, sides, city=city)
