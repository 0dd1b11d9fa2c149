"""``tdflow demo`` runs its steps, writes the figures and the report, and reuses its data.

The real demo (``--preset cpu``) takes minutes; here the same steps run with ``--preset tiny``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tdflow.cli import main


def test_demo_small(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--steps", "300", "--preset", "tiny", "--jobs", "1"]
    assert main(args) == 0
    assert (out / "coverage.png").stat().st_size > 1000
    assert (out / "samples.png").stat().st_size > 1000
    report = (out / "report.md").read_text()
    assert "300 transitions" in report and "| top_left |" in report and "mujoco 4.0.1" in report
    assert "| maze-loop | TD²-CFM |" in report and "| TD-CFM |" in report and "![samples](samples.png)" in report
    assert "random policy" in capsys.readouterr().out
    rows = sorted(p.name for p in (out / "run" / "rows").glob("*.json"))
    assert rows == ["maze-loop__td-cfm__g0.99__s0.json", "maze-loop__td2-cfm__g0.99__s0.json"]
    assert main(args) == 0  # second run: data reused, rows skipped
    printed = capsys.readouterr().out
    assert "[data] reusing" in printed and "2 already done, 0 to run" in printed
    assert "(reused)" in (out / "report.md").read_text()
    assert main(["demo", "--out", str(out), "--steps", "200", "--preset", "tiny"]) == 2  # other settings: refuse
    assert "pass --fresh" in capsys.readouterr().err
