"""TD²-DD (paper eqs. 14/26): the diffusion analogue of TD²-CFM.

The bootstrap term runs the target model's reverse process (DDIM) from ``X_T`` down to a noise level and
regresses the online network's output onto the target's output there (both in the ``prediction``
parametrisation; the regression's minimiser is the mixture's, as for TD²-CFM's velocities).

Where the bootstrap level comes from (§9 item 3, ``DiffusionConfig.bootstrap``):

* ``"level"`` (tdflow's default): the one-step term's level ``tau`` (one of the 1,000 DDPM levels, shared
  by both terms as in Algorithm 1), reached by the target's chain from ``tau = 1`` in ``bootstrap_steps``
  steps of its own (the analogue of TD²-CFM integrating to each sample's own ``t``). Every level the
  network is trained or sampled at then sees both terms of the Bellman mixture.
* ``"grid"`` (the paper's reading): a uniform stop on the ``ddim_steps`` sampling grid ``{1, 0.95, ...,
  0.05}``; the one-step term uses all 1,000 levels, so the levels between grid points, which the
  likelihood ODE visits, only ever see the one-step term.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from tdflow.methods.base import Batch, Context, register, td_regression
from tdflow.methods.diffusion import DiffusionMethod, Sampler, as_eps, prediction_target, raw_fn
from tdflow.paths.solvers import EpsFn


def td2_dd_loss(
    f_online: EpsFn, f_target: EpsFn, sampler: Sampler, next_obs: torch.Tensor,
    tau_one: torch.Tensor, eps_one: torch.Tensor, x_T: torch.Tensor, gamma: float,
    stop: torch.Tensor | None = None, bootstrap_steps: int = 10, prediction: str = "eps",
    weight: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """TD²-DD loss with explicit noise.

    Args:
        f_online: the online net's raw output, bound to ``(S, A)`` repeated twice (``2B`` rows).
        f_target: the target net's raw output at ``(S', pi(S'))``.
        tau_one: ``(B,)`` levels of the one-step term. eps_one: its noise.
        x_T: ``(B, d)`` start of the target's reverse process.
        stop: ``None`` for the ``"level"`` bootstrap (the chain runs to ``tau_one`` in ``bootstrap_steps``
            steps); else ``(B,)`` integer steps in ``[0, sampler.steps)`` of the shared sampling grid at
            which each bootstrap sample stops (the ``"grid"`` bootstrap), its level ``grid[stop]``.
        weight: the per-level loss weight (:func:`tdflow.methods.diffusion.level_weight`; None = 1).
    """
    schedule = sampler.schedule
    eps_target = as_eps(f_target, prediction, schedule)
    with torch.no_grad():
        if stop is None:
            tau_boot = tau_one
            x_hat = sampler(eps_target, x_T, bootstrap_steps, tau_end=tau_boot)
        else:
            grid = schedule.ddim_grid(sampler.steps, next_obs.device, next_obs.dtype, sampler.spacing)
            tau_boot = grid[stop]
            x_hat = sampler(eps_target, x_T, stop_step=stop)
        target_boot = f_target(x_hat, tau_boot)
    x_one = schedule.noise(next_obs, eps_one, tau_one)
    target_one = prediction_target(prediction, schedule, next_obs, eps_one, tau_one)
    return td_regression(f_online, x_one, tau_one, target_one, x_hat, tau_boot, target_boot, gamma, weight)


@register
class TD2DD(DiffusionMethod):
    name = "td2-dd"

    def loss(self, group: str, nets, target, batch: Batch, ctx: Context):
        g, dev, s = ctx.generator, batch.obs.device, batch.next_obs
        tau_one = self.schedule.sample_levels(s.shape[0], g, dev)
        eps_one, x_T = torch.randn(s.shape, generator=g, device=dev), torch.randn(s.shape, generator=g, device=dev)
        stop = None
        if self.cfg.bootstrap == "grid":
            stop = torch.randint(0, self.cfg.ddim_steps, (s.shape[0],), generator=g, device=dev)
        return td2_dd_loss(raw_fn(nets["field"], batch.cond, 2), raw_fn(target["field"], batch.next_cond),
                           self.sampler, s, tau_one, eps_one, x_T, ctx.gamma, stop, self.cfg.bootstrap_steps,
                           self.cfg.prediction, self.weight)
