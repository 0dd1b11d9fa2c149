"""TD-DD (paper eqs. 13/25): DDPM epsilon-matching where the data ``X_0`` comes from ``T^pi``
applied to the target model: ``S'`` (weight 1 - gamma) or a full 20-step DDIM sample of the target
net at ``(S', pi(S'))`` (weight gamma), re-noised at a random level."""

from __future__ import annotations

import torch

from tdflow.methods.base import Batch, Context, register, td_regression
from tdflow.methods.diffusion import DiffusionMethod, eps_fn
from tdflow.paths.schedules import VPSchedule
from tdflow.paths.solvers import EpsFn, ddim_sample


def td_dd_loss(
    eps_online: EpsFn, eps_target: EpsFn, schedule: VPSchedule, next_obs: torch.Tensor, tau: torch.Tensor,
    eps_one: torch.Tensor, eps_boot: torch.Tensor, x_T: torch.Tensor, gamma: float, ddim_steps: int,
    clip_x0: float | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """TD-DD loss with explicit noise; ``eps_online`` takes ``2B`` rows; ``tau`` ``(B,)`` is shared."""
    with torch.no_grad():
        x0_boot = ddim_sample(eps_target, x_T, schedule, ddim_steps, clip_x0=clip_x0)
    x_one = schedule.noise(next_obs, eps_one, tau)
    x_boot = schedule.noise(x0_boot, eps_boot, tau)
    return td_regression(eps_online, x_one, tau, eps_one, x_boot, tau, eps_boot, gamma)


@register
class TDDD(DiffusionMethod):
    name = "td-dd"

    def loss(self, group: str, nets, target, batch: Batch, ctx: Context):
        g, dev, s = ctx.generator, batch.obs.device, batch.next_obs
        tau = self.schedule.sample_levels(s.shape[0], g, dev)
        eps_one, eps_boot, x_T = (torch.randn(s.shape, generator=g, device=dev) for _ in range(3))
        return td_dd_loss(eps_fn(nets["field"], batch.cond, 2), eps_fn(target["field"], batch.next_cond),
                          self.schedule, s, tau, eps_one, eps_boot, x_T, ctx.gamma, self.cfg.ddim_steps,
                          self.cfg.clip_x0)
