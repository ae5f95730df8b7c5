"""The planner's side record: what each planning step produced, beside the tlog.

A tlog holds every MAVLink frame but not what the planner thought: the track, the predicted
probability map, the planned paths. ``persense gcs`` therefore writes, beside each tlog
segment ``NAME.tlog``, the side record ``NAME.tlog.plan.jsonl.gz``, written and rotated with
it, so that ``persense replay`` can show those layers at any time of the flight.

Format: a sequence of gzip members (RFC 1952 section 2.2: "a gzip file consists of a series
of members"), each one JSON document and a newline, so that ``zcat NAME.tlog.plan.jsonl.gz``
prints JSON Lines. One member per record keeps the writer's discipline of the tlog: a
record is whole or absent, a record the disk cut short is completed first, and a reader
can skip a damaged one. The records:

- a header, first in every segment: ``{"record": "header", "format": "persense-plan-record",
  "version": 1, "view_version": ..., "segment": n, "tlog": "NAME.tlog", "t_unix": ...,
  "map": <the map document the daemon flies, docs/map-format.md>, "planner": <the planner
  configuration>, "vehicles": [system ids], "gcs_system_id": 255}``;
- one step record per planning step: ``{"record": "step", "t_unix": ..., "status": <the
  station's status document>, "plan": <gcs.plan_view's document>}``.

JSON rather than a binary format: the documents are the console's own (status and
plan_view), readable with ``zcat | jq``; gzip takes them to a fifth of their size.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import math
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from planner.citymap import CityMap
from planner.config import PlannerConfig
from planner.mapformat import map_to_dict

from .mavlink.codec import DEFAULT_SYSTEM_ID
from .mavlink.tlog import SegmentedRecordLog, segment_path
from .plan_view import VIEW_VERSION

__all__ = [
    "FORMAT",
    "SIDE_SUFFIX",
    "VERSION",
    "PlanRecordWriter",
    "decode_members",
    "encode_record",
    "header_record",
    "side_path",
]

FORMAT = "persense-plan-record"
VERSION = 1
"""Bumped when a record's keys change meaning; a reader refuses a side record of another."""
SIDE_SUFFIX = ".plan.jsonl.gz"
_GZIP_MAGIC = b"\x1f\x8b\x08"  # ID1 ID2 CM=deflate (RFC 1952 section 2.3.1)


def side_path(tlog_segment: str | Path) -> Path:
    """The side record of one tlog segment: ``NAME.tlog`` -> ``NAME.tlog.plan.jsonl.gz``."""
    tlog_segment = Path(tlog_segment)
    return tlog_segment.with_name(tlog_segment.name + SIDE_SUFFIX)


def encode_record(doc: dict[str, Any]) -> bytes:
    """One record: a gzip member holding ``doc`` as one line of compact JSON (a NaN or an
    infinity, which JSON cannot hold, becomes null)."""
    try:
        text = json.dumps(doc, separators=(",", ":"), allow_nan=False)
    except ValueError:
        text = json.dumps(_finite(doc), separators=(",", ":"), allow_nan=False)
    return gzip.compress(text.encode("utf-8") + b"\n", compresslevel=6, mtime=0)


def _finite(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def decode_members(data: bytes) -> tuple[list[bytes], list[str]]:
    """Split a side record's bytes into its members' contents (sans-I/O).

    Returns:
        The decompressed contents of the whole members, in order, and one problem per
        damaged stretch (``member at offset N: reason``): a damaged member is skipped up to
        the next gzip header, a truncated last one ends the list.
    """
    members: list[bytes] = []
    problems: list[str] = []

    def skip(offset: int, reason: str) -> int:
        """The next gzip header after a damaged member at ``offset`` (-1: none)."""
        nxt = data.find(_GZIP_MAGIC, offset + 1)
        problems.append(f"member at offset {offset}: {reason}"
                        + ("" if nxt < 0 else f", skipped to offset {nxt}"))
        return nxt

    offset = 0
    while 0 <= offset < len(data):
        if not data.startswith(_GZIP_MAGIC, offset):
            offset = skip(offset, "not a gzip member")
            continue
        d = zlib.decompressobj(wbits=31)  # 16 + 15: a gzip header and trailer
        try:
            content = d.decompress(data[offset:])
        except zlib.error as exc:
            offset = skip(offset, str(exc))
            continue
        if not d.eof:
            problems.append(f"member at offset {offset}: truncated")
            break
        members.append(content)
        offset = len(data) - len(d.unused_data)
    return members, problems


def header_record(city: CityMap, planner: PlannerConfig, *, vehicles: Sequence[int],
                  t_unix: float, tlog: str, segment: int,
                  link_timeout: float = 3.0,
                  gcs_system_id: int = DEFAULT_SYSTEM_ID) -> dict[str, Any]:
    """The header of one side segment: all a replay needs besides the tlog (the map, the
    planner configuration, the vehicles expected, gcs.link_timeout that judges a vehicle
    lost, the ground station's system id, the start time)."""
    return {
        "record": "header", "format": FORMAT, "version": VERSION,
        "view_version": VIEW_VERSION, "segment": segment, "tlog": tlog,
        "t_unix": round(t_unix, 6), "map": map_to_dict(city),
        "planner": dataclasses.asdict(planner), "vehicles": list(vehicles),
        "link_timeout": link_timeout, "gcs_system_id": gcs_system_id,
    }


class PlanRecordWriter(SegmentedRecordLog):
    """Writes the side record of one run, its segments beside the tlog's.

    Nothing is written before the first step; each segment starts with its header (kept in
    memory, never dropped, while the disk is full). Writing follows the tlog's discipline
    (:class:`gcs.mavlink.tlog.SegmentedRecordLog`): bounded memory, errors counted, never
    raises on a full disk.

    Args:
        tlog_base: the run's first tlog segment (:attr:`TlogWriter.base`).
        header: the header of every segment but its ``segment`` and ``tlog``
            (:func:`header_record`).
        max_pending_bytes: records kept in memory while the side record cannot be written.
        flush_interval_us: flush when a record's time is this far past the last flush.
    """

    def __init__(self, tlog_base: str | Path, header: dict[str, Any], *,
                 max_pending_bytes: int, flush_interval_us: int = 1_000_000) -> None:
        super().__init__(flush_interval_us=flush_interval_us,
                         max_pending_bytes=max_pending_bytes, what="plan record")
        self._base = Path(tlog_base)
        self._header = dict(header)
        self._segment: int | None = None  # the segment of the last record given
        self.bytes_written = 0  # bytes of records given (in the file, waiting or dropped)
        self.steps_written = 0

    def segment_file(self, index: int) -> Path:
        return side_path(segment_path(self._base, index))

    def write_step(self, *, t_unix: float, status: dict[str, Any],
                   plan: dict[str, Any] | None, segment: int) -> None:
        """Append one step record, beside tlog segment ``segment``.

        Raises:
            ValueError: the writer is closed.
        """
        if self._closed:
            raise ValueError("write to a closed PlanRecordWriter")
        if segment != self._segment:
            header = {**self._header, "segment": segment,
                      "tlog": segment_path(self._base, segment).name}
            self._put(encode_record(header), segment, keep=True)
            self._segment = segment
        self._put(encode_record({"record": "step", "t_unix": round(t_unix, 6),
                                 "status": status, "plan": plan}), segment, keep=False)
        self.steps_written += 1
        self.flush_if_due(round(t_unix * 1e6))

    def _put(self, record: bytes, segment: int, *, keep: bool) -> None:
        self.bytes_written += len(record)
        self._append(record, segment=segment, keep=keep)
