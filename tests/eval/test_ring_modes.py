"""The ring world's mode test: exact samples pass it, samples in the wrong proportions or off the ring fail."""

import torch

from tdflow.envs.toy import RingWorld
from tdflow.eval.exact import evaluation_points, ring_mode_test, uniform_mixing

GAMMA = 0.9


def _setup():
    world = RingWorld()
    s, a = evaluation_points(world, 8, torch.Generator().manual_seed(0))
    return world, s, a


def _mixture_samples(world, s, a, lam, n, g):
    """``n`` samples per condition from ``(1 − lam) m + lam · (the blobs equally likely)``."""
    w = world.successor_weights(s, a, GAMMA)
    mixed = (1 - lam) * w + lam / w.shape[1]
    z = torch.multinomial(mixed, n, replacement=True, generator=g).T  # (n, B)
    return world.centres[z] + 0.02 * torch.randn(n, s.shape[0], 2, generator=g, dtype=torch.float64)


def test_exact_samples_pass():
    world, s, a = _setup()
    x = world.successor_sample(s, a, GAMMA, 2000, torch.Generator().manual_seed(1))
    out = ring_mode_test(world, x, s, a, GAMMA)
    assert out["off_ring"] == 0.0 and out["modes_hit"] == 1.0
    assert out["median_p"] > 0.05 and out["frac_p_below_0.01"] <= 0.25
    assert out["tv"] < 0.05


def test_wrong_proportions_and_off_ring_mass_fail():
    world, s, a = _setup()
    g = torch.Generator().manual_seed(2)
    # every blob equally likely: the right support, the wrong weights
    out = ring_mode_test(world, _mixture_samples(world, s, a, 1.0, 2000, g), s, a, GAMMA)
    assert out["frac_p_below_0.01"] == 1.0 and out["tv"] > 0.2
    # exact samples blurred off the discs
    x = world.successor_sample(s, a, GAMMA, 2000, g)
    blurred = x + 0.3 * torch.randn(x.shape, generator=g)
    assert ring_mode_test(world, blurred, s, a, GAMMA)["off_ring"] > 0.3


def test_too_few_samples_on_the_ring_give_no_test_not_an_error():
    """With almost every sample off the ring no cell reaches the expected count of 5: the condition's χ² and
    p are NaN (no test), and the other statistics are still computed."""
    world, s, a = _setup()
    x = world.successor_sample(s, a, GAMMA, 4, torch.Generator().manual_seed(3))
    out = ring_mode_test(world, x, s, a, GAMMA)
    assert all(v != v for v in out["p_value"]) and out["frac_p_below_0.01"] == 0.0
    assert out["off_ring"] == 0.0 and 0.0 < out["modes_hit"] <= 1.0


def test_uniform_mixing_is_recovered():
    """The diagnosis finds the uniform component a model's proportions were mixed with, and nothing in exact
    samples; once it is allowed for, the proportions fit (tv_unmixed small) although the raw TV does not."""
    world, s, a = _setup()
    g = torch.Generator().manual_seed(4)
    exact = ring_mode_test(world, world.successor_sample(s, a, GAMMA, 4000, g), s, a, GAMMA)
    assert exact["uniform_mix"] < 0.03
    for lam in (0.15, 0.4):
        out = ring_mode_test(world, _mixture_samples(world, s, a, lam, 4000, g), s, a, GAMMA)
        assert abs(out["uniform_mix"] - lam) < 0.03, out["uniform_mix"]
        assert out["tv_unmixed"] < 0.03 < out["tv"]


def test_uniform_mixing_closed_form():
    w = torch.tensor([[0.7, 0.2, 0.1, 0.0], [0.1, 0.1, 0.4, 0.4]], dtype=torch.float64)
    for lam in (0.0, 0.25, 1.0):
        assert abs(uniform_mixing((1 - lam) * w + lam / 4, w) - lam) < 1e-12
    # beyond uniform, or towards sharper proportions: clipped to [0, 1]
    assert uniform_mixing(-0.5 * w + 1.5 / 4, w) == 1.0 and uniform_mixing(1.5 * w - 0.5 / 4, w) == 0.0
    assert uniform_mixing(torch.full((1, 4), 0.25, dtype=torch.float64), torch.full((1, 4), 0.25, dtype=torch.float64)) == 0.0


def test_fixed_point_of_a_blurred_bellman_operator_is_a_uniform_mixture():
    """The docstring's algebra on the ring's own chain: iterate M ← (1 − γ) P + γ P ((1 − ε) M + ε U) and compare
    with (1 − λ) W_{γ(1 − ε)} + λ U, λ = γ ε / (1 − γ + γ ε)."""
    world = RingWorld()
    gamma, eps = 0.95, 0.01
    p_pi = world.P_pi
    n = p_pi.shape[0]
    u = torch.full((n, n), 1.0 / n, dtype=torch.float64)
    m = torch.zeros_like(p_pi)
    for _ in range(3000):
        m = (1 - gamma) * p_pi + gamma * p_pi @ ((1 - eps) * m + eps * u)
    g2 = gamma * (1 - eps)
    w2 = (1 - g2) * p_pi @ world.green(g2)
    lam = gamma * eps / (1 - gamma + gamma * eps)
    assert torch.allclose(m, (1 - lam) * w2 + lam * u, atol=1e-10)
    assert abs(lam - 0.16) < 0.005
