"""The set-up contract: the locks that `make demo` and `make test` install, and the script
that installs the tests' Debian packages where they are missing."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tempfile
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOCKS = ROOT / "requirements"
SCRIPT = ROOT / "scripts" / "system-packages.sh"
PIN = re.compile(r"^([A-Za-z0-9_.-]+)==([^ ;\\]+)(?: ; ([^\\]+?))?\s*\\?$")


def pins(lock: Path) -> dict[str, set[str]]:
    """Every ``name==version`` of a lock, by normalised name (a name the lock forks on for
    some Python versions has several)."""
    found: dict[str, set[str]] = {}
    for line in lock.read_text(encoding="utf-8").splitlines():
        m = PIN.match(line)
        if m:
            found.setdefault(m.group(1).lower().replace("_", "-"), set()).add(m.group(2))
    return found


def pyproject() -> dict[str, object]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))


def test_every_lock_pins_with_hashes() -> None:
    for name in ("build.txt", "runtime.txt", "test.txt"):
        text = (LOCKS / name).read_text(encoding="utf-8")
        requirements = [ln for ln in text.splitlines() if ln and ln[0].isalnum()]
        assert requirements, name
        assert all(PIN.match(ln) for ln in requirements), name
        assert text.count("--hash=sha256:") >= len(requirements), name


def test_runtime_lock_holds_the_dependencies_and_no_test_extra() -> None:
    project = pyproject()["project"]
    assert isinstance(project, dict)
    runtime = pins(LOCKS / "runtime.txt")
    for dep in project["dependencies"]:
        req = Requirement(dep)
        name = req.name.lower()
        assert name in runtime, name
        assert all(Version(v) in req.specifier for v in runtime[name]), (name, runtime[name])
    for extra in ("pytest", "mavproxy", "mavsdk", "dask", "mypy", "vtk", "opencv-python"):
        assert extra not in runtime, extra


def test_the_test_lock_pins_the_runtime_s_versions_and_every_extra() -> None:
    runtime, test = pins(LOCKS / "runtime.txt"), pins(LOCKS / "test.txt")
    for name, versions in runtime.items():
        assert test.get(name) == versions, name
    project = pyproject()["project"]
    assert isinstance(project, dict)
    for dep in project["optional-dependencies"]["test"]:
        assert Requirement(dep).name.lower() in test, dep
    # One numpy and one scipy for every Python the project supports before 3.15, so that a
    # campaign's ratios agree across them.
    assert len(test["numpy"]) == len(test["scipy"]) <= 2


def test_the_build_lock_satisfies_the_build_system() -> None:
    build = pins(LOCKS / "build.txt")
    system = pyproject()["build-system"]
    assert isinstance(system, dict)
    for dep in system["requires"]:
        req = Requirement(dep)
        assert all(Version(v) in req.specifier for v in build[req.name.lower()]), dep
    assert "pip" in build


def run_script(*args: str, user: str | None = None,
               script: Path = SCRIPT) -> subprocess.CompletedProcess[str]:
    prefix = ["runuser", "-u", user, "--"] if user else []
    return subprocess.run([*prefix, "bash", str(script), *args], capture_output=True,
                          text=True, timeout=60, stdin=subprocess.DEVNULL,
                          env={"PATH": "/usr/sbin:/usr/bin:/sbin:/bin"}, check=False)


def test_nothing_is_installed_when_every_program_is_there(tmp_path: Path) -> None:
    ran = run_script(str(tmp_path / "apt.log"), "coreutils=/bin/ls", "bash=/bin/bash")
    assert (ran.returncode, ran.stdout, ran.stderr) == (0, "", "")
    assert not (tmp_path / "apt.log").exists()


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("runuser") is None,
                    reason="needs root to run the script as an unprivileged user")
def test_a_user_who_cannot_install_is_told_in_one_line_what_to_install() -> None:
    # The script and its log in a directory the unprivileged user can reach: the checkout
    # and pytest's temporary directories may sit below ones only root may enter.
    with tempfile.TemporaryDirectory(prefix="persense-setup-") as shared:
        Path(shared).chmod(0o777)
        script = Path(shared) / SCRIPT.name
        shutil.copy(SCRIPT, script)
        ran = run_script(str(Path(shared) / "apt.log"), "persense-missing=/nonexistent/bin/x",
                         user="nobody", script=script)
    assert ran.returncode == 1
    lines = ran.stderr.splitlines()
    assert len(lines) == 1, ran.stderr
    assert "persense-missing" in lines[0] and "apt-get install persense-missing" in lines[0]
    assert ran.stdout == ""
