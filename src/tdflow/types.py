"""Data contracts shared across the pipeline."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from tdflow.errors import TdflowError


def _as_tensor(x: Any, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach()
    else:
        try:
            arr = np.asarray(x)
        except Exception as e:  # noqa: BLE001 - turned into a one-line error
            raise TdflowError(f"Transitions.{name}: cannot convert to an array ({type(e).__name__})") from None
        if arr.dtype.kind not in "biuf":
            raise TdflowError(f"Transitions.{name}: expected a real numeric array, got dtype {arr.dtype}")
        t = torch.as_tensor(arr)
    if t.is_complex():
        raise TdflowError(f"Transitions.{name}: expected a real numeric array, got dtype {t.dtype}")
    if t.ndim != 2:
        raise TdflowError(f"Transitions.{name}: expected a 2-D array (N, dim), got shape {tuple(t.shape)}")
    if t.shape[1] == 0:
        raise TdflowError(f"Transitions.{name}: has 0 columns (shape {tuple(t.shape)}); each row needs >= 1 value")
    if not torch.is_floating_point(t):
        t = t.to(torch.float32)
    t = t.to(torch.float32)
    if not torch.isfinite(t).all():
        bad = int((~torch.isfinite(t)).any(dim=1).nonzero()[0, 0])
        raise TdflowError(f"Transitions.{name}: contains NaN or inf (first at row {bad})")
    return t


@dataclass(frozen=True)
class Transitions:
    """Off-policy one-step transitions ``(s, a, s')`` that every GHM is trained on.

    Args:
        obs: states ``s``, shape ``(N, ds)``.
        action: actions ``a``, shape ``(N, da)``.
        next_obs: next states ``s'``, shape ``(N, ds)``.

    numpy arrays or torch tensors are accepted; they are stored as float32 CPU tensors.
    """

    obs: torch.Tensor
    action: torch.Tensor
    next_obs: torch.Tensor

    def __post_init__(self) -> None:
        obs = _as_tensor(self.obs, "obs")
        action = _as_tensor(self.action, "action")
        next_obs = _as_tensor(self.next_obs, "next_obs")
        n = obs.shape[0]
        for name, t in (("action", action), ("next_obs", next_obs)):
            if t.shape[0] != n:
                raise TdflowError(f"Transitions.{name}: has {t.shape[0]} rows but obs has {n}")
        if next_obs.shape[1] != obs.shape[1]:
            raise TdflowError(
                f"Transitions.next_obs: dim {next_obs.shape[1]} differs from obs dim {obs.shape[1]}"
            )
        if n == 0:
            raise TdflowError("Transitions: no rows")
        object.__setattr__(self, "obs", obs)
        object.__setattr__(self, "action", action)
        object.__setattr__(self, "next_obs", next_obs)

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @property
    def state_dim(self) -> int:
        return int(self.obs.shape[1])

    @property
    def action_dim(self) -> int:
        return int(self.action.shape[1])
