"""Slow learning check: TD²-CFM on the linear-Gaussian world beats both exact baselines by far."""

from __future__ import annotations

import pytest
import torch

from tdflow.envs.toy import LinearGaussianWorld
from tdflow.eval import exact


@pytest.mark.slow
def test_td2_cfm_learns_linear_gaussian_successor_measure() -> None:
    """3,000 tiny-net steps at γ = 0.9 (≈ 10 min on a loaded 2-core CPU).

    Measured once with these settings: model EMD 0.022 vs floor 0.015, one-step 0.709, constant
    Gaussian 0.663; KL/dim 0.008 vs 0.909 for the constant Gaussian. The thresholds (a quarter of the
    better baseline) leave a wide margin for seed and platform differences while still failing for a
    model that learnt only the first step or ignored the conditioning.
    """
    import tdflow

    torch.set_num_threads(1)
    world, gamma = LinearGaussianWorld(), 0.9
    data = world.dataset(100_000, seed=0)
    ghm = tdflow.train(data, world.policy, method="td2-cfm", gamma=gamma, steps=3000, seed=0, device="cpu",
                       preset="tiny", batch_size=256, log_every=500, progress=False)
    g = torch.Generator().manual_seed(123)
    s, a = exact.evaluation_points(world, 16, g)
    emd = exact.emd_to_exact(world, lambda s_, a_, n_: ghm.sample(s_, a_, n_, seed=1), s, a, gamma, 512, g)
    kl = exact.kl_per_dim(world, lambda x, s_, a_: ghm.log_prob(x, s_, a_), s, a, gamma, 128, g)
    base = exact.baselines(world, s, a, gamma, 512, torch.Generator().manual_seed(7))
    assert emd < 0.25 * min(base["emd_one_step"], base["emd_constant_gaussian"]), (emd, base)
    assert kl < 0.25 * base["kl_per_dim_constant_gaussian"], (kl, base)
