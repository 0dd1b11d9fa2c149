"""TD-GAN baseline (paper §3.6, Table 7): a relativistic GAN gamma-model with zero-centred R1/R2
penalties (R3GAN-style), coefficient decayed linearly 0.05 -> 0.005 and Adam beta2 0.9 -> 0.99.

"Real" samples come from ``T^pi`` applied to the target generator: ``S'`` (weight 1 - gamma) and a
target-generator sample at ``(S', pi(S'))`` (weight gamma); each is paired with the same fake.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from tdflow.configbase import ranged
from tdflow.methods.base import Batch, Context, Method, register, td_mix
from tdflow.models.generative import ResMLP


@dataclass(frozen=True)
class GANConfig:
    """TD-GAN settings (Table 7); the ranges are checked when ``tdflow.train`` starts (``validation``)."""

    penalty_start: float = ranged(0.05, lo=0.0)
    """R1 + R2 coefficient at the start of training (decays linearly)."""
    penalty_end: float = ranged(0.005, lo=0.0)
    beta2_start: float = ranged(0.9, lo=0.0, hi=1.0, hi_open=True)
    """Adam beta2 at the start (increases linearly)."""
    beta2_end: float = ranged(0.99, lo=0.0, hi=1.0, hi_open=True)


def _lerp(a: float, b: float, p: float) -> float:
    return a + (b - a) * min(max(p, 0.0), 1.0)


def grad_penalty(disc: nn.Module, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
    """Zero-centred penalty ``||grad_x D(x | c)||^2`` per sample ``(B,)`` (R1 on reals, R2 on fakes)."""
    x = x.detach().requires_grad_(True)
    (g,) = torch.autograd.grad(disc(x, cond).sum(), x, create_graph=True)
    return (g * g).sum(-1)


def gan_losses(
    gen: nn.Module, disc: nn.Module, cond: torch.Tensor, next_obs: torch.Tensor, x_boot: torch.Tensor,
    noise: torch.Tensor, gamma: float, penalty: float, group: str,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Relativistic pairing loss for ``group`` in {"discriminator", "generator"}.

    D minimises ``softplus(D(fake) - D(real))``; G minimises ``softplus(D(real) - D(fake))``; both are
    mixed over the two kinds of real sample with the (1-gamma)/gamma weights.
    """
    fake = gen(noise, cond)
    if group == "discriminator":
        fake = fake.detach()
    d_fake = disc(fake, cond).squeeze(-1)
    d_one, d_boot = disc(next_obs, cond).squeeze(-1), disc(x_boot, cond).squeeze(-1)
    sign = 1.0 if group == "discriminator" else -1.0
    loss = td_mix(F.softplus(sign * (d_fake - d_one)), F.softplus(sign * (d_fake - d_boot)), gamma)
    metrics = {f"loss_{group[0]}": loss.detach()}
    if group == "discriminator":
        r1 = td_mix(grad_penalty(disc, next_obs, cond), grad_penalty(disc, x_boot, cond), gamma)
        r2 = grad_penalty(disc, fake, cond).mean()
        loss = loss + 0.5 * penalty * (r1 + r2)
        metrics.update(r1=r1.detach(), r2=r2.detach())
    return loss, metrics


@register
class GAN(Method):
    name = "gan"
    config_cls = GANConfig
    groups = ("discriminator", "generator")
    group_nets = {"discriminator": ("disc",), "generator": ("gen",)}
    # The R1/R2 penalties differentiate through a gradient (create_graph=True): AOTAutograd, behind
    # torch.compile, has no double backward, so only the target networks are compiled.
    compile_online = False

    def build(self, state_dim: int, cond_dim: int) -> nn.ModuleDict:
        act = nn.LeakyReLU
        gen = ResMLP(state_dim, state_dim, cond_dim, self.net, act=act)
        gen.state_dim = state_dim
        return nn.ModuleDict({"gen": gen, "disc": ResMLP(state_dim, 1, cond_dim, self.net, act=act)})

    def loss(self, group: str, nets, target, batch: Batch, ctx: Context):
        g, s = ctx.generator, batch.next_obs
        with torch.no_grad():
            x_boot = target["gen"](torch.randn(s.shape, generator=g, device=s.device), batch.next_cond)
        noise = torch.randn(s.shape, generator=g, device=s.device)
        penalty = _lerp(self.cfg.penalty_start, self.cfg.penalty_end, ctx.progress)
        return gan_losses(nets["gen"], nets["disc"], batch.cond, s, x_boot, noise, ctx.gamma, penalty, group)

    def sample(self, nets, cond, generator, num_steps=None, noise=None):
        gen = nets["gen"]
        return gen(self.source_noise(noise, cond.shape[0], gen.state_dim, generator, cond.device), cond)

    def optim_hparams(self, group: str, progress: float):
        return {"betas": (0.9, _lerp(self.cfg.beta2_start, self.cfg.beta2_end, progress))}
