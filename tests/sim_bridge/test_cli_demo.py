"""``persense demo`` through the real command-line entry point: a run is never overwritten."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs.cli import main


def test_an_out_folder_that_holds_a_run_is_refused(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--duration", "4", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert "gcs.tlog" in before and "truth.csv" in before
    capsys.readouterr()
    assert main(["demo", "--duration", "4", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("persense demo: invalid configuration: --out: ")
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before
