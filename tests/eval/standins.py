"""Analytic stand-ins for a GHM (the simulator is never stood in for)."""

from __future__ import annotations

import math

import numpy as np
import torch

from tdflow.eval.ground_truth import GroundTruth, GroundTruthKey


class GaussianGHM:
    """``m̃(·|s, a) = N(s + shift, sigma² I)``: exact ``sample`` and ``log_prob`` in closed form."""

    def __init__(self, gamma: float, sigma: float, shift: float | np.ndarray = 0.0, density: bool = True):
        self.gamma = gamma
        self.sigma = sigma
        self.shift = torch.as_tensor(shift, dtype=torch.float32)
        self.density = density

    def sample(self, obs: torch.Tensor, action: torch.Tensor, num_samples: int, z: None = None, *,
               generator: torch.Generator | None = None) -> torch.Tensor:
        assert z is None  # z is the policy latent of a multi-policy GHM; this one is single-policy
        eps = torch.randn(num_samples, *obs.shape, generator=generator)
        return obs[None] + self.shift + self.sigma * eps

    def log_prob(self, x: torch.Tensor, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if not self.density:
            raise NotImplementedError("a GAN has no density")
        d = x.shape[-1]
        r2 = ((x - obs[None] - self.shift) ** 2).sum(-1) / self.sigma**2
        return -0.5 * r2 - 0.5 * d * math.log(2 * math.pi * self.sigma**2)


def gaussian_ground_truth(num_starts: int, num_samples: int, ds: int, sigma: float, gamma: float,
                          seed: int = 0) -> GroundTruth:
    """A GroundTruth whose samples are exactly N(s_0, sigma² I) (for metric tests, not for rollouts)."""
    rng = np.random.default_rng(seed)
    s0 = rng.normal(size=(num_starts, ds)).astype(np.float32)
    samples = (s0[:, None] + sigma * rng.normal(size=(num_starts, num_samples, ds))).astype(np.float32)
    H = 4
    key = GroundTruthKey(task="maze-loop", policy_id="gaussian", gamma=gamma, seed=seed,
                         num_starts=num_starts, num_samples=num_samples, horizon=H)
    zeros = np.zeros((num_starts, H))
    return GroundTruth(key=key, start_physics=s0.astype(np.float64), start_obs=s0, start_states=s0,
                       start_actions=np.zeros((num_starts, 2), np.float32), samples=samples,
                       offsets=np.ones((num_starts, num_samples), np.int64), rewards=zeros,
                       sim_rewards=zeros, returns=np.zeros(num_starts))
