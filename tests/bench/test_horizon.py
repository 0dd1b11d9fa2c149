"""``tdflow bench horizon``: the rollout estimator against closed forms, and the bench end to end."""

from __future__ import annotations

import math

import pytest
import torch

from tdflow.bench.horizon import HorizonConfig, bump_reward, rollout_value, run_horizon, train_dynamics
from tdflow.envs.toy import LinearGaussianWorld


def test_bump_reward_peaks_at_its_centre():
    r = bump_reward(torch.tensor([0.3, 0.3]), 0.4)
    x = torch.tensor([[0.3, 0.3], [0.7, 0.3], [5.0, 5.0]])
    torch.testing.assert_close(r(x), torch.tensor([1.0, math.exp(-0.5), 0.0]), atol=1e-6, rtol=0)


def test_rollout_of_constant_reward_is_the_truncated_geometric_sum():
    world, gamma, h = LinearGaussianWorld(), 0.99, 100
    g = torch.Generator().manual_seed(0)
    s = world.reset_states(3, g)
    v = rollout_value(lambda x, u: world.step(x, u, g), world.policy, lambda x: torch.ones(x.shape[0]), s,
                      world.policy(s), gamma, h, 5)
    torch.testing.assert_close(v, torch.full((3,), (1 - gamma**h) / (1 - gamma)), rtol=1e-5, atol=0)


def test_long_exact_rollout_matches_the_exact_successor_value():
    """Rolling out the true dynamics for H = 1000 (tail 4e-5) gives E_m[r] / (1 - gamma) from exact samples."""
    world, gamma, n = LinearGaussianWorld(), 0.99, 1000
    g = torch.Generator().manual_seed(1)
    s = world.reset_states(2, g)
    a = world.policy(s)
    r = bump_reward(torch.tensor([0.3, 0.3]), 0.4)
    x = world.successor_sample(s, a, gamma, 40_000, g)
    rx = r(x.reshape(-1, 2)).view(40_000, -1)
    v_true, se_true = rx.mean(0) / (1 - gamma), rx.std(0) / (1 - gamma) / math.sqrt(40_000)
    v_roll = rollout_value(lambda x_, u: world.step(x_, u, g), world.policy, r, s, a, gamma, 1000, n)
    # Rollout returns are bounded by 1 / (1 - gamma); their standard error is below that / sqrt(n).
    se_roll = (1 / (1 - gamma)) / math.sqrt(n)
    assert ((v_roll - v_true).abs() < 4 * (se_true + se_roll) + gamma**1000 / (1 - gamma)).all()
    assert v_true.min() > 1.0  # the bump is visited: a non-trivial value


def test_run_horizon_smoke():
    cfg = HorizonConfig(ghm_steps=3, model_steps=3, dataset_size=512, width=16, batch_size=16, eval_points=2,
                        samples=4, true_samples=64, horizons=(3, 5), timing_repeats=1)
    res = run_horizon(cfg, progress=False)
    names = [r["estimator"] for r in res["rows"]]
    assert names[0].startswith("GHM") and len(names) == 5
    assert all(r["ms_per_estimate"] > 0 and r["mean_abs_error"] >= 0 for r in res["rows"])
    assert res["truncation_mass"]["3"] == pytest.approx(0.99**3)


@pytest.mark.slow
def test_dynamics_model_learns_the_linear_world():
    world = LinearGaussianWorld()
    data = world.dataset(20_000, seed=0)
    model = train_dynamics(data, 1500, 64, 256, seed=0, progress=False)
    g = torch.Generator().manual_seed(3)
    s = world.behaviour_states(512, g).float()
    a = world.behaviour_actions(s, g).float()
    with torch.no_grad():
        mean, log_std = model(s, a)
    true_mean = s + a  # A = I, B = [I, 0] with da = ds
    assert (mean - true_mean).abs().mean() < 0.05
    assert log_std.exp().mean() == pytest.approx(world.config.noise_std, rel=0.3)
