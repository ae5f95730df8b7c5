"""Reading the small secret files the programs are given (signing keys, MQTT passwords), and
writing output files whole or not at all."""

from __future__ import annotations

import errno
import os
import stat
import tempfile
from pathlib import Path

__all__ = ["read_regular_text", "write_text_atomic"]


def read_regular_text(path: str | Path) -> str:
    """The UTF-8 text of the regular file ``path``.

    Raises:
        OSError: it cannot be read, or it is a FIFO, socket or device (reading a FIFO
            without a writer blocks for ever; EINVAL).
        UnicodeDecodeError: it is not UTF-8 text.
    """
    if not stat.S_ISREG(Path(path).stat().st_mode):
        raise OSError(errno.EINVAL, "not a regular file (a FIFO, socket or device)")
    return Path(path).read_text(encoding="utf-8")


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` through a temporary file in its directory,
    flushed to disk and renamed over ``path``: a reader sees the old file or the whole new
    one, and a failure (a full disk, an interrupt) leaves no partial ``path`` behind.

    Raises:
        OSError: the directory cannot be written.
    """
    out = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
