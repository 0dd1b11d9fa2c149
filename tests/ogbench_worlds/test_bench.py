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


def test_bench_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cache = tmp_path / "cache"
    assert main(["bench", "ogbench", "--maze", "giant", "--preset", "tiny"]) == 2
    assert "invalid choice: 'giant'" in capsys.readouterr().err
    assert main(["bench", "ogbench", "--maze", "large", "--preset", "tiny", "--methods", "td3-cfm", "--cache",
                 str(cache), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tdflow: error: --methods: unknown method 'td3-cfm'") and err.count("\n") == 1
    assert not cache.exists()  # refused before any collection


def test_bench_presets_are_the_run_experiments() -> None:
    from tdflow.bench.ogbench import bench_preset
    from tdflow.experiments.presets import get_preset

    assert bench_preset("medium", "cpu") is get_preset("ogbench", "cpu")
    large = bench_preset("large", "cpu")
    assert large is get_preset("ogbench-large", "cpu") and large.tasks == ("ogbench-pointmaze-large-task3",)
    assert large.data.algo == "oracle-noisy" and large.policy.preset == "waypoint-bc"


@pytest.mark.slow
@pytest.mark.parametrize("maze", ["medium", "large"])
def test_bench_tiny_end_to_end(maze: str, tmp_path: Path) -> None:
    out, rep = tmp_path / "run", tmp_path / "report"
    assert main(["bench", "ogbench", "--maze", maze, "--preset", "tiny", "--out", str(out), "--cache",
                 str(tmp_path / "cache"), "--episodes", "1", "--report", str(rep)]) == 0
    task = f"ogbench-pointmaze-{maze}-task1"
    rows = sorted(p.name for p in (out / "rows").glob("*.json"))
    assert len(rows) == 2 and all(r.startswith(task) for r in rows)
    assert json.loads((out / "tasks.json").read_text()).keys() == {f"ogbench-pointmaze-{maze}-task{k}" for k in range(1, 6)}
    assert (tmp_path / "cache" / "data" / f"ogbench-pointmaze-{maze}-oracle-noisy-1000-s0-tiny" / "metadata.json").is_file()
    text = (rep / f"ogbench-pointmaze-{maze}-tiny.md").read_text()
    assert f"# OGBench pointmaze-{maze}, preset tiny" in text
    assert "| td2-cfm | 1 |" in text and "no interval" in text
    assert (rep / f"ogbench-pointmaze-{maze}-tiny.csv").read_text().count("\n") == 3
