"""Argument parsers shared by the subcommands."""

from __future__ import annotations

import argparse
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

from planner.errors import ConfigError

__all__ = ["host_port", "int_at_least", "writable_dir", "writable_file"]


def host_port(text: str, *, option: str = "--mqtt") -> tuple[str, int]:
    """Parse ``HOST:PORT`` (HOST defaults to 127.0.0.1); errors name the option."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(option, f"{text!r} is not HOST:PORT with a port in 1..65535")
    return host or "127.0.0.1", int(port)


def int_at_least(low: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer >= ``low`` (argparse then names the option)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, not {v}")
        return v
    return parse


def writable_dir(path: str | Path, *, option: str = "--out") -> Path:
    """Create the output directory ``path`` (and its parents) and check that a file can be
    written in it, before any work whose results would go there is started.

    Raises:
        ConfigError: naming ``option``: the directory cannot be created or written.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise ConfigError(option, f"{out} exists and is not a directory")
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".persense-write-check-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(option, f"cannot write in {out}: {exc.strerror or exc}") from None
    return out


def writable_file(path: str | Path, *, option: str) -> Path:
    """Check, before any work whose results would go there is started, that the output
    file ``path`` can be written: it is not a directory, and a file can be created in its
    directory (made, with its parents, when missing). The file itself is not created.

    Raises:
        ConfigError: naming ``option``: ``path`` is a directory, or its directory cannot be
            created or written.
    """
    out = Path(path)
    if out.is_dir():
        raise ConfigError(option, f"{out} is a directory")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out.parent):
            pass
    except OSError as exc:
        raise ConfigError(option, f"cannot write {out}: {exc.strerror or exc}") from None
    return out
