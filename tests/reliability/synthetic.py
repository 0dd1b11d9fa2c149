"""Small synthetic ExORL folders of the maze domain (obs 4, action 2, physics 4; no simulator needed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tdflow.data.exorl import make_episode, write_episode


def write_maze_folder(out: Path, episodes: int = 3, length: int = 40, seed: int = 0) -> Path:
    """``out/buffer`` with ``episodes`` random episodes of ``length`` steps and ``out/metadata.json``."""
    rng = np.random.default_rng(seed)
    for i in range(episodes):
        obs = rng.uniform(-0.3, 0.3, (length + 1, 4))
        act = np.concatenate([np.zeros((1, 2)), rng.uniform(-1, 1, (length, 2))])
        write_episode(out / "buffer", i, make_episode(obs, act, np.zeros(length + 1), obs.copy()))
    (out / "metadata.json").write_text(json.dumps({"domain": "maze"}))
    return out


class TinyFB:
    """What ``tdflow train-ghm`` uses of an FB model (dims, ``act``, ``sample_z``): fixed random maps."""

    def __init__(self, seed: int = 0, obs_dim: int = 4, action_dim: int = 2, z_dim: int = 4) -> None:
        import torch

        self.obs_dim, self.action_dim, self.z_dim = obs_dim, action_dim, z_dim
        self.w = torch.randn(obs_dim + z_dim, action_dim, generator=torch.Generator().manual_seed(seed))

    def act(self, obs, z):
        import torch

        return torch.tanh(torch.cat([torch.as_tensor(obs, dtype=torch.float32), z], -1) @ self.w)

    def sample_z(self, n, generator, obs_pool=None):
        import torch

        return torch.randn(n, self.z_dim, generator=generator, device=generator.device)
