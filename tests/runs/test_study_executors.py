"""The planning study's rows on Ray equal its local rows (tiny preset, the FB and MPPI planners: an FB and a
dynamics model to train, then two planner rows), on one local Ray instance (2 CPUs)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from tdflow.cli import main

ray = pytest.importorskip("ray")

# What a planner row computes (everything but when, where and how long).
SAME = ("key", "study", "task", "planner", "method", "candidates", "seed", "episodes", "env_seeds", "returns",
        "return_mean", "return_std", "choices", "reward_samples", "config", "fingerprint", "models")


def rows_of(out: Path) -> dict[str, dict[str, Any]]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / "rows").glob("*.json"))}


@pytest.fixture(scope="module")
def local_ray() -> Any:
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="ERROR", configure_logging=False)
    yield ray
    ray.shutdown()


def test_study_rows_on_ray_equal_local_rows(tmp_path: Path, local_ray: Any) -> None:
    common = ["gpi-study", "maze", "--preset", "tiny", "--planners", "fb,mppi", "--cache", str(tmp_path / "cache")]
    assert main([*common, "--out", str(tmp_path / "local")]) == 0
    assert main([*common, "--out", str(tmp_path / "ray"), "--executor", "ray", "--cpus-per-row", "1"]) == 0
    local, on_ray = rows_of(tmp_path / "local"), rows_of(tmp_path / "ray")
    assert sorted(local) == ["maze-reach_top_left__fb__none__s0", "maze-reach_top_left__mppi__none__s0"]
    assert {k: {f: r.get(f) for f in SAME} for k, r in local.items()} == \
        {k: {f: r.get(f) for f in SAME} for k, r in on_ray.items()}
    node = local_ray.get_runtime_context().get_node_id()
    assert {r["executor"]["executor"] for r in on_ray.values()} == {"ray"}
    assert {r["executor"]["node_id"] for r in on_ray.values()} == {node}
    assert {r["executor"]["executor"] for r in local.values()} == {"local"}  # inline, one job
    assert (tmp_path / "ray" / "report.md").is_file() and not list((tmp_path / "ray" / "running").glob("*"))
