"""The progress bar: what it draws, and how often off a terminal."""

from __future__ import annotations

import io

from gcs.progress import ProgressBar, format_duration


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_format_duration() -> None:
    assert [format_duration(s) for s in (0.4, 59.6, 125, 3723)] == ["0s", "1m00s", "2m05s",
                                                                    "1h02m03s"]


def test_line_shows_done_total_and_the_eta_from_the_rate_so_far() -> None:
    clock = Clock()
    bar = ProgressBar(io.StringIO(), width=10, clock=clock)
    assert bar.line(0, 4) == "[..........] 0/4 runs   0%  elapsed 0s  ETA --"
    clock.t = 10.0
    assert bar.line(1, 4) == "[##........] 1/4 runs  25%  elapsed 10s  ETA 30s"
    assert bar.line(4, 4).startswith("[##########] 4/4 runs 100%")


def test_off_a_terminal_it_writes_a_line_per_tenth_or_per_minute() -> None:
    clock = Clock()
    stream = io.StringIO()
    bar = ProgressBar(stream, clock=clock)
    for done in range(0, 101):
        clock.t = done * 0.1
        bar(done, 100)
    assert len(stream.getvalue().splitlines()) == 11
    clock.t = 200.0
    bar(100, 100)  # a minute of silence: the bar speaks again
    assert len(stream.getvalue().splitlines()) == 12
    assert "\r" not in stream.getvalue()


def test_on_a_terminal_it_redraws_in_place_and_ends_the_line() -> None:
    stream = Tty()
    bar = ProgressBar(stream, clock=Clock())
    bar(1, 2)
    bar(2, 2)
    text = stream.getvalue()
    assert text.count("\r") == 2 and text.endswith("\n") and text.count("\n") == 1
