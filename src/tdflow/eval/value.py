"""Value estimates from successor-measure samples, and MSE(V) (paper §5.3).

Eq. (2): ``Q^π(s, a) = (1−γ)^{-1} E_{X ~ m^π(·|s,a)} r(X)``, so with samples ``X̃_1..X̃_N`` of
``m̃(·|s_0, π(s_0))``::

    Ṽ(s_0) = (1−γ)^{-1} · (1/N) Σ_j r(X̃_j)

The same ``reward_fn`` is applied to model samples, to Monte-Carlo samples and (in
:mod:`tdflow.eval.ground_truth`) to the rollout states that give ``Ṽ_MC = Σ_k γ^k r(s_{k+1})``, so the
only difference between the two sides is the successor measure itself.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from tdflow.errors import TdflowError, check_gamma

RewardFn = Callable[..., Any]


def rewards_of(reward_fn: RewardFn, states: np.ndarray | torch.Tensor,
               actions: np.ndarray | None = None) -> np.ndarray:
    """``reward_fn`` on a batch of GHM states ``(..., ds)``; returns float64 rewards of shape ``(...)``."""
    if isinstance(states, torch.Tensor):
        states = states.detach().cpu().numpy()
    states = np.asarray(states, dtype=np.float32)
    lead = states.shape[:-1]
    flat = states.reshape(-1, states.shape[-1])
    flat_a = None if actions is None else np.asarray(actions).reshape(flat.shape[0], -1)
    r = reward_fn(flat) if flat_a is None else reward_fn(flat, flat_a)
    if isinstance(r, torch.Tensor):
        r = r.detach().cpu().numpy()
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (flat.shape[0],):
        raise TdflowError(f"reward_fn returned shape {r.shape} for {flat.shape[0]} states, "
                          f"expected ({flat.shape[0]},)")
    return r.reshape(lead)


def value_from_samples(samples: np.ndarray | torch.Tensor, reward_fn: RewardFn, gamma: float) -> np.ndarray:
    """``Ṽ = (1−γ)^{-1} mean_j r(X_j)`` per start.

    Args:
        samples: ``(S, N, ds)`` successor-measure samples for ``S`` start states.
        reward_fn: batched ``f(states (M, ds)) -> (M,)``.
        gamma: discount in (0, 1).

    Returns:
        ``(S,)`` float64 value estimates.
    """
    gamma = check_gamma(gamma)
    r = rewards_of(reward_fn, samples)
    if r.ndim != 2:
        raise TdflowError(f"samples must have shape (S, N, ds), got {tuple(np.shape(samples))}")
    return r.mean(axis=1) / (1.0 - gamma)


def value_standard_error(samples: np.ndarray, reward_fn: RewardFn, gamma: float) -> np.ndarray:
    """Standard error ``(S,)`` of :func:`value_from_samples` for i.i.d. samples (a lower bound when
    the samples come from one deterministic rollout: they are i.i.d. *given* the trajectory)."""
    gamma = check_gamma(gamma)
    r = rewards_of(reward_fn, samples)
    return r.std(axis=1, ddof=1) / np.sqrt(r.shape[1]) / (1.0 - gamma)


def mse(estimate: np.ndarray, target: np.ndarray) -> float:
    """Mean over start states of ``(estimate − target)²``; both ``(S,)``."""
    estimate, target = np.asarray(estimate, np.float64), np.asarray(target, np.float64)
    if estimate.shape != target.shape:
        raise TdflowError(f"mse: shapes {estimate.shape} and {target.shape} differ")
    return float(np.mean((estimate - target) ** 2))
