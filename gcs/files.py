"""Reading the small secret files the programs are given (signing keys, MQTT passwords)."""

from __future__ import annotations

import errno
import stat
from pathlib import Path

__all__ = ["read_regular_text"]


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
