"""The protocol core stays sans-I/O: no event loop, sockets, clocks or randomness."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import gcs.mavlink

PACKAGE = Path(gcs.mavlink.__file__).parent
CORE = ["_frame.py", "codec.py", "commands.py", "errors.py", "events.py", "urls.py"]
IO_MODULES = {"asyncio", "socket", "selectors", "time", "random", "termios", "fcntl", "os"}


def imported_modules(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("module", CORE)
def test_core_module_imports_no_io(module: str) -> None:
    assert imported_modules(PACKAGE / module) & IO_MODULES == set()


def test_signing_reads_files_only_through_pathlib_and_no_clock() -> None:
    # read_key_file is the one shell-side helper kept beside the key derivation.
    assert imported_modules(PACKAGE / "signing.py") & IO_MODULES == set()


def test_every_public_module_declares_all() -> None:
    for path in PACKAGE.glob("[!_]*.py"):
        tree = ast.parse(path.read_text())
        assigned = {
            target.id
            for node in tree.body
            if isinstance(node, ast.Assign)
            for target in node.targets
            if isinstance(target, ast.Name)
        }
        assert "__all__" in assigned, path.name
