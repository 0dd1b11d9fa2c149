"""What every GHM method shares: the batch, the context, the method interface and the registry.

A method is a small class with no training loop. It builds its networks, returns one loss per
parameter group (the Trainer steps one optimiser per group, in ``groups`` order, and never branches on
the method), samples from the learned successor measure and, if it has one, evaluates its density.
All tensors a method sees are in the GHM's *normalised* state space (see ``tdflow.api``).

The TD-specific logic of each method is a *pure* loss function with explicit noise inputs, so the unit
tests can hand-compute it; ``Method.loss`` only draws the noise and calls it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
from torch import nn

from tdflow.errors import TdflowError
from tdflow.models.vector_field import NetConfig


@dataclass(frozen=True)
class Batch:
    """A mini-batch of transitions, states already normalised.

    Attributes:
        obs: ``(B, ds)`` states ``S``.
        action: ``(B, da)`` dataset actions ``A`` (the online model's conditioning action).
        next_obs: ``(B, ds)`` next states ``S'``.
        next_action: ``(B, da)`` ``A' = pi(S')`` from the evaluated policy.
        z: ``(B, dz)`` policy embeddings for policy-conditioned GHMs, else ``None``.
    """

    obs: torch.Tensor
    action: torch.Tensor
    next_obs: torch.Tensor
    next_action: torch.Tensor
    z: torch.Tensor | None = None

    @property
    def cond(self) -> torch.Tensor:
        """Online conditioning ``(S, A[, z])``: ``(B, cond_dim)``."""
        return make_cond(self.obs, self.action, self.z)

    @property
    def next_cond(self) -> torch.Tensor:
        """Bootstrap conditioning ``(S', pi(S')[, z])``: ``(B, cond_dim)``."""
        return make_cond(self.next_obs, self.next_action, self.z)


def make_cond(obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
    """Concatenate the conditioning inputs ``(s, a[, z])`` along the last dim."""
    parts = [obs, action] if z is None else [obs, action, z]
    return torch.cat(parts, dim=-1)


@dataclass(frozen=True)
class Context:
    """Per-step information a loss may use. ``progress`` = step / total steps, in [0, 1]."""

    gamma: float
    step: int
    progress: float
    generator: torch.Generator | None


def sq_norm(x: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean norm over the last dim: ``(B, d) -> (B,)``."""
    return (x * x).sum(-1)


def td_mix(loss_one_step: torch.Tensor, loss_bootstrap: torch.Tensor, gamma: float) -> torch.Tensor:
    """Algorithm 1, line 12: ``mean_k [(1 - gamma) l_k^one + gamma l_k^boot]``.

    A deterministic weighting of the two terms on every sample (lower variance than Bernoulli mixing,
    equal in expectation; §9 item 4). We use it for every TD method, GAN and VAE included.
    """
    return ((1.0 - gamma) * loss_one_step + gamma * loss_bootstrap).mean()


def td_regression(
    f_online, x_one: torch.Tensor, t_one: torch.Tensor, target_one: torch.Tensor,
    x_boot: torch.Tensor, t_boot: torch.Tensor, target_boot: torch.Tensor, gamma: float,
    weight: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The shared tail of every flow/diffusion TD loss: regress the online net onto the one-step and
    bootstrap targets in one stacked ``2B`` forward pass, then mix with :func:`td_mix`.

    ``f_online(x (2B, d), t (2B,))`` is bound to the ``(S, A)`` conditioning repeated twice.
    ``weight(t (B,)) -> (B,)``: an optional per-sample loss weight that depends on the time/level alone, so
    both terms at one level carry the same weight and the regression's minimiser there is still the
    Bellman mixture (Lemma 2).
    """
    pred = f_online(torch.cat([x_one, x_boot]), torch.cat([t_one, t_boot]))
    p_one, p_boot = pred.chunk(2)
    l_one, l_boot = sq_norm(p_one - target_one), sq_norm(p_boot - target_boot)
    if weight is not None:
        l_one, l_boot = weight(t_one) * l_one, weight(t_boot) * l_boot
    return td_mix(l_one, l_boot, gamma), {"loss_one": l_one.mean().detach(), "loss_boot": l_boot.mean().detach()}


class Method:
    """Interface of a GHM method; subclasses override what differs."""

    name: ClassVar[str] = "base"
    config_cls: ClassVar[type] = object
    groups: ClassVar[tuple[str, ...]] = ("model",)
    has_density: ClassVar[bool] = False
    # Networks whose parameters each group's optimiser steps.
    group_nets: ClassVar[dict[str, tuple[str, ...]]] = {"model": ("field",)}
    # Whether TrainConfig.compile may compile the online networks too (the target ones always can).
    compile_online: ClassVar[bool] = True
    # True for a method whose Transitions.next_obs must hold samples X ~ m^pi(.|s, a) of the successor measure
    # (Monte-Carlo or exact futures) instead of next states: the benches hand such a method future data.
    trains_on_futures: ClassVar[bool] = False

    def __init__(self, cfg: Any, net: NetConfig):
        self.cfg, self.net = cfg, net

    def build(self, state_dim: int, cond_dim: int) -> nn.ModuleDict:
        raise NotImplementedError

    def loss(self, group: str, nets: nn.ModuleDict, target: nn.ModuleDict, batch: Batch,
             ctx: Context) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``(loss, metrics)``: the group's scalar loss and detached scalar tensors to log (read on the host
        only every ``log_every`` steps)."""
        raise NotImplementedError

    def sample(self, nets: nn.ModuleDict, cond: torch.Tensor, generator: torch.Generator | None,
               num_steps: int | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
        """One sample of ``m(.|cond)`` per row of ``cond`` ``(N, cond_dim)`` -> ``(N, ds)``.

        A sample is a deterministic function of its source noise ``(N, noise_dim(ds))``; ``noise`` passes
        that noise in (common random numbers across conditions), ``None`` draws it from ``generator``.
        """
        raise NotImplementedError

    def noise_dim(self, state_dim: int) -> int:
        """Width of one sample's source noise (the flow's ``x_0``, DDIM's ``x_T``, the GAN's input)."""
        return state_dim

    def source_noise(self, noise: torch.Tensor | None, n: int, state_dim: int, generator: torch.Generator | None,
                     device: torch.device) -> torch.Tensor:
        """``noise`` (checked to be ``(n, noise_dim)``) or ``n`` fresh standard-normal rows from ``generator``."""
        d = self.noise_dim(state_dim)
        if noise is None:
            return torch.randn(n, d, generator=generator, device=device)
        if tuple(noise.shape) != (n, d):
            raise TdflowError(f"{self.name}: noise must have shape ({n}, {d}), got {tuple(noise.shape)}")
        return noise.to(device)

    def log_prob(self, nets: nn.ModuleDict, x: torch.Tensor, cond: torch.Tensor, num_steps: int | None,
                 divergence: str, num_probes: int, generator: torch.Generator | None) -> torch.Tensor:
        """``log m(x | cond)`` for ``x`` ``(N, ds)`` and ``cond`` ``(N, cond_dim)`` -> ``(N,)``."""
        raise TdflowError(
            f"method {self.name!r} has no tractable density: log_prob is available for the flow and "
            "diffusion methods only"
        )

    def optim_hparams(self, group: str, progress: float) -> dict[str, Any]:
        """Optimiser hyper-parameters that change during training (e.g. the GAN's beta2 schedule)."""
        return {}


METHODS: dict[str, type[Method]] = {}


def register(cls: type[Method]) -> type[Method]:
    """Class decorator adding a method to the registry under ``cls.name``."""
    METHODS[cls.name] = cls
    return cls


def get_method(name: str) -> type[Method]:
    if name not in METHODS:
        raise TdflowError(f"unknown method {name!r}; choose from {', '.join(sorted(METHODS))}")
    return METHODS[name]
