"""The frozen policy object: determinism, numpy/torch in-out, save/load, wrong-env errors, baselines."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.policies import (
    OfflineArrays,
    RandomPolicy,
    TD3Policy,
    ZeroPolicy,
    evaluate_return,
    load_policy,
    preset,
    train_policy,
)
from tdflow.policies.td3 import Actor


def _policy(task: str = "maze-loop", seed: int = 0) -> TD3Policy:
    torch.manual_seed(seed)
    actor = Actor(4, 2, (32, 32))
    actor.obs_mean.copy_(torch.tensor([0.1, -0.1, 0.0, 0.0]))
    actor.obs_std.copy_(torch.tensor([0.2, 0.2, 0.05, 0.05]))
    return TD3Policy(actor, {"task": task, "domain": "maze", "config": preset("cpu").to_dict()})


def test_deterministic_and_kind_preserving() -> None:
    pol = _policy()
    obs = np.random.default_rng(0).normal(size=(7, 4)).astype(np.float32)
    a1, a2 = pol(obs), pol(obs.copy())
    assert isinstance(a1, np.ndarray) and a1.shape == (7, 2) and a1.dtype == np.float32
    assert np.array_equal(a1, a2)
    assert np.abs(a1).max() <= 1.0
    t = pol(torch.from_numpy(obs).double())
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float64 and t.shape == (7, 2)
    assert np.allclose(t.numpy(), a1, atol=1e-6)
    single = pol(obs[0])
    # other batch sizes may pick other matmul kernels: equal up to float32 rounding
    assert single.shape == (2,) and np.allclose(single, a1[0], atol=1e-6)
    assert np.allclose(pol(obs[3:4])[0], a1[3], atol=1e-6)


def test_bad_obs_shape() -> None:
    with pytest.raises(TdflowError, match=r"expected obs of shape \(N, 4\)"):
        _policy()(np.zeros((3, 5)))


def test_save_load_round_trip(tmp_path) -> None:
    pol = _policy()
    path = pol.save(tmp_path / "sub" / "p.safetensors")
    back = load_policy(path, task="maze-loop", obs_dim=4, action_dim=2)
    obs = np.random.default_rng(1).normal(size=(64, 4)).astype(np.float32)
    assert np.array_equal(pol(obs), back(obs))
    assert back.task == "maze-loop" and back.domain == "maze"
    assert back.meta["config"] == preset("cpu").to_dict()
    # the file is code-free: safetensors tensors + JSON metadata in its header
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        keys, header = set(f.keys()), f.metadata()
    assert keys == {"net.0.weight", "net.0.bias", "net.1.weight", "net.1.bias", "net.2.weight",
                    "net.2.bias", "obs_mean", "obs_std"}
    meta = json.loads(header["meta"])
    assert header["format"] == "tdflow-policy"
    assert (meta["obs_dim"], meta["action_dim"], meta["hidden"]) == (4, 2, [32, 32])


def test_action_from_file_by_hand(tmp_path) -> None:
    """The documented formula tanh(MLP((obs - mean) / std)) reproduces the policy from raw tensors."""
    from safetensors.numpy import load_file

    pol = _policy()
    path = pol.save(tmp_path / "p.safetensors")
    t = load_file(str(path))
    obs = np.random.default_rng(2).normal(size=(5, 4)).astype(np.float32)
    x = (obs - t["obs_mean"]) / t["obs_std"]
    for i in range(3):
        x = x @ t[f"net.{i}.weight"].T + t[f"net.{i}.bias"]
        x = np.maximum(x, 0) if i < 2 else np.tanh(x)
    assert np.allclose(x, pol(obs), atol=1e-5)


def test_wrong_env_errors(tmp_path) -> None:
    path = _policy("maze-loop").save(tmp_path / "p.safetensors")
    with pytest.raises(TdflowError, match="trained for task 'maze-loop', not 'maze-square'") as e:
        load_policy(path, task="maze-square")
    assert "\n" not in str(e.value)
    with pytest.raises(TdflowError, match="obs_dim is 4, env has 24"):
        load_policy(path, obs_dim=24)
    with pytest.raises(TdflowError, match="trained for task"):
        evaluate_return(load_policy(path), "maze-square", episodes=1)
    with pytest.raises(TdflowError, match="not found"):
        load_policy(tmp_path / "nope.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a safetensors file at all")
    with pytest.raises(TdflowError, match="not a safetensors policy file"):
        load_policy(bad)
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"
    save_file({"x": torch.zeros(2)}, str(other), metadata={"format": "something-else"})
    with pytest.raises(TdflowError, match="metadata 'format'"):
        load_policy(other)


def test_random_and_zero_policies() -> None:
    obs = np.zeros((5, 4), np.float32)
    r1, r2 = RandomPolicy(2, seed=0), RandomPolicy(2, seed=0)
    a = r1(obs)
    assert a.shape == (5, 2) and np.abs(a).max() <= 1.0
    assert np.array_equal(a, r2(obs))
    assert not np.array_equal(a, r1(obs))  # a stream, not a function of obs
    assert not np.array_equal(a, RandomPolicy(2, seed=1)(obs))
    z = ZeroPolicy(3)(torch.ones(2, 7))
    assert isinstance(z, torch.Tensor) and torch.equal(z, torch.zeros(2, 3))


def test_evaluate_return_matches_manual_rollout() -> None:
    """Lockstep batched evaluation equals a plain per-episode loop in the simulator."""
    from tdflow.envs import make

    pol = _policy("maze-loop")
    got = evaluate_return(pol, "maze-loop", episodes=2, seed=5)
    want = []
    for i in range(2):
        env = make("maze-loop", seed=5 + i)
        obs, total, last = env.reset(), 0.0, False
        while not last:
            obs, r, last = env.step(pol(obs))
            total += r
        want.append(total)
    assert got.shape == (2,)
    assert np.allclose(got, want)


def test_smoke_train_on_real_maze_data(maze_small, tmp_path) -> None:
    """A few hundred TD3 steps on simulator data: finite losses, a valid policy file, actions in range."""
    d = maze_small
    data = OfflineArrays.from_arrays(d["obs"], d["action"], d["reward"], d["next_obs"])
    cfg = preset("cpu", steps=300, hidden=(64, 64))
    pol, summary = train_policy(data, "maze-reach_top_left", cfg, seed=0, progress=False)
    assert np.isfinite(summary["critic_loss"]) and summary["steps_per_second"] > 0
    assert pol.meta["num_transitions"] == len(d["obs"])
    assert pol.meta["normalization"]["mean"] == pytest.approx(d["obs"].mean(0).tolist(), abs=1e-5)
    back = load_policy(pol.save(tmp_path / "p.safetensors"), task="maze-reach_top_left")
    a = back(d["obs"][:100])
    assert np.abs(a).max() <= 1.0 and np.array_equal(a, pol(d["obs"][:100]))
    with pytest.raises(TdflowError, match="action_dim 2"):
        bad = OfflineArrays.from_arrays(d["obs"][:, :3], d["action"], d["reward"], d["next_obs"][:, :3])
        train_policy(bad, "maze-reach_top_left", cfg)
