"""FBModel: representations, reward inference against the closed form, policies, save/load and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.fb import FBModel, load_fb


def test_backward_rep_normalised_and_uses_stats(tiny_fb, maze_data) -> None:
    fb = tiny_fb
    obs = maze_data.next_obs[:50]
    b = fb.backward_rep(obs)
    assert b.shape == (50, fb.z_dim)
    assert torch.allclose(b.norm(dim=-1), torch.full((50,), math.sqrt(fb.z_dim)), rtol=1e-5)
    by_hand = fb.backward_net((obs - fb.obs_mean) / fb.obs_std)
    assert torch.allclose(b, by_hand)
    assert torch.allclose(fb.obs_mean, maze_data.obs.mean(0)) and fb.obs_std.shape == (4,)


def test_infer_z_closed_form(tiny_fb, maze_data) -> None:
    """w_r = sqrt(d) * u / ||u||, u = (1/N) sum_i B(s'_i) r_i, by an explicit numpy loop."""
    fb = tiny_fb
    next_obs = maze_data.next_obs[:7].numpy()
    r = np.array([0.5, 0.0, 1.0, -0.25, 2.0, 0.0, 0.1], np.float32)
    b = fb.backward_rep(next_obs).double().numpy()
    u = sum(b[i] * r[i] for i in range(7)) / 7
    expected = math.sqrt(fb.z_dim) * u / np.linalg.norm(u)
    w = fb.infer_z(next_obs, r)
    assert w.shape == (fb.z_dim,)
    assert np.allclose(w.numpy(), expected, atol=1e-5)
    assert torch.allclose(fb.infer_z(next_obs, 3.0 * r), w, atol=1e-5)  # a positive scale does not matter
    with pytest.raises(TdflowError, match="no direction"):
        fb.infer_z(next_obs, np.zeros(7, np.float32))
    with pytest.raises(TdflowError):
        fb.infer_z(next_obs, r[:5])
    with pytest.raises(TdflowError):
        fb.infer_z(next_obs[:, :3], r)


def test_q_value_and_forward_rep(tiny_fb, maze_data) -> None:
    fb = tiny_fb
    obs, act = maze_data.obs[:9], maze_data.action[:9]
    z = fb.sample_z_uniform(9, torch.Generator().manual_seed(0))
    w = fb.sample_z_uniform(1, torch.Generator().manual_seed(1))[0]
    heads = fb.forward_net(fb.normalize(obs), act, z)  # (2, 9, d)
    q = fb.q_value(obs, act, z, w)
    assert q.shape == (9,)
    assert torch.allclose(q, (heads @ w).min(0).values, atol=1e-5)  # min over heads of F^T w
    assert torch.allclose(fb.forward_rep(obs, act, z), heads.min(0).values, atol=1e-6)


def test_act_and_policy(tiny_fb, maze_data) -> None:
    fb = tiny_fb
    obs = maze_data.obs[:5]
    z = fb.sample_z_uniform(1, torch.Generator().manual_seed(0))[0]
    a = fb.act(obs, z.expand(5, -1))
    assert a.shape == (5, 2) and a.abs().max() < 1.0
    pi = fb.policy(z)
    out = pi(obs.numpy())
    assert isinstance(out, np.ndarray) and np.allclose(out, a.numpy(), atol=1e-6)
    assert pi(obs[0].numpy()).shape == (2,)
    pi.check_compatible(task="maze-loop", obs_dim=4, action_dim=2)
    with pytest.raises(TdflowError, match="domain"):
        pi.check_compatible(task="walker-run")
    with pytest.raises(TdflowError):
        fb.policy(torch.zeros(fb.z_dim + 1))
    with pytest.raises(TdflowError):
        fb.act(obs[:, :3], z.expand(5, -1))
    with pytest.raises(TdflowError):
        fb.act(obs, z.expand(4, -1))
    with pytest.raises(TdflowError, match="cannot convert"):
        fb.backward_rep([["a", "b", "c", "d"]])


def test_save_load_round_trip(tiny_fb, maze_data, tmp_path) -> None:
    fb = tiny_fb
    path = fb.save(tmp_path / "sub" / "fb.safetensors")
    fb2 = load_fb(path, domain="maze")
    assert isinstance(fb2, FBModel)
    assert (fb2.z_dim, fb2.obs_dim, fb2.action_dim, fb2.domain, fb2.gamma) == (16, 4, 2, "maze", 0.99)
    assert fb2.config == fb.config and fb2.meta["seed"] == 0
    obs, act = maze_data.obs[:20], maze_data.action[:20]
    z = fb.sample_z_uniform(20, torch.Generator().manual_seed(0))
    assert torch.equal(fb2.act(obs, z), fb.act(obs, z))
    assert torch.equal(fb2.backward_rep(obs), fb.backward_rep(obs))
    assert torch.equal(fb2.forward_rep(obs, act, z), fb.forward_rep(obs, act, z))


def test_load_errors(tiny_fb, tmp_path) -> None:
    path = tiny_fb.save(tmp_path / "fb.safetensors")
    with pytest.raises(TdflowError, match="domain 'maze', not 'walker'"):
        load_fb(path, domain="walker")
    with pytest.raises(TdflowError, match="not found"):
        load_fb(tmp_path / "missing.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file at all")
    with pytest.raises(TdflowError, match="not a safetensors"):
        load_fb(junk)
    # a file of another format (a TD3 policy) and a tampered one
    from safetensors.torch import load_file, save_file

    tensors = load_file(str(path))
    other = tmp_path / "other.safetensors"
    save_file(tensors, str(other), metadata={"format": "tdflow-policy", "version": "1", "meta": "{}"})
    with pytest.raises(TdflowError, match="format"):
        load_fb(other)
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        header = f.metadata()
    tensors["backward.l1.weight"] = torch.zeros(3, 3)
    bad = tmp_path / "bad.safetensors"
    save_file(tensors, str(bad), metadata=header)
    with pytest.raises(TdflowError, match="do not match"):
        load_fb(bad)
    with pytest.raises(TdflowError) as info:
        load_fb(bad)
    assert "\n" not in str(info.value)
