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
is never split across segments. Records are kept in memory and written whenever the
timestamp of the record being written is at least ``flush_interval_us`` past the last flush
(a timer calls :meth:`TlogWriter.flush_if_due` too), and on close.

A log that cannot be written (disk full, I/O error) never raises: the error is logged once
per reason and counted (:attr:`TlogWriter.write_errors`), the records wait in memory, and the
next flush tries again, so that writing resumes where it stopped when space returns. The
memory holds the newest ``max_pending_bytes`` of records; older ones are dropped, counted
(:attr:`TlogWriter.records_dropped`) and logged. A record partly written when the disk filled
is completed first, so the file stays a sequence of whole records.

As the MAVLink devguide asks of telemetry logs ("Message Signing: Logging"), frames are
logged without their signature block and SETUP_SIGNING is logged with its key replaced by
0xFF bytes, unless ``keep_signatures=True``.
"""

from __future__ import annotations

import errno
import logging
import os
import re
import struct
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import IO, Any, NamedTuple

from pymavlink.dialects.v20 import ardupilotmega as dialect

from gcs.mavlink import _frame
from gcs.mavlink.events import Direction

__all__ = [
    "DEFAULT_MAX_BYTES",
    "DEFAULT_MAX_PENDING_BYTES",
    "MAX_RUN_NAMES",
    "SegmentedRecordLog",
    "TlogParse",
    "TlogRecord",
    "TlogWriter",
    "parse_tlog",
    "read_tlog",
    "run_path",
    "segment_path",
    "tlog_segments",
]

logger = logging.getLogger(__name__)

DEFAULT_MAX_BYTES = 64 * 1024 * 1024
DEFAULT_MAX_PENDING_BYTES = 16 * 1024 * 1024
_CHUNK = 1 << 20  # bytes handed to one write() call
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


class SegmentedRecordLog(ABC):
    """Records appended to numbered segment files, with the discipline of a telemetry log.

    The part :class:`TlogWriter` and the planner's side record
    (:class:`gcs.plan_record.PlanRecordWriter`) share: records wait in memory and are
    written at each flush; a file that cannot be written never raises (the error is logged
    once per reason and counted, the records wait, the next flush tries again); memory
    holds the newest ``max_pending_bytes`` of records, older ones are dropped, counted and
    logged, except those appended with ``keep=True`` (a segment's header); a record is never
    split across segments, and one partly written when the disk filled is completed first.
    Each record is given the number of the segment it belongs to: segments are opened in
    that order, each once, with exclusive creation, the previous one fsync'ed and closed.

    Args:
        flush_interval_us: flush when a record's time is this far past the last flush.
        max_pending_bytes: records kept in memory while the log cannot be written, bytes
            (>= 1).
        what: how log messages name this log ("telemetry log").
    """

    def __init__(self, *, flush_interval_us: int, max_pending_bytes: int,
                 what: str = "log") -> None:
        if max_pending_bytes < 1:
            raise ValueError(f"max_pending_bytes must be >= 1, got {max_pending_bytes}")
        if flush_interval_us < 0:
            raise ValueError(f"flush_interval_us must be >= 0, got {flush_interval_us}")
        self._max_pending = max_pending_bytes
        self._flush_interval_us = flush_interval_us
        self._what = what
        self._index = 0
        self._file: IO[bytes] | None = None
        self._last_flush_us: int | None = None
        self._records = 0
        self._closed = False
        # Records not yet (wholly) in the file, oldest first, each with the number of the
        # segment it belongs to (that of the file open, or a later one) and whether it may
        # be dropped. The first may be partly written already: ``_head_done`` bytes of it.
        self._pending: deque[tuple[int, bytes, bool]] = deque()
        self._pending_bytes = 0
        self._head_done = 0
        self._file_segment = 0  # the segment number of the records in the open file
        self._dropped = 0
        self._write_errors = 0
        self._error: str | None = None  # the last write's failure, until one succeeds

    @abstractmethod
    def segment_file(self, index: int) -> Path:
        """The path of segment ``index`` (each kind of log names its own)."""

    @property
    def path(self) -> Path:
        """The segment being written."""
        return self.segment_file(self._index)

    @property
    def records_written(self) -> int:
        """Records given to the log (in the file, waiting, or dropped)."""
        return self._records

    @property
    def records_dropped(self) -> int:
        """Records lost: beyond ``max_pending_bytes`` while the log could not be written,
        or still waiting when it was closed."""
        return self._dropped

    @property
    def write_errors(self) -> int:
        """Writes (and segment opens) that failed; each is tried again at the next flush."""
        return self._write_errors

    @property
    def pending_bytes(self) -> int:
        """Bytes of records waiting to be written."""
        return self._pending_bytes - self._head_done

    @property
    def error(self) -> str | None:
        """Why the last write failed, until a write succeeds again (None: writing)."""
        return self._error

    @property
    def closed(self) -> bool:
        return self._closed

    def _open(self, index: int) -> IO[bytes]:
        # Unbuffered: the records wait in ``_pending``, which knows what reached the file.
        return open(self.segment_file(index), "xb", buffering=0)

    def _append(self, record: bytes, *, segment: int, keep: bool = False) -> None:
        """Queue one record of segment ``segment`` (>= that of every record before it)."""
        self._pending.append((segment, record, keep))
        self._pending_bytes += len(record)
        self._records += 1
        self._bound()

    def flush_if_due(self, now_us: int) -> bool:
        """Flush if ``flush_interval_us`` has passed since the last flush (or time went back).

        A quiet link writes no records, so a shell that must bound data loss on a silent link
        calls this from a timer. Returns True if it flushed.
        """
        if self._closed:
            return False
        last = self._last_flush_us
        if last is not None and last <= now_us < last + self._flush_interval_us:
            return False
        self._last_flush_us = now_us
        self._drain()
        return True

    def _bound(self) -> None:
        """Keep at most ``max_pending_bytes`` waiting: write them now if the log is being
        written, else drop the oldest (never the one partly written, which must be
        completed for the file to stay whole records, nor the newest, nor a kept one)."""
        if self.pending_bytes <= self._max_pending:
            return
        if self._error is None and self._drain():
            return  # written early, not dropped; while failing, tried at each flush only
        i = 1 if self._head_done else 0
        dropped = 0
        while self.pending_bytes > self._max_pending and i < len(self._pending) - 1:
            _, record, keep = self._pending[i]
            if keep:
                i += 1
                continue
            del self._pending[i]
            self._pending_bytes -= len(record)
            dropped += 1
        if dropped:
            before = self._dropped
            self._dropped += dropped
            if before == 0 or before // 1000 != self._dropped // 1000:
                logger.warning("%s %s: %d records dropped so far (more than %d "
                               "bytes waiting to be written)", self._what, self.path,
                               self._dropped, self._max_pending)

    def _drain(self) -> bool:
        """Write what waits; False (logged, counted) if the file system refused."""
        try:
            while self._pending:
                segment = self._pending[0][0]
                if self._file is None:  # not opened yet, or its open failed
                    self._file = self._open(segment)
                    self._index = segment
                    self._file_segment = segment
                elif segment != self._file_segment:
                    done, self._file = self._file, None
                    _close_durably(done)
                    continue
                chunk: list[bytes] = []
                size = -self._head_done
                for seg, record, _ in self._pending:
                    if seg != segment or (chunk and size + len(record) > _CHUNK):
                        break
                    chunk.append(record)
                    size += len(record)
                data = memoryview(b"".join(chunk))[self._head_done:]
                n = self._file.write(data) or 0
                if n == 0:
                    raise OSError(errno.EIO, "the file took no bytes")
                self._advance(n)
        except OSError as exc:
            self._write_errors += 1
            reason = f"{type(exc).__name__}: {exc.strerror or exc}"
            if reason != self._error:
                logger.warning("%s %s: cannot write it (%s); %d bytes wait in "
                               "memory (at most %d), tried again at every flush", self._what,
                               self.path, reason, self.pending_bytes, self._max_pending)
            self._error = reason
            return False
        if self._error is not None:
            logger.info("%s %s: written again (%d records dropped meanwhile)",
                        self._what, self.path, self._dropped)
            self._error = None
        return True

    def _advance(self, n: int) -> None:
        """``n`` more bytes of the waiting records reached the file."""
        while n > 0:
            record = self._pending[0][1]
            left = len(record) - self._head_done
            if n < left:
                self._head_done += n
                return
            n -= left
            self._pending.popleft()
            self._pending_bytes -= len(record)
            self._head_done = 0

    def close(self) -> None:
        """Write what waits, fsync and close the current segment. Idempotent. Never raises:
        records that still cannot be written are counted as dropped and logged."""
        if self._closed:
            return
        self._drain()
        self._closed = True
        if self._pending:
            lost = len(self._pending)
            self._dropped += lost
            logger.error("%s %s: %d records (%d bytes) could not be written and "
                         "are lost (%s)", self._what, self.path, lost, self.pending_bytes,
                         self._error)
            self._pending.clear()
            self._pending_bytes = self._head_done = 0
        if self._file is not None:
            done, self._file = self._file, None
            try:
                _close_durably(done)
            except OSError as exc:
                logger.error("%s %s: closing it failed: %s", self._what, self.path,
                             exc.strerror or exc)


class TlogWriter(SegmentedRecordLog):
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
        max_pending_bytes: records kept in memory while the log cannot be written, bytes
            (the newest are kept; >= 1).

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
        max_pending_bytes: int = DEFAULT_MAX_PENDING_BYTES,
    ) -> None:
        if max_bytes < 1:
            raise ValueError(f"max_bytes must be >= 1, got {max_bytes}")
        super().__init__(flush_interval_us=flush_interval_us,
                         max_pending_bytes=max_pending_bytes, what="telemetry log")
        self._max_bytes = max_bytes
        self._keep_signatures = keep_signatures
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
        self._tail_segment = 0  # the segment the next record goes to, and its size so far
        self._tail_size = 0

    def segment_file(self, index: int) -> Path:
        return segment_path(self._base, index)

    @property
    def base(self) -> Path:
        """The run's first segment (``path``, or the free name ``unique`` chose)."""
        return self._base

    @property
    def segments(self) -> list[Path]:
        """Every segment written so far, in order."""
        return [segment_path(self._base, i) for i in range(self._index + 1)]

    @property
    def tail_segment(self) -> int:
        """The number of the segment the records given so far end in (it may still wait to
        be opened while the disk is full): a side record of now belongs beside it."""
        return self._tail_segment

    def write(self, raw: bytes, *, t_us: int) -> None:
        """Append one frame received or sent at Unix time ``t_us`` (µs).

        Raises:
            ValueError: the writer is closed, or ``t_us`` is negative.
        """
        if self._closed:
            raise ValueError("write to a closed TlogWriter")
        if t_us < 0:
            raise ValueError(f"tlog timestamp must be >= 0, got {t_us}")
        frame = raw if self._keep_signatures else _sanitized(raw)
        record = _STAMP.pack(t_us) + frame
        rotate = self._tail_size > 0 and self._tail_size + len(record) > self._max_bytes
        if rotate:
            self._tail_segment += 1
            self._tail_size = 0
        self._tail_size += len(record)
        self._append(record, segment=self._tail_segment)
        if rotate:
            self._drain()  # the full segment closed, the next one opened, as they fill
        self.flush_if_due(t_us)

    def on_packet(self, direction: Direction, raw: bytes, t_us: int) -> None:
        """The raw-packet hook of :class:`~gcs.mavlink.transport.MavlinkLink`.

        Both directions go to the same log, as MAVProxy does; the frame's source system
        and component tell them apart.
        """
        self.write(raw, t_us=t_us)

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


class TlogParse(NamedTuple):
    """What :func:`parse_tlog` found in one segment's bytes.

    Attributes:
        records: the decoded records, in file order.
        skipped: frames that failed their CRC or did not decode.
        stopped: why the parse ended before the last byte (``truncated record at offset N``,
            ``no MAVLink frame at offset N``), None when it read every byte.
    """

    records: list[TlogRecord]
    skipped: int
    stopped: str | None


def parse_tlog(data: bytes | bytearray | memoryview) -> TlogParse:
    """The records of one tlog segment given as bytes (sans-I/O: :func:`read_tlog` reads
    the file).

    Frames that fail their CRC or do not decode are skipped and counted; frames of message
    ids unknown to the dialect are kept as pymavlink's ``UNKNOWN_<id>`` messages, as mavutil
    does. The parse ends cleanly at a truncated last record, as a log cut short by a crash
    or power loss has, and at bytes that are not a record (a tail zero-filled by the
    filesystem), saying where in ``stopped``.
    """
    parser: Any = dialect.MAVLink(None)
    view = memoryview(data)
    records: list[TlogRecord] = []
    skipped = 0
    offset = 0
    while offset < len(view):
        head = bytes(view[offset + _STAMP.size:offset + _STAMP.size + 3])
        if len(head) < 3:
            return TlogParse(records, skipped, f"truncated record at offset {offset}")
        if head[0] not in (_frame.STX_V1, _frame.STX_V2):
            return TlogParse(records, skipped, f"no MAVLink frame at offset {offset}")
        length = _frame.frame_length(head)
        assert length is not None  # 3 bytes always tell the length
        end = offset + _STAMP.size + length
        if end > len(view):
            return TlogParse(records, skipped, f"truncated record at offset {offset}")
        message = _decode_logged(parser, bytes(view[offset + _STAMP.size:end]))
        if message is None:
            skipped += 1
        else:
            records.append(TlogRecord(_STAMP.unpack_from(view, offset)[0], message))
        offset = end
    return TlogParse(records, skipped, None)


def read_tlog(path: str | Path) -> Iterator[TlogRecord]:
    """Yield the records of one tlog segment in file order (:func:`parse_tlog` of the
    file's bytes): undecodable frames are skipped (logged at debug level), a truncated or
    garbled tail ends the iteration with a warning giving the offset."""
    parse = parse_tlog(Path(path).read_bytes())
    if parse.skipped:
        logger.debug("%s: skipped %d undecodable frames", path, parse.skipped)
    if parse.stopped is not None:
        logger.warning("%s: %s", path, parse.stopped)
    yield from parse.records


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
