"""persense's own version, as ``persense --version`` prints it and a campaign's summary.json
records it."""

from __future__ import annotations

import importlib.metadata
import tomllib
from pathlib import Path

__all__ = ["persense_version"]


def persense_version() -> str:
    """The installed distribution's version, else the source tree's pyproject.toml."""
    try:
        return importlib.metadata.version("persense")
    except importlib.metadata.PackageNotFoundError:
        pyproject = Path(__file__).resolve().parent.parent / "pyproject.toml"
        try:
            return str(tomllib.loads(pyproject.read_text(encoding="utf-8"))["project"]["version"])
        except (OSError, KeyError, tomllib.TOMLDecodeError):
            return "unknown"
