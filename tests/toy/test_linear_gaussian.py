"""LinearGaussianWorld: exact sampler vs exact density vs closed forms vs simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.stats
import torch

from tdflow.envs.toy import LinearGaussianConfig, LinearGaussianWorld
from tdflow.errors import TdflowError

WORLD = LinearGaussianWorld()
S = torch.tensor([[1.0, -0.5], [-0.8, 0.9], [0.2, 0.1], [1.5, 1.0]])


def _actions(world: LinearGaussianWorld, s: torch.Tensor) -> torch.Tensor:
    """Policy actions, except one off-policy row so the first-step action matters."""
    a = world.policy(s).clone()
    a[0] += torch.tensor([0.3, -0.2])
    return a


def test_defaults_are_stable_rotation() -> None:
    eig = np.linalg.eigvals(WORLD.M)
    assert np.allclose(np.abs(eig), WORLD.config.rho)
    assert np.allclose(np.abs(np.angle(eig)), WORLD.config.angle)
    assert np.allclose(WORLD.A + WORLD.B @ WORLD.K, WORLD.M)


@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99, 0.3])  # 0.3 after 0.99: a cached longer table
def test_moments_match_lyapunov_closed_form(gamma: float) -> None:
    """The mixture's moments against an independent infinite-sum formula.

    ``E[X] = (1−γ)(I − γM)⁻¹ μ_1``; ``E[XXᵀ] = Y + Z`` with ``Y = Σ_j γ^j M^j Σ_w M^jᵀ`` and
    ``Z = (1−γ) Σ_k γ^k M^k μ_1 μ_1ᵀ M^kᵀ``, both discrete Lyapunov equations in ``√γ M``.
    """
    a = _actions(WORLD, S)
    mean, cov = WORLD.successor_moments(S, a, gamma)
    M, d = WORLD.M, WORLD.state_dim
    Y = scipy.linalg.solve_discrete_lyapunov(math.sqrt(gamma) * M, WORLD.noise_cov)
    for b in range(S.shape[0]):
        mu1 = WORLD.A @ S[b].double().numpy() + WORLD.B @ a[b].double().numpy()
        m = (1 - gamma) * np.linalg.solve(np.eye(d) - gamma * M, mu1)
        Z = scipy.linalg.solve_discrete_lyapunov(math.sqrt(gamma) * M, (1 - gamma) * np.outer(mu1, mu1))
        np.testing.assert_allclose(mean[b].numpy(), m, atol=1e-9)
        np.testing.assert_allclose(cov[b].numpy(), Y + Z - np.outer(m, m), atol=1e-9)


@pytest.mark.parametrize("gamma", [0.9, 0.99])
def test_sampler_moments(gamma: float, gen: torch.Generator, moments_ok) -> None:
    a = _actions(WORLD, S)
    x = WORLD.successor_sample(S, a, gamma, 20_000, gen)
    assert x.shape == (20_000, 4, 2) and x.dtype == torch.float32
    moments_ok(x, *WORLD.successor_moments(S, a, gamma))


def test_simulation_matches_closed_form(gen: torch.Generator, moments_ok) -> None:
    """Rolling step()/policy() with geometric stopping gives the same measure as the closed form."""
    a = _actions(WORLD, S)
    x = WORLD.simulate_successor(S, a, 0.9, 5_000, gen)
    moments_ok(x, *WORLD.successor_moments(S, a, 0.9))


def test_density_integrates_to_one() -> None:
    """Riemann sum on a grid. For Gaussians with std ≥ 0.05 the rule on a spacing of 0.02 is
    exponentially accurate (error ~ exp(−2π²σ²/h²) < 1e-20), and the box holds all but < 1e-9 of the
    mass, so the only error left is float round-off."""
    s, a = S[:1], _actions(WORLD, S)[:1]
    h = 0.02
    g = torch.arange(-3.0, 3.0, h, dtype=torch.float64) + h / 2
    xx, yy = torch.meshgrid(g, g, indexing="ij")
    x = torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)[:, None]  # (G, 1, 2)
    total = WORLD.successor_log_prob(x, s, a, 0.9).exp().sum().item() * h * h
    assert abs(total - 1.0) < 1e-6


def test_histogram_matches_density(gen: torch.Generator) -> None:
    """Pearson χ² of a 2-D histogram of exact samples against the integrated exact density."""
    s, a = S[:1], _actions(WORLD, S)[:1]
    n, bin_w, sub = 100_000, 0.1, 5
    x = WORLD.successor_sample(s, a, 0.9, n, gen)[:, 0].double()
    edges = torch.arange(-2.0, 2.0 + 1e-9, bin_w, dtype=torch.float64)
    nb = edges.numel() - 1
    h = bin_w / sub  # sub-grid midpoint rule inside each bin
    g = torch.arange(-2.0, 2.0, h, dtype=torch.float64) + h / 2
    xx, yy = torch.meshgrid(g, g, indexing="ij")
    pts = torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)[:, None]
    dens = WORLD.successor_log_prob(pts, s, a, 0.9).exp().reshape(g.numel(), g.numel()) * h * h
    expected = n * dens.reshape(nb, sub, nb, sub).sum((1, 3))
    ix = torch.bucketize(x[:, 0].contiguous(), edges) - 1
    iy = torch.bucketize(x[:, 1].contiguous(), edges) - 1
    inside = (ix >= 0) & (ix < nb) & (iy >= 0) & (iy < nb)
    observed = torch.zeros(nb * nb, dtype=torch.float64)
    observed.index_add_(0, (ix * nb + iy)[inside], torch.ones(int(inside.sum()), dtype=torch.float64))
    e, o = expected.reshape(-1), observed
    big = e >= 10
    e_all = torch.cat([e[big], (n - e[big].sum()).reshape(1)])  # pool small bins + outside into one
    o_all = torch.cat([o[big], (n - o[big].sum()).reshape(1)])
    chi2 = (((o_all - e_all) ** 2) / e_all).sum().item()
    dof = e_all.numel() - 1
    assert chi2 < scipy.stats.chi2.ppf(1 - 1e-5, dof), (chi2, dof)


def test_one_step_sample(gen: torch.Generator, moments_ok) -> None:
    a = _actions(WORLD, S)
    x = WORLD.one_step_sample(S, a, 20_000, gen)
    mean = S.double() @ torch.as_tensor(WORLD.A).T + a.double() @ torch.as_tensor(WORLD.B).T
    moments_ok(x, mean, torch.as_tensor(WORLD.noise_cov).expand(4, 2, 2))


def test_dataset_is_off_policy_and_follows_dynamics(moments_ok) -> None:
    data = WORLD.dataset(20_000, seed=3)
    assert len(data) == 20_000 and data.state_dim == 2 and data.action_dim == 2
    gap = data.action - WORLD.policy(data.obs)
    # Behaviour actions are N(0, 0.3²) independent of s, so a − π(s) has std ≥ 0.3 per dimension.
    assert (gap.std(0) > 0.9 * WORLD.config.data_action_std).all()
    resid = data.next_obs.double() - data.obs.double() @ torch.as_tensor(WORLD.A).T
    resid = (resid - data.action.double() @ torch.as_tensor(WORLD.B).T)[:, None]
    moments_ok(resid, torch.zeros(1, 2, dtype=torch.float64), torch.as_tensor(WORLD.noise_cov)[None])
    again = WORLD.dataset(20_000, seed=3)
    assert torch.equal(again.next_obs, data.next_obs)
    assert not torch.equal(WORLD.dataset(20_000, seed=4).obs, data.obs)


def test_policy_numpy_and_torch() -> None:
    s = np.array([[1.0, 2.0], [0.5, -1.0]], dtype=np.float32)
    a_np = WORLD.policy(s)
    assert isinstance(a_np, np.ndarray) and a_np.dtype == np.float32 and a_np.shape == (2, 2)
    np.testing.assert_allclose(a_np, s @ WORLD.K.T, rtol=1e-6)
    a_t = WORLD.policy(torch.from_numpy(s))
    assert isinstance(a_t, torch.Tensor) and a_t.dtype == torch.float32
    np.testing.assert_allclose(a_t.numpy(), a_np)
    assert WORLD.policy(s[0]).shape == (2,)


def test_higher_dimensional_world(gen: torch.Generator, moments_ok) -> None:
    world = LinearGaussianWorld(LinearGaussianConfig(state_dim=3, action_dim=4))
    s = torch.randn(3, 3, generator=gen)
    a = torch.randn(3, 4, generator=gen) * 0.3
    x = world.successor_sample(s, a, 0.9, 20_000, gen)
    moments_ok(x, *world.successor_moments(s, a, 0.9))
    lp = world.successor_log_prob(x[:10], s, a, 0.9)
    assert lp.shape == (10, 3) and torch.isfinite(lp).all()


def test_truncation_mass() -> None:
    for gamma in (0.5, 0.9, 0.99):
        k = WORLD.k_max(gamma)
        assert gamma**k < 1e-12 <= gamma ** (k - 2)


def test_bad_input_raises() -> None:
    with pytest.raises(TdflowError, match="gamma"):
        WORLD.successor_sample(S, WORLD.policy(S), 1.0, 4)
    with pytest.raises(TdflowError, match="a: expected shape"):
        WORLD.successor_sample(S, torch.zeros(4, 3), 0.9, 4)
    with pytest.raises(TdflowError, match="x: expected shape"):
        WORLD.successor_log_prob(torch.zeros(5, 3, 2), S, WORLD.policy(S), 0.9)
    with pytest.raises(TdflowError, match="rho"):
        LinearGaussianConfig(rho=1.0)
    with pytest.raises(TdflowError, match="action_dim"):
        LinearGaussianConfig(state_dim=3, action_dim=2)
