"""Shared pieces of the flow-matching methods (TD-CFM, TD-CFM(C), TD²-CFM, MC-CFM)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from tdflow.configbase import ranged
from tdflow.methods.base import Method
from tdflow.models.vector_field import VectorField
from tdflow.paths.affine import get_path
from tdflow.paths.solvers import VelocityFn, midpoint, ode_log_prob


@dataclass(frozen=True)
class FlowConfig:
    """Flow-matching settings (Table 5); the ranges are checked when ``tdflow.train`` starts (``validation``)."""

    path: str = "linear"
    """Probability path: ``"linear"`` (conditional OT, sigma_min = 0) or ``"cosine"`` (curved ablation)."""
    train_ode_steps: int = ranged(10)
    """Midpoint steps for the bootstrap integration during training (dt = 0.1)."""
    eval_ode_steps: int = ranged(10)
    """Midpoint steps for sampling and for the likelihood ODE (dt = 0.1)."""
    time_power: float = ranged(1.0, lo=0.0, lo_open=True)
    """Training flow times ``t = u ** (1 / time_power)``, ``u ~ U[0, 1)``: density ``p t^(p-1)``. 1 is the
    paper's uniform times; ``p > 1`` weights the regression towards ``t -> 1``, where a thin target's field
    is steep. Any positive density keeps the minimiser (the marginal field at every t)."""


def field_fn(net: VectorField, cond: torch.Tensor, repeat: int = 1) -> VelocityFn:
    """Bind ``net`` to a condition ``(B, cond_dim)``; the FiLM condition part is computed once.

    With ``repeat = k`` the returned function takes ``k * B`` rows: ``k`` stacked copies of the batch
    sharing the ``B`` conditions (used to run the one-step and bootstrap terms in one forward pass).
    """
    encoded = net.encode(cond)
    if repeat > 1:
        encoded = encoded.repeat(repeat, 1)
    return lambda x, t: net(x, t, encoded=encoded)


def sample_times(batch: int, generator: torch.Generator | None, device: torch.device,
                 power: float = 1.0) -> torch.Tensor:
    """Flow times ``(B,)``, one per sample, shared by the one-step and bootstrap terms: ``t ~ U[0, 1)``, or
    with ``power = p`` the density ``p t^(p-1)`` on [0, 1) (``t = u^(1/p)``)."""
    u = torch.rand(batch, generator=generator, device=device)
    return u if power == 1.0 else u.pow(1.0 / power)


class FlowMethod(Method):
    """Vector-field networks, ODE sampling and exact-divergence likelihood."""

    config_cls = FlowConfig
    has_density = True

    def __init__(self, cfg: FlowConfig, net):
        super().__init__(cfg, net)
        self.path = get_path(cfg.path)

    def build(self, state_dim: int, cond_dim: int) -> nn.ModuleDict:
        return nn.ModuleDict({"field": VectorField(state_dim, cond_dim, self.net)})

    def sample(self, nets, cond, generator, num_steps=None, noise=None):
        net = nets["field"]
        x_0 = self.source_noise(noise, cond.shape[0], net.state_dim, generator, cond.device)
        return midpoint(field_fn(net, cond), x_0, 0.0, 1.0, num_steps or self.cfg.eval_ode_steps)

    def log_prob(self, nets, x, cond, num_steps, divergence, num_probes, generator):
        v = field_fn(nets["field"], cond)
        return ode_log_prob(v, x, num_steps or self.cfg.eval_ode_steps, divergence, num_probes, generator)

    def noise(self, like: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        return torch.randn(like.shape, generator=generator, device=like.device, dtype=like.dtype)
