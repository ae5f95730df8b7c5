"""The ``persense`` command line.

Each subcommand is a module with ``add_parser(subparsers)`` and ``run(args) -> int``,
named by an entry point of the group ``persense.commands`` (pyproject.toml): the ground
station's own in :mod:`gcs.commands`, those that run the world in
:mod:`sim_bridge.commands`. The command line knows none of them by import: only the module
of the command given is imported (``persense gcs`` never loads the simulator, the campaign or
matplotlib); ``persense --help`` and a mistyped command import them all, to list them.
Errors in user input (configuration, map, arguments) end the program with exit status 2 and
one line naming the field and the reason.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import os
import sys
import tomllib
from collections.abc import Sequence
from pathlib import Path

from gcs.version import persense_version
from planner.errors import PlannerError

__all__ = ["COMMANDS_GROUP", "build_parser", "commands", "main"]

COMMANDS_GROUP = "persense.commands"


def commands() -> dict[str, str]:
    """Every subcommand's module by name: the installed distribution's ``persense.commands``
    entry points, else (a source tree never installed) pyproject.toml's."""
    found = {ep.name: ep.value for ep in importlib.metadata.entry_points(group=COMMANDS_GROUP)}
    if found:
        return found
    pyproject = Path(__file__).resolve().parent.parent / "pyproject.toml"
    project = tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]
    return dict(project["entry-points"][COMMANDS_GROUP])


def version() -> str:
    """The installed distribution's version, else the source tree's pyproject.toml (the one
    rule the campaign's summary.json records too)."""
    return persense_version()


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line; with ``only``, a known command's name, only that command's module
    is imported (and only its options are known)."""
    parser = argparse.ArgumentParser(
        prog="persense",
        description="Information-driven persistent sensing of a ground target with UAVs.",
    )
    parser.add_argument("--version", action="version", version=f"persense {version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module in sorted(commands().items()):
        if only is None or name == only:
            importlib.import_module(module).add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    words = list(sys.argv[1:] if argv is None else argv)
    known = commands()
    first = words[0] if words else None
    try:
        parser = build_parser(first if first in known else None)
        args = parser.parse_args(words)
        status: int = args.run(args)
    except PlannerError as exc:
        print(f"persense {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader went away (``persense replay run.tlog | head``): stop quietly, as
        # the shell's own tools do, and keep the interpreter's final flush of stdout from
        # raising the same error again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, what a shell reports for a tool its pipe closed
    return status


if __name__ == "__main__":
    sys.exit(main())
