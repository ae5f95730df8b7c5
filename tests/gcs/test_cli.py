"""The ``persense`` entry point itself: ``--version`` and the subcommands' help."""

from __future__ import annotations

import argparse
import importlib.metadata
import tomllib
from pathlib import Path

import pytest

from gcs.cli import build_parser, main, version


def test_version_prints_the_installed_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out == f"persense {importlib.metadata.version('persense')}\n"


def test_version_from_a_source_tree_is_pyproject_s(monkeypatch: pytest.MonkeyPatch) -> None:
    # Run from a checkout that was never installed: no distribution metadata.
    def not_installed(name: str) -> str:
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "version", not_installed)
    pyproject = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())
    assert version() == pyproject["project"]["version"]


@pytest.mark.parametrize("command", ["gcs", "sim", "campaign", "bench"])
def test_every_option_has_a_help_text(command: str) -> None:
    sub = next(a for a in build_parser()._actions
               if isinstance(a, argparse._SubParsersAction))
    parser = sub.choices[command]
    bare = [a.option_strings[0] for a in parser._actions if not a.help]
    assert bare == [], f"persense {command}: options without help: {bare}"
