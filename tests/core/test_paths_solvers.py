"""Closed-form checks of the paths, the midpoint integrator, the ODE likelihood and DDIM."""

import math

import numpy as np
import pytest
import torch

from tdflow.bench.sampler import gaussian_eps, normal_quantiles
from tdflow.errors import TdflowError
from tdflow.paths.affine import CondOTPath, CosinePath, get_path
from tdflow.paths.schedules import VPSchedule
from tdflow.paths.solvers import ddim_sample, midpoint, ode_log_prob, velocity_and_divergence


@pytest.mark.parametrize("name", ["linear", "cosine"])
def test_path_interpolant_and_velocity(name, gen):
    path = get_path(name)
    x_0, x_1 = torch.randn(16, 3, generator=gen), torch.randn(16, 3, generator=gen)
    t = torch.rand(16, generator=gen) * 0.98
    ps = path.sample(x_0, x_1, t)
    if name == "linear":
        a, b, da, db = t, 1 - t, torch.ones_like(t), -torch.ones_like(t)
    else:
        a, b = torch.sin(math.pi * t / 2), torch.cos(math.pi * t / 2)
        da, db = math.pi / 2 * torch.cos(math.pi * t / 2), -math.pi / 2 * torch.sin(math.pi * t / 2)
    torch.testing.assert_close(ps.x_t, a[:, None] * x_1 + b[:, None] * x_0)
    torch.testing.assert_close(ps.dx_t, da[:, None] * x_1 + db[:, None] * x_0)
    # dx_t is the time derivative of x_t (central finite difference, float64).
    h = 1e-6
    fd = (path.sample(x_0.double(), x_1.double(), t.double() + h).x_t
          - path.sample(x_0.double(), x_1.double(), t.double() - h).x_t) / (2 * h)
    torch.testing.assert_close(fd.float(), ps.dx_t, atol=1e-4, rtol=1e-4)
    # u_{t|1}(x_t | x_1) equals the endpoint-conditioned velocity on these Gaussian paths.
    torch.testing.assert_close(path.velocity_given_x1(ps.x_t, x_1, t), ps.dx_t, atol=1e-4, rtol=1e-4)


def test_linear_path_velocity_is_difference():
    x_0, x_1 = torch.tensor([[1.0, 2.0]]), torch.tensor([[4.0, -1.0]])
    ps = CondOTPath().sample(x_0, x_1, torch.tensor([0.25]))
    torch.testing.assert_close(ps.x_t, torch.tensor([[1.75, 1.25]]))
    torch.testing.assert_close(ps.dx_t, torch.tensor([[3.0, -3.0]]))
    torch.testing.assert_close(CosinePath().sample(x_0, x_1, torch.tensor([1.0])).x_t, x_1)


def test_unknown_path():
    with pytest.raises(TdflowError, match="unknown path"):
        get_path("spline")


def test_midpoint_linear_ode_per_sample_end_times():
    """dx/dt = a x: each midpoint step multiplies by 1 + h a + (h a)^2 / 2, with h = t_i / n per sample."""
    a = -1.3
    x_0 = torch.tensor([[1.0], [2.0], [-0.5], [3.0]], dtype=torch.float64)
    t_1 = torch.tensor([0.0, 0.3, 0.7, 1.0], dtype=torch.float64)
    n = 10
    out = midpoint(lambda x, t: a * x, x_0, 0.0, t_1, n)
    h = t_1 / n
    expected = x_0[:, 0] * (1 + h * a + (h * a) ** 2 / 2) ** n
    torch.testing.assert_close(out[:, 0], expected)
    # ... and it is second-order accurate against the exact solution (relative error ~ n (h a)^3 / 6).
    assert torch.allclose(out[:, 0], x_0[:, 0] * torch.exp(a * t_1), rtol=5e-3, atol=0)
    # time-dependent field dx/dt = 3 t^2 (solution t^3): midpoint is exact up to O(h^2) per unit time.
    out = midpoint(lambda x, t: 3 * t[:, None] ** 2 * torch.ones_like(x), torch.zeros(4, 1, dtype=torch.float64),
                   0.0, t_1, 20)
    torch.testing.assert_close(out[:, 0], t_1**3, atol=2e-3, rtol=0)


def _gaussian_flow(mu: torch.Tensor, sigma: float):
    """Marginal velocity of the linear path from N(0, I) to N(mu, sigma^2 I): p_t = N(t mu, s_t^2 I)."""

    def v(x, t):
        t = t[:, None]
        s = torch.sqrt((1 - t) ** 2 + (t * sigma) ** 2)
        ds = (-(1 - t) + t * sigma**2) / s
        return mu + (x - t * mu) * ds / s

    return v


@pytest.mark.parametrize("divergence", ["exact", "hutchinson"])
def test_ode_log_prob_matches_gaussian(divergence, gen):
    d, sigma = 3, 0.5
    mu = torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)
    x = mu + sigma * torch.randn(256, d, generator=gen, dtype=torch.float64)
    exact = torch.distributions.Normal(mu, sigma).log_prob(x).sum(-1)
    probes = 1 if divergence == "exact" else 64
    lp = ode_log_prob(_gaussian_flow(mu, sigma), x, num_steps=200, divergence=divergence, num_probes=probes,
                      generator=torch.Generator().manual_seed(1))
    err_per_dim = (lp - exact).abs().mean() / d
    # The bar: error < 1e-3 nats/dim for the exact divergence.
    assert err_per_dim < (1e-3 if divergence == "exact" else 5e-2), float(err_per_dim)


def test_exact_divergence_of_linear_field(gen):
    A = torch.randn(4, 4, generator=gen, dtype=torch.float64)
    x = torch.randn(8, 4, generator=gen, dtype=torch.float64)
    v, div = velocity_and_divergence(lambda y, t: y @ A.T, x, torch.zeros(8, dtype=torch.float64))
    torch.testing.assert_close(v, x @ A.T)
    torch.testing.assert_close(div, torch.full((8,), float(torch.trace(A)), dtype=torch.float64))


def test_vp_schedule_closed_form():
    s = VPSchedule()
    tau = torch.tensor([0.0, 0.5, 1.0], dtype=torch.float64)
    expected = torch.exp(-(0.1 * tau + 0.5 * 19.9 * tau**2))
    torch.testing.assert_close(s.alpha_bar(tau), expected)
    grid = s.ddim_grid(20, torch.device("cpu"))
    assert grid[0] == 1.0 and grid[-1] == 0.0 and len(grid) == 21
    assert np.allclose((grid * 1000).numpy(), np.round((grid * 1000).numpy()))  # on the DDPM grid


def test_ddim_with_exact_noise_predictor_recovers_gaussian(gen):
    """For data N(mu, sigma^2), eps*(x, tau) = sqrt(1-ab) (x - sqrt(ab) mu) / (ab sigma^2 + 1 - ab)."""
    s, mu, sigma = VPSchedule(), 1.5, 0.3

    def eps(x, tau):
        ab = s.alpha_bar(tau)[:, None]
        return (1 - ab).sqrt() * (x - ab.sqrt() * mu) / (ab * sigma**2 + 1 - ab)

    x_T = torch.randn(20000, 1, generator=gen, dtype=torch.float64)
    stds = []
    for n in (20, 200, 1000):
        x = ddim_sample(eps, x_T, s, n)
        assert abs(float(x.mean()) - mu) < 0.02
        stds.append(float(x.std()))
    # DDIM is first order: with few steps it under-disperses, and the error shrinks as steps grow.
    assert abs(stds[-1] - sigma) < 0.01
    assert abs(stds[0] - sigma) > abs(stds[1] - sigma) > abs(stds[2] - sigma)


def test_ddim_clip_bounds_the_clean_prediction(gen):
    s = VPSchedule()
    wild = lambda x, tau: 50.0 * torch.ones_like(x)  # noqa: E731  a badly wrong noise predictor
    x_T = torch.randn(64, 2, generator=gen)
    free = ddim_sample(wild, x_T, s, 20)
    clipped = ddim_sample(wild, x_T, s, 20, clip_x0=6.0)
    assert free.abs().max() > 6.0
    assert clipped.abs().max() <= 6.0 + 1e-6  # the last step returns the (clipped) x0 prediction


@pytest.mark.parametrize("kind", ["linear", "cosine"])
def test_schedule_log_snr_inverse_and_beta(kind):
    s = VPSchedule(kind=kind)
    tau = torch.linspace(1e-3, 1.0, 50, dtype=torch.float64)
    torch.testing.assert_close(s.tau_of_log_snr(s.log_snr(tau)), tau)
    assert bool((s.log_snr(tau).diff() < 0).all())
    h = 1e-6  # beta = -d log alpha_bar / d tau
    num = -(torch.log(s.alpha_bar(tau[1:-1] + h)) - torch.log(s.alpha_bar(tau[1:-1] - h))) / (2 * h)
    torch.testing.assert_close(s.beta(tau[1:-1]), num, rtol=1e-5, atol=1e-6)
    # both schedules start from the same signal fraction at tau = 1
    assert math.isclose(float(s.alpha_bar(torch.tensor(1.0, dtype=torch.float64))), math.exp(-10.05), rel_tol=1e-9)


def test_log_snr_grid_ends_and_floor():
    s = VPSchedule()
    grid = s.ddim_grid(20, torch.device("cpu"), torch.float64, spacing="log-snr")
    assert len(grid) == 21 and grid[0] == 1.0 and grid[-2] == 1e-3 and grid[-1] == 0.0
    assert bool((grid.diff() < 0).all())
    lam = s.log_snr(grid[1:-1])
    assert math.isclose(float(lam[0]), -6.0, abs_tol=1e-9)  # one step from pure noise to the floor
    torch.testing.assert_close(lam.diff(), torch.full_like(lam.diff(), float(lam.diff()[0])))  # then even


def test_partial_grid_per_sample_ends():
    s = VPSchedule()
    end = torch.tensor([1.0, 0.5, 1e-3], dtype=torch.float64)
    for spacing in ("uniform", "log-snr"):
        g = s.partial_grid(end, 5, spacing)
        assert g.shape == (6, 3)
        torch.testing.assert_close(g[0], torch.ones(3, dtype=torch.float64))
        torch.testing.assert_close(g[-1], end)
        assert bool((g[:, 1:].diff(dim=0) < 0).all()) and bool((g[:, 0] == 1.0).all())


def test_ddim_to_tau_one_is_the_identity(gen):
    """A chain whose end level is tau = 1 (TD²-DD's bootstrap at the top level) returns its start, no NaN."""
    s = VPSchedule()
    x_T = torch.randn(4, 2, generator=gen, dtype=torch.float64)
    out = ddim_sample(gaussian_eps(s, 0.5, 0.3), x_T, s, 6, spacing="log-snr", order=2,
                      tau_end=torch.tensor([1.0, 1.0, 0.4, 0.01], dtype=torch.float64))
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[:2], x_T[:2])


@pytest.mark.parametrize("sigma", [0.1, 0.3, 1.0])
def test_second_order_log_snr_ddim_keeps_the_variance(gen, sigma):
    """With the exact noise predictor of N(mu, sigma^2), 20 steps of the default sampler (log-SNR grid,
    second order) reproduce the variance within 3 %; the paper's 20 uniform first-order DDIM steps lose
    more than 15 % of it at sigma <= 0.3 (the last step jumps from tau = 0.05 to clean data)."""
    s, mu = VPSchedule(), 1.5
    x_T = torch.randn(50_000, 1, generator=gen, dtype=torch.float64)
    ours = ddim_sample(gaussian_eps(s, mu, sigma), x_T, s, 20, spacing="log-snr", order=2)
    assert abs(float(ours.var()) / sigma**2 - 1) < 0.03
    assert abs(float(ours.mean()) - mu) < 0.02 * max(sigma, 0.5)
    paper = ddim_sample(gaussian_eps(s, mu, sigma), x_T, s, 20, spacing="uniform", order=1)
    if sigma <= 0.3:
        assert float(paper.var()) / sigma**2 < 0.85


@pytest.mark.parametrize("kind", ["cosine", "linear"])
def test_twenty_second_order_steps_inflate_the_variance_past_one_over_gamma(kind):
    """Why TD-DD samples in 40 steps: its bootstrap feeds the target's own DDIM samples back as data, so a
    sampler that multiplies a law's variance by k > 1/gamma makes the learned spread grow with the horizon.
    With the exact noise predictor of N(1.5, 0.3^2) and x_T at the normal quantiles (no sampling noise: the
    sampler is a deterministic monotone map), 20 second-order log-SNR steps give k > 1/0.99 (1.019-1.023); 40
    give 0.99 k < 1 (1.003-1.005)."""
    s, mu, sigma = VPSchedule(kind=kind), 1.5, 0.3
    n = 100_000
    x_T = normal_quantiles(n)
    x_T = x_T / x_T.std()  # exactly unit variance in, so the ratio is the sampler's alone
    k20 = float(ddim_sample(gaussian_eps(s, mu, sigma), x_T, s, 20, spacing="log-snr", order=2).var()) / sigma**2
    k40 = float(ddim_sample(gaussian_eps(s, mu, sigma), x_T, s, 40, spacing="log-snr", order=2).var()) / sigma**2
    assert k20 > 1 / 0.99
    assert 0.99 < k40 < 1 / 0.99
