"""The gradient-variance estimator against answers known independently of it.

* the vmap per-sample gradients equal a brute-force loop of one-sample losses (explicit noise);
* their mean equals the autograd gradient of the method's real batch loss (same generator seed);
* the ANOVA statistics recover a known covariance on synthetic Gaussian "gradients";
* the per-sample sigma² equals batch_size x the variance of independent mini-batch gradients
  (Tr Cov of a mean of B iid terms is sigma²/B), within the estimators' own standard errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from tdflow.envs.toy import LinearGaussianWorld
from tdflow.errors import TdflowError
from tdflow.eval.gradvar import _group_stats, gradient_variance, per_sample_grads
from tdflow.methods import get_method
from tdflow.methods.base import Batch, Context
from tdflow.methods.flow import field_fn
from tdflow.methods.td2_cfm import td2_cfm_loss
from tdflow.methods.td_cfm import td_cfm_loss
from tdflow.models.vector_field import NetConfig, VectorField
from tdflow.paths.affine import CondOTPath
from tdflow.training.trainer import DeviceData

NET = NetConfig(widths=(16, 16), cond_widths=(16,), time_freq_dim=8, time_widths=(8,))
B, DS, DA = 6, 2, 2


def _nets(seed: int) -> nn.ModuleDict:
    torch.manual_seed(seed)
    net = VectorField(DS, DS + DA, NET)
    # The FiLM maps start at zero; perturb them so every parameter gets a non-trivial gradient.
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return nn.ModuleDict({"field": net})


def _batch(n: int, seed: int) -> Batch:
    g = torch.Generator().manual_seed(seed)
    return Batch(*(torch.randn(n, d, generator=g) for d in (DS, DA, DS, DA)))


def _flat_grad(loss: torch.Tensor, net: nn.Module) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(loss, list(net.parameters()))])


@pytest.mark.parametrize("coupled", [None, False, True])
def test_vmap_matches_brute_force_loop(coupled):
    """``coupled=None``: TD²-CFM; ``False``/``True``: TD-CFM / TD-CFM(C), all with explicit noise."""
    nets, target, batch, path = _nets(0), _nets(1), _batch(B, 2), CondOTPath()
    g = torch.Generator().manual_seed(3)
    t = torch.rand(B, generator=g)
    x0_one, x0_boot, x0_other = (torch.randn(B, DS, generator=g) for _ in range(3))
    x0_path = x0_boot if coupled else x0_other
    gamma = 0.7

    def loss(nd: nn.ModuleDict, rows: slice) -> torch.Tensor:
        b = Batch(batch.obs[rows], batch.action[rows], batch.next_obs[rows], batch.next_action[rows])
        v_on = field_fn(nd["field"], b.cond, repeat=2)
        v_tg = field_fn(target["field"], b.next_cond)
        if coupled is None:
            return td2_cfm_loss(v_on, v_tg, path, b.next_obs, t[rows], x0_one[rows], x0_boot[rows], gamma,
                                4)[0]
        return td_cfm_loss(v_on, v_tg, path, b.next_obs, t[rows], x0_one[rows], x0_boot[rows], x0_path[rows],
                           gamma, 4)[0]

    fast = per_sample_grads(lambda nd: loss(nd, slice(None)), nets["field"], B)
    slow = torch.stack([_flat_grad(loss(nets, slice(k, k + 1)), nets["field"]) for k in range(B)])
    assert fast.shape == slow.shape == (B, sum(p.numel() for p in nets.parameters()))
    assert slow.abs().max() > 1e-3  # a non-degenerate case
    torch.testing.assert_close(fast, slow, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("name", ["td-cfm", "td-cfm-c", "td2-cfm", "td-dd", "td2-dd"])
def test_mean_of_per_sample_grads_is_the_batch_gradient(name):
    """Through the registry method's own ``loss`` (its own noise draws) the recorder changes nothing."""
    method = get_method(name)(get_method(name).config_cls(), NET)
    nets, target, batch = _nets(0), _nets(1), _batch(B, 2)
    ctx = lambda: Context(0.8, 0, 1.0, torch.Generator().manual_seed(5))  # noqa: E731 - same draws twice
    fast = per_sample_grads(lambda nd: method.loss("model", nd, target, batch, ctx())[0], nets["field"], B)
    full = _flat_grad(method.loss("model", nets, target, batch, ctx())[0], nets["field"])
    torch.testing.assert_close(fast.mean(0), full, rtol=1e-4, atol=1e-6)


def test_anova_recovers_known_covariance():
    """g_jr = mu + A d_j + C e_jr: total Tr Cov = |A|_F² + |C|_F², algorithm part = |C|_F²."""
    gen = torch.Generator().manual_seed(0)
    p, j, r, groups = 5, 64, 4, 200
    mu, a = torch.randn(p, generator=gen), torch.randn(p, p, generator=gen)
    c = 0.5 * torch.randn(p, p, generator=gen)
    stats = []
    for _ in range(groups):
        d = torch.randn(j, 1, p, generator=gen) @ a.T
        e = torch.randn(j, r, p, generator=gen) @ c.T
        stats.append(_group_stats((mu + d + e).reshape(j * r, p), r))
    truth = {"sigma2": float((a**2).sum() + (c**2).sum()), "sigma2_algo": float((c**2).sum()),
             "sigma2_data": float((a**2).sum())}
    for key, want in truth.items():
        vals = np.array([s[key] for s in stats])
        se = vals.std(ddof=1) / math.sqrt(groups)
        assert abs(vals.mean() - want) < 4 * se, (key, vals.mean(), want, se)
    one = _group_stats(torch.randn(4000, p, generator=gen) @ c.T, 1)
    assert abs(one["sigma2"] - truth["sigma2_algo"]) < 0.1 * truth["sigma2_algo"]


def test_per_sample_sigma2_is_batch_size_times_minibatch_variance():
    world = LinearGaussianWorld()
    data = world.dataset(2000, seed=0)
    na = torch.as_tensor(world.policy(data.next_obs.numpy()), dtype=torch.float32)
    source = DeviceData(data.obs, data.action, data.next_obs, na).sample
    nets, target = _nets(0), _nets(1)
    cfg = {"train_ode_steps": 2}  # a consistency check: the ODE's accuracy is irrelevant, its cost is not
    per = gradient_variance("td-cfm", nets, target, source, 0.9, num_batches=8, batch_size=128, seed=0,
                            method_config=cfg)
    mini = gradient_variance("td-cfm", nets, target, source, 0.9, num_batches=200, batch_size=8, seed=1,
                             per_sample=False, method_config=cfg)
    print(per["sigma2"], per["sigma2_se"], mini["sigma2"], mini["sigma2_se"])
    se = math.hypot(per["sigma2_se"], mini["sigma2_se"])
    assert abs(per["sigma2"] - mini["sigma2"]) < 4 * se, (per["sigma2"], mini["sigma2"], se)
    assert se < 0.25 * per["sigma2"]  # the comparison has power
    assert per["num_samples"] == 8 * 128 and 0 <= per["snr"] < 1


def test_bad_input_raises():
    nets = _nets(0)
    source = lambda n, g: _batch(n, 0)  # noqa: E731
    with pytest.raises(TdflowError, match="single-network"):
        gradient_variance("gan", nets, nets, source, 0.9, num_batches=2, batch_size=4)
    with pytest.raises(TdflowError, match="gamma"):
        gradient_variance("td-cfm", nets, nets, source, 1.0, num_batches=2, batch_size=4)
    with pytest.raises(TdflowError, match="replicas"):
        gradient_variance("td-cfm", nets, nets, source, 0.9, num_batches=2, batch_size=4, replicas=0)
    with pytest.raises(TdflowError, match="unknown method"):
        gradient_variance("nope", nets, nets, source, 0.9, num_batches=2, batch_size=4)
