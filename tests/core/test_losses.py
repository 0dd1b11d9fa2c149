"""Each method's loss on a fixed tiny batch, against a value computed by hand (numpy recurrences
with linear fields, so every quantity has a closed form)."""

import math

import numpy as np
import torch
from torch import nn

from tdflow.methods.diffusion import Sampler, eps_from_prediction, level_weight
from tdflow.methods.gan import gan_losses
from tdflow.methods.mc_cfm import mc_cfm_loss
from tdflow.methods.td2_cfm import td2_cfm_loss
from tdflow.methods.td2_dd import td2_dd_loss
from tdflow.methods.td_cfm import td_cfm_loss
from tdflow.methods.td_dd import td_dd_loss
from tdflow.methods.vae import Decoder, neg_elbo
from tdflow.models.vector_field import NetConfig
from tdflow.paths.affine import CondOTPath
from tdflow.paths.schedules import VPSchedule

D = torch.float64
S_NEXT = torch.tensor([[1.0, -2.0], [0.5, 0.25]], dtype=D)
T = torch.tensor([0.3, 0.8], dtype=D)
X0_ONE = torch.tensor([[0.1, 0.2], [-0.3, 0.4]], dtype=D)
X0_BOOT = torch.tensor([[0.7, -0.1], [0.2, 0.9]], dtype=D)
X0_PATH = torch.tensor([[-0.5, 0.6], [1.1, -0.2]], dtype=D)
A_ON, B_TG, GAMMA, N = 0.6, -0.4, 0.9, 10


def lin(c):
    return lambda x, t: c * x


def rk2_factor(c, h):
    return 1 + h * c + (h * c) ** 2 / 2


def np_(x):
    return x.numpy()


def test_td2_cfm_hand_computed():
    loss, _ = td2_cfm_loss(lin(A_ON), lin(B_TG), CondOTPath(), S_NEXT, T, X0_ONE, X0_BOOT, GAMMA, N)
    s, t, x0, xb = np_(S_NEXT), np_(T)[:, None], np_(X0_ONE), np_(X0_BOOT)
    x_t = t * s + (1 - t) * x0
    l_one = ((A_ON * x_t - (s - x0)) ** 2).sum(1)
    x_boot = xb * rk2_factor(B_TG, t / N) ** N  # 10 midpoint steps of t/10 on dx/dt = b x
    l_boot = ((A_ON * x_boot - B_TG * x_boot) ** 2).sum(1)
    expected = ((1 - GAMMA) * l_one + GAMMA * l_boot).mean()
    assert math.isclose(float(loss), expected, rel_tol=1e-12)


def _td_cfm_expected(x0_path):
    s, t, x0, xb = np_(S_NEXT), np_(T)[:, None], np_(X0_ONE), np_(X0_BOOT)
    x_t = t * s + (1 - t) * x0
    l_one = ((A_ON * x_t - (s - x0)) ** 2).sum(1)
    x_1 = xb * rk2_factor(B_TG, 1 / N) ** N
    xp = np_(x0_path)
    xt_b = t * x_1 + (1 - t) * xp
    l_boot = ((A_ON * xt_b - (x_1 - xp)) ** 2).sum(1)
    return ((1 - GAMMA) * l_one + GAMMA * l_boot).mean()


def test_td_cfm_and_coupled_hand_computed():
    loss, _ = td_cfm_loss(lin(A_ON), lin(B_TG), CondOTPath(), S_NEXT, T, X0_ONE, X0_BOOT, X0_PATH, GAMMA, N)
    assert math.isclose(float(loss), _td_cfm_expected(X0_PATH), rel_tol=1e-12)
    coupled, _ = td_cfm_loss(lin(A_ON), lin(B_TG), CondOTPath(), S_NEXT, T, X0_ONE, X0_BOOT, X0_BOOT, GAMMA, N)
    assert math.isclose(float(coupled), _td_cfm_expected(X0_BOOT), rel_tol=1e-12)


def test_mc_cfm_hand_computed():
    loss, _ = mc_cfm_loss(lin(A_ON), CondOTPath(), S_NEXT, T, X0_ONE)
    s, t, x0 = np_(S_NEXT), np_(T)[:, None], np_(X0_ONE)
    expected = ((A_ON * (t * s + (1 - t) * x0) - (s - x0)) ** 2).sum(1).mean()
    assert math.isclose(float(loss), expected, rel_tol=1e-12)


def _ddim_np(c, x, sched, steps, stop=None):
    grid = sched.ddim_grid(steps, torch.device("cpu"), torch.float64).numpy()
    ab = np.exp(-(0.1 * grid + 0.5 * 19.9 * grid**2))
    ab[-1] = 1.0
    stop = np.full(len(x), steps) if stop is None else stop
    for k in range(steps):
        eps = c * x
        nxt = np.sqrt(ab[k + 1]) * (x - np.sqrt(1 - ab[k]) * eps) / np.sqrt(ab[k]) + np.sqrt(1 - ab[k + 1]) * eps
        x = np.where((stop > k)[:, None], nxt, x)
    return x, grid


PAPER_DDIM = Sampler(VPSchedule(), 20, "uniform", 1, None)  # the paper's sampler: uniform, first order


def _ab(tau):
    return np.exp(-(0.1 * tau + 0.5 * 19.9 * tau**2))


def test_td_dd_hand_computed():
    tau = torch.tensor([0.25, 0.6], dtype=D)
    loss, _ = td_dd_loss(lin(A_ON), lin(B_TG), PAPER_DDIM, S_NEXT, tau, X0_ONE, X0_PATH, X0_BOOT, GAMMA)
    x0b, _ = _ddim_np(B_TG, np_(X0_BOOT), PAPER_DDIM.schedule, 20)
    ab = _ab(np_(tau))[:, None]
    x_one = np.sqrt(ab) * np_(S_NEXT) + np.sqrt(1 - ab) * np_(X0_ONE)
    x_boot = np.sqrt(ab) * x0b + np.sqrt(1 - ab) * np_(X0_PATH)
    l_one = ((A_ON * x_one - np_(X0_ONE)) ** 2).sum(1)
    l_boot = ((A_ON * x_boot - np_(X0_PATH)) ** 2).sum(1)
    assert math.isclose(float(loss), ((1 - GAMMA) * l_one + GAMMA * l_boot).mean(), rel_tol=1e-10)


def test_td_dd_v_prediction_hand_computed():
    """v-prediction: the net's output is regressed on v = sqrt(ab) eps - sqrt(1 - ab) x0; the target's DDIM
    sample uses the implied eps = sqrt(1 - ab) x + sqrt(ab) v of a linear v-field v = c x."""
    tau = torch.tensor([0.25, 0.6], dtype=D)
    loss, _ = td_dd_loss(lin(A_ON), lambda x, t: (1 - PAPER_DDIM.schedule.alpha_bar(t)[:, None]).sqrt() * x
                         + PAPER_DDIM.schedule.alpha_bar(t)[:, None].sqrt() * (B_TG * x),
                         PAPER_DDIM, S_NEXT, tau, X0_ONE, X0_PATH, X0_BOOT, GAMMA, prediction="v")
    grid = PAPER_DDIM.schedule.ddim_grid(20, torch.device("cpu"), torch.float64).numpy()
    ab_g = _ab(grid)
    ab_g[-1] = 1.0
    x = np_(X0_BOOT)
    for k in range(20):
        eps = np.sqrt(1 - ab_g[k]) * x + np.sqrt(ab_g[k]) * B_TG * x
        x0 = (x - np.sqrt(1 - ab_g[k]) * eps) / np.sqrt(ab_g[k])
        x = np.sqrt(ab_g[k + 1]) * x0 + np.sqrt(1 - ab_g[k + 1]) * eps
    ab = _ab(np_(tau))[:, None]
    x_one = np.sqrt(ab) * np_(S_NEXT) + np.sqrt(1 - ab) * np_(X0_ONE)
    x_boot = np.sqrt(ab) * x + np.sqrt(1 - ab) * np_(X0_PATH)
    v_one = np.sqrt(ab) * np_(X0_ONE) - np.sqrt(1 - ab) * np_(S_NEXT)
    v_boot = np.sqrt(ab) * np_(X0_PATH) - np.sqrt(1 - ab) * x
    l_one = ((A_ON * x_one - v_one) ** 2).sum(1)
    l_boot = ((A_ON * x_boot - v_boot) ** 2).sum(1)
    assert math.isclose(float(loss), ((1 - GAMMA) * l_one + GAMMA * l_boot).mean(), rel_tol=1e-10)


def test_td2_dd_hand_computed():
    """The paper's grid bootstrap: stop on the uniform sub-grid, target eps at the stop level."""
    tau = torch.tensor([0.25, 0.6], dtype=D)
    stop = torch.tensor([3, 0])
    loss, _ = td2_dd_loss(lin(A_ON), lin(B_TG), PAPER_DDIM, S_NEXT, tau, X0_ONE, X0_BOOT, GAMMA, stop=stop)
    x_hat, grid = _ddim_np(B_TG, np_(X0_BOOT), PAPER_DDIM.schedule, 20, stop.numpy())
    assert np.allclose(x_hat[1], np_(X0_BOOT)[1])  # stop = 0 leaves the noise untouched (level tau = 1)
    ab = _ab(np_(tau))[:, None]
    x_one = np.sqrt(ab) * np_(S_NEXT) + np.sqrt(1 - ab) * np_(X0_ONE)
    l_one = ((A_ON * x_one - np_(X0_ONE)) ** 2).sum(1)
    l_boot = ((A_ON * x_hat - B_TG * x_hat) ** 2).sum(1)
    assert math.isclose(float(loss), ((1 - GAMMA) * l_one + GAMMA * l_boot).mean(), rel_tol=1e-10)


def test_td2_dd_level_bootstrap_hand_computed():
    """tdflow's default bootstrap: each sample's chain runs from tau = 1 to its own one-step level in
    ``bootstrap_steps`` uniform first-order steps here, and the target is scored at that level."""
    tau = torch.tensor([0.25, 0.6], dtype=D)
    loss, _ = td2_dd_loss(lin(A_ON), lin(B_TG), PAPER_DDIM, S_NEXT, tau, X0_ONE, X0_BOOT, GAMMA, bootstrap_steps=4)
    x = np_(X0_BOOT).copy()
    for i, t_end in enumerate(np_(tau)):
        levels = 1.0 + np.linspace(0, 1, 5) * (t_end - 1.0)
        ab_g = _ab(levels)
        for k in range(4):
            eps = B_TG * x[i]
            x0 = (x[i] - np.sqrt(1 - ab_g[k]) * eps) / np.sqrt(ab_g[k])
            x[i] = np.sqrt(ab_g[k + 1]) * x0 + np.sqrt(1 - ab_g[k + 1]) * eps
    ab = _ab(np_(tau))[:, None]
    x_one = np.sqrt(ab) * np_(S_NEXT) + np.sqrt(1 - ab) * np_(X0_ONE)
    l_one = ((A_ON * x_one - np_(X0_ONE)) ** 2).sum(1)
    l_boot = ((A_ON * x - B_TG * x) ** 2).sum(1)
    assert math.isclose(float(loss), ((1 - GAMMA) * l_one + GAMMA * l_boot).mean(), rel_tol=1e-10)


def test_min_snr_weight_is_the_clean_data_weight_in_every_parametrisation():
    """min-SNR-gamma: weight * |output error|^2 = min(SNR, gamma) * |x0 error|^2 for eps, v and x0 outputs,
    with the clean-data error of an output computed through the implied eps (independent of the identity
    the weight uses); ``none`` is no weight."""
    sched = PAPER_DDIM.schedule
    tau = torch.tensor([0.02, 0.1, 0.3, 0.9], dtype=D)
    g = torch.Generator().manual_seed(0)
    x, out, err = (torch.randn(4, 2, generator=g, dtype=D) for _ in range(3))
    ab = sched.alpha_bar(tau)[:, None]
    snr = (ab / (1 - ab)).squeeze(-1)
    assert level_weight("none", "v", sched) is None
    for pred in ("eps", "v", "x0"):
        def x0_of(o, pred=pred):
            return (x - (1 - ab).sqrt() * eps_from_prediction(pred, sched, o, x, tau)) / ab.sqrt()

        x0_err = ((x0_of(out + err) - x0_of(out)) ** 2).sum(1)
        w = level_weight("min-snr", pred, sched, min_snr_gamma=5.0)
        assert torch.allclose(w(tau) * (err ** 2).sum(1), snr.clamp(max=5.0) * x0_err, rtol=1e-9)
    assert snr.min() < 5.0 < snr.max()  # both sides of the truncation are exercised


def test_td2_dd_weighted_loss_hand_computed():
    """A per-level weight multiplies each term's squared error at its own level before the mixture."""
    tau = torch.tensor([0.25, 0.6], dtype=D)
    stop = torch.tensor([3, 0])
    w = lambda t: 1.0 + 2.0 * t  # noqa: E731
    plain, _ = td2_dd_loss(lin(A_ON), lin(B_TG), PAPER_DDIM, S_NEXT, tau, X0_ONE, X0_BOOT, GAMMA, stop=stop)
    loss, _ = td2_dd_loss(lin(A_ON), lin(B_TG), PAPER_DDIM, S_NEXT, tau, X0_ONE, X0_BOOT, GAMMA, stop=stop,
                          weight=w)
    x_hat, grid = _ddim_np(B_TG, np_(X0_BOOT), PAPER_DDIM.schedule, 20, stop.numpy())
    ab = _ab(np_(tau))[:, None]
    x_one = np.sqrt(ab) * np_(S_NEXT) + np.sqrt(1 - ab) * np_(X0_ONE)
    l_one = ((A_ON * x_one - np_(X0_ONE)) ** 2).sum(1) * (1 + 2 * np_(tau))
    l_boot = ((A_ON * x_hat - B_TG * x_hat) ** 2).sum(1) * (1 + 2 * grid[stop.numpy()])
    assert math.isclose(float(loss), ((1 - GAMMA) * l_one + GAMMA * l_boot).mean(), rel_tol=1e-10)
    assert not math.isclose(float(loss), float(plain), rel_tol=1e-3)


class LinD(nn.Module):
    def __init__(self, w):
        super().__init__()
        self.w = nn.Parameter(torch.tensor(w, dtype=D))

    def forward(self, x, cond):
        return (x * self.w).sum(-1, keepdim=True)


class ShiftG(nn.Module):
    def __init__(self, m):
        super().__init__()
        self.m = nn.Parameter(torch.tensor(m, dtype=D))

    def forward(self, z, cond):
        return z + self.m


def test_gan_hand_computed():
    w, m = [0.5, -1.5], [0.2, 0.1]
    disc, gen = LinD(w), ShiftG(m)
    cond = torch.zeros(2, 1, dtype=D)
    sp = lambda x: np.log1p(np.exp(x))  # noqa: E731
    fake = np_(X0_ONE) + np.array(m)
    d = lambda x: x @ np.array(w)  # noqa: E731
    s, xb = np_(S_NEXT), np_(X0_BOOT)
    pen = 0.05
    loss_d, _ = gan_losses(gen, disc, cond, S_NEXT, X0_BOOT, X0_ONE, GAMMA, pen, "discriminator")
    adv = ((1 - GAMMA) * sp(d(fake) - d(s)) + GAMMA * sp(d(fake) - d(xb))).mean()
    r = float(np.sum(np.array(w) ** 2))  # ||grad_x D||^2 = ||w||^2 everywhere, for R1 and R2 alike
    assert math.isclose(float(loss_d.detach()), adv + 0.5 * pen * (r + r), rel_tol=1e-12)
    loss_g, _ = gan_losses(gen, disc, cond, S_NEXT, X0_BOOT, X0_ONE, GAMMA, pen, "generator")
    adv_g = ((1 - GAMMA) * sp(d(s) - d(fake)) + GAMMA * sp(d(xb) - d(fake))).mean()
    assert math.isclose(float(loss_g.detach()), adv_g, rel_tol=1e-12)


def test_vae_neg_elbo_hand_computed():
    cfg = NetConfig(widths=(4,), cond_widths=(4,))
    dec = Decoder(2, 1, cfg, min_log_std=-7.0).double()
    with torch.no_grad():
        dec.log_std.copy_(torch.tensor([0.1, -0.2], dtype=D))
    dec.mu = ShiftG([0.3, -0.3])  # mu(z, c) = z + m
    enc = lambda x, c: torch.cat([0.5 * x, torch.full_like(x, -0.7)], -1)  # noqa: E731  mu_q = x/2, log_std_q = -0.7
    eps = X0_ONE
    beta = 0.5
    got = neg_elbo(enc, dec, S_NEXT, None, eps, beta)
    x = np_(S_NEXT)
    mu_q, ls_q = 0.5 * x, -0.7
    z = mu_q + np.exp(ls_q) * np_(eps)
    mu, ls = z + np.array([0.3, -0.3]), np.array([0.1, -0.2])
    nll = (0.5 * ((x - mu) / np.exp(ls)) ** 2 + ls + 0.5 * np.log(2 * np.pi)).sum(1)
    kl = 0.5 * (mu_q**2 + np.exp(2 * ls_q) - 1 - 2 * ls_q).sum(1)
    np.testing.assert_allclose(got.detach().numpy(), nll + beta * kl, rtol=1e-12)
