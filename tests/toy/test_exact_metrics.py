"""tdflow.eval.exact: KL/dim and EMD against exact successor measures, baselines, evaluation points."""

from __future__ import annotations

import math

import pytest
import torch

from tdflow.envs.toy import LinearGaussianWorld, RingWorld
from tdflow.errors import TdflowError
from tdflow.eval import exact

LIN = LinearGaussianWorld()
RING = RingWorld()


def _points(world, gen: torch.Generator, b: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    return exact.evaluation_points(world, b, gen)


def test_kl_of_exact_model_is_zero_and_wrong_gamma_is_positive(gen: torch.Generator) -> None:
    for world in (LIN, RING):
        s, a = _points(world, gen)
        fresh = type(world)()  # a separate instance: no shared caches

        def same(x, s_, a_, w=fresh):
            return w.successor_log_prob(x, s_, a_, 0.9)

        def other(x, s_, a_, w=fresh):
            return w.successor_log_prob(x, s_, a_, 0.8)

        assert exact.kl_per_dim(world, same, s, a, 0.9, 500, gen) == pytest.approx(0.0, abs=1e-12)
        terms = exact.kl_terms(world, other, s, a, 0.9, 2000, gen)
        assert terms.mean() > 5 * terms.std() / terms.numel() ** 0.5  # KL > 0 far beyond sampling error


def test_kl_matches_grid_integral(gen: torch.Generator) -> None:
    """The sample estimate of KL(m ‖ m(· − δ)) agrees with ∫ m log(m / m̃) on a fine grid."""
    s, a = _points(LIN, gen, 1)
    delta = torch.tensor([0.2, -0.1], dtype=torch.float64)

    def shifted(x, s_, a_):
        return LIN.successor_log_prob(x.double() - delta, s_, a_, 0.9)

    terms = exact.kl_terms(LIN, shifted, s, a, 0.9, 20_000, gen)
    h = 0.02
    g = torch.arange(-3.5, 3.5, h, dtype=torch.float64) + h / 2
    xx, yy = torch.meshgrid(g, g, indexing="ij")
    x = torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)[:, None]
    log_m = LIN.successor_log_prob(x, s, a, 0.9)
    kl_grid = (log_m.exp() * (log_m - shifted(x, s, a))).sum().item() * h * h
    se = terms.std().item() / terms.numel() ** 0.5
    assert kl_grid > 0.05
    assert abs(terms.mean().item() - kl_grid) < 5 * se, (terms.mean().item(), kl_grid, se)


def test_emd_exact_model_at_floor_and_shift_identity(gen: torch.Generator) -> None:
    """With the squared cost, W_2²(P + δ, Q) = W_2²(P, Q) + |δ|² + 2δ·(mean_P − mean_Q) exactly, so a
    shifted copy of fixed model samples checks the whole plumbing (transposes, batching, mean)."""
    s, a = _points(LIN, gen, 2)
    n = 256
    X = LIN.successor_sample(s, a, 0.9, n, gen)  # fixed "model" samples
    Y = LIN.successor_sample(s, a, 0.9, n, torch.Generator().manual_seed(99))  # what emd_to_exact draws
    delta = torch.tensor([1.0, -0.5])
    floor = exact.emd_to_exact(LIN, lambda s_, a_, n_: X, s, a, 0.9, n, torch.Generator().manual_seed(99))
    moved = exact.emd_to_exact(LIN, lambda s_, a_, n_: X + delta, s, a, 0.9, n,
                               torch.Generator().manual_seed(99))
    cross = 2 * ((X.double().mean(0) - Y.double().mean(0)) @ delta.double()).mean().item()
    assert moved == pytest.approx(floor + float(delta @ delta) + cross, abs=1e-5)
    one_step = exact.baselines(LIN, s, a, 0.9, n, gen)["emd_one_step"]
    assert floor < 0.1 * one_step


def test_baselines_order_and_gaussian_fit(gen: torch.Generator, moments_ok) -> None:
    s, a = _points(LIN, gen, 4)
    out = exact.baselines(LIN, s, a, 0.9, 256, gen)
    assert set(out) == {"emd_one_step", "emd_constant_gaussian", "emd_floor", "kl_per_dim_constant_gaussian"}
    assert out["emd_floor"] < out["emd_constant_gaussian"] and out["emd_floor"] < out["emd_one_step"]
    assert out["kl_per_dim_constant_gaussian"] > 0
    # The fit is the ML Gaussian of the pooled exact samples ...
    mean, cov = exact.fit_constant_gaussian(LIN, s, a, 0.9, 5_000, torch.Generator().manual_seed(5))
    x = LIN.successor_sample(s, a, 0.9, 5_000, torch.Generator().manual_seed(5)).reshape(-1, 2).double()
    torch.testing.assert_close(mean, x.mean(0))
    torch.testing.assert_close(cov, torch.cov(x.T, correction=0))
    # ... whose law is the pooled mixture: mean = avg of means, cov = avg(C_b + μ_b μ_bᵀ) − μμᵀ.
    mu_b, c_b = LIN.successor_moments(s, a, 0.9)
    mu = mu_b.mean(0)
    pooled = (c_b + mu_b[:, :, None] * mu_b[:, None, :]).mean(0) - torch.outer(mu, mu)
    moments_ok(x[:, None], mu[None], pooled[None])
    # and gaussian_sampler draws from N(mean, cov).
    y = exact.gaussian_sampler(mean, cov, gen)(s, a, 20_000)
    moments_ok(y, mean.expand(4, 2), cov.expand(4, 2, 2))


def test_evaluation_points_follow_the_policy_occupancy(gen: torch.Generator, moments_ok) -> None:
    """For the linear world s_t = M^t s_0 + noise, so the mixture over t ~ U{0..H−1} has a known cov."""
    horizon = 20
    s, a = exact.evaluation_points(LIN, 20_000, gen, horizon=horizon)
    torch.testing.assert_close(a, LIN.policy(s))
    M = torch.as_tensor(LIN.M)
    cov = torch.zeros(2, 2, dtype=torch.float64)
    sig_t = torch.zeros(2, 2, dtype=torch.float64)
    for t in range(horizon):
        Mt = torch.linalg.matrix_power(M, t)
        cov += (LIN.config.reset_std**2 * Mt @ Mt.T + sig_t) / horizon
        sig_t = M @ sig_t @ M.T + torch.as_tensor(LIN.noise_cov)
    moments_ok(s[:, None], torch.zeros(1, 2, dtype=torch.float64), cov[None])


def test_bad_model_outputs_raise(gen: torch.Generator) -> None:
    s, a = _points(RING, gen, 2)
    with pytest.raises(TdflowError, match="log_prob_fn"):
        exact.kl_per_dim(RING, lambda x, s_, a_: torch.zeros(3), s, a, 0.9, 10, gen)
    with pytest.raises(TdflowError, match="sample_fn"):
        exact.emd_to_exact(RING, lambda s_, a_, n_: torch.zeros(n_, 1, 2), s, a, 0.9, 10, gen)
    with pytest.raises(TdflowError, match="gamma"):
        exact.baselines(RING, s, a, 0.0, 10, gen)


def test_ring_model_without_support_has_infinite_kl(gen: torch.Generator) -> None:
    s, a = _points(RING, gen, 2)
    kl = exact.kl_per_dim(RING, lambda x, s_, a_: torch.full(x.shape[:2], -math.inf), s, a, 0.9, 10, gen)
    assert kl == math.inf
