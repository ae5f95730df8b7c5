"""The ``persense`` entry point itself: ``--version`` and the subcommands' help."""

from __future__ import annotations

import argparse
import importlib.metadata

import pytest

from gcs.cli import build_parser, main


def test_version_prints_the_installed_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out == f"persense {importlib.metadata.version('persense')}\n"


@pytest.mark.parametrize("command", ["gcs", "sim", "campaign", "bench"])
def test_every_option_has_a_help_text(command: str) -> None:
    sub = next(a for a in build_parser()._actions
               if isinstance(a, argparse._SubParsersAction))
    parser = sub.choices[command]
    bare = [a.option_strings[0] for a in parser._actions if not a.help]
    assert bare == [], f"persense {command}: options without help: {bare}"
