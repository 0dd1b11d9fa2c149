"""URLB-faithful reward-free DDPG + RND explorer (docs/data.md, spec data.md §2), written from the
description of URLB's agents (no code copied).

The agent sees only flat float32 observations and acts in ``[-1, 1]^action_dim``. Its reward is the
RND intrinsic reward; the environment's reward is ignored (``reward_free = true``), so the collected
data serve every task of the domain after relabelling.

Two presets (:data:`PRESETS`):

* ``urlb``: URLB's settings (width 1024, batch 1024, an update every 2 steps) for a GPU;
* ``cpu``: the same algorithm with narrower networks, a smaller batch and fewer updates per step,
  sized so that 200k maze steps take a few minutes on 2 CPU cores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from tdflow.configbase import FrozenConfig, pick_preset, ranged
from tdflow.errors import TdflowError
from tdflow.training.polyak import polyak_update


@dataclass(frozen=True)
class RNDConfig(FrozenConfig):
    """Hyper-parameters of the DDPG+RND explorer (defaults: URLB's ``rnd`` agent on states)."""

    feature_dim: int = ranged(50)  # actor trunk width (Linear -> LayerNorm -> tanh)
    hidden_dim: int = ranged(1024)  # actor/critic hidden width
    rnd_hidden_dim: int = ranged(1024)  # RND predictor/target hidden width
    rnd_rep_dim: int = ranged(512)  # RND output width
    lr: float = ranged(1e-4, lo=0.0, hi=1.0, lo_open=True)  # Adam, for actor, critic and RND predictor
    gamma: float = ranged(0.99, lo=0.0, hi=1.0, lo_open=True, hi_open=True)  # discount of the intrinsic return
    tau: float = ranged(0.01, lo=0.0, hi=1.0, lo_open=True)  # critic target Polyak rate
    nstep: int = ranged(3)  # n-step returns
    batch_size: int = ranged(1024)
    update_every_steps: int = ranged(2)  # one gradient update every this many env steps
    num_seed_frames: int = ranged(4000, lo=0)  # uniform-random actions, no updates, before this many steps
    stddev: float = ranged(0.2, lo=0.0)  # fixed exploration-noise std
    stddev_clip: float = ranged(0.3, lo=0.0)  # clip of the target-policy / actor-loss noise
    rnd_scale: float = ranged(1.0, lo=0.0)  # intrinsic reward scale
    obs_clip: float = ranged(5.0, lo=0.0, lo_open=True)  # RND inputs: BatchNorm-normalised, then clipped to +-obs_clip
    replay_size: int = ranged(1_000_000)  # transitions kept for sampling (most recent episodes)
    bf16: bool = False  # bfloat16 autocast for the gradient updates (CPU AMX / GPU)


PRESETS: dict[str, RNDConfig] = {
    "urlb": RNDConfig(),
    # Same algorithm, scaled for 2 CPU cores: 8x narrower networks, 8x smaller batches and an update
    # every 4 steps instead of 2, i.e. 1/4 of the updates; the learning rate is raised 30x so that
    # the fewer updates still move the actor. Measured (docs/data.md): with lr 1e-3 the explorer had
    # reached 3 rooms after 78k steps and never the diagonal one; with 3e-3 all 4 rooms by 24k.
    "cpu": RNDConfig(hidden_dim=128, rnd_hidden_dim=128, rnd_rep_dim=64, batch_size=128,
                     update_every_steps=4, lr=3e-3),
}


def get_preset(name: str, **overrides: Any) -> RNDConfig:
    """Return the named preset, optionally with some fields replaced."""
    return pick_preset(PRESETS, name, "rnd", **overrides)


class Actor(nn.Module):
    """Deterministic policy: Linear(obs->50), LayerNorm, tanh, Linear(50->H), ReLU, Linear(H->act), tanh."""

    def __init__(self, obs_dim: int, action_dim: int, cfg: RNDConfig) -> None:
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(obs_dim, cfg.feature_dim), nn.LayerNorm(cfg.feature_dim), nn.Tanh())
        self.policy = nn.Sequential(
            nn.Linear(cfg.feature_dim, cfg.hidden_dim), nn.ReLU(), nn.Linear(cfg.hidden_dim, action_dim)
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs (B, obs_dim) -> mean action (B, action_dim)`` in (-1, 1)."""
        return torch.tanh(self.policy(self.trunk(obs)))


class Critic(nn.Module):
    """Twin Q: trunk Linear(obs+act->H), LayerNorm, tanh; heads Linear(H->H), ReLU, Linear(H->1)."""

    def __init__(self, obs_dim: int, action_dim: int, cfg: RNDConfig) -> None:
        super().__init__()
        h = cfg.hidden_dim
        self.trunk = nn.Sequential(nn.Linear(obs_dim + action_dim, h), nn.LayerNorm(h), nn.Tanh())
        self.q1 = nn.Sequential(nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 1))
        self.q2 = nn.Sequential(nn.Linear(h, h), nn.ReLU(), nn.Linear(h, 1))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, obs_dim), (B, action_dim) -> (Q1, Q2)``, each ``(B, 1)``."""
        h = self.trunk(torch.cat([obs, action], dim=-1))
        return self.q1(h), self.q2(h)


def _mlp(d_in: int, h: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, d_out))


class RND(nn.Module):
    """Random network distillation: a trained predictor regresses a frozen random target network.

    Inputs are normalised by a non-affine BatchNorm (batch statistics in training, running ones
    otherwise) and clipped to ``+-obs_clip``, so that the novelty signal does not depend on the scale
    of each observation coordinate.
    """

    def __init__(self, obs_dim: int, cfg: RNDConfig) -> None:
        super().__init__()
        self.obs_clip = cfg.obs_clip
        self.normalize = nn.BatchNorm1d(obs_dim, affine=False)
        self.predictor = _mlp(obs_dim, cfg.rnd_hidden_dim, cfg.rnd_rep_dim)
        self.target = _mlp(obs_dim, cfg.rnd_hidden_dim, cfg.rnd_rep_dim)
        for p in self.target.parameters():
            p.requires_grad_(False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs (B, obs_dim) -> per-sample mean squared prediction error (B, 1)``."""
        x = torch.clamp(self.normalize(obs), -self.obs_clip, self.obs_clip)
        prediction, target = self.predictor(x), self.target(x)
        return torch.square(target.detach() - prediction).float().mean(dim=-1, keepdim=True)


class RunningMeanStd:
    """Running mean/variance over all values seen (parallel-update formula of Chan et al.)."""

    def __init__(self, epsilon: float = 1e-4) -> None:
        self.mean, self.var, self.count = 0.0, 1.0, epsilon

    def update(self, x: torch.Tensor) -> None:
        """Fold a batch of values ``x (B, 1)`` into the statistics."""
        b_mean, b_var, b_count = float(x.mean()), float(x.var(unbiased=False)), x.numel()
        delta, total = b_mean - self.mean, self.count + b_count
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.mean, self.var, self.count = self.mean + delta * b_count / total, m2 / total, total


class RNDAgent:
    """Reward-free DDPG whose reward is the normalised RND prediction error of ``s_{t+n}``.

    Args:
        obs_dim, action_dim: environment sizes.
        cfg: hyper-parameters.
        seed: seeds network initialisation and the update noise.
        device: torch device for the networks.
    """

    def __init__(self, obs_dim: int, action_dim: int, cfg: RNDConfig, seed: int = 0,
                 device: str | torch.device = "cpu") -> None:
        self.cfg, self.action_dim, self.device = cfg, action_dim, torch.device(device)
        torch.manual_seed(seed)  # network init only; the explicit generator below drives the noise
        self.gen = torch.Generator(device=self.device).manual_seed(seed + 1)
        self.actor = Actor(obs_dim, action_dim, cfg).to(self.device)
        self.critic = Critic(obs_dim, action_dim, cfg).to(self.device)
        self.critic_target = Critic(obs_dim, action_dim, cfg).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.rnd = RND(obs_dim, cfg).to(self.device)
        # fused Adam: one kernel per step instead of a few per tensor; a third of the update time
        # on CPU at the ``cpu`` preset's sizes, where per-op overhead dominates.
        adam: dict[str, Any] = {"lr": cfg.lr, "fused": True}
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), **adam)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), **adam)
        self.rnd_opt = torch.optim.Adam(self.rnd.predictor.parameters(), **adam)
        self._online: list[torch.Tensor] = list(self.critic.parameters())
        self._target: list[torch.Tensor] = list(self.critic_target.parameters())
        self.reward_rms = RunningMeanStd()

    @torch.inference_mode()
    def act(self, obs: np.ndarray, step: int, rng: np.random.Generator) -> np.ndarray:
        """Exploration action for one observation ``(obs_dim,) -> (action_dim,)`` float32.

        Uniform in ``[-1, 1]`` during the seed frames; afterwards the actor mean plus Gaussian noise
        of std ``cfg.stddev``, clamped to ``[-1, 1]`` (URLB's unclipped truncated-normal sample).
        """
        if step < self.cfg.num_seed_frames:
            return rng.uniform(-1.0, 1.0, self.action_dim).astype(np.float32)
        o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
        mean = self.actor(o)[0].float().cpu().numpy()
        noise = rng.normal(0.0, self.cfg.stddev, self.action_dim)
        return np.clip(mean + noise, -1.0, 1.0).astype(np.float32)

    def _noisy(self, mean: torch.Tensor) -> torch.Tensor:
        """Actor mean plus clipped noise (``clip = stddev_clip``), clamped to [-1, 1]."""
        noise = torch.randn(mean.shape, generator=self.gen, device=self.device) * self.cfg.stddev
        return torch.clamp(mean + noise.clamp(-self.cfg.stddev_clip, self.cfg.stddev_clip), -1.0, 1.0)

    def update(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor,
               discount: torch.Tensor) -> dict[str, float]:
        """One gradient step of RND, critic and actor on an n-step batch.

        Args:
            obs: ``s_t`` (B, obs_dim).  action: ``a_t`` (B, action_dim).
            next_obs: ``s_{t+n}`` (B, obs_dim).  discount: ``gamma^n`` (B, 1).
        Returns:
            scalar metrics.
        """
        cfg = self.cfg
        dev_type = self.device.type
        with torch.autocast(dev_type, dtype=torch.bfloat16, enabled=cfg.bf16):
            # RND: train the predictor on s_t, then reward the transition by the novelty of s_{t+n}.
            rnd_loss = self.rnd(obs).mean()
            self.rnd_opt.zero_grad(set_to_none=True)
            rnd_loss.backward()
            self.rnd_opt.step()
            with torch.no_grad():
                err = self.rnd(next_obs)
                self.reward_rms.update(err)
                reward = cfg.rnd_scale * err / (math.sqrt(self.reward_rms.var) + 1e-8)
                next_action = self._noisy(self.actor(next_obs))
                tq1, tq2 = self.critic_target(next_obs, next_action)
                target_q = reward + discount * torch.min(tq1, tq2).float()
            q1, q2 = self.critic(obs, action)
            critic_loss = ((q1.float() - target_q) ** 2).mean() + ((q2.float() - target_q) ** 2).mean()
            self.critic_opt.zero_grad(set_to_none=True)
            critic_loss.backward()
            self.critic_opt.step()
            # Actor: maximise min(Q1, Q2) of a noisy (clipped) action.
            pq1, pq2 = self.critic(obs, self._noisy(self.actor(obs)))
            actor_loss = -torch.min(pq1, pq2).float().mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
        with torch.no_grad():
            polyak_update(self._target, self._online, cfg.tau)
        return {"rnd_loss": rnd_loss.item(), "critic_loss": critic_loss.item(),
                "actor_loss": actor_loss.item(), "intr_reward": reward.mean().item()}


class EpisodeReplay:
    """Replay of completed episodes, sampled as n-step transitions.

    Keeps the most recent ``capacity // length`` episodes (URLB samples from the most recent 1M
    transitions) in preallocated arrays of shape ``(episodes, length+1, dim)`` with ExORL's row
    layout, so n-step windows never cross an episode boundary. As URLB's loader, it samples an
    episode uniformly, then a start index uniformly within it.
    """

    def __init__(self, obs_dim: int, action_dim: int, length: int, capacity: int, nstep: int,
                 gamma: float) -> None:
        self.length, self.nstep, self.gamma = length, nstep, gamma
        self.max_episodes = max(1, capacity // length)
        self.obs = np.zeros((self.max_episodes, length + 1, obs_dim), np.float32)
        self.action = np.zeros((self.max_episodes, length + 1, action_dim), np.float32)
        self.lengths = np.zeros(self.max_episodes, np.int64)
        self.num_episodes, self.next_slot = 0, 0

    def add(self, observation: np.ndarray, action: np.ndarray) -> None:
        """Store one finished episode given as ExORL rows ``(L+1, dim)``, ``nstep <= L <= length``."""
        rows = observation.shape[0]
        if not self.nstep < rows <= self.length + 1:
            raise TdflowError(f"replay: episode of {rows - 1} steps outside [{self.nstep}, {self.length}]")
        self.obs[self.next_slot, :rows], self.action[self.next_slot, :rows] = observation, action
        self.lengths[self.next_slot] = rows - 1
        self.next_slot = (self.next_slot + 1) % self.max_episodes
        self.num_episodes = min(self.num_episodes + 1, self.max_episodes)

    def sample(self, batch_size: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        """Uniform n-step batch: ``(obs_t, a_t, obs_{t+n}, gamma^n)``; shapes ``(B, ·)``, ``(B, 1)``."""
        e = rng.integers(0, self.num_episodes, batch_size)
        # row of a_t: k in [1, L_e - n + 1], so that s_{t+n} = row k + n - 1 stays in the episode
        k = 1 + (rng.random(batch_size) * (self.lengths[e] - self.nstep + 1)).astype(np.int64)
        discount = np.full((batch_size, 1), self.gamma**self.nstep, np.float32)
        return self.obs[e, k - 1], self.action[e, k], self.obs[e, k + self.nstep - 1], discount
