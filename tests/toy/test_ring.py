"""RingWorld: blob weights vs tabular power series and simulation, sampler vs density, noise law."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats
import torch

from tdflow.envs.toy import RingConfig, RingWorld
from tdflow.errors import TdflowError

WORLD = RingWorld()
N = WORLD.config.num_nodes


def _points(gen: torch.Generator, b: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
    """States on several nodes and behaviour-like actions in [−1, 1] (not the policy)."""
    s = WORLD.reset_states(b, gen)
    a = 2 * torch.rand(b, 1, generator=gen) - 1
    return s, a


@pytest.mark.parametrize("gamma", [0.5, 0.9, 0.99])
def test_weights_match_power_series(gamma: float, gen: torch.Generator) -> None:
    """``w = (1−γ) Σ_k γ^k P_a[i] P_π^k`` summed term by term (independent of the matrix inverse)."""
    s, a = _points(gen)
    w = WORLD.successor_weights(s, a, gamma).numpy()
    P_pi = WORLD.P_pi.numpy()
    for b in range(s.shape[0]):
        i = int(WORLD.node(s[b : b + 1])[0])
        ai = float(a[b, 0])
        row = np.zeros(N)
        row[i] = WORLD.config.stay_prob
        row[(i + 1) % N] += (1 - WORLD.config.stay_prob) * (1 + ai) / 2
        row[(i - 1) % N] += (1 - WORLD.config.stay_prob) * (1 - ai) / 2
        total, term = np.zeros(N), row.copy()
        for k in range(int(math.log(1e-14) / math.log(gamma)) + 1):
            total += (1 - gamma) * gamma**k * term
            term = term @ P_pi
        np.testing.assert_allclose(w[b], total, atol=1e-12)
        assert abs(w[b].sum() - 1) < 1e-12


def test_weights_match_tabular_simulation(gen: torch.Generator) -> None:
    """Node frequencies of step()/policy() rollouts with geometric stopping vs w (multinomial SE)."""
    s, a = _points(gen, 3)
    n = 8_000
    x = WORLD.simulate_successor(s, a, 0.9, n, gen)
    freq = torch.nn.functional.one_hot(WORLD.node(x), N).double().mean(0)  # (B, N)
    w = WORLD.successor_weights(s, a, 0.9)
    se = torch.sqrt(w * (1 - w) / n) + 1e-12
    assert ((freq - w).abs() <= 5 * se).all(), (freq, w)


@pytest.mark.parametrize("gamma", [0.9, 0.99])
def test_sampler_moments_and_nodes(gamma: float, gen: torch.Generator, moments_ok) -> None:
    s, a = _points(gen)
    n = 20_000
    x = WORLD.successor_sample(s, a, gamma, n, gen)
    assert x.shape == (n, 5, 2)
    moments_ok(x, *WORLD.successor_moments(s, a, gamma))
    w = WORLD.successor_weights(s, a, gamma)
    freq = torch.nn.functional.one_hot(WORLD.node(x), N).double().mean(0)
    assert ((freq - w).abs() <= 5 * torch.sqrt(w * (1 - w) / n) + 1e-12).all()


def test_blob_noise_law(gen: torch.Generator) -> None:
    """|s' − c| after a step follows the disc-truncated Rayleigh law (Kolmogorov–Smirnov)."""
    s, a = _points(gen, 1)
    y = WORLD.one_step_sample(s, a, 20_000, gen)[:, 0].double()
    r = (y - WORLD.centres[WORLD.node(y)]).norm(dim=-1).numpy()
    sigma, r0 = WORLD.config.noise_std, WORLD.config.noise_radius
    z = 1 - math.exp(-(r0**2) / (2 * sigma**2))

    def cdf(t: np.ndarray) -> np.ndarray:
        return np.clip((1 - np.exp(-(t**2) / (2 * sigma**2))) / z, 0.0, 1.0)

    assert r.max() <= r0
    assert scipy.stats.kstest(r, cdf).pvalue > 1e-4


def test_density_integrates_to_one() -> None:
    """Riemann sum on a grid of spacing h. The blobs are smooth inside their discs (exponentially
    accurate sum) but jump at the disc edge; the cells straddling an edge can err by at most
    (edge density) × (their area) ≈ q(r0) · 2π r0 · √2 h per blob, which is the tolerance."""
    s, a = WORLD.reset_states(1, torch.Generator().manual_seed(0)), torch.tensor([[0.3]])
    h = 0.005
    g = torch.arange(-1.3, 1.3, h, dtype=torch.float64) + h / 2
    xx, yy = torch.meshgrid(g, g, indexing="ij")
    x = torch.stack([xx.reshape(-1), yy.reshape(-1)], -1)[:, None]
    total = WORLD.successor_log_prob(x, s, a, 0.9).exp().sum().item() * h * h
    sigma, r0 = WORLD.config.noise_std, WORLD.config.noise_radius
    q_edge = math.exp(-(r0**2) / (2 * sigma**2)) / (2 * math.pi * sigma**2 * (1 - math.exp(-(r0**2) / (2 * sigma**2))))
    tol = q_edge * 2 * math.pi * r0 * math.sqrt(2) * h
    assert abs(total - 1.0) < tol, (total, tol)


def test_log_prob_support(gen: torch.Generator) -> None:
    s, a = _points(gen, 2)
    x = WORLD.successor_sample(s, a, 0.9, 100, gen)
    assert torch.isfinite(WORLD.successor_log_prob(x, s, a, 0.9)).all()
    far = torch.zeros(1, 2, 2)  # the origin lies in no blob's disc
    assert torch.isneginf(WORLD.successor_log_prob(far, s, a, 0.9)).all()


def test_dataset_is_off_policy() -> None:
    data = WORLD.dataset(10_000, seed=0)
    assert data.state_dim == 2 and data.action_dim == 1
    a_pi = WORLD.policy(data.obs)
    assert (data.action - a_pi).abs().mean() > 0.3  # uniform actions vs a policy in {0, ±0.9}
    assert data.action.min() >= -1 and data.action.max() <= 1
    # Every behaviour state lies in some blob's disc (so node(s) is exact) and all nodes are covered.
    nodes = WORLD.node(data.obs)
    d = (data.obs.double() - WORLD.centres[nodes]).norm(dim=-1)
    assert (d <= WORLD.config.noise_radius + 1e-6).all()
    assert torch.bincount(nodes, minlength=N).min() > 0.8 * 10_000 / N


def test_policy_is_node_table() -> None:
    a = WORLD.policy(WORLD.centres.numpy() + 0.05)
    assert isinstance(a, np.ndarray) and a.shape == (N, 1)
    np.testing.assert_allclose(a[:, 0], WORLD.node_actions.numpy(), atol=1e-7)


def test_bad_config_raises() -> None:
    with pytest.raises(TdflowError, match="noise_radius"):
        RingConfig(noise_radius=0.5)
    with pytest.raises(TdflowError, match="num_nodes"):
        RingConfig(num_nodes=2)
    with pytest.raises(TdflowError, match="a: expected shape"):
        WORLD.successor_sample(torch.zeros(2, 2), torch.zeros(2, 2), 0.9, 3)
