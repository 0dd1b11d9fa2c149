"""Affine Gaussian probability paths ``x_t = alpha_t x_1 + beta_t x_0`` (paper §2.2).

A path only knows ``(x_0, x_1, t)``; nothing here knows about RL. Time runs from noise (t=0,
``x_0 ~ N(0, I)``) to data (t=1), as in flow matching.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from tdflow.errors import TdflowError


@dataclass(frozen=True)
class PathSample:
    """A point on a conditional path and its velocity.

    Attributes:
        x_t: ``(B, d)`` the interpolant ``alpha_t x_1 + beta_t x_0``.
        dx_t: ``(B, d)`` its time derivative ``alpha'_t x_1 + beta'_t x_0``, the endpoint-conditioned
            velocity ``u_{t|0,1}``; for these Gaussian paths it equals ``u_{t|1}(x_t | x_1)`` too.
        t: ``(B,)`` times.
    """

    x_t: torch.Tensor
    dx_t: torch.Tensor
    t: torch.Tensor


class AffinePath:
    """Base class: subclasses define ``alpha``, ``beta`` and their derivatives, all of shape ``(B,)``."""

    name = "affine"

    def alpha(self, t: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def beta(self, t: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def d_alpha(self, t: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def d_beta(self, t: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def sample(self, x_0: torch.Tensor, x_1: torch.Tensor, t: torch.Tensor) -> PathSample:
        """Interpolate ``x_0, x_1`` of shape ``(B, d)`` at times ``t`` of shape ``(B,)``."""
        tt = t.unsqueeze(-1)
        x_t = self.alpha(tt) * x_1 + self.beta(tt) * x_0
        dx_t = self.d_alpha(tt) * x_1 + self.d_beta(tt) * x_0
        return PathSample(x_t=x_t, dx_t=dx_t, t=t)

    def velocity_given_x1(self, x_t: torch.Tensor, x_1: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Conditional velocity ``u_{t|1}(x_t | x_1) = (a' - a b'/b) x_1 + (b'/b) x_t`` (paper §2.2).

        Undefined at ``t = 1`` where ``beta = 0``; callers sample ``t`` in ``[0, 1)``.
        """
        tt = t.unsqueeze(-1)
        a, b, da, db = self.alpha(tt), self.beta(tt), self.d_alpha(tt), self.d_beta(tt)
        return (da - a * db / b) * x_1 + (db / b) * x_t


class CondOTPath(AffinePath):
    """Linear conditional-OT path with sigma_min = 0: ``alpha_t = t``, ``beta_t = 1 - t`` (§9 item 1)."""

    name = "linear"

    def alpha(self, t: torch.Tensor) -> torch.Tensor:
        return t

    def beta(self, t: torch.Tensor) -> torch.Tensor:
        return 1.0 - t

    def d_alpha(self, t: torch.Tensor) -> torch.Tensor:
        return torch.ones_like(t)

    def d_beta(self, t: torch.Tensor) -> torch.Tensor:
        return -torch.ones_like(t)


class CosinePath(AffinePath):
    """Curved variance-preserving path ``alpha_t = sin(pi t / 2)``, ``beta_t = cos(pi t / 2)`` (Tables 2, 12)."""

    name = "cosine"

    def alpha(self, t: torch.Tensor) -> torch.Tensor:
        return torch.sin(0.5 * math.pi * t)

    def beta(self, t: torch.Tensor) -> torch.Tensor:
        return torch.cos(0.5 * math.pi * t)

    def d_alpha(self, t: torch.Tensor) -> torch.Tensor:
        return 0.5 * math.pi * torch.cos(0.5 * math.pi * t)

    def d_beta(self, t: torch.Tensor) -> torch.Tensor:
        return -0.5 * math.pi * torch.sin(0.5 * math.pi * t)


PATHS: dict[str, type[AffinePath]] = {"linear": CondOTPath, "cosine": CosinePath}


def get_path(name: str) -> AffinePath:
    """Look a path up by name (``"linear"`` or ``"cosine"``)."""
    if name not in PATHS:
        raise TdflowError(f"unknown path {name!r}; choose from {sorted(PATHS)}")
    return PATHS[name]()
