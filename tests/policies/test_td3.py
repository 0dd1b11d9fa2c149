"""TD3(+BC): hand-checked losses, targets and determinism."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.policies.td3 import (
    PRESETS,
    TD3,
    Actor,
    OfflineArrays,
    TD3Config,
    TwinCritic,
    actor_loss,
    critic_loss,
    critic_target,
    nstep_arrays,
    preset,
    smoothed_action,
    train_td3,
)


def _random_data(n: int = 512, seed: int = 0) -> OfflineArrays:
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 3))
    return OfflineArrays.from_arrays(obs, rng.uniform(-1, 1, (n, 2)), rng.normal(size=n), obs + 0.1)


def test_critic_target_by_hand() -> None:
    reward = torch.tensor([1.0, 0.0, -1.0])
    discount = torch.tensor([1.0, 0.0, 1.0])
    next_q = torch.tensor([[2.0, 5.0, -3.0], [3.0, 4.0, -1.0]])
    # min over critics: [2, 4, -3]; y = r + 0.5 * d * min
    y = critic_target(reward, discount, next_q, gamma=0.5)
    assert torch.allclose(y, torch.tensor([2.0, 0.0, -2.5]))


def test_critic_target_soft_clipping() -> None:
    next_q = torch.tensor([[2.0, 5.0], [4.0, 1.0]])
    zero = torch.zeros(2)
    # w min + (1 - w) max with w = 0.75: [0.75 * 2 + 0.25 * 4, 0.75 * 1 + 0.25 * 5]
    y = critic_target(zero, torch.ones(2), next_q, gamma=1.0, min_weight=0.75)
    assert torch.allclose(y, torch.tensor([2.5, 2.0]))
    assert torch.equal(critic_target(zero, torch.ones(2), next_q, 1.0, 1.0), torch.tensor([2.0, 1.0]))


def test_nstep_arrays_by_hand() -> None:
    # Two episodes, states 0 -> 1 -> 2 -> 3 and 10 -> 11 -> 12, rewards 1..5, gamma 0.5, n = 3.
    obs, nxt = torch.tensor([[0.0], [1.0], [2.0], [10.0], [11.0]]), torch.tensor([[1.0], [2.0], [3.0], [11.0], [12.0]])
    data = OfflineArrays.from_arrays(obs, torch.zeros(5, 1), torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]), nxt)
    out = nstep_arrays(data, 3, 0.5)
    # row 0: 1 + 0.5 * 2 + 0.25 * 3, bootstrapping from s = 3 with gamma * d = 0.5^3; the chains stop at the
    # episodes' ends (rows 1, 2, 3 and 4 have fewer steps left).
    assert torch.allclose(out.reward, torch.tensor([2.75, 3.5, 3.0, 6.5, 5.0]))
    assert torch.equal(out.next_obs[:, 0], torch.tensor([3.0, 3.0, 3.0, 12.0, 12.0]))
    assert torch.allclose(out.discount, torch.tensor([0.25, 0.5, 1.0, 0.5, 1.0]))
    assert nstep_arrays(data, 1, 0.5) is data
    # A termination (discount 0) ends the chain after its own reward.
    term = OfflineArrays.from_arrays(obs, torch.zeros(5, 1), data.reward, nxt, torch.tensor([1.0, 0.0, 1.0, 1.0, 1.0]))
    out = nstep_arrays(term, 3, 0.5)
    assert torch.allclose(out.reward[:2], torch.tensor([2.0, 2.0])) and torch.equal(out.discount[:2], torch.zeros(2))


def test_critic_loss_by_hand() -> None:
    q = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    target = torch.tensor([1.0, 1.0])
    # critic 1: (0 + 1) / 2 = 0.5 ; critic 2: (4 + 9) / 2 = 6.5
    assert critic_loss(q, target).item() == pytest.approx(7.0)


def test_actor_loss_by_hand() -> None:
    q_pi = torch.tensor([2.0, 6.0], requires_grad=True)
    pi = torch.tensor([[0.5, 0.0], [0.0, 0.0]])
    a = torch.tensor([[0.0, 0.0], [0.0, 1.0]])
    loss, bc = actor_loss(q_pi, pi, a, alpha_bc=0.4)
    # mean|Q| = 4 -> -(2/4 + 6/4)/2 = -1 ; bc = (0.25 + 1) / 4 = 0.3125
    assert bc.item() == pytest.approx(0.3125)
    assert loss.item() == pytest.approx(-1.0 + 0.4 * 0.3125)
    loss.backward()
    # mean|Q| is a constant: d loss / d q_i = -1 / (B * mean|Q|) = -1/8
    assert torch.allclose(q_pi.grad, torch.tensor([-0.125, -0.125]))


def test_smoothed_action_noise_is_clipped() -> None:
    actor = Actor(3, 2, (8,))
    with torch.no_grad():
        actor.net[-1].weight.zero_()
        actor.net[-1].bias.zero_()  # mu'(s) = tanh(0) = 0
    g = torch.Generator().manual_seed(0)
    a = smoothed_action(actor, torch.randn(4096, 3), noise=10.0, noise_clip=0.5, generator=g)
    assert a.abs().max().item() == pytest.approx(0.5)
    a0 = smoothed_action(actor, torch.randn(16, 3), noise=0.0, noise_clip=0.5, generator=g)
    assert torch.equal(a0, torch.zeros(16, 2))


def test_q_converges_to_known_value() -> None:
    """Constant reward 1, no termination, gamma 0.5: Q(s, a) = 1 / (1 - 0.5) = 2 everywhere."""
    n = 256
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, (n, 2))
    data = OfflineArrays.from_arrays(obs, rng.uniform(-1, 1, (n, 1)), np.ones(n), obs[::-1])
    cfg = TD3Config(steps=600, batch_size=128, hidden=(32, 32), gamma=0.5, tau=0.05, lr_critic=3e-3,
                    lr_actor=1e-3)
    agent, _ = train_td3(data, cfg, seed=0, progress=False)
    with torch.no_grad():
        q = agent.critic(agent.obs_n, data.action)
    assert q.mean().item() == pytest.approx(2.0, abs=0.05)
    assert q.std().item() < 0.05


def test_terminal_discount_zero_gives_reward() -> None:
    """With discount 0 everywhere the target is the reward itself: Q -> r."""
    n = 256
    rng = np.random.default_rng(1)
    obs = rng.uniform(-1, 1, (n, 2))
    reward = np.where(obs[:, 0] > 0, 1.0, -1.0)
    data = OfflineArrays.from_arrays(obs, np.zeros((n, 1)), reward, obs, discount=np.zeros(n))
    cfg = TD3Config(steps=800, batch_size=128, hidden=(32, 32), lr_critic=3e-3)
    agent, _ = train_td3(data, cfg, seed=0, progress=False)
    with torch.no_grad():
        q = agent.critic(agent.obs_n, data.action).mean(0)
    far = np.abs(obs[:, 0]) > 0.2  # away from the step
    assert np.abs(q.numpy()[far] - reward[far]).max() < 0.2


def test_same_seed_same_parameters_and_global_rng_untouched() -> None:
    data = _random_data()
    cfg = preset("cpu", steps=30, hidden=(16, 16), batch_size=32)
    state = torch.get_rng_state()
    a1, _ = train_td3(data, cfg, seed=3, progress=False)
    assert torch.equal(torch.get_rng_state(), state)
    a2, _ = train_td3(data, cfg, seed=3, progress=False)
    a3, _ = train_td3(data, cfg, seed=4, progress=False)
    for p1, p2 in zip(a1.actor.parameters(), a2.actor.parameters()):
        assert torch.equal(p1, p2)
    for p1, p2 in zip(a1.critic.parameters(), a2.critic.parameters()):
        assert torch.equal(p1, p2)
    assert not all(torch.equal(p1, p3) for p1, p3 in zip(a1.actor.parameters(), a3.actor.parameters()))


def test_delayed_actor_and_target_updates() -> None:
    agent = TD3(_random_data(), preset("cpu", hidden=(16, 16), batch_size=32), seed=0)
    actor0 = [p.clone() for p in agent.actor.parameters()]
    target0 = [p.clone() for p in agent.critic_target.parameters()]
    m = agent.update()  # step 1: critic only
    assert "actor_loss" not in m
    assert all(torch.equal(a, b) for a, b in zip(actor0, agent.actor.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(target0, agent.critic_target.parameters()))
    m = agent.update()  # step 2: actor + Polyak targets
    assert "actor_loss" in m
    assert not all(torch.equal(a, b) for a, b in zip(actor0, agent.actor.parameters()))
    # theta' = (1 - tau) theta'_0 + tau theta: check one tensor exactly
    t, p = next(agent.critic_target.parameters()), next(agent.critic.parameters())
    assert torch.allclose(t, 0.995 * target0[0] + 0.005 * p, atol=1e-7)


def test_layer_norm_critic_by_hand() -> None:
    """Each critic normalises every hidden layer over its width (mean 0, variance 1), then scales and shifts
    with its own parameters, before the ReLU; recomputed here layer by layer for both critics."""
    torch.manual_seed(0)
    net = TwinCritic(3, 2, (8, 5), layer_norm=True)
    with torch.no_grad():
        for p in net.norms:  # non-trivial affine parameters
            p.copy_(torch.randn_like(p))
    obs, act = torch.randn(7, 3), torch.rand(7, 2) * 2 - 1
    out = net(obs, act)
    assert out.shape == (2, 7)
    for k in range(2):
        x = torch.cat([obs, act], dim=1)
        for i, layer in enumerate(net.layers):
            x = x @ layer.weight[k] + layer.bias[k]
            if i < len(net.layers) - 1:
                mu, var = x.mean(-1, keepdim=True), x.var(-1, unbiased=False, keepdim=True)
                x = (x - mu) / torch.sqrt(var + 1e-5) * net.norms[2 * i][k, 0] + net.norms[2 * i + 1][k, 0]
                x = torch.relu(x)
        assert torch.allclose(out[k], x[:, 0], atol=1e-5)


def test_layer_norm_is_off_by_default_and_keeps_the_critic() -> None:
    """At its default the critic has no norm parameters, so policies trained before the option existed, and
    their cache keys, are unchanged; switched on, training runs and stays deterministic."""
    assert not TD3Config().critic_layer_norm and not PRESETS["cpu"].critic_layer_norm
    data = _random_data()
    plain = TD3(data, preset("cpu", hidden=(16, 16), batch_size=32), seed=0)
    assert len(plain.critic.norms) == 0
    cfg = preset("cpu", hidden=(16, 16), batch_size=32, steps=20, critic_layer_norm=True)
    a1, s1 = train_td3(data, cfg, seed=1, progress=False)
    a2, _ = train_td3(data, cfg, seed=1, progress=False)
    assert len(a1.critic.norms) == 4 and np.isfinite(s1["critic_loss"])
    for p1, p2 in zip(a1.critic.parameters(), a2.critic.parameters()):
        assert torch.equal(p1, p2)
    with pytest.raises(TdflowError):
        preset("cpu", critic_layer_norm=1)


def test_actor_average_follows_the_online_actor_by_polyak() -> None:
    """With ``actor_ema`` the policy is a Polyak average of the actor, updated after each actor step:
    ``avg <- (1 - rate) avg + rate actor``, from the initial actor; without it the policy is the online actor."""
    data = _random_data()
    plain = TD3(data, preset("cpu", hidden=(16, 16), batch_size=32), seed=0)
    assert plain.actor_average is None and plain.policy_actor is plain.actor
    agent = TD3(data, preset("cpu", hidden=(16, 16), batch_size=32, actor_ema=0.25), seed=0)
    assert agent.policy_actor is agent.actor_average
    want = [p.clone() for p in agent.actor.parameters()]  # the average starts at the initial actor
    for _ in range(3):
        agent.update()  # critic only
        before = [p.clone() for p in agent.actor.parameters()]
        agent.update()  # actor step, then the average
        assert not all(torch.equal(a, b) for a, b in zip(before, agent.actor.parameters()))
        want = [0.75 * w + 0.25 * p for w, p in zip(want, agent.actor.parameters())]
    for w, p in zip(want, agent.policy_actor.parameters()):
        assert torch.allclose(w, p, atol=1e-6)
    assert torch.equal(agent.policy_actor.obs_mean, agent.actor.obs_mean)  # the normalisation is copied
    assert not any(p.requires_grad for p in agent.policy_actor.parameters())
    with pytest.raises(TdflowError):
        preset("cpu", actor_ema=0.0)


def test_train_policy_saves_the_average(tmp_path) -> None:
    """train_policy wraps the averaged actor when actor_ema is set (its actions differ from the online actor's)."""
    from tdflow.policies.train import train_policy

    rng = np.random.default_rng(0)
    obs = rng.normal(size=(256, 4))
    data = OfflineArrays.from_arrays(obs, rng.uniform(-1, 1, (256, 2)), rng.normal(size=256), obs + 0.1)
    cfg = preset("cpu", hidden=(16, 16), batch_size=32, steps=40, actor_ema=0.05)
    policy, _ = train_policy(data, "maze-loop", cfg, seed=0, progress=False)
    agent, _ = train_td3(data, cfg, seed=0, progress=False)
    x = torch.as_tensor(obs[:8], dtype=torch.float32)
    assert torch.allclose(torch.as_tensor(policy(x)), agent.actor_average(x), atol=1e-6)
    assert not torch.allclose(agent.actor(x), agent.actor_average(x), atol=1e-3)
    assert policy.meta["config"]["actor_ema"] == 0.05


def test_normalisation_from_dataset() -> None:
    data = _random_data()
    agent = TD3(data, preset("cpu", hidden=(8,)), seed=0)
    assert torch.allclose(agent.actor.obs_mean, data.obs.mean(0))
    assert torch.allclose(agent.obs_n.std(0), torch.ones(3), atol=1e-4)


def test_config_validation() -> None:
    with pytest.raises(TdflowError, match="gamma"):
        TD3Config(gamma=1.0)
    with pytest.raises(TdflowError, match="unknown field"):
        preset("cpu", stepz=3)
    with pytest.raises(TdflowError, match="unknown TD3 preset"):
        preset("gpu")
    with pytest.raises(TdflowError, match="steps"):
        preset("cpu", steps=0)
    assert set(PRESETS) == {"paper", "cpu", "cpu-n5", "cpu-ln"}
    n5 = PRESETS["cpu-n5"]
    assert n5.replace(tau=0.005, lr_actor=3e-4, lr_critic=3e-4, nstep=1) == PRESETS["cpu"]  # only those differ
    assert PRESETS["cpu-ln"].replace(critic_layer_norm=False, gamma=0.99, alpha_bc=0.4) == n5
    assert PRESETS["paper"].tau == 0.005 and PRESETS["paper"].policy_delay == 2
    assert TD3Config.from_dict(PRESETS["cpu"].to_dict()) == PRESETS["cpu"]


def test_data_validation() -> None:
    with pytest.raises(TdflowError, match=r"actions must lie in \[-1, 1\]"):
        OfflineArrays.from_arrays(np.zeros((4, 2)), np.full((4, 1), 2.0), np.zeros(4), np.zeros((4, 2)))
    with pytest.raises(TdflowError, match="reward has 3 rows"):
        OfflineArrays.from_arrays(np.zeros((4, 2)), np.zeros((4, 1)), np.zeros(3), np.zeros((4, 2)))
    with pytest.raises(TdflowError, match="NaN"):
        OfflineArrays.from_arrays(np.full((4, 2), np.nan), np.zeros((4, 1)), np.zeros(4), np.zeros((4, 2)))
