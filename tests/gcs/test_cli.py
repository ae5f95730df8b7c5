"""The ``persense`` entry point itself: the subcommands' help."""

from __future__ import annotations

import argparse

import pytest

from gcs.cli import build_parser


@pytest.mark.parametrize("command", ["gcs", "sim", "campaign", "bench"])
def test_every_option_has_a_help_text(command: str) -> None:
    sub = next(a for a in build_parser()._actions
               if isinstance(a, argparse._SubParsersAction))
    parser = sub.choices[command]
    bare = [a.option_strings[0] for a in parser._actions if not a.help]
    assert bare == [], f"persense {command}: options without help: {bare}"
