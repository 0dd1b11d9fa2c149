"""Collectors: rnd (cpu preset, tiny) and random write ExORL episodes and metadata; the CLI works."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tdflow.cli import main
from tdflow.data import exorl, load
from tdflow.data.collect import CollectConfig, collect
from tdflow.data.rnd import PRESETS
from tdflow.errors import TdflowError

TINY = {"hidden_dim": 32, "rnd_hidden_dim": 32, "rnd_rep_dim": 16, "batch_size": 32, "num_seed_frames": 100}


def test_rnd_collector_tiny(tmp_path: Path) -> None:
    out = tmp_path / "rnd"
    r = collect(CollectConfig("maze", "rnd", 400, out, seed=3, preset="cpu", episode_len=100, overrides=TINY,
                              sim_steps=200), progress=False)
    assert r.num_episodes == 4 and r.steps == 400 and r.steps_per_s > 0 and r.sim_steps_per_s > 0
    names = [f.name for f in exorl.list_episodes(out / "buffer")]
    assert names == [f"episode_{i:06d}_100.npz" for i in range(4)]
    meta = json.loads((out / "metadata.json").read_text())
    assert (meta["algo"], meta["preset"], meta["seed"], meta["steps"], meta["domain"]) == ("rnd", "cpu", 3, 400, "maze")
    cfg = meta["rnd_config"]
    assert cfg["hidden_dim"] == 32 and cfg["update_every_steps"] == PRESETS["cpu"].update_every_steps
    # Updates start once the seed frames are over and the first episode (steps 1..100) is in the
    # replay, i.e. from step 101 on, one every update_every_steps steps.
    every = PRESETS["cpu"].update_every_steps
    assert meta["num_updates"] == len([s for s in range(101, 401) if s % every == 0])
    assert set(meta["versions"]) >= {"mujoco", "dm_control", "torch", "tdflow"}
    ds = load(out)
    assert len(ds) == 400 and np.all(np.abs(ds.action) <= 1)
    # Seed frames are U(-1, 1): mean 0, std 0.577 (the actor's actions are tested in test_rnd).
    a = np.asarray(ds.action[:100])
    assert abs(a.mean()) < 0.15 and 0.45 < a.std() < 0.7


def test_random_collector_and_seed(tmp_path: Path) -> None:
    a = collect(CollectConfig("maze", "random", 50, tmp_path / "a", seed=1, sim_steps=0), progress=False)
    b = collect(CollectConfig("maze", "random", 50, tmp_path / "b", seed=1, sim_steps=0), progress=False)
    ea, eb = (exorl.read_episode(exorl.list_episodes(r.buffer)[0]) for r in (a, b))
    assert ea.length == 50  # the last (here: only) episode is cut at --steps
    np.testing.assert_array_equal(ea.observation, eb.observation)  # seeded: reproducible
    np.testing.assert_array_equal(ea.action, eb.action)
    meta = json.loads((tmp_path / "a" / "metadata.json").read_text())
    assert meta["algo"] == "random" and meta["preset"] is None and meta["rnd_config"] is None


def test_collector_refuses_bad_input(tmp_path: Path) -> None:
    collect(CollectConfig("maze", "random", 10, tmp_path, sim_steps=0), progress=False)
    with pytest.raises(TdflowError, match="already holds episodes"):
        collect(CollectConfig("maze", "random", 10, tmp_path, sim_steps=0), progress=False)
    with pytest.raises(TdflowError, match="unknown collection algo 'icm'"):
        collect(CollectConfig("maze", "icm", 10, tmp_path / "x"), progress=False)
    with pytest.raises(TdflowError, match="unknown domain 'hopper'"):
        collect(CollectConfig("hopper", "random", 10, tmp_path / "x"), progress=False)
    with pytest.raises(TdflowError, match="--steps must be >= 1"):
        collect(CollectConfig("maze", "random", 0, tmp_path / "x"), progress=False)
    with pytest.raises(TdflowError, match="unknown rnd preset 'gpu'"):
        collect(CollectConfig("maze", "rnd", 10, tmp_path / "y", preset="gpu"), progress=False)


def test_collect_cli_maze(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    assert main(["collect", "maze", "--algo", "random", "--steps", "120", "--out", str(out), "--seed", "2"]) == 0
    text = capsys.readouterr().out
    assert "collector throughput:" in text and "simulator only (maze):" in text
    assert "coverage (visited fraction of 0.02 m cells per room): top_left" in text
    assert (out / "coverage.png").stat().st_size > 1000
    meta = json.loads((out / "metadata.json").read_text())
    assert set(meta["coverage"]["rooms"]) == {"top_left", "top_right", "bottom_left", "bottom_right"}
    assert meta["coverage"]["rooms"]["top_left"] > 0 and meta["seed"] == 2


def test_collect_dmc_domains(tmp_path: Path) -> None:
    for domain, dims in (("walker", (24, 6, 18)), ("quadruped", (78, 12, 57))):
        collect(CollectConfig(domain, "rnd", 30, tmp_path / domain, episode_len=15,
                              overrides={**TINY, "num_seed_frames": 15}, sim_steps=0), progress=False)
        ds = load(tmp_path / domain)
        assert ds.domain == domain and (ds.obs.shape[1], ds.action.shape[1], ds.physics.shape[1]) == dims
    assert load(tmp_path / "quadruped").state.shape == (30, 83)  # GHM state: obs + root height, quaternion


def test_set_overrides(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tdflow.data.cli import parse_overrides

    assert parse_overrides(["lr=3e-3", "bf16=true", "batch_size=64"]) == {"lr": 3e-3, "bf16": True, "batch_size": 64}
    for bad, msg in ((["lr=abc"], "'abc' is not a valid float"), (["width=3"], "expected FIELD=VALUE"),
                     (["bf16=maybe"], "not a valid bool")):
        with pytest.raises(TdflowError, match=msg):
            parse_overrides(bad)
    assert main(["collect", "maze", "--steps", "10", "--out", str(tmp_path), "--set", "lr=x"]) == 2
    assert "tdflow: error: --set 'lr=x'" in capsys.readouterr().err
