"""MC-CFM (paper eq. 6): plain conditional flow matching on Monte-Carlo samples of the successor
measure. The non-TD reference: it needs on-policy trajectories, and its path is the fixed point that
the TD methods converge to (Corollary 1).

Data convention: for this method ``Transitions.next_obs`` holds a sample ``X ~ m^pi(.|s, a)`` (the
state ``t ~ Geometric(1 - gamma)`` steps ahead on an on-policy trajectory), not the next state.
``geometric_future_pairs`` builds such pairs from trajectories.
"""

from __future__ import annotations

import numpy as np
import torch

from tdflow.methods.base import Batch, Context, register, sq_norm
from tdflow.methods.flow import FlowMethod, field_fn, sample_times
from tdflow.paths.affine import AffinePath
from tdflow.paths.solvers import VelocityFn


def mc_cfm_loss(v_online: VelocityFn, path: AffinePath, x_1: torch.Tensor, t: torch.Tensor,
                x_0: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``mean || v(x_t | S, A) - u_{t|1}(x_t | X_1) ||^2`` with ``X_1 ~ m^pi(.|S, A)``, all ``(B, d)``."""
    ps = path.sample(x_0, x_1, t)
    loss = sq_norm(v_online(ps.x_t, t) - ps.dx_t).mean()
    return loss, {"loss_one": loss.detach()}


@register
class MCCFM(FlowMethod):
    name = "mc-cfm"
    trains_on_futures = True

    def loss(self, group: str, nets, target, batch: Batch, ctx: Context):
        t = sample_times(batch.obs.shape[0], ctx.generator, batch.obs.device, self.cfg.time_power)
        x_0 = self.noise(batch.next_obs, ctx.generator)
        return mc_cfm_loss(field_fn(nets["field"], batch.cond), self.path, batch.next_obs, t, x_0)


def geometric_future_pairs(
    states: np.ndarray, actions: np.ndarray, gamma: float, rng: np.random.Generator,
    futures_per_state: int = 1,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Monte-Carlo successor-measure pairs from on-policy trajectories.

    Args:
        states: ``(E, T + 1, d)`` states of ``E`` trajectories. actions: ``(E, T, da)``.
        gamma: discount. futures_per_state: samples drawn per ``(s, a)``.

    Returns:
        ``(obs, action, future)`` with ``future = S_{k+j}``, ``j ~ Geometric(1 - gamma)`` on ``{1, 2, ...}``
        truncated to the trajectory (re-drawn from the truncated distribution, so no mass is lost).
    """
    e, tp1, _ = states.shape
    horizon = tp1 - 1
    ep = np.repeat(np.arange(e), horizon * futures_per_state)
    k = np.tile(np.repeat(np.arange(horizon), futures_per_state), e)
    room = horizon - k  # offsets 1..room are available
    # Inverse-CDF sampling of a geometric truncated to {1..room}: P(j) ∝ (1-g) g^(j-1).
    u = rng.random(k.shape)
    j = np.floor(np.log1p(-u * (1.0 - gamma**room)) / np.log(gamma)).astype(np.int64) + 1
    j = np.clip(j, 1, room)
    return states[ep, k], actions[ep, k], states[ep, k + j]
