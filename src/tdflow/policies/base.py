"""The policy contract and the baseline policies.

A policy is a batched callable ``obs (N, obs_dim) -> action (N, action_dim)`` with actions in
``[-1, 1]``. numpy in gives numpy out (float32); torch in gives torch out (same device and dtype).
A single observation ``(obs_dim,)`` is accepted and gives a single action ``(action_dim,)``.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from tdflow.errors import TdflowError


@runtime_checkable
class PolicyLike(Protocol):
    """Anything the pipeline accepts as a policy: ``policy(obs) -> action``."""

    def __call__(self, obs: Any) -> Any: ...


class Policy:
    """Base class: converts numpy/torch at the boundary and calls :meth:`act` on a torch batch.

    Subclasses implement ``act(obs: Tensor (N, obs_dim) float32) -> Tensor (N, action_dim)``.
    """

    obs_dim: int | None  # None: any width is accepted (baselines that ignore the observation)
    action_dim: int

    def act(self, obs: torch.Tensor) -> torch.Tensor:  # pragma: no cover - abstract
        raise NotImplementedError

    def _device(self) -> torch.device:
        return torch.device("cpu")

    def __call__(self, obs: Any) -> Any:
        is_torch = isinstance(obs, torch.Tensor)
        if is_torch:
            x = obs.detach()
            out_device, out_dtype = obs.device, (obs.dtype if obs.is_floating_point() else torch.float32)
        else:
            try:
                x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
            except (TypeError, ValueError) as e:
                raise TdflowError(f"policy input: cannot convert obs to a float array ({e})") from None
        shape = tuple(x.shape)
        single = x.ndim == 1
        if single:
            x = x[None]
        if x.ndim != 2 or (self.obs_dim is not None and x.shape[1] != self.obs_dim):
            want = "obs_dim" if self.obs_dim is None else self.obs_dim
            raise TdflowError(f"policy input: expected obs of shape (N, {want}), got {shape}")
        with torch.no_grad():
            a = self.act(x.to(device=self._device(), dtype=torch.float32))
        if single:
            a = a[0]
        if is_torch:
            return a.to(device=out_device, dtype=out_dtype)
        return a.cpu().numpy().astype(np.float32, copy=False)


class RandomPolicy(Policy):
    """Uniform random actions in ``[-1, 1]^action_dim`` (the baseline that collects ExORL's random data).

    Not a function of the observation: two calls on the same obs give different actions. The stream
    is reproducible from ``seed``.
    """

    def __init__(self, action_dim: int, seed: int = 0, obs_dim: int | None = None) -> None:
        self.action_dim = int(action_dim)
        self.obs_dim = None if obs_dim is None else int(obs_dim)
        self._g = torch.Generator().manual_seed(int(seed))

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.rand(obs.shape[0], self.action_dim, generator=self._g) * 2.0 - 1.0


class ZeroPolicy(Policy):
    """Always the zero action (no force): the passive-dynamics baseline."""

    def __init__(self, action_dim: int, obs_dim: int | None = None) -> None:
        self.action_dim = int(action_dim)
        self.obs_dim = None if obs_dim is None else int(obs_dim)

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.zeros(obs.shape[0], self.action_dim)
