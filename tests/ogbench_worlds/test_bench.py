"""``tdflow bench ogbench``: the distilled evaluation policy, and the whole pipeline at the tiny preset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tdflow.cli import main
from tdflow.policies import load_policy

pytest.importorskip("ogbench")
TASK = "ogbench-pointmaze-medium-task3"


def test_distilled_policy_is_a_policy_file(tmp_path: Path) -> None:
    from tdflow.policies.waypoint import DistillConfig, distill_waypoint

    pol = distill_waypoint(TASK, DistillConfig(steps=30, batch_size=64, hidden=(32, 32)), seed=0)
    path = pol.save(tmp_path / "p.safetensors")
    back = load_policy(path, task=TASK)
    assert back.meta["algo"] == "waypoint-bc"
    x = np.random.default_rng(0).uniform(0, 20, (5, 2)).astype(np.float32)
    np.testing.assert_array_equal(back(x), pol(x))


@pytest.mark.slow
def test_bench_tiny_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, rep = tmp_path / "run", tmp_path / "report"
    assert main(["bench", "ogbench", "--preset", "tiny", "--out", str(out), "--cache", str(tmp_path / "cache"),
                 "--episodes", "1", "--report", str(rep)]) == 0
    rows = sorted(p.name for p in (out / "rows").glob("*.json"))
    assert len(rows) == 2 and json.loads((out / "tasks.json").read_text()).keys() >= {TASK}
    text = (rep / "ogbench-pointmaze-medium-tiny.md").read_text()
    assert "| td2-cfm | 1 |" in text and "no interval" in text
    assert (rep / "ogbench-pointmaze-medium-tiny.csv").read_text().count("\n") == 3
