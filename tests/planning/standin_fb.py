"""A small stand-in with the ``tdflow.fb.FBModel`` interface (fixed random networks, no training).

The planners only call this interface, so their tests do not depend on FB training. The maps are
smooth and deterministic, every embedding method returns sphere points, and ``sample_z`` mixes goal
embeddings ``B(s)`` of ``obs_pool`` with uniform draws as FB's training prior does in the maze.
"""

from __future__ import annotations

import math

import torch

from tdflow.policies.base import Policy


class _FixedZPolicy(Policy):
    def __init__(self, fb: StandInFB, z: torch.Tensor) -> None:
        self.fb, self.z = fb, fb.project(torch.as_tensor(z, dtype=torch.float32).reshape(1, -1))
        self.obs_dim, self.action_dim = fb.obs_dim, fb.action_dim

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.fb.act(obs, self.z.expand(obs.shape[0], -1))


class StandInFB:
    def __init__(self, obs_dim: int = 4, action_dim: int = 2, z_dim: int = 8, domain: str = "maze",
                 gamma: float = 0.99, seed: int = 0) -> None:
        self.obs_dim, self.action_dim, self.z_dim = obs_dim, action_dim, z_dim
        self.domain, self.gamma = domain, gamma
        g = torch.Generator().manual_seed(seed)
        self.w_pi = torch.randn(obs_dim + z_dim, action_dim, generator=g) / math.sqrt(obs_dim + z_dim)
        self.w_f = torch.randn(obs_dim + action_dim + z_dim, z_dim, generator=g) / math.sqrt(obs_dim + 2)
        self.w_b = torch.randn(obs_dim, z_dim, generator=g)

    def project(self, z: torch.Tensor) -> torch.Tensor:
        z = torch.as_tensor(z, dtype=torch.float32)
        return math.sqrt(self.z_dim) * z / z.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def act(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return torch.tanh(torch.cat([torch.as_tensor(obs, dtype=torch.float32), z], -1) @ self.w_pi)

    def policy(self, z: torch.Tensor) -> Policy:
        return _FixedZPolicy(self, z)

    def forward_rep(self, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return torch.tanh(torch.cat([obs, action, z / math.sqrt(self.z_dim)], -1) @ self.w_f)

    def backward_rep(self, obs: torch.Tensor) -> torch.Tensor:
        return self.project(torch.as_tensor(obs, dtype=torch.float32) @ self.w_b)

    def sample_z_uniform(self, n: int, generator: torch.Generator) -> torch.Tensor:
        return self.project(torch.randn(n, self.z_dim, generator=generator))

    def sample_z(self, n: int, generator: torch.Generator, obs_pool: torch.Tensor | None = None
                 ) -> torch.Tensor:
        z = self.sample_z_uniform(n, generator)
        if obs_pool is not None:
            goal = torch.rand(n, generator=generator) < 0.5
            idx = torch.randint(0, obs_pool.shape[0], (n,), generator=generator)
            z = torch.where(goal[:, None], self.backward_rep(obs_pool[idx]), z)
        return z

    def infer_z(self, next_obs: torch.Tensor, rewards: torch.Tensor) -> torch.Tensor:
        b = self.backward_rep(torch.as_tensor(next_obs, dtype=torch.float32))
        return (b * torch.as_tensor(rewards, dtype=torch.float32)[:, None]).mean(0)

    def q_value(self, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor, w: torch.Tensor
                ) -> torch.Tensor:
        return (self.forward_rep(obs, action, z) * w).sum(-1)
