"""Shared pieces of the denoising-diffusion methods (TD-DD, TD²-DD): DDPM with epsilon-prediction on
the paper's VP schedule, DDIM sampling, and the probability-flow-ODE likelihood (§2.4, §5.3)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from tdflow.methods.base import Method
from tdflow.models.vector_field import VectorField
from tdflow.paths.schedules import VPSchedule
from tdflow.paths.solvers import EpsFn, ddim_sample, ode_log_prob


@dataclass(frozen=True)
class DiffusionConfig:
    """DDPM/DDIM settings (Table 5)."""

    beta_min: float = 0.1
    beta_max: float = 20.0
    num_levels: int = 1000
    """Discretisation of the VP SDE (T)."""
    ddim_steps: int = 20
    """DDIM steps for training targets and for sampling (§9 item 2: 20, as Table 5; eta = 0)."""
    pf_ode_steps: int = 20
    """Midpoint steps for the probability-flow likelihood ODE."""
    clip_x0: float | None = 6.0
    """Clamp DDIM's clean-data prediction to +-clip_x0 training-data standard deviations (None = off)."""

    @property
    def schedule(self) -> VPSchedule:
        return VPSchedule(self.beta_min, self.beta_max, self.num_levels)


def eps_fn(net: VectorField, cond: torch.Tensor, repeat: int = 1) -> EpsFn:
    """Bind the noise-prediction net to a condition (FiLM condition part computed once)."""
    encoded = net.encode(cond)
    if repeat > 1:
        encoded = encoded.repeat(repeat, 1)
    return lambda x, tau: net(x, tau, encoded=encoded)


class DiffusionMethod(Method):
    config_cls = DiffusionConfig
    has_density = True

    def __init__(self, cfg: DiffusionConfig, net):
        super().__init__(cfg, net)
        self.schedule = cfg.schedule

    def build(self, state_dim: int, cond_dim: int) -> nn.ModuleDict:
        return nn.ModuleDict({"field": VectorField(state_dim, cond_dim, self.net)})

    def sample(self, nets, cond, generator, num_steps=None, noise=None):
        net = nets["field"]
        x_T = self.source_noise(noise, cond.shape[0], net.state_dim, generator, cond.device)  # DDIM is deterministic
        return ddim_sample(eps_fn(net, cond), x_T, self.schedule, num_steps or self.cfg.ddim_steps,
                           clip_x0=self.cfg.clip_x0)

    def log_prob(self, nets, x, cond, num_steps, divergence, num_probes, generator):
        """PF-ODE likelihood. Flow time ``s in [0, 1]`` maps to ``tau = 1 - s (1 - tau_min)``, with
        ``tau_min = 1/T`` the smallest trained level (the ODE is singular at ``tau = 0``) and the source
        ``N(0, I)`` at ``tau = 1`` (exact up to ``alpha_bar(1) = 4.3e-5``)."""
        eps = eps_fn(nets["field"], cond)
        sched, tau_min = self.schedule, 1.0 / self.cfg.num_levels

        def v(x_s: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
            tau = 1.0 - s * (1.0 - tau_min)
            return -(1.0 - tau_min) * sched.pf_ode_velocity(x_s, eps(x_s, tau), tau)

        return ode_log_prob(v, x, num_steps or self.cfg.pf_ode_steps, divergence, num_probes, generator)
