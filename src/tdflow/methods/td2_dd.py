"""TD²-DD (paper eqs. 14/26): the diffusion analogue of TD²-CFM.

The bootstrap term runs the target model's reverse process (DDIM) from ``X_T`` down to a randomly
selected noise level and regresses the online noise prediction onto the target's noise prediction
there. §9 item 3: the level is drawn uniformly from the DDIM sub-grid ``{1, 0.95, ..., 0.05}`` (the
only levels the 20-step reverse process visits); the one-step term uses all 1,000 DDPM levels.
"""

from __future__ import annotations

import torch

from tdflow.methods.base import Batch, Context, register, td_regression
from tdflow.methods.diffusion import DiffusionMethod, eps_fn
from tdflow.paths.schedules import VPSchedule
from tdflow.paths.solvers import EpsFn, ddim_sample


def td2_dd_loss(
    eps_online: EpsFn, eps_target: EpsFn, schedule: VPSchedule, next_obs: torch.Tensor,
    tau_one: torch.Tensor, eps_one: torch.Tensor, x_T: torch.Tensor, stop: torch.Tensor,
    gamma: float, ddim_steps: int, clip_x0: float | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """TD²-DD loss with explicit noise.

    Args:
        tau_one: ``(B,)`` levels of the one-step DDPM term. eps_one: its noise.
        x_T: ``(B, d)`` start of the target reverse process. stop: ``(B,)`` integer DDIM step at which
            each bootstrap sample stops, in ``[0, ddim_steps)``; its level is ``grid[stop]``.
    """
    grid = schedule.ddim_grid(ddim_steps, next_obs.device, next_obs.dtype)
    tau_boot = grid[stop]
    with torch.no_grad():
        x_hat = ddim_sample(eps_target, x_T, schedule, ddim_steps, stop_step=stop, clip_x0=clip_x0)
        target_eps = eps_target(x_hat, tau_boot)
    x_one = schedule.noise(next_obs, eps_one, tau_one)
    return td_regression(eps_online, x_one, tau_one, eps_one, x_hat, tau_boot, target_eps, gamma)


@register
class TD2DD(DiffusionMethod):
    name = "td2-dd"

    def loss(self, group: str, nets, target, batch: Batch, ctx: Context):
        g, dev, s = ctx.generator, batch.obs.device, batch.next_obs
        tau_one = self.schedule.sample_levels(s.shape[0], g, dev)
        eps_one, x_T = torch.randn(s.shape, generator=g, device=dev), torch.randn(s.shape, generator=g, device=dev)
        stop = torch.randint(0, self.cfg.ddim_steps, (s.shape[0],), generator=g, device=dev)
        return td2_dd_loss(eps_fn(nets["field"], batch.cond, 2), eps_fn(target["field"], batch.next_cond),
                           self.schedule, s, tau_one, eps_one, x_T, stop, ctx.gamma, self.cfg.ddim_steps,
                           self.cfg.clip_x0)
