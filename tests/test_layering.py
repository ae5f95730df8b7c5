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


def imported_modules(path: Path) -> set[str]:
    """The top-level modules ``path`` imports, at module level or inside a function (a lazy
    import is an import all the same)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def project_imports(path: Path) -> set[str]:
    """The top-level project packages ``path`` imports."""
    return imported_modules(path) & set(CHAIN)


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
    for command in ("gcs", "cmd", "keys", "map", "replay"):
        loaded = _modules_loaded_by([command, "--help"])
        assert not loaded & {"sim_bridge", "matplotlib", "dask", "distributed", "osmium",
                             "shapely"}, command
    assert "sim_bridge" in _modules_loaded_by(["sim", "--help"])


def test_every_subcommand_is_an_entry_point_of_the_project() -> None:
    from gcs.cli import commands

    assert set(commands()) == {"gcs", "cmd", "keys", "map", "replay", "sim", "campaign",
                               "bench", "demo"}
    for name, module in commands().items():
        package = module.split(".")[0]
        assert package in CHAIN and (ROOT / Path(*module.split("."))).with_suffix(".py").is_file()
        assert name in ("gcs", "cmd", "keys", "map", "replay") or package == "sim_bridge", name


# The cores: state machines and policy with bytes, messages and times in and out. The shells
# (gcs/daemon.py, sim_bridge/sim_shell.py, the commands) are the only ones that may touch
# the event loop, a socket, a file or a clock.
SANS_IO = ("gcs/station.py", "gcs/plan_view.py", "gcs/flight_record.py", "gcs/vehicles.py",
           "gcs/guidance_out.py",
           "gcs/safety.py", "gcs/resolution.py", "gcs/inputs.py", "gcs/mavlink/codec.py",
           "gcs/mavlink/commands.py", "sim_bridge/simulator.py",
           "sim_bridge/mavlink_vehicle.py", "sim_bridge/memory_loop.py",
           "gcs/console/model.py", "gcs/console/source.py", "gcs/console/replay.py")
IO = frozenset({"asyncio", "socket", "selectors", "threading", "subprocess", "os", "time",
                "datetime", "aiomqtt", "aiohttp", "pathlib", "shutil", "tempfile", "random"})


@pytest.mark.parametrize("module", SANS_IO)
def test_a_core_imports_no_event_loop_socket_file_or_clock(module: str) -> None:
    # run_in_memory measures the station's work per step (a benchmark figure, never an
    # input of the loop): time's perf_counter is its one clock.
    allowed = {"time"} if module == "sim_bridge/memory_loop.py" else set()
    assert imported_modules(ROOT / module) & IO - allowed == set()
