"""The package chain runs one way, planner <- gcs <- sim_bridge: the planner imports neither
of the others, the ground station never imports the world it is tested against, and the
``persense`` entry point loads only the command it runs."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CHAIN = ("planner", "gcs", "sim_bridge")
# What each package may import of the three (itself and those below it).
ALLOWED = {name: set(CHAIN[: i + 1]) for i, name in enumerate(CHAIN)}


def project_imports(path: Path) -> set[str]:
    """The top-level project packages ``path`` imports, at module level or inside a
    function (a lazy import is an import all the same)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names & set(CHAIN)


@pytest.mark.parametrize("package", CHAIN)
def test_a_package_imports_only_itself_and_those_below_it(package: str) -> None:
    wrong = {str(path.relative_to(ROOT)): sorted(project_imports(path) - ALLOWED[package])
             for path in sorted((ROOT / package).rglob("*.py"))}
    assert {k: v for k, v in wrong.items() if v} == {}


def _modules_loaded_by(argv: list[str]) -> set[str]:
    code = "\n".join([
        "import sys",
        "from gcs.cli import main",
        "try:",
        f"    main({argv!r})",
        "except SystemExit:",
        "    pass",
        "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))",
    ])
    ran = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True, cwd=ROOT)
    return set(ran.stdout.split())


def test_the_entry_point_loads_only_the_command_it_runs() -> None:
    for command in ("gcs", "keys", "map"):
        loaded = _modules_loaded_by([command, "--help"])
        assert not loaded & {"sim_bridge", "matplotlib", "dask", "distributed", "osmium",
                             "shapely"}, command
    assert "sim_bridge" in _modules_loaded_by(["sim", "--help"])


def test_every_subcommand_is_an_entry_point_of_the_project() -> None:
    from gcs.cli import commands

    assert set(commands()) == {"gcs", "keys", "map", "sim", "campaign", "bench", "demo"}
    for name, module in commands().items():
        package = module.split(".")[0]
        assert package in CHAIN and (ROOT / Path(*module.split("."))).with_suffix(".py").is_file()
        assert name in ("gcs", "keys", "map") or package == "sim_bridge", name
