"""The ``persense`` entry point itself: ``--version`` and the subcommands' help."""

from __future__ import annotations

import argparse
import importlib.metadata
import re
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


# Where each command's synopsis stands: the code block line that starts `persense COMMAND`.
SYNOPSES = {"gcs": "docs/gcs.md", "cmd": "docs/gcs.md", "demo": "docs/gcs.md",
            "sim": "docs/simulator.md", "campaign": "docs/campaign.md",
            "bench": "docs/performance.md"}


def synopsis_options(doc: Path, command: str) -> set[str]:
    """The options of ``persense COMMAND``'s synopsis in ``doc``: its first line and the
    indented lines that continue it."""
    lines = doc.read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"persense {command} "))
    block = [lines[start]]
    for line in lines[start + 1:]:
        if not line.startswith(" "):
            break
        block.append(line)
    return set(re.findall(r"(?<![\w-])(--?[a-z][a-z-]*)", " ".join(block)[len(command) + 9:]))


@pytest.mark.parametrize("command", sorted(SYNOPSES))
def test_the_docs_synopsis_lists_every_option_of_the_command(command: str) -> None:
    sub = next(a for a in build_parser()._actions
               if isinstance(a, argparse._SubParsersAction))
    parsers = [sub.choices[command]]
    for p in parsers:  # the command's own subcommands too (persense cmd pause --vehicle N)
        parsers += [c for a in p._actions if isinstance(a, argparse._SubParsersAction)
                    for c in a.choices.values()]
    actions = [set(a.option_strings) for p in parsers for a in p._actions
               if a.option_strings and "--help" not in a.option_strings]
    documented = synopsis_options(Path(__file__).parents[2] / SYNOPSES[command], command)
    missing = sorted(min(names) for names in actions if not names & documented)
    unknown = sorted(documented - set().union(*actions))
    assert (missing, unknown) == ([], []), (
        f"persense {command}: in --help only {missing}, in {SYNOPSES[command]} only {unknown}")

