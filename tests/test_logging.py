"""The one metric logger (tdflow.training.logging): CSV, TensorBoard and W&B, and the five training loops that
write through it (GHM, TD3, FB, the RND explorer, the dynamics model), each at tiny sizes."""

from __future__ import annotations

import csv
import importlib.util
import sys
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.training.logging import WANDB_ENV_VAR, Logger


def _rows(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


def _transitions(n: int = 256, ds: int = 4, da: int = 2, seed: int = 0) -> Any:
    from tdflow.types import Transitions

    g = torch.Generator().manual_seed(seed)
    obs = torch.rand(n, ds, generator=g)
    act = torch.rand(n, da, generator=g) * 2 - 1
    return Transitions(obs, act, obs + 0.1 * act.sum(1, keepdim=True))


class FakeWandb(types.ModuleType):
    """Stands in for the wandb package: records what tdflow asks of it (wandb is an external service)."""

    def __init__(self) -> None:
        super().__init__("wandb")
        self.runs: list[FakeRun] = []

    def init(self, **kwargs: Any) -> FakeRun:
        run = FakeRun(kwargs)
        self.runs.append(run)
        return run


class FakeRun:
    def __init__(self, kwargs: dict[str, Any]) -> None:
        self.kwargs, self.logged, self.finished = kwargs, [], False

    def log(self, data: dict[str, float], step: int) -> None:
        assert not self.finished
        self.logged.append((step, dict(data)))

    def finish(self) -> None:
        self.finished = True


@pytest.fixture
def fake_wandb(monkeypatch: pytest.MonkeyPatch) -> FakeWandb:
    fake = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", fake)
    monkeypatch.delenv(WANDB_ENV_VAR, raising=False)
    return fake


# ------------------------------------------------------------------ the logger itself


def test_a_metric_that_appears_late_widens_the_csv(tmp_path: Path) -> None:
    with Logger(tmp_path, tensorboard=False) as log:
        log.log(1, {"critic": 1.0})
        log.log(2, {"critic": 2.0, "actor": -1.0})
        log.log(3, {"critic": 3.0})
    fields, rows = _rows(tmp_path / "metrics.csv")
    assert fields == ["step", "train/critic", "train/actor"]
    assert [(r["step"], r["train/critic"], r["train/actor"]) for r in rows] == [
        ("1", "1.0", ""), ("2", "2.0", "-1.0"), ("3", "3.0", "")]


def test_a_resumed_run_with_a_new_metric_keeps_the_earlier_rows(tmp_path: Path) -> None:
    with Logger(tmp_path, tensorboard=False) as log:
        for step in (10, 20, 30):
            log.log(step, {"loss": float(step)})
    resumed = Logger(tmp_path, tensorboard=False)
    resumed.start(20)
    resumed.log(30, {"loss": -1.0, "lr": 0.1})
    resumed.close()
    assert (tmp_path / "metrics.csv").read_text().splitlines() == [
        "step,train/loss,train/lr", "10,10.0,", "20,20.0,", "30,-1.0,0.1"]


def test_tensorboard_event_file(tmp_path: Path) -> None:
    with Logger(tmp_path) as log:
        log.log(1, {"loss": torch.tensor(0.5)})
    assert list(tmp_path.glob("events.out.tfevents.*"))


def test_no_folder_logs_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv(WANDB_ENV_VAR, "ignored-without-a-folder")
    log = Logger(None)
    log.log(1, {"loss": 1.0})
    log.close()
    assert not log.enabled and not list(tmp_path.iterdir())


def test_wandb_call_pattern(tmp_path: Path, fake_wandb: FakeWandb) -> None:
    log = Logger(tmp_path / "run", tensorboard=False, wandb="proj", config={"lr": 0.1})
    log.log(5, {"loss": 2.0})
    log.log(10, {"loss": 1.0})
    log.close()
    (run,) = fake_wandb.runs
    assert run.kwargs == {"project": "proj", "name": "run", "config": {"lr": 0.1}, "reinit": "create_new",
                          "dir": str(tmp_path / "run")}
    assert run.logged == [(5, {"train/loss": 2.0}), (10, {"train/loss": 1.0})] and run.finished
    assert (tmp_path / "run" / "metrics.csv").is_file()  # the CSV is written as well


def test_wandb_project_from_the_environment(tmp_path: Path, fake_wandb: FakeWandb,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(WANDB_ENV_VAR, "from-env")
    with Logger(tmp_path, tensorboard=False) as log:
        log.log(1, {"loss": 1.0})
    assert [r.kwargs["project"] for r in fake_wandb.runs] == ["from-env"]


def test_wandb_asked_for_but_not_installed_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb raises ImportError
    with pytest.raises(TdflowError, match=r"wandb package is not installed: pip install 'tdflow\[wandb\]'") as e:
        Logger(tmp_path, wandb="proj")
    assert "\n" not in str(e.value)
    assert not (tmp_path / "metrics.csv").exists()


def test_cli_wandb_without_the_package_stops_before_training(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    from tdflow.cli import main

    monkeypatch.setitem(sys.modules, "wandb", None)
    status = main(["collect", "maze", "--algo", "random", "--steps", "5", "--out", str(tmp_path / "d"),
                   "--wandb", "proj"])
    err = capsys.readouterr().err.strip()
    assert status == 2 and "\n" not in err and "wandb package is not installed" in err
    assert not (tmp_path / "d" / "buffer").exists()


@pytest.mark.skipif(importlib.util.find_spec("wandb") is None, reason="the wandb extra is not installed")
def test_real_wandb_offline_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for var in ("WANDB_DIR", "WANDB_CONFIG_DIR", "WANDB_CACHE_DIR", "WANDB_DATA_DIR"):
        monkeypatch.setenv(var, str(tmp_path / var.lower()))
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.delenv(WANDB_ENV_VAR, raising=False)
    with Logger(tmp_path / "run", tensorboard=False, wandb="tdflow-test", config={"steps": 2}) as log:
        log.log(1, {"loss": 1.0})
        log.log(2, {"loss": 0.5})
    (run_dir,) = (tmp_path / "run" / "wandb").glob("offline-run-*")
    assert list(run_dir.glob("*.wandb"))  # the run's records, for `wandb sync`


# ------------------------------------------------------------------ the five training loops


def test_ghm_training_curve(tmp_path: Path, fake_wandb: FakeWandb, monkeypatch: pytest.MonkeyPatch) -> None:
    import tdflow

    monkeypatch.setenv(WANDB_ENV_VAR, "ghm-proj")  # how --wandb reaches the GHM trainer
    data = _transitions()
    tdflow.train(data, lambda s: torch.zeros(s.shape[0], 2), method="td2-cfm", gamma=0.9, steps=4, preset="tiny",
                 progress=False, device="cpu", log_dir=tmp_path, log_every=2)
    fields, rows = _rows(tmp_path / "metrics.csv")
    assert fields[0] == "step" and "train/loss_model" in fields and "train/steps_per_s" in fields
    assert [r["step"] for r in rows] == ["2", "4"]
    (run,) = fake_wandb.runs
    assert run.kwargs["project"] == "ghm-proj" and [s for s, _ in run.logged] == [2, 4] and run.finished


def test_td3_training_curve(tmp_path: Path) -> None:
    from tdflow.policies.td3 import OfflineArrays, TD3Config, train_td3

    d = _transitions(n=64)
    data = OfflineArrays.from_arrays(d.obs, d.action, d.obs[:, 0], d.next_obs)
    cfg = TD3Config(steps=5, batch_size=8, hidden=(16,))
    _, summary = train_td3(data, cfg, progress=False, log_every=1, log_dir=tmp_path)
    fields, rows = _rows(tmp_path / "metrics.csv")
    assert fields == ["step", "train/critic_loss", "train/q", "train/steps_per_s", "train/actor_loss", "train/bc"]
    assert [r["step"] for r in rows] == ["1", "2", "3", "4", "5"]
    assert rows[0]["train/actor_loss"] == "" and rows[1]["train/actor_loss"] != ""  # actor every 2nd step
    assert float(rows[-1]["train/critic_loss"]) == pytest.approx(summary["critic_loss"])


def test_fb_training_curve(tmp_path: Path) -> None:
    from tdflow.fb.train import train_fb

    fb = train_fb(_transitions(), "maze", preset="tiny", steps=4, progress=False, log_every=2, log_dir=tmp_path)
    fields, rows = _rows(tmp_path / "metrics.csv")
    assert fields == ["step", "train/fb_loss", "train/offdiag", "train/diag", "train/orth_loss",
                      "train/actor_loss", "train/q", "train/steps_per_s"]
    assert [r["step"] for r in rows] == ["2", "4"]
    assert float(rows[-1]["train/fb_loss"]) == pytest.approx(fb.meta["train"]["fb_loss"])


def test_rnd_explorer_curve(tmp_path: Path) -> None:
    from tdflow.data.collect import CollectConfig, collect

    tiny = {"hidden_dim": 16, "rnd_hidden_dim": 16, "rnd_rep_dim": 8, "batch_size": 16, "num_seed_frames": 20}
    collect(CollectConfig("maze", "rnd", 60, tmp_path / "d", episode_len=20, overrides=tiny, sim_steps=0),
            progress=False, log_dir=tmp_path / "d" / "logs")
    fields, rows = _rows(tmp_path / "d" / "logs" / "metrics.csv")
    assert fields == ["step", "train/updates", "train/episodes", "train/steps_per_s", "train/rnd_loss",
                      "train/critic_loss", "train/actor_loss", "train/intr_reward"]
    assert [r["step"] for r in rows] == ["20", "40", "60"]
    assert rows[0]["train/rnd_loss"] == "" and rows[0]["train/updates"] == "0.0"  # seed frames: no update yet
    assert float(rows[-1]["train/updates"]) > float(rows[1]["train/updates"]) > 0
    assert np.isfinite(float(rows[-1]["train/rnd_loss"]))


def test_dynamics_training_curve(tmp_path: Path) -> None:
    from tdflow.planning.dynamics import train_dynamics

    model = train_dynamics(_transitions(), "tiny", steps=250, progress=False, log_dir=tmp_path)
    fields, rows = _rows(tmp_path / "metrics.csv")
    assert fields == ["step", "train/mse", "train/lr", "train/steps_per_s"]
    assert [r["step"] for r in rows] == ["200", "250"]
    assert float(rows[-1]["train/mse"]) == pytest.approx(model.meta["train"]["final_mse_normalised"])
    assert float(rows[-1]["train/lr"]) < float(rows[0]["train/lr"])  # the tiny preset's cosine decay
