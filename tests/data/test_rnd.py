"""DDPG+RND pieces: architectures, n-step replay windows, running std, one update."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from tdflow.data.rnd import PRESETS, RND, Actor, Critic, EpisodeReplay, RNDAgent, RunningMeanStd, get_preset


def test_urlb_preset_matches_spec() -> None:
    c = PRESETS["urlb"]
    assert (c.feature_dim, c.hidden_dim, c.rnd_hidden_dim, c.rnd_rep_dim) == (50, 1024, 1024, 512)
    assert (c.lr, c.gamma, c.tau, c.nstep, c.batch_size, c.update_every_steps) == (1e-4, 0.99, 0.01, 3, 1024, 2)
    assert (c.num_seed_frames, c.stddev, c.stddev_clip, c.obs_clip, c.rnd_scale) == (4000, 0.2, 0.3, 5.0, 1.0)
    cpu = PRESETS["cpu"]  # same algorithm constants, smaller sizes
    assert (cpu.gamma, cpu.tau, cpu.nstep, cpu.num_seed_frames, cpu.stddev, cpu.stddev_clip) == \
        (c.gamma, c.tau, c.nstep, c.num_seed_frames, c.stddev, c.stddev_clip)


def test_architectures() -> None:
    cfg = PRESETS["urlb"]
    actor, critic, rnd = Actor(4, 2, cfg), Critic(4, 2, cfg), RND(4, cfg)
    layers = [type(m) for m in actor.modules() if not isinstance(m, nn.Sequential)][1:]
    assert layers == [nn.Linear, nn.LayerNorm, nn.Tanh, nn.Linear, nn.ReLU, nn.Linear]
    assert actor.trunk[0].out_features == 50 and actor.policy[0].out_features == 1024
    assert critic.trunk[0].in_features == 6 and critic.q1[0].out_features == 1024
    assert [m.out_features for m in rnd.predictor if isinstance(m, nn.Linear)] == [1024, 1024, 512]
    assert not rnd.normalize.affine and all(not p.requires_grad for p in rnd.target.parameters())
    mean = actor(torch.randn(5, 4))
    assert mean.shape == (5, 2) and mean.abs().max() < 1
    q1, q2 = critic(torch.randn(5, 4), mean)
    assert q1.shape == q2.shape == (5, 1)


def test_replay_nstep_windows_stay_in_episode() -> None:
    length, n = 20, 3
    rb = EpisodeReplay(1, 1, length, capacity=100, nstep=n, gamma=0.9)
    for e in range(3):
        rows = np.arange(length + 1, dtype=np.float32)[:, None] + 100 * e  # obs value = 100 e + row
        rb.add(rows, rows)
    short = np.arange(6, dtype=np.float32)[:, None] + 1000  # a 5-step final episode
    rb.add(short, short)
    obs, act, nxt, disc = rb.sample(5000, np.random.default_rng(0))
    row_o, row_a, row_n = obs[:, 0] % 100, act[:, 0] % 100, nxt[:, 0] % 100
    assert np.all(row_a == row_o + 1) and np.all(row_n == row_o + n)  # a_t on row k, s_{t+n} on k+n-1
    assert np.all(obs[:, 0] // 100 == nxt[:, 0] // 100)  # never across episodes
    long_ep = obs[:, 0] < 1000
    assert row_o[long_ep].min() == 0 and row_n[long_ep].max() == length
    assert row_n[~long_ep].max() == 5 and 0.2 < (~long_ep).mean() < 0.3  # episodes sampled uniformly
    np.testing.assert_allclose(disc, 0.9**3)
    assert rb.max_episodes == 5


def test_running_mean_std() -> None:
    rms = RunningMeanStd(epsilon=1e-12)
    g = torch.Generator().manual_seed(0)
    xs = [torch.randn(64, 1, generator=g) * (i + 1) + i for i in range(10)]
    for x in xs:
        rms.update(x)
    allx = torch.cat(xs).numpy()
    np.testing.assert_allclose(rms.mean, allx.mean(), rtol=1e-6)
    np.testing.assert_allclose(rms.var, allx.var(), rtol=1e-5)


def test_agent_update_changes_networks() -> None:
    cfg = get_preset("cpu", hidden_dim=32, rnd_hidden_dim=32, rnd_rep_dim=16, batch_size=16)
    agent = RNDAgent(4, 2, cfg, seed=0)
    before = {k: v.clone() for k, v in agent.critic.state_dict().items()}
    target_before = [p.clone() for p in agent.critic_target.parameters()]
    pred_before = [p.clone() for p in agent.rnd.predictor.parameters()]
    g = torch.Generator().manual_seed(1)
    obs, nxt = torch.randn(16, 4, generator=g), torch.randn(16, 4, generator=g)
    m = agent.update(obs, torch.rand(16, 2, generator=g) * 2 - 1, nxt, torch.full((16, 1), 0.99**3))
    assert all(np.isfinite(v) for v in m.values()) and m["intr_reward"] > 0
    assert any(not torch.equal(before[k], v) for k, v in agent.critic.state_dict().items())
    assert any(not torch.equal(a, b) for a, b in zip(pred_before, agent.rnd.predictor.parameters()))
    # Polyak: target <- target + tau (online - target), with the online weights after the step.
    for tb, tp, p in zip(target_before, agent.critic_target.parameters(), agent.critic.parameters()):
        torch.testing.assert_close(tp, tb + cfg.tau * (p.detach() - tb))
    rng = np.random.default_rng(0)
    assert agent.act(np.zeros(4, np.float32), 0, rng).shape == (2,)  # seed frame: uniform
    # After the seed frames: actor mean + N(0, stddev), clamped to [-1, 1].
    o = np.full(4, 0.1, np.float32)
    acts = np.stack([agent.act(o, 10**6, rng) for _ in range(4000)])
    with torch.no_grad():
        mean = agent.actor(torch.as_tensor(o)[None])[0].numpy()
    assert acts.dtype == np.float32 and np.all(np.abs(acts) <= 1)
    assert np.all(np.abs(mean) < 0.5)  # far from the clamp, so the noise is seen unclipped
    np.testing.assert_allclose(acts.mean(0), mean, atol=0.02)
    np.testing.assert_allclose(acts.std(0), cfg.stddev, rtol=0.06)
