"""The executors on the real maze at the tiny preset: Ray rows equal local rows, and a worker killed mid-row
fails only that row, which runs again from its training checkpoint and ends as an uninterrupted run's row.

One module-scoped local run (data, TD3, ground truth, two rows of ``KILL_PRESET``) is the reference; one local
Ray instance (2 CPUs) serves the Ray tests.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from tdflow.cli import main
from tdflow.errors import TdflowError
from tdflow.experiments.presets import get_preset
from tdflow.experiments.runner import run_experiment
from tdflow.runs.executors import LocalExecutor, RayExecutor, make_executor

ray = pytest.importorskip("ray")

# TD-CFM's row long enough (a checkpoint every 5 of 40 steps) that its worker can be killed after its first
# checkpoint; the GAN's row (10 steps) runs beside it and must not be disturbed.
KILL_PRESET = dataclasses.replace(get_preset("table1", "tiny"), methods=("td-cfm", "gan"), seeds=1,
                                  ghm_overrides=(("steps", 40), ("log_every", 5)),
                                  method_overrides=(("gan", (("steps", 10),)),))
KILLED = "maze-loop__td-cfm__g0.99__s0"
# What a row computes (everything but when, where and how long).
SAME = ("key", "metrics", "per_start", "effective_discount", "ghm_meta", "train_fingerprint", "eval", "inputs",
        "ghm_overrides", "variant_overrides")


def rows_of(out: Path) -> dict[str, dict[str, Any]]:
    return {p.stem: json.loads(p.read_text()) for p in sorted((out / "rows").glob("*.json"))}


def computed(row: dict[str, Any]) -> dict[str, Any]:
    out = {k: row.get(k) for k in SAME}
    out["effective_discount"] = {k: v for k, v in (out["effective_discount"] or {}).items() if k != "seconds"}
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("executors")
    out, cache = base / "reference", base / "cache"
    run_experiment(KILL_PRESET, out, cache, jobs=1, tasks=["maze-loop"], episodes=1)
    return out, cache


@pytest.fixture(scope="module")
def local_ray() -> Any:
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level="ERROR", configure_logging=False)
    yield ray
    ray.shutdown()


def kill_when_checkpointed(out: Path, row_id: str, killed: list[int], timeout: float = 240.0) -> threading.Thread:
    """A thread that SIGKILLs the worker of ``row_id`` once that row has written a training checkpoint."""

    def watch() -> None:
        marker, ckpt = out / "running" / f"{row_id}.json", out / "checkpoints" / f"{row_id}.ckpt"
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if marker.is_file() and ckpt.is_file():
                pid = json.loads(marker.read_text())["pid"]
                if pid != os.getpid():
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
            time.sleep(0.02)

    t = threading.Thread(target=watch, daemon=True)
    t.start()
    return t


def check_retried_from_checkpoint(out: Path, reference: Path) -> None:
    rows, ref = rows_of(out), rows_of(reference)
    assert set(rows) == set(ref) == {KILLED, "maze-loop__gan__g0.99__s0"}
    for name in rows:
        assert computed(rows[name]) == computed(ref[name]), name  # as if nothing had happened
    assert rows[KILLED]["executor"]["attempt"] == 1 and rows[KILLED]["timings"]["resumed_from_step"] > 0
    other = rows["maze-loop__gan__g0.99__s0"]
    assert other["executor"]["attempt"] == 0 and other["timings"]["resumed_from_step"] is None  # never retried
    assert not list((out / "running").glob("*.json")) and not list((out / "checkpoints").glob("*"))


def test_killed_local_worker_reruns_only_its_row_from_its_checkpoint(reference: tuple[Path, Path],
                                                                      tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    killed: list[int] = []
    watcher = kill_when_checkpointed(out, KILLED, killed)
    summary = run_experiment(KILL_PRESET, out, reference[1], tasks=["maze-loop"], episodes=1,
                             executor=LocalExecutor(jobs=2, retries=1))
    watcher.join(1)
    assert killed and len(summary["done"]) == 2 and not summary["failed"]
    assert f"[retry] {KILLED}: its worker died (killed by SIGKILL)" in capsys.readouterr().out
    check_retried_from_checkpoint(out, reference[0])


def test_killed_ray_worker_reruns_only_its_row_from_its_checkpoint(reference: tuple[Path, Path], tmp_path: Path,
                                                                    local_ray: Any) -> None:
    out = tmp_path / "run"
    killed: list[int] = []
    watcher = kill_when_checkpointed(out, KILLED, killed)
    summary = run_experiment(KILL_PRESET, out, reference[1], tasks=["maze-loop"], episodes=1,
                             executor=RayExecutor(cpus=1, retries=1))
    watcher.join(1)
    assert killed and len(summary["done"]) == 2 and not summary["failed"]
    check_retried_from_checkpoint(out, reference[0])
    node = local_ray.get_runtime_context().get_node_id()
    assert {r["executor"]["node_id"] for r in rows_of(out).values()} == {node}


def test_ray_rows_equal_local_rows(reference: tuple[Path, Path], tmp_path: Path, local_ray: Any) -> None:
    cache = str(reference[1])
    common = ["run", "table1", "--preset", "tiny", "--tasks", "maze-loop", "--methods", "td-cfm,gan", "--seeds", "1",
              "--episodes", "1", "--cache", cache]
    assert main([*common, "--out", str(tmp_path / "local"), "--jobs", "1"]) == 0
    assert main([*common, "--out", str(tmp_path / "ray"), "--executor", "ray", "--cpus-per-row", "1"]) == 0
    local, on_ray = rows_of(tmp_path / "local"), rows_of(tmp_path / "ray")
    assert len(local) == 2 and {k: computed(r) for k, r in local.items()} == {k: computed(r) for k, r in on_ray.items()}
    assert {r["executor"]["executor"] for r in on_ray.values()} == {"ray"}
    assert {r["executor"]["executor"] for r in local.values()} == {"local"}  # inline, one job


def test_executor_flags_are_checked() -> None:
    with pytest.raises(TdflowError, match="need --executor ray"):
        make_executor("local", address="auto")
    with pytest.raises(TdflowError, match="unknown executor"):
        make_executor("slurm")
    with pytest.raises(TdflowError, match="--gpus-per-row >= 0"):
        RayExecutor(gpus=-0.5)
    assert RayExecutor(gpus=0.5).gpus == 0.5  # fractional GPUs are a Ray resource request
