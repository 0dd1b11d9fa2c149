"""TD²-CFM (paper eq. 9, Table 4 row 3): the recommended method.

The bootstrap half of the target path is the target model's own marginal path: integrate the target
flow from ``X_0`` to the sample's own ``t`` (10 midpoint steps of ``t/10``) and regress the online
field onto the target field at that point. Lemma 1 makes this the exact TD update of the path, and
Theorem 2 shows it removes TD-CFM's extra "computational" gradient variance.
"""

from __future__ import annotations

import torch

from tdflow.methods.base import Batch, Context, register, td_regression
from tdflow.methods.flow import FlowMethod, field_fn, sample_times
from tdflow.paths.affine import AffinePath
from tdflow.paths.solvers import VelocityFn, midpoint


def td2_cfm_loss(
    v_online: VelocityFn, v_target: VelocityFn, path: AffinePath, next_obs: torch.Tensor,
    t: torch.Tensor, x0_one: torch.Tensor, x0_boot: torch.Tensor, gamma: float, num_steps: int,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """TD²-CFM loss with explicit noise.

    Args:
        v_online: online field conditioned on ``(S, A)``, taking ``2B`` rows (two stacked copies).
        v_target: target field conditioned on ``(S', pi(S'))``, ``B`` rows.
        path: the one-step path ``p_{t|1}``.
        next_obs: ``(B, d)`` ``S'``.
        t: ``(B,)`` flow times. x0_one, x0_boot: ``(B, d)`` source noise of the two terms.
    """
    one = path.sample(x0_one, next_obs, t)
    with torch.no_grad():
        x_boot = midpoint(v_target, x0_boot, 0.0, t, num_steps)
        u_boot = v_target(x_boot, t)
    return td_regression(v_online, one.x_t, t, one.dx_t, x_boot, t, u_boot, gamma)


@register
class TD2CFM(FlowMethod):
    name = "td2-cfm"

    def loss(self, group: str, nets, target, batch: Batch, ctx: Context):
        t = sample_times(batch.obs.shape[0], ctx.generator, batch.obs.device, self.cfg.time_power)
        x0_one, x0_boot = self.noise(batch.next_obs, ctx.generator), self.noise(batch.next_obs, ctx.generator)
        return td2_cfm_loss(
            field_fn(nets["field"], batch.cond, repeat=2), field_fn(target["field"], batch.next_cond),
            self.path, batch.next_obs, t, x0_one, x0_boot, ctx.gamma, self.cfg.train_ode_steps,
        )
