"""A policy-conditioned TD²-CFM GHM learns two policies' exact successor measures at once (CI-sized).

World: the linear-Gaussian world with two evaluation policies that rotate in opposite directions
(angle +0.1 and -0.1 per step, same dynamics), so the two successor measures are spiral arms of
opposite sense. ``z`` is a one-hot code of the policy. Thresholds were fixed before the first run:
- for each policy, the GHM's EMD to that policy's exact measure is below 1/4 of the EMD between the
  two policies' exact measures (what a model that ignored z would at best pay, roughly) and below
  1/4 of the one-step predictor's;
"""

import pytest
import torch

import tdflow
from tdflow.envs.toy import LinearGaussianConfig, LinearGaussianWorld
from tdflow.eval import exact as ex

GAMMA = 0.95
# 5 midpoint steps for the bootstrap's target samples, as in test_exact_worlds.py (CI time; not a threshold).
NET = dict(widths=(64, 64), cond_widths=(64,), time_freq_dim=32, time_widths=(32, 32), train_ode_steps=5)
WORLDS = [LinearGaussianWorld(LinearGaussianConfig(angle=0.1)), LinearGaussianWorld(LinearGaussianConfig(angle=-0.1))]
K = torch.stack([torch.as_tensor(w.K, dtype=torch.float32) for w in WORLDS])  # (2, da, ds)


def family(obs, z):
    """``pi_z(s) = (sum_i z_i K_i) s`` for one-hot ``z``: ``(N, ds), (N, 2) -> (N, da)``."""
    return torch.einsum("ni,ijk,nk->nj", z, K.to(obs.device), obs)


def z_sampler(n, generator):
    idx = torch.randint(0, 2, (n,), generator=generator, device=generator.device)
    return torch.nn.functional.one_hot(idx, 2).float()


@pytest.fixture(scope="module")
def result():
    data = WORLDS[0].dataset(50_000, seed=0)  # behaviour data does not depend on the evaluated policy
    ghm = tdflow.train(data, family, method="td2-cfm", gamma=GAMMA, steps=1500, seed=0, preset="cpu",
                       progress=False, z_sampler=z_sampler, **NET)
    out = []
    for i, world in enumerate(WORLDS):
        g = torch.Generator().manual_seed(100 + i)
        s, a = ex.evaluation_points(world, 16, g)
        z = torch.nn.functional.one_hot(torch.full((16,), i), 2).float()
        # The samplers are called within this iteration: the default arguments only bind the loop's values.
        model = ex.emd_to_exact(world, lambda s_, a_, n_, z=z: ghm.sample(s_, a_, n_, z=z, seed=0),
                                s, a, GAMMA, 256, g)
        other = WORLDS[1 - i]
        cross = ex.emd_to_exact(world, lambda s_, a_, n_, o=other, g=g: o.successor_sample(
            s_, a_, GAMMA, n_, g), s, a, GAMMA, 256, g)
        one = ex.emd_to_exact(world, lambda s_, a_, n_, w=world, g=g: w.one_step_sample(s_, a_, n_, g), s, a,
                              GAMMA, 256, g)
        out.append({"policy": i, "emd": model, "cross_policy": cross, "one_step": one})
    print("\n", out)
    return out


def test_conditioned_ghm_matches_each_policy(result):
    for r in result:
        assert r["emd"] < 0.25 * r["cross_policy"], r
        assert r["emd"] < 0.25 * r["one_step"], r
