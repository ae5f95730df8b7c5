"""A text progress bar for long commands: done/total, percent, elapsed and ETA on a stream.

On a terminal the bar redraws in place; into a file or a pipe (``nohup``) it writes a line
per tenth of the work, and at least one a minute, so that logs stay short but alive.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TextIO

__all__ = ["ProgressBar", "format_duration"]


def format_duration(seconds: float) -> str:
    """``1h02m03s``, ``2m03s`` or ``3s``."""
    s = max(0, round(seconds))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    if h:
        return f"{h}h{m:02d}m{sec:02d}s"
    if m:
        return f"{m}m{sec:02d}s"
    return f"{sec}s"


class ProgressBar:
    """Call it with (done, total) after every unit of work.

    Args:
        stream: where to draw (stderr, typically).
        unit: what is counted (``runs``).
        width: characters of the bar.
        clock: seconds, monotonic (injectable for tests).
    """

    quiet_s = 60.0  # off a terminal, the longest silence between two lines

    def __init__(
        self, stream: TextIO, *, unit: str = "runs", width: int = 30,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.stream = stream
        self.unit = unit
        self.width = width
        self.clock = clock
        self.started = clock()
        self.interactive = bool(getattr(stream, "isatty", lambda: False)())
        self._last_tenth = -1
        self._last_line = -float("inf")

    def line(self, done: int, total: int) -> str:
        """The bar's text for ``done`` of ``total``."""
        frac = done / total if total else 1.0
        filled = round(self.width * frac)
        elapsed = self.clock() - self.started
        eta = "--" if done == 0 else format_duration(elapsed * (total - done) / done)
        return (f"[{'#' * filled}{'.' * (self.width - filled)}] {done}/{total} {self.unit} "
                f"{100 * frac:3.0f}%  elapsed {format_duration(elapsed)}  ETA {eta}")

    def __call__(self, done: int, total: int) -> None:
        text = self.line(done, total)
        if self.interactive:
            end = "\n" if done >= total else ""
            self.stream.write(f"\r{text}\033[K{end}")
        else:
            tenth = (10 * done) // total if total else 10
            now = self.clock()
            if tenth == self._last_tenth and now - self._last_line < self.quiet_s:
                return
            self._last_tenth, self._last_line = tenth, now
            self.stream.write(text + "\n")
        self.stream.flush()
