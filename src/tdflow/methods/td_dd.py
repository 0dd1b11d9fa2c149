"""TD-DD (paper eqs. 13/25): denoising regression where the data ``X_0`` comes from ``T^pi`` applied to
the target model: ``S'`` (weight 1 - gamma) or a full DDIM sample of the target net at ``(S', pi(S'))``
(weight gamma), re-noised at a random level. The network's output is in the ``prediction``
parametrisation (``tdflow.methods.diffusion``)."""

from __future__ import annotations

from collections.abc import Callable

import torch

from tdflow.methods.base import Batch, Context, register, td_regression
from tdflow.methods.diffusion import DiffusionMethod, Sampler, prediction_target, raw_fn
from tdflow.paths.solvers import EpsFn


def td_dd_loss(
    f_online: EpsFn, eps_target: EpsFn, sampler: Sampler, next_obs: torch.Tensor, tau: torch.Tensor,
    eps_one: torch.Tensor, eps_boot: torch.Tensor, x_T: torch.Tensor, gamma: float, prediction: str = "eps",
    weight: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """TD-DD loss with explicit noise.

    Args:
        f_online: the online net's raw output, bound to ``(S, A)`` repeated twice (``2B`` rows).
        eps_target: the target net's noise prediction at ``(S', pi(S'))``.
        tau: ``(B,)`` levels shared by both terms. eps_one, eps_boot: ``(B, d)`` their noise.
        x_T: ``(B, d)`` start of the target's DDIM sample.
        weight: the per-level loss weight (:func:`tdflow.methods.diffusion.level_weight`; None = 1).
    """
    schedule = sampler.schedule
    with torch.no_grad():
        x0_boot = sampler(eps_target, x_T)
    x_one = schedule.noise(next_obs, eps_one, tau)
    x_boot = schedule.noise(x0_boot, eps_boot, tau)
    return td_regression(f_online, x_one, tau, prediction_target(prediction, schedule, next_obs, eps_one, tau),
                         x_boot, tau, prediction_target(prediction, schedule, x0_boot, eps_boot, tau), gamma, weight)


@register
class TDDD(DiffusionMethod):
    name = "td-dd"

    def loss(self, group: str, nets, target, batch: Batch, ctx: Context):
        g, dev, s = ctx.generator, batch.obs.device, batch.next_obs
        tau = self.schedule.sample_levels(s.shape[0], g, dev)
        eps_one, eps_boot, x_T = (torch.randn(s.shape, generator=g, device=dev) for _ in range(3))
        return td_dd_loss(raw_fn(nets["field"], batch.cond, 2), self.eps(target["field"], batch.next_cond),
                          self.sampler, s, tau, eps_one, eps_boot, x_T, ctx.gamma, self.cfg.prediction,
                          self.weight)
