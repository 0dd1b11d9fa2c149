"""``--device`` reaches every stage of ``tdflow run``: the data collection's explorer, the TD3 policy, the GHM rows
(each on a free GPU slot of the local executor) and their evaluation; ``cuda`` without CUDA is one line. No GPU
needed: CUDA's presence is monkeypatched and the stages are stand-ins that record the device they are given."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.experiments import rows as rows_mod
from tdflow.experiments import runner
from tdflow.experiments.presets import Variant, get_preset
from tdflow.experiments.rows import Prepared, RowJob
from tdflow.runs import cache as cache_mod
from tdflow.runs.executors import LocalExecutor
from tdflow.runs.store import RowKey


@pytest.fixture
def fake_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    """A machine with two GPUs, as far as device parsing and counting go (nothing runs on them)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)


def test_gpu_slots(fake_cuda: None) -> None:
    assert runner.gpu_slots("cuda") == runner.gpu_slots("auto") == ("cuda:0", "cuda:1")
    assert runner.gpu_slots("cuda", count=lambda: 3) == ("cuda:0", "cuda:1", "cuda:2")
    assert runner.gpu_slots("cuda:1") == () and runner.gpu_slots("cpu") == ()


def test_gpu_slots_without_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert runner.gpu_slots("auto") == () and runner.gpu_slots("cpu") == ()
    with pytest.raises(TdflowError, match="--device 'cuda': CUDA is not available"):
        runner.gpu_slots("cuda")


def test_run_gives_device_to_prepare_rows_and_executor(fake_cuda: None, monkeypatch: pytest.MonkeyPatch,
                                                       tmp_path: Path) -> None:
    seen: dict[str, Any] = {}

    def prepare(rows: list[Any], preset: Any, cache: Path, data_paths: Any, episodes: int,
                device: str | None = None) -> Any:
        seen["prepare"] = device
        prepared = {(k.task, v.gamma): Prepared("d", "p", "pid", "gt") for k, v in rows}
        return prepared, {k.task: {"policy": {}} for k, _ in rows}

    def dispatch(jobs: list[RowJob], executor: Any) -> list[Any]:
        seen["jobs"], seen["executor"] = jobs, executor
        return []

    monkeypatch.setattr(runner, "prepare", prepare)
    monkeypatch.setattr(runner, "_dispatch", dispatch)
    preset = get_preset("table1", "tiny")
    runner.run_experiment(preset, tmp_path / "out", tmp_path / "cache", jobs=2, tasks=["maze-loop"],
                          methods=["td-cfm", "gan"], seeds=1, device="cuda")
    assert seen["prepare"] == "cuda"  # data collection and TD3 on --device
    assert {j.device for j in seen["jobs"]} == {"cuda"} and len(seen["jobs"]) == 2
    assert isinstance(seen["executor"], LocalExecutor) and seen["executor"].devices == ("cuda:0", "cuda:1")
    runner.run_experiment(preset, tmp_path / "out2", tmp_path / "cache", jobs=2, tasks=["maze-loop"],
                          methods=["td-cfm"], seeds=1, device="cuda:1")
    assert seen["prepare"] == "cuda:1" and seen["jobs"][0].device == "cuda:1" and seen["executor"].devices == ()


def test_prepare_passes_the_device_to_data_and_policy(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    seen: dict[str, Any] = {}

    def ensure_data(domain: str, spec: Any, cache: Path, path: Any = None, device: str = "default") -> Any:
        seen["data"] = device
        return tmp_path / "data", 0.0

    def ensure_policy(task: str, spec: Any, data: Path, cache: Path, episodes: int = 10,
                      device: str = "default") -> Any:
        seen["policy"] = device
        return tmp_path / "pol.safetensors", "pid", {k: 0.0 for k in ("return_mean", "return_std",
                                                                       "random_return_mean", "random_return_std")}

    monkeypatch.setattr(runner, "ensure_data", ensure_data)
    monkeypatch.setattr(runner, "ensure_policy", ensure_policy)
    monkeypatch.setattr(runner, "load_policy", lambda *a, **k: None)
    monkeypatch.setattr(runner, "ensure_ground_truth", lambda *a, **k: tmp_path / "gt")
    key = RowKey("table1", "tiny", "maze-loop", "td-cfm", 0, "g0.99")
    runner.prepare([(key, Variant("g0.99", 0.99))], get_preset("table1", "tiny"), tmp_path, device="cuda:1")
    assert seen == {"data": "cuda:1", "policy": "cuda:1"}
    runner.prepare([(key, Variant("g0.99", 0.99))], get_preset("table1", "tiny"), tmp_path)
    assert seen == {"data": "default", "policy": "default"}  # no device: each stage's own default


def test_the_cache_stages_use_the_device(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """``ensure_data`` collects with the device (its explorer), ``ensure_policy`` trains TD3 on it; ``cuda``
    without CUDA stops the policy stage in one line."""
    preset = get_preset("table1", "tiny")
    seen: dict[str, Any] = {}
    monkeypatch.setattr(cache_mod, "collect", lambda cfg: seen.setdefault("collect", cfg.device))
    cache_mod.ensure_data("maze", preset.data, tmp_path, device="cpu")
    assert seen["collect"] == "cpu"

    class Stop(Exception):
        pass

    def load_offline(path: Any, task: str, device: str = "cpu", reward: str = "online") -> Any:
        seen["td3"] = device
        raise Stop

    monkeypatch.setattr(cache_mod, "load_offline", load_offline)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    with pytest.raises(Stop):
        cache_mod.ensure_policy("maze-loop", preset.policy, tmp_path / "data", tmp_path, device="cuda")
    assert seen["td3"] == "cuda"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(TdflowError, match="--device 'cuda': CUDA is not available"):
        cache_mod.ensure_policy("maze-loop", preset.policy, tmp_path / "data", tmp_path, device="cuda")


def test_a_row_runs_on_the_slot_its_executor_gave(monkeypatch: pytest.MonkeyPatch) -> None:
    """``where["device"]`` (the GPU slot) is the device the row trains and evaluates on."""
    seen: list[str] = []
    monkeypatch.setattr(rows_mod, "compute_row", lambda job, where: seen.append(job.device) or {})
    job = RowJob(RowKey("table1", "tiny", "maze-loop", "td-cfm", 0, "g0.99"), Variant("g0.99", 0.99),
                 get_preset("table1", "tiny"), Prepared("d", "p", "pid", "gt"), "out", device="cuda")
    assert rows_mod.run_row(job, {"executor": "local", "device": "cuda:1"})["status"] == "done"
    assert rows_mod.run_row(job, {"executor": "local"})["status"] == "done"
    assert seen == ["cuda:1", "cuda"]
