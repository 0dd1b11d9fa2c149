"""The DDPM variance-preserving schedule (paper §2.4, Table 5).

Diffusion time ``tau`` runs the other way from flow time: data at ``tau = 0``, noise at ``tau = 1``.
The linear VP schedule ``beta(tau) = beta_min + tau (beta_max - beta_min)`` gives the closed form
``alpha_bar(tau) = exp(-(beta_min tau + (beta_max - beta_min) tau^2 / 2))``. Training draws one of the
``T = 1000`` discrete levels ``tau_i = i / T``; the probability-flow ODE uses the same continuous form,
so the two stay consistent.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class VPSchedule:
    """Linear VP schedule. ``beta_min=0.1``, ``beta_max=20``, ``num_steps=1000`` are the paper's values."""

    beta_min: float = 0.1
    beta_max: float = 20.0
    num_steps: int = 1000

    def beta(self, tau: torch.Tensor) -> torch.Tensor:
        """Instantaneous noise rate ``beta(tau)``, shape of ``tau``."""
        return self.beta_min + tau * (self.beta_max - self.beta_min)

    def alpha_bar(self, tau: torch.Tensor) -> torch.Tensor:
        """Signal fraction ``alpha_bar(tau)``; ``x_tau = sqrt(alpha_bar) x_0 + sqrt(1 - alpha_bar) eps``."""
        return torch.exp(-(self.beta_min * tau + 0.5 * (self.beta_max - self.beta_min) * tau**2))

    def sample_levels(self, batch: int, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
        """Uniform discrete levels ``tau_i = i / T``, ``i ~ U{1..T}``; shape ``(batch,)``."""
        i = torch.randint(1, self.num_steps + 1, (batch,), generator=generator, device=device)
        return i.to(torch.float32) / self.num_steps

    def ddim_grid(self, num_steps: int, device: torch.device, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """``num_steps + 1`` levels from ``tau = 1`` down to ``0`` on the discrete grid (DDIM sub-grid)."""
        idx = torch.linspace(self.num_steps, 0, num_steps + 1, device=device, dtype=torch.float64).round().to(dtype)
        return idx / self.num_steps

    def noise(self, x_0: torch.Tensor, eps: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Forward marginal sample at levels ``tau`` ``(B,)`` for data ``x_0`` and noise ``eps`` ``(B, d)``."""
        ab = self.alpha_bar(tau).unsqueeze(-1)
        return ab.sqrt() * x_0 + (1.0 - ab).sqrt() * eps

    def pf_ode_velocity(self, x: torch.Tensor, eps_hat: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Probability-flow ODE drift ``dx/dtau = -beta(tau)/2 (x - eps_hat / sqrt(1 - alpha_bar))`` (§2.4)."""
        tt = tau.unsqueeze(-1)
        return -0.5 * self.beta(tt) * (x - eps_hat / (1.0 - self.alpha_bar(tt)).sqrt())
