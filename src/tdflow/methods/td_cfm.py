"""TD-CFM (paper eq. 7, Table 4 row 1) and TD-CFM(C) (eq. 8, row 2).

Both draw a full bootstrap sample ``X_1 = psi_1(X_0 | S', pi(S'))`` from the target flow (10 midpoint
steps) and regress onto the conditional velocity of a path ending at ``X_1``. TD-CFM starts that path
from fresh noise, so paths cross (Fig. 1); the coupled variant reuses the ``X_0`` that produced
``X_1``, which aligns the path with the target ODE trajectory (Theorem 3).
"""

from __future__ import annotations

import torch

from tdflow.methods.base import Batch, Context, register, td_regression
from tdflow.methods.flow import FlowMethod, field_fn, sample_times
from tdflow.paths.affine import AffinePath
from tdflow.paths.solvers import VelocityFn, midpoint


def td_cfm_loss(
    v_online: VelocityFn, v_target: VelocityFn, path: AffinePath, next_obs: torch.Tensor,
    t: torch.Tensor, x0_one: torch.Tensor, x0_boot: torch.Tensor, x0_path: torch.Tensor,
    gamma: float, num_steps: int,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """TD-CFM loss with explicit noise (``x0_path is x0_boot`` gives TD-CFM(C)).

    Args:
        v_online: online field on ``(S, A)``, ``2B`` rows. v_target: target field on ``(S', pi(S'))``.
        next_obs: ``(B, d)``. t: ``(B,)``.
        x0_one: noise of the one-step path. x0_boot: noise integrated to ``X_1`` by the target flow.
        x0_path: noise at the start of the bootstrap regression path.
    """
    one = path.sample(x0_one, next_obs, t)
    with torch.no_grad():
        x_1 = midpoint(v_target, x0_boot, 0.0, 1.0, num_steps)
    boot = path.sample(x0_path, x_1, t)
    return td_regression(v_online, one.x_t, t, one.dx_t, boot.x_t, t, boot.dx_t, gamma)


@register
class TDCFM(FlowMethod):
    name = "td-cfm"
    coupled = False

    def loss(self, group: str, nets, target, batch: Batch, ctx: Context):
        t = sample_times(batch.obs.shape[0], ctx.generator, batch.obs.device, self.cfg.time_power)
        x0_one = self.noise(batch.next_obs, ctx.generator)
        x0_boot = self.noise(batch.next_obs, ctx.generator)
        x0_path = x0_boot if self.coupled else self.noise(batch.next_obs, ctx.generator)
        return td_cfm_loss(
            field_fn(nets["field"], batch.cond, repeat=2), field_fn(target["field"], batch.next_cond),
            self.path, batch.next_obs, t, x0_one, x0_boot, x0_path, ctx.gamma, self.cfg.train_ode_steps,
        )


@register
class TDCFMCoupled(TDCFM):
    name = "td-cfm-c"
    coupled = True
