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
    "TlogRecord",
    "TlogWriter",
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
        if max_pending_bytes < 1:
            raise ValueError(f"max_pending_bytes must be >= 1, got {max_pending_bytes}")
        self._max_pending = max_pending_bytes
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
        self._last_flush_us: int | None = None
        self._records = 0
        self._closed = False
        # Records not yet (wholly) in the file, oldest first, each with the number of the
        # segment it belongs to (that of the file open, or a later one). The first may be
        # partly written already: ``_head_done`` bytes of it.
        self._pending: deque[tuple[int, bytes]] = deque()
        self._pending_bytes = 0
        self._head_done = 0
        self._file_segment = 0  # the segment number of the records in the open file
        self._tail_segment = 0  # the segment the next record goes to, and its size so far
        self._tail_size = 0
        self._dropped = 0
        self._write_errors = 0
        self._error: str | None = None  # the last write's failure, until one succeeds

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
        """Records given to :meth:`write` (in the file, waiting, or dropped)."""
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
        return open(segment_path(self._base, index), "xb", buffering=0)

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
        self._pending.append((self._tail_segment, record))
        self._pending_bytes += len(record)
        self._tail_size += len(record)
        self._records += 1
        self._bound()
        if rotate:
            self._drain()  # the full segment closed, the next one opened, as they fill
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
        completed for the file to stay whole records)."""
        if self.pending_bytes <= self._max_pending:
            return
        if self._error is None and self._drain():
            return  # written early, not dropped; while failing, tried at each flush only
        first = 1 if self._head_done else 0
        dropped = 0
        while self.pending_bytes > self._max_pending and len(self._pending) > first + 1:
            _, record = self._pending[first]
            del self._pending[first]
            self._pending_bytes -= len(record)
            dropped += 1
        if dropped:
            before = self._dropped
            self._dropped += dropped
            if before == 0 or before // 1000 != self._dropped // 1000:
                logger.warning("telemetry log %s: %d records dropped so far (more than %d "
                               "bytes waiting to be written)", self.path, self._dropped,
                               self._max_pending)

    def _drain(self) -> bool:
        """Write what waits; False (logged, counted) if the file system refused."""
        try:
            while self._pending:
                segment = self._pending[0][0]
                if self._file is None:  # a rotation whose new segment could not be opened
                    self._file = self._open(self._index + 1)
                    self._index += 1
                    self._file_segment = segment
                elif segment != self._file_segment:
                    done, self._file = self._file, None
                    _close_durably(done)
                    continue
                chunk: list[bytes] = []
                size = -self._head_done
                for seg, record in self._pending:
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
                logger.warning("telemetry log %s: cannot write it (%s); %d bytes wait in "
                               "memory (at most %d), tried again at every flush", self.path,
                               reason, self.pending_bytes, self._max_pending)
            self._error = reason
            return False
        if self._error is not None:
            logger.info("telemetry log %s: written again (%d records dropped meanwhile)",
                        self.path, self._dropped)
            self._error = None
        return True

    def _advance(self, n: int) -> None:
        """``n`` more bytes of the waiting records reached the file."""
        while n > 0:
            _, record = self._pending[0]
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
            logger.error("telemetry log %s: %d records (%d bytes) could not be written and "
                         "are lost (%s)", self.path, lost, self.pending_bytes, self._error)
            self._pending.clear()
            self._pending_bytes = self._head_done = 0
        if self._file is not None:
            done, self._file = self._file, None
            try:
                _close_durably(done)
            except OSError as exc:
                logger.error("telemetry log %s: closing it failed: %s", self.path,
                             exc.strerror or exc)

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
