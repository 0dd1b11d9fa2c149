"""`tdflow train-policy` end to end on a tiny ExORL folder written from the real simulator."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tdflow.cli import main


@pytest.fixture(scope="module")
def exorl_dir(tmp_path_factory, write_random_exorl):
    d = tmp_path_factory.mktemp("maze_exorl")
    write_random_exorl(d, "maze-reach_top_left", episodes=2)
    return d


def test_online_reward_matches_simulator(exorl_dir) -> None:
    """'online' rewards r(s', a) equal the env's rewards stored in the episodes; 'exorl' ignores control."""
    from tdflow.data import read_episode
    from tdflow.policies import load_offline

    data = load_offline(exorl_dir, "maze-reach_top_left", reward="online")
    stored = np.concatenate([read_episode(p).reward[1:, 0] for p in sorted(exorl_dir.glob("episode_*.npz"))])
    assert np.allclose(data.reward.numpy(), stored, atol=1e-5)
    exorl = load_offline(exorl_dir, "maze-reach_top_left", reward="exorl").reward.numpy()
    assert np.all(exorl >= data.reward.numpy() - 1e-6)  # small_control <= 1


def test_train_policy_cli(exorl_dir, tmp_path, capsys) -> None:
    out, js = tmp_path / "p.safetensors", tmp_path / "r.json"
    rc = main(["train-policy", "maze-reach_top_left", "--data", str(exorl_dir), "--steps", "40",
               "--hidden", "16,16", "--episodes", "2", "--out", str(out), "--json", str(js), "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "TD3" in text and "random" in text and "±" in text and "scripted" in text
    res = json.loads(js.read_text())
    assert len(res["td3_returns"]) == 2 and len(res["random_returns"]) == 2
    # maze tasks also report the scripted controller on the same starts (it holds the top-left goal)
    assert len(res["scripted_returns"]) == 2 and res["scripted_mean"] > 900.0
    assert res["td3_over_scripted"] == pytest.approx(res["td3_mean"] / res["scripted_mean"])
    assert res["td3_over_scripted_ci"] is None  # 2 episodes: too few for an interval
    from tdflow.policies import load_policy

    pol = load_policy(out, task="maze-reach_top_left")
    assert pol.meta["config"]["steps"] == 40 and pol.meta["data"] == str(exorl_dir)


def test_train_policy_cli_errors(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("TDFLOW_DATA", raising=False)
    assert main(["train-policy", "maze-loop"]) == 2
    err = capsys.readouterr().err
    assert "datasets/maze/rnd: dataset not found" in err and err.count("\n") == 1
    assert main(["train-policy", "maze-lop", "--data", str(tmp_path)]) == 2
    assert "unknown task" in capsys.readouterr().err
    assert main(["train-policy", "maze-loop", "--data", str(tmp_path), "--preset", "gpu"]) == 2
    assert "unknown TD3 preset" in capsys.readouterr().err


def test_train_policy_set_overrides_and_refusals(tmp_path, capsys) -> None:
    """--set reaches the TD3 config (over the named flags) and is checked there, before any data is read."""
    import argparse

    from tdflow.policies import cli as policy_cli

    parser = argparse.ArgumentParser()
    policy_cli.add_arguments(parser)
    args = parser.parse_args(["maze-loop", "--steps", "100", "--set", "tau=0.04", "--set", "steps=200",
                              "--set", "hidden=[64,64]"])
    cfg = policy_cli._config(args)
    assert (cfg.tau, cfg.steps, cfg.hidden) == (0.04, 200, (64, 64))
    for bad, why in [("nosuch=1", "unknown field"), ("tau=2", "TD3Config.tau must lie in"),
                     ("steps=0", "TD3Config.steps")]:
        assert main(["train-policy", "maze-loop", "--data", str(tmp_path / "nodata"), "--set", bad]) == 2
        err = capsys.readouterr().err
        assert why in err and err.count("\n") == 1, err


def test_train_policy_model_evaluates_a_saved_policy(exorl_dir, tmp_path, capsys) -> None:
    """--model scores a saved policy with no training: on its run's starts it gives that run's returns (TD3,
    random with the file's seed, scripted) exactly; other starts give others; training options and a missing
    file are refused in one line."""
    out, js, js2 = tmp_path / "p.safetensors", tmp_path / "r.json", tmp_path / "m.json"
    assert main(["train-policy", "maze-reach_top_left", "--data", str(exorl_dir), "--steps", "40", "--seed", "3",
                 "--hidden", "16,16", "--episodes", "2", "--out", str(out), "--json", str(js), "--no-progress"]) == 0
    trained = json.loads(js.read_text())
    capsys.readouterr()
    assert main(["train-policy", "maze-reach_top_left", "--model", str(out), "--episodes", "2", "--json",
                 str(js2)]) == 0
    assert "evaluating" in capsys.readouterr().out
    again = json.loads(js2.read_text())
    for k in ("td3_returns", "random_returns", "scripted_returns"):
        assert again[k] == trained[k], k
    assert again["seed"] == 3 and again["config"]["steps"] == 40
    assert main(["train-policy", "maze-reach_top_left", "--model", str(out), "--episodes", "4", "--eval-seed", "7",
                 "--json", str(js2)]) == 0
    other = json.loads(js2.read_text())
    assert other["td3_returns"][:2] != trained["td3_returns"]
    lo, hi = other["td3_over_scripted_ci"]  # 4 episodes: an interval around the share
    assert lo <= other["td3_over_scripted"] <= hi and "95 % CI" in capsys.readouterr().out
    capsys.readouterr()
    assert main(["train-policy", "maze-reach_top_left", "--model", str(out), "--steps", "5", "--set", "tau=0.1"]) == 2
    err = capsys.readouterr().err
    assert "takes no training option (--steps, --set)" in err and err.count("\n") == 1
    assert main(["train-policy", "maze-reach_top_left", "--model", str(tmp_path / "none.safetensors")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["train-policy", "maze-loop", "--model", str(out)]) == 2
    assert capsys.readouterr().err.count("\n") == 1
