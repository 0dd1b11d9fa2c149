"""Variance-preserving diffusion schedules (paper §2.4, Table 5) and the grids their samplers walk.

Diffusion time ``tau`` runs the other way from flow time: data at ``tau = 0``, noise at ``tau = 1``, and
``x_tau = sqrt(alpha_bar) x_0 + sqrt(1 - alpha_bar) eps``.

* ``kind="linear"`` (the paper's): ``beta(tau) = beta_min + tau (beta_max - beta_min)``, so
  ``alpha_bar(tau) = exp(-(beta_min tau + (beta_max - beta_min) tau^2 / 2))``.
* ``kind="cosine"`` (Nichol & Dhariwal 2021): ``alpha_bar = f(c tau) / f(0)`` with
  ``f(u) = cos^2(pi/2 (u + s) / (1 + s))``, ``s = 0.008``; ``c < 1`` is set so that ``alpha_bar(1)``
  equals the linear schedule's (4.3e-5), so the two start from the same signal-to-noise ratio.

Training draws one of the ``T = 1000`` discrete levels ``tau_i = i / T``; the probability-flow ODE uses
the same continuous form, so the two stay consistent. The sampling grids:

* ``spacing="uniform"`` (the paper's DDIM sub-grid): ``n + 1`` levels evenly spaced in ``tau`` on the
  discrete grid, from 1 to 0.
* ``spacing="log-snr"``: one step from ``tau = 1`` to ``lambda = -6`` (:data:`LOG_SNR_FLOOR`), ``n - 2``
  steps evenly spaced in the log signal-to-noise ratio ``lambda = log(alpha_bar / (1 - alpha_bar))`` down
  to the smallest trained level ``tau = 1/T``, then a last step to ``tau = 0`` (the clean-data prediction
  there). With the uniform grid
  the last step jumps from ``tau = 0.05`` (noise std 0.17) to clean data, which collapses every
  distribution narrower than that onto its posterior mean (``docs/methods.md``, "Diffusion").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from tdflow.errors import TdflowError

SCHEDULES = ("linear", "cosine")
LOG_SNR_FLOOR = -6.0
"""Where the log-SNR grid's even steps begin. GHM states are standardised (std 1 per dimension), so below
``lambda = -6`` (noise 20 times the data's std) the clean-data prediction is the data mean and one DDIM step
from ``tau = 1`` covers that range; evenly spaced steps there would be wasted."""
SPACINGS = ("uniform", "log-snr")
_COSINE_S = 0.008


@dataclass(frozen=True)
class VPSchedule:
    """A VP schedule. ``beta_min=0.1``, ``beta_max=20``, ``num_steps=1000``, ``kind="linear"`` are the
    paper's values; ``beta_min``/``beta_max`` also set the cosine schedule's end point."""

    beta_min: float = 0.1
    beta_max: float = 20.0
    num_steps: int = 1000
    kind: str = "linear"

    def __post_init__(self) -> None:
        if self.kind not in SCHEDULES:
            raise TdflowError(f"schedule must be one of {', '.join(SCHEDULES)}, got {self.kind!r}")

    # ------------------------------------------------------------------ closed forms
    def _linear_neg_log_ab(self, tau: torch.Tensor) -> torch.Tensor:
        return self.beta_min * tau + 0.5 * (self.beta_max - self.beta_min) * tau**2

    @property
    def _cosine_scale(self) -> float:
        """``c`` with ``f(c) / f(0)`` equal to the linear schedule's ``alpha_bar(1)``."""
        ab_end = math.exp(-(self.beta_min + 0.5 * (self.beta_max - self.beta_min)))
        f0 = math.cos(0.5 * math.pi * _COSINE_S / (1 + _COSINE_S)) ** 2
        return (2 / math.pi) * (1 + _COSINE_S) * math.acos(math.sqrt(ab_end * f0)) - _COSINE_S

    def _cosine_angle(self, tau: torch.Tensor) -> torch.Tensor:
        return 0.5 * math.pi * (self._cosine_scale * tau + _COSINE_S) / (1 + _COSINE_S)

    def alpha_bar(self, tau: torch.Tensor) -> torch.Tensor:
        """Signal fraction ``alpha_bar(tau)``, shape of ``tau``."""
        if self.kind == "linear":
            return torch.exp(-self._linear_neg_log_ab(tau))
        f0 = math.cos(0.5 * math.pi * _COSINE_S / (1 + _COSINE_S)) ** 2
        return torch.cos(self._cosine_angle(tau)) ** 2 / f0

    def beta(self, tau: torch.Tensor) -> torch.Tensor:
        """Instantaneous noise rate ``beta(tau) = -d log alpha_bar / d tau``, shape of ``tau``."""
        if self.kind == "linear":
            return self.beta_min + tau * (self.beta_max - self.beta_min)
        return self._cosine_scale * math.pi / (1 + _COSINE_S) * torch.tan(self._cosine_angle(tau))

    def log_snr(self, tau: torch.Tensor) -> torch.Tensor:
        """``lambda(tau) = log(alpha_bar / (1 - alpha_bar))``, decreasing in ``tau``."""
        if self.kind == "linear":  # ab = exp(-c): log(ab / (1 - ab)) = -log(expm1(c)), stable near c = 0
            return -torch.log(torch.expm1(self._linear_neg_log_ab(tau)))
        ab = self.alpha_bar(tau)
        return torch.log(ab) - torch.log1p(-ab)

    def tau_of_log_snr(self, lam: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`log_snr` on ``(0, 1]``."""
        ab = torch.sigmoid(lam)
        if self.kind == "linear":  # solve beta_min tau + (beta_max - beta_min) tau^2 / 2 = -log ab
            c = torch.nn.functional.softplus(-lam)  # -log sigmoid(lam)
            a, b = 0.5 * (self.beta_max - self.beta_min), self.beta_min
            return 2 * c / (b + torch.sqrt(b * b + 4 * a * c))  # the stable root
        f0 = math.cos(0.5 * math.pi * _COSINE_S / (1 + _COSINE_S)) ** 2
        u = (2 / math.pi) * (1 + _COSINE_S) * torch.acos(torch.sqrt(ab * f0).clamp(max=1.0)) - _COSINE_S
        return u / self._cosine_scale

    # ------------------------------------------------------------------ levels and grids
    def sample_levels(self, batch: int, generator: torch.Generator | None, device: torch.device) -> torch.Tensor:
        """Uniform discrete levels ``tau_i = i / T``, ``i ~ U{1..T}``; shape ``(batch,)``."""
        i = torch.randint(1, self.num_steps + 1, (batch,), generator=generator, device=device)
        return i.to(torch.float32) / self.num_steps

    def ddim_grid(self, num_steps: int, device: torch.device, dtype: torch.dtype = torch.float32,
                  spacing: str = "uniform") -> torch.Tensor:
        """``num_steps + 1`` levels from ``tau = 1`` down to ``0`` (see the module docstring)."""
        if spacing == "uniform":
            idx = torch.linspace(self.num_steps, 0, num_steps + 1, device=device, dtype=torch.float64).round()
            return (idx / self.num_steps).to(dtype)
        if spacing == "log-snr":
            if num_steps < 2:
                raise TdflowError(f"log-snr spacing needs at least 2 sampling steps, got {num_steps}")
            ends = torch.tensor([1.0, 1.0 / self.num_steps], dtype=torch.float64, device=device)
            lam_hi, lam_lo = (float(v) for v in self.log_snr(ends))
            floor = max(lam_hi, LOG_SNR_FLOOR)
            if floor > lam_hi and num_steps >= 3:  # one step from pure noise to the floor, the rest evenly
                lams = torch.cat([torch.tensor([lam_hi], dtype=torch.float64, device=device),
                                  torch.linspace(floor, lam_lo, num_steps - 1, dtype=torch.float64, device=device)])
            else:
                lams = torch.linspace(lam_hi, lam_lo, num_steps, dtype=torch.float64, device=device)
            taus = self.tau_of_log_snr(lams)
            taus[0], taus[-1] = 1.0, 1.0 / self.num_steps  # exact ends despite round-off
            return torch.cat([taus, taus.new_zeros(1)]).to(dtype)
        raise TdflowError(f"spacing must be one of {', '.join(SPACINGS)}, got {spacing!r}")

    def partial_grid(self, tau_end: torch.Tensor, num_steps: int, spacing: str = "uniform") -> torch.Tensor:
        """Per-sample grids from ``tau = 1`` down to ``tau_end`` ``(B,)`` in ``num_steps`` steps:
        ``(num_steps + 1, B)``, evenly spaced in ``tau`` or in the log-SNR."""
        if spacing not in SPACINGS:
            raise TdflowError(f"spacing must be one of {', '.join(SPACINGS)}, got {spacing!r}")
        frac = torch.linspace(0, 1, num_steps + 1, device=tau_end.device, dtype=torch.float64)[:, None]
        end = tau_end.to(torch.float64)[None]
        if spacing == "uniform":
            grid = 1.0 + frac * (end - 1.0)
        else:
            lam0 = self.log_snr(torch.ones((), dtype=torch.float64, device=tau_end.device))
            grid = self.tau_of_log_snr(lam0 + frac * (self.log_snr(end) - lam0))
            grid = torch.where(end == 1.0, torch.ones_like(grid), grid.clamp(max=1.0))  # exact despite round-off
            grid[0], grid[-1] = 1.0, end[0]
        return grid.to(tau_end.dtype)

    def noise(self, x_0: torch.Tensor, eps: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Forward marginal sample at levels ``tau`` ``(B,)`` for data ``x_0`` and noise ``eps`` ``(B, d)``."""
        ab = self.alpha_bar(tau).unsqueeze(-1)
        return ab.sqrt() * x_0 + (1.0 - ab).sqrt() * eps

    def pf_ode_velocity(self, x: torch.Tensor, eps_hat: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Probability-flow ODE drift ``dx/dtau = -beta(tau)/2 (x - eps_hat / sqrt(1 - alpha_bar))`` (§2.4)."""
        tt = tau.unsqueeze(-1)
        return -0.5 * self.beta(tt) * (x - eps_hat / (1.0 - self.alpha_bar(tt)).sqrt())
