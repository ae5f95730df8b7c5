"""Telemetry logs in pymavlink's ``.tlog`` format, written by size-rotated segments.

Format (what ``mavutil.mavlink_connection("x.tlog")`` and MAVProxy read): a sequence of
records, each an 8-byte big-endian unsigned timestamp in Unix microseconds followed by one
raw MAVLink frame. There is no file header and no record length; a reader finds the frame
length from the MAVLink header.

Segments of one run, in write order: ``NAME.tlog``, ``NAME.1.tlog``, ``NAME.2.tlog``, ...
A run never overwrites another: with ``unique=True`` a run whose name is taken (by any
segment of an earlier run) is written as the first free of ``NAME-1.tlog``, ``NAME-2.tlog``,
... instead (whose segments are ``NAME-1.1.tlog``, ...), chosen with exclusive creation so
that two writers started at once never share a name.

A segment is closed (flushed and fsync'ed) before it would exceed ``max_bytes``; a record
is never split across segments. Writes are buffered and flushed whenever the timestamp of the
record being written is at least ``flush_interval_us`` past the last flush, and on close.

As the MAVLink devguide asks of telemetry logs ("Message Signing: Logging"), frames are
logged without their signature block and SETUP_SIGNING is logged with its key replaced by
0xFF bytes, unless ``keep_signatures=True``.
"""

from __future__ import annotations

import logging
import os
import re
import struct
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import IO, Any, NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.mavlink import _frame
from gcs.mavlink.events import Direction

__all__ = [
    "DEFAULT_MAX_BYTES",
    "MAX_RUN_NAMES",
    "TlogRecord",
    "TlogWriter",
    "read_tlog",
    "run_path",
    "segment_path",
    "tlog_segments",
]

logger = logging.getLogger(__name__)

DEFAULT_MAX_BYTES = 64 * 1024 * 1024
_STAMP = struct.Struct(">Q")
MAX_RUN_NAMES = 10_000
"""How many ``NAME-n`` names a ``unique`` writer tries before it gives up."""


def run_path(path: str | Path, n: int) -> Path:
    """The ``n``-th alternative name of a run: 0 is ``path`` itself, n is ``STEM-n.SUFFIX``."""
    path = Path(path)
    if n == 0:
        return path
    return path.with_name(f"{path.stem}-{n}{path.suffix}")


def segment_path(path: str | Path, index: int) -> Path:
    """Path of segment ``index`` of a run: 0 is ``path`` itself, n is ``STEM.n.SUFFIX``."""
    path = Path(path)
    if index == 0:
        return path
    return path.with_name(f"{path.stem}.{index}{path.suffix}")


def tlog_segments(path: str | Path) -> list[Path]:
    """The existing segments of the run started at ``path``, in write order."""
    path = Path(path)
    pattern = re.compile(rf"{re.escape(path.stem)}\.(\d+){re.escape(path.suffix)}\Z")
    numbered: list[tuple[int, Path]] = []
    if path.parent.is_dir():
        for candidate in path.parent.iterdir():
            match = pattern.match(candidate.name)
            if match is not None and int(match.group(1)) > 0:
                numbered.append((int(match.group(1)), candidate))
    head = [path] if path.exists() else []
    return head + [p for _, p in sorted(numbered)]


class TlogWriter:
    """Writes one run's telemetry log; use as a context manager or call :meth:`close`.

    Args:
        path: the first segment, e.g. ``runs/2024-05-01T10-00-00.tlog``. Neither it nor any
            numbered segment of it may exist: a run never overwrites another.
        unique: when ``path`` (or a segment of it) exists, write the run under the first free
            :func:`run_path` name instead of raising (:attr:`base` says which).
        max_bytes: segment size limit in bytes (>= 1).
        flush_interval_us: flush when a record's timestamp is this far past the last flush.
        keep_signatures: log frames exactly as sent/received (signatures and SETUP_SIGNING
            keys included) instead of sanitized.

    Raises:
        FileExistsError: a segment of this run already exists (without ``unique``, or when
            every name up to :data:`MAX_RUN_NAMES` is taken).
        OSError: the file cannot be created.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        max_bytes: int = DEFAULT_MAX_BYTES,
        flush_interval_us: int = 1_000_000,
        keep_signatures: bool = False,
        unique: bool = False,
    ) -> None:
        if max_bytes < 1:
            raise ValueError(f"max_bytes must be >= 1, got {max_bytes}")
        if flush_interval_us < 0:
            raise ValueError(f"flush_interval_us must be >= 0, got {flush_interval_us}")
        self._max_bytes = max_bytes
        self._flush_interval_us = flush_interval_us
        self._keep_signatures = keep_signatures
        self._index = 0
        self._file: IO[bytes] | None = None
        for n in range(MAX_RUN_NAMES if unique else 1):
            self._base = run_path(path, n)
            existing = tlog_segments(self._base)
            if existing:
                if not unique:
                    raise FileExistsError(f"telemetry log segment {existing[0]} already exists")
                continue
            try:
                self._file = self._open(0)
            except FileExistsError:
                if not unique:
                    raise
                continue  # created by another writer since tlog_segments looked
            break
        if self._file is None:
            raise FileExistsError(f"telemetry log {path}: every name up to "
                                  f"{run_path(path, MAX_RUN_NAMES - 1).name} is taken")
        if self._base != Path(path):
            logger.info("telemetry log %s exists; this run is %s", path, self._base)
        self._size = 0
        self._last_flush_us: int | None = None
        self._records = 0

    @property
    def base(self) -> Path:
        """The run's first segment (``path``, or the free name ``unique`` chose)."""
        return self._base

    @property
    def path(self) -> Path:
        """The segment being written."""
        return segment_path(self._base, self._index)

    @property
    def segments(self) -> list[Path]:
        """Every segment written so far, in order."""
        return [segment_path(self._base, i) for i in range(self._index + 1)]

    @property
    def records_written(self) -> int:
        return self._records

    @property
    def closed(self) -> bool:
        return self._file is None

    def _open(self, index: int) -> IO[bytes]:
        return open(segment_path(self._base, index), "xb")

    def write(self, raw: bytes, *, t_us: int) -> None:
        """Append one frame received or sent at Unix time ``t_us`` (µs).

        Raises:
            ValueError: the writer is closed, or ``t_us`` is negative.
        """
        if self._file is None:
            raise ValueError("write to a closed TlogWriter")
        if t_us < 0:
            raise ValueError(f"tlog timestamp must be >= 0, got {t_us}")
        frame = raw if self._keep_signatures else _sanitized(raw)
        record = _STAMP.pack(t_us) + frame
        if self._size > 0 and self._size + len(record) > self._max_bytes:
            self._rotate()
        assert self._file is not None
        self._file.write(record)
        self._size += len(record)
        self._records += 1
        self.flush_if_due(t_us)

    def on_packet(self, direction: Direction, raw: bytes, t_us: int) -> None:
        """The raw-packet hook of :class:`~gcs.mavlink.transport.MavlinkLink`.

        Both directions go to the same log, as MAVProxy does; the frame's source system
        and component tell them apart.
        """
        self.write(raw, t_us=t_us)

    def flush_if_due(self, now_us: int) -> bool:
        """Flush if ``flush_interval_us`` has passed since the last flush (or time went back).

        A quiet link writes no records, so a shell that must bound data loss on a silent link
        calls this from a timer. Returns True if it flushed.
        """
        if self._file is None:
            return False
        last = self._last_flush_us
        if last is not None and last <= now_us < last + self._flush_interval_us:
            return False
        self._file.flush()
        self._last_flush_us = now_us
        return True

    def _rotate(self) -> None:
        assert self._file is not None
        _close_durably(self._file)
        self._index += 1
        self._file = self._open(self._index)
        self._size = 0

    def close(self) -> None:
        """Flush, fsync and close the current segment. Idempotent."""
        if self._file is not None:
            _close_durably(self._file)
            self._file = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _close_durably(file: IO[bytes]) -> None:
    try:
        file.flush()
        os.fsync(file.fileno())
    finally:
        file.close()


def _sanitized(raw: bytes) -> bytes:
    if not raw or raw[0] not in (_frame.STX_V1, _frame.STX_V2):
        return raw
    length = _frame.frame_length(raw)
    if length is None or length != len(raw):
        return raw  # not exactly one frame: log it as given
    return _frame.sanitized_for_log(raw)


class TlogRecord(NamedTuple):
    """One logged frame: Unix time in µs and the decoded pymavlink message."""

    t_us: int
    message: Any


def read_tlog(path: str | Path) -> Iterator[TlogRecord]:
    """Yield the records of one tlog segment in file order.

    Frames that fail their CRC or do not decode are skipped (logged at debug level); frames
    of message ids unknown to the dialect are yielded as pymavlink's ``UNKNOWN_<id>``
    messages, as mavutil does. The iteration ends cleanly at a truncated last record, as a
    log cut short by a crash or power loss has, and at bytes that are not a record (a tail
    zero-filled by the filesystem), logging a warning with the offset.
    """
    parser: Any = dialect.MAVLink(None)
    with open(path, "rb") as file:
        offset = 0
        while True:
            stamp = file.read(_STAMP.size)
            if not stamp:
                return
            head = file.read(3)
            if len(stamp) < _STAMP.size or len(head) < 3:
                logger.warning("%s: truncated record at offset %d", path, offset)
                return
            if head[0] not in (_frame.STX_V1, _frame.STX_V2):
                logger.warning("%s: no MAVLink frame at offset %d", path, offset)
                return
            length = _frame.frame_length(head)
            assert length is not None  # 3 bytes always tell the length
            rest = file.read(length - len(head))
            if len(rest) < length - len(head):
                logger.warning("%s: truncated record at offset %d", path, offset)
                return
            frame = head + rest
            offset += _STAMP.size + length
            message = _decode_logged(parser, frame)
            if message is None:
                logger.debug("%s: skipped an undecodable frame before offset %d", path, offset)
                continue
            yield TlogRecord(_STAMP.unpack(stamp)[0], message)


def _decode_logged(parser: Any, frame: bytes) -> Any:
    header = _frame.parse_header(frame)
    if _frame.unsupported_flags(frame):
        return None
    extra = _frame.crc_extra(header.msg_id)
    if extra is not None and not _frame.checksum_ok(frame, header, extra):
        return None
    try:
        return parser.decode(bytearray(frame))
    except Exception:  # pymavlink raises MAVError, struct.error... on bad payloads
        return None
