"""Argument parsers shared by the subcommands."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

from planner.errors import ConfigError

__all__ = [
    "first_free_dir",
    "host_port",
    "human_lines",
    "int_at_least",
    "unused_dir",
    "writable_dir",
    "writable_file",
]


def host_port(text: str, *, option: str = "--mqtt") -> tuple[str, int]:
    """Parse ``HOST:PORT`` (HOST defaults to 127.0.0.1); errors name the option."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(option, f"{text!r} is not HOST:PORT with a port in 1..65535")
    return host or "127.0.0.1", int(port)


def human_lines(*, json_out: bool) -> Callable[[str], None]:
    """Where a command's human-readable lines go: stdout, or stderr with ``--json``, whose
    stdout is then the JSON summary alone."""
    stream = sys.stderr if json_out else sys.stdout
    return lambda line: print(line, file=stream, flush=True)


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


def unused_dir(path: str | Path, *, option: str, results: tuple[str, ...]) -> Path:
    """``path``, which must not hold the results of an earlier run: results are never
    overwritten.

    Args:
        path: the output directory asked for (it may not exist yet).
        option: the option or field that named it, for the error.
        results: the file names an earlier run leaves there (``summary.json``, ``gcs.tlog``).

    Raises:
        ConfigError: naming ``option``: ``path`` holds one of ``results``.
    """
    out = Path(path)
    taken = [name for name in results if (out / name).exists()]
    if taken:
        raise ConfigError(option, f"{out} already holds a run ({taken[0]}); results are never "
                                  "overwritten: give a new folder")
    return out


def first_free_dir(base: Path, *, option: str) -> Path:
    """Create and return the first of ``base``, ``base-1``, ``base-2``, ... that does not
    exist yet (two runs started together never share one).

    Raises:
        ConfigError: naming ``option``: every name is taken.
    """
    for n in range(10_000):
        folder = base if n == 0 else base.with_name(f"{base.name}-{n}")
        try:
            folder.mkdir(parents=True)
        except FileExistsError:
            continue
        return folder
    raise ConfigError(option, f"every folder {base}-n is taken")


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
