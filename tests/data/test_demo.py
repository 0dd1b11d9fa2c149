"""``tdflow demo`` runs its steps, writes the figure and the report, and reuses its data."""

from __future__ import annotations

from pathlib import Path

import pytest

from tdflow.cli import main


def test_demo_small(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--steps", "300"]) == 0
    assert (out / "coverage.png").stat().st_size > 1000
    report = (out / "report.md").read_text()
    assert "300 transitions" in report and "| top_left |" in report and "mujoco 4.0.1" in report
    capsys.readouterr()
    assert main(["demo", "--out", str(out), "--steps", "300"]) == 0
    assert "[data] reusing" in capsys.readouterr().out
    assert "(reused)" in (out / "report.md").read_text()
    assert main(["demo", "--out", str(out), "--steps", "200"]) == 2  # other settings: refuse, no overwrite
    assert "pass --fresh" in capsys.readouterr().err
