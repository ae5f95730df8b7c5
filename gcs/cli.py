"""The ``persense`` command line.

Each subcommand lives in :mod:`gcs.commands` as a module with ``add_parser(subparsers)`` and
``run(args) -> int``. Errors in user input (configuration, map, arguments) end the program
with exit status 2 and one line naming the field and the reason.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from gcs.version import persense_version
from planner.errors import PlannerError

__all__ = ["main"]

COMMANDS = ("demo", "campaign", "sim", "gcs", "bench", "keys")


def version() -> str:
    """The installed distribution's version, else the source tree's pyproject.toml (the one
    rule the campaign's summary.json records too)."""
    return persense_version()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="persense",
        description="Information-driven persistent sensing of a ground target with UAVs.",
    )
    parser.add_argument("--version", action="version", version=f"persense {version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"gcs.commands.{name}").add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        status: int = args.run(args)
    except PlannerError as exc:
        print(f"persense {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    return status


if __name__ == "__main__":
    sys.exit(main())
