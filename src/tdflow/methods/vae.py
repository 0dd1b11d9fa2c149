"""TD-VAE baseline (paper §3.6, Table 6): a beta-VAE gamma-model (Thakoor et al. 2022), beta = 0.5,
latent dimension = state dimension, prior N(0, I).

§7.3 leaves the decoder likelihood open: we use a Gaussian with a learned per-dimension standard
deviation shared across inputs, and sample with that noise (so samples come from the model's
distribution, not its mean).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from tdflow.configbase import ranged
from tdflow.methods.base import Batch, Context, Method, register, td_mix
from tdflow.models.generative import ResMLP


@dataclass(frozen=True)
class VAEConfig:
    """TD-VAE settings (Table 6); the ranges are checked when ``tdflow.train`` starts (``validation``)."""

    beta: float = ranged(0.5, lo=0.0)
    """Weight of the KL term."""
    min_log_std: float = -7.0
    """Floor on the decoder's log standard deviation (keeps the likelihood bounded)."""


class Decoder(nn.Module):
    """``p(x | z, c) = N(mu(z, c), diag(exp(2 log_std)))``."""

    def __init__(self, state_dim: int, cond_dim: int, net, min_log_std: float):
        super().__init__()
        self.mu = ResMLP(state_dim, state_dim, cond_dim, net)
        self.log_std = nn.Parameter(torch.zeros(state_dim))
        self.state_dim, self.min_log_std = state_dim, min_log_std

    def std(self) -> torch.Tensor:
        return self.log_std.clamp_min(self.min_log_std).exp()

    def sample(self, z: torch.Tensor, cond: torch.Tensor, generator: torch.Generator | None,
               eps: torch.Tensor | None = None) -> torch.Tensor:
        mu = self.mu(z, cond)
        eps = torch.randn(mu.shape, generator=generator, device=mu.device) if eps is None else eps
        return mu + self.std() * eps


def neg_elbo(enc: nn.Module, dec: Decoder, x: torch.Tensor, cond: torch.Tensor, eps: torch.Tensor,
             beta: float) -> torch.Tensor:
    """``-(E_q log p(x | z, c) - beta KL(q(z | x, c) || N(0, I)))`` per sample, one reparameterised draw."""
    mu_q, log_std_q = enc(x, cond).chunk(2, dim=-1)
    log_std_q = log_std_q.clamp(-10.0, 5.0)
    z = mu_q + log_std_q.exp() * eps
    log_std = dec.log_std.clamp_min(dec.min_log_std)
    nll = (0.5 * ((x - dec.mu(z, cond)) / log_std.exp()) ** 2 + log_std + 0.5 * math.log(2 * math.pi)).sum(-1)
    kl = 0.5 * (mu_q**2 + (2 * log_std_q).exp() - 1.0 - 2 * log_std_q).sum(-1)
    return nll + beta * kl


@register
class VAE(Method):
    name = "vae"
    config_cls = VAEConfig
    group_nets = {"model": ("enc", "dec")}

    def build(self, state_dim: int, cond_dim: int) -> nn.ModuleDict:
        return nn.ModuleDict({
            "enc": ResMLP(state_dim, 2 * state_dim, cond_dim, self.net),
            "dec": Decoder(state_dim, cond_dim, self.net, self.cfg.min_log_std),
        })

    def loss(self, group: str, nets, target, batch: Batch, ctx: Context):
        g, s = ctx.generator, batch.next_obs
        with torch.no_grad():
            z = torch.randn(s.shape, generator=g, device=s.device)
            x_boot = target["dec"].sample(z, batch.next_cond, g)
        eps = torch.randn((2, *s.shape), generator=g, device=s.device)
        l_one = neg_elbo(nets["enc"], nets["dec"], s, batch.cond, eps[0], self.cfg.beta)
        l_boot = neg_elbo(nets["enc"], nets["dec"], x_boot, batch.cond, eps[1], self.cfg.beta)
        return td_mix(l_one, l_boot, ctx.gamma), {"loss_one": l_one.mean().detach(),
                                                  "loss_boot": l_boot.mean().detach()}

    def noise_dim(self, state_dim: int) -> int:
        return 2 * state_dim  # the latent z, then the decoder's output noise

    def sample(self, nets, cond, generator, num_steps=None, noise=None):
        dec = nets["dec"]
        if noise is None:  # drawn in two parts, as before the noise argument existed (same samples per seed)
            z = torch.randn(cond.shape[0], dec.state_dim, generator=generator, device=cond.device)
            return dec.sample(z, cond, generator)
        z, eps = self.source_noise(noise, cond.shape[0], dec.state_dim, generator, cond.device).chunk(2, dim=-1)
        return dec.sample(z, cond, generator, eps)
