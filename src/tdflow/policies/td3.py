"""Offline TD3(+BC): the frozen deterministic evaluation policies of the paper (§5.2).

The paper pre-trains "one deterministic TD3 policy per task" (following Thakoor et al. 2022) and does
not say how; we train it offline on the domain's exploration dataset with the task's rewards, in the
TD3+BC form of Fujimoto & Gu (2021):

* twin critics ``Q_1, Q_2`` with target ``y = r + gamma * d * min_i Q_i'(s', clip(mu'(s') + eps))``,
  ``eps = clip(N(0, policy_noise^2), -noise_clip, noise_clip)`` (target policy smoothing);
* the actor and both targets are updated every ``policy_delay`` critic steps, targets by Polyak
  averaging with rate ``tau``;
* actor loss ``-Q_1(s, mu(s)) / mean|Q_1| + alpha_bc * mean((mu(s) - a)^2)``. Fujimoto & Gu write
  ``-lambda Q + (mu - a)^2`` with ``lambda = alpha / mean|Q|``, ``alpha = 2.5``; dividing by alpha
  gives our form with ``alpha_bc = 1 / alpha = 0.4``. ``alpha_bc = 0`` is plain (offline) TD3 with a
  scale-free actor loss.

Inputs are environment observations, normalised by the dataset mean/std (stored with the policy);
actions are in ``[-1, 1]`` (tanh head). See ``docs/policies.md`` for the presets and measured returns.
"""

from __future__ import annotations

import copy
import math
import os
import sys
import time
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
from torch import nn

from tdflow.configbase import FrozenConfig, pick_preset, ranged
from tdflow.errors import TdflowError
from tdflow.models.ensemble import EnsembleLinear
from tdflow.progress import progress_bar
from tdflow.training.logging import Logger, make_logger
from tdflow.training.polyak import polyak_update


@dataclass(frozen=True)
class TD3Config(FrozenConfig):
    """TD3(+BC) hyper-parameters (defaults: Fujimoto et al. 2018 / Fujimoto & Gu 2021)."""

    steps: int = ranged(1_000_000)  # gradient steps of the critic
    batch_size: int = ranged(256)
    hidden: tuple[int, ...] = (256, 256)  # MLP widths of actor and of each critic
    lr_actor: float = ranged(3e-4, lo=0.0, hi=1.0, lo_open=True)
    lr_critic: float = ranged(3e-4, lo=0.0, hi=1.0, lo_open=True)
    gamma: float = ranged(0.99, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    tau: float = ranged(0.005, lo=0.0, hi=1.0, lo_open=True)  # Polyak rate of the target networks
    policy_noise: float = ranged(0.2, lo=0.0)  # std of the target-policy smoothing noise
    noise_clip: float = ranged(0.5, lo=0.0)
    policy_delay: int = ranged(2)  # actor/target update every this many critic steps
    alpha_bc: float = ranged(0.4, lo=0.0)  # weight of the BC term; 0 = plain TD3 (1/alpha of Fujimoto & Gu)
    # Added later: at their defaults (TD3 itself) they stay out of the policy cache's key (configbase.ranged).
    min_weight: float = ranged(1.0, lo=0.0, hi=1.0, added=True)  # target: w min + (1 - w) max of the twins
    nstep: int = ranged(1, added=True)  # n-step targets along the data's own episodes (1 = one-step TD3)
    # LayerNorm after each hidden layer of the critics (ReBRAC, Tarasov et al. 2023): bounds how far Q can
    # extrapolate to actions the data lacks, which lets a sparse reward propagate without blowing up.
    critic_layer_norm: bool = ranged(False, choices=(False, True), added=True)
    # Polyak rate of an average of the actor's weights, updated after every actor step; the average, not the last
    # online actor, is the policy that is saved and evaluated (None: the online actor). Offline TD3's actor moves
    # with every critic change, so its last iterate's return swings from checkpoint to checkpoint.
    actor_ema: float | None = ranged(None, lo=0.0, hi=1.0, lo_open=True, added=True)
    normalize_obs: bool = True


# "paper": the TD3 / TD3+BC reference scale (1M steps, batch 256, 256-256 MLPs), since the paper gives
# no TD3 settings. "cpu": about 1-2 minutes of one free CPU core per task; 128-wide nets halve the cost
# of the 256-wide ones, which matters on a shared machine; alpha_bc chosen on maze-loop
# (docs/policies.md has what was tried and the measured returns).
PRESETS: dict[str, TD3Config] = {
    "paper": TD3Config(),
    "cpu": TD3Config(steps=15_000, batch_size=256, hidden=(128, 128), alpha_bc=0.4),
    # The cpu sizes with faster targets (tau 0.04, both LRs 1e-3) and 5-step targets: chosen on two maze reach
    # tasks with validation env seeds, reported on all 8 maze tasks (docs/policies.md). Not the default: the
    # experiments' cached policies and rows were made with "cpu".
    "cpu-n5": TD3Config(steps=15_000, batch_size=256, hidden=(128, 128), alpha_bc=0.4, tau=0.04, lr_actor=1e-3,
                        lr_critic=1e-3, nstep=5),
    # cpu-n5 with a LayerNorm in each critic's hidden layers, gamma 0.995 and half the BC weight: chosen on the 8 maze
    # tasks with validation env seeds (docs/policies.md, "The cpu-ln preset").
    "cpu-ln": TD3Config(steps=15_000, batch_size=256, hidden=(128, 128), alpha_bc=0.2, tau=0.04, lr_actor=1e-3,
                        lr_critic=1e-3, nstep=5, gamma=0.995, critic_layer_norm=True),
}


def preset(name: str, **overrides: Any) -> TD3Config:
    """Named config with overrides, e.g. ``preset("cpu", steps=5000)``."""
    return pick_preset(PRESETS, name, "TD3", **overrides)


# ---------------------------------------------------------------------------------------------
# Networks


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic actor ``mu(s) = tanh(MLP((s - mean) / std))``; obs ``(N, ds)`` -> action ``(N, da)``."""

    obs_mean: torch.Tensor  # buffers
    obs_std: torch.Tensor

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.hidden = obs_dim, action_dim, tuple(hidden)
        self.net = _mlp([obs_dim, *hidden, action_dim])
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def forward_normalized(self, obs_n: torch.Tensor) -> torch.Tensor:
        """Action from an already normalised observation ``(N, ds)``."""
        return torch.tanh(self.net(obs_n))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.forward_normalized(self.normalize(obs))


class TwinCritic(nn.Module):
    """Two critics ``Q_i(s_n, a)`` on normalised obs, computed together (one matmul per layer for both).

    ``forward(obs_n (B, ds), action (B, da)) -> (2, B)``.
    """

    def __init__(self, obs_dim: int, action_dim: int, hidden: tuple[int, ...], layer_norm: bool = False) -> None:
        super().__init__()
        sizes = [obs_dim + action_dim, *hidden, 1]
        self.layers = nn.ModuleList(EnsembleLinear(2, sizes[i], sizes[i + 1]) for i in range(len(sizes) - 1))
        # One LayerNorm per hidden layer and critic: (2, width) affine parameters, normalised over the width.
        self.norms = nn.ParameterList()
        if layer_norm:
            for w in hidden:
                self.norms.append(nn.Parameter(torch.ones(2, 1, w)))
                self.norms.append(nn.Parameter(torch.zeros(2, 1, w)))

    def forward(self, obs_n: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs_n, action], dim=-1).unsqueeze(0).expand(2, -1, -1)
        n = len(self.layers)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < n - 1:
                if len(self.norms):
                    x = nn.functional.layer_norm(x, x.shape[-1:]) * self.norms[2 * i] + self.norms[2 * i + 1]
                x = torch.relu(x)
        return x.squeeze(-1)


# ---------------------------------------------------------------------------------------------
# Losses (pure functions, so the tests can check them by hand)


def critic_target(
    reward: torch.Tensor, discount: torch.Tensor, next_q: torch.Tensor, gamma: float, min_weight: float = 1.0
) -> torch.Tensor:
    """Clipped double-Q target ``y = r + gamma * d * (w min(Q_1', Q_2') + (1 - w) max(Q_1', Q_2'))``.

    ``w = min_weight = 1`` is TD3's clipped double Q; ``w < 1`` is the soft clipping of BCQ (Fujimoto et al.
    2019, ``w = 0.75`` there), which shrinks the min's downward bias. Args: reward ``(B,)``, discount ``(B,)``
    (0 at a true termination, else 1), next_q ``(2, B)``. Returns ``(B,)``.
    """
    lo, hi = next_q.min(dim=0).values, next_q.max(dim=0).values
    nxt = lo if min_weight == 1.0 else min_weight * lo + (1.0 - min_weight) * hi
    return reward + gamma * discount * nxt


def smoothed_action(
    actor_target: Actor, next_obs_n: torch.Tensor, noise: float, noise_clip: float, generator: torch.Generator
) -> torch.Tensor:
    """Target policy smoothing: ``clip(mu'(s') + clip(noise * N(0, I), -c, c), -1, 1)``, ``(B, da)``."""
    a = actor_target.forward_normalized(next_obs_n)
    eps = torch.randn(a.shape, generator=generator, device=a.device, dtype=a.dtype) * noise
    return (a + eps.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0)


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Sum over the two critics of the mean squared TD error; q ``(2, B)``, target ``(B,)``."""
    return ((q - target.unsqueeze(0)) ** 2).mean(dim=1).sum()


def actor_loss(
    q_pi: torch.Tensor, pi: torch.Tensor, action: torch.Tensor, alpha_bc: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """TD3+BC actor loss ``-mean(Q/mean|Q|) + alpha_bc * mean((pi - a)^2)``.

    ``mean|Q|`` is treated as a constant (no gradient), as in Fujimoto & Gu. q_pi ``(B,)``,
    pi and action ``(B, da)``. Returns (loss, bc term).
    """
    scale = q_pi.abs().mean().detach().clamp_min(1e-6)
    bc = ((pi - action) ** 2).mean()
    return -(q_pi / scale).mean() + alpha_bc * bc, bc


# ---------------------------------------------------------------------------------------------
# The learner


@dataclass(frozen=True)
class OfflineArrays:
    """Offline transitions for TD3, as float32 tensors on one device.

    obs, next_obs ``(N, ds)``; action ``(N, da)`` in [-1, 1]; reward ``(N,)`` = r(s', a);
    discount ``(N,)`` (1 except at true terminations; time-outs keep 1).
    """

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    discount: torch.Tensor

    @classmethod
    def from_arrays(
        cls, obs: Any, action: Any, reward: Any, next_obs: Any, discount: Any = None, device: str = "cpu"
    ) -> OfflineArrays:
        """Validate and convert numpy / memory-mapped / torch arrays (copied into memory once)."""

        def conv(x: Any, name: str, ndim: int) -> torch.Tensor:
            if isinstance(x, torch.Tensor):
                x = x.detach().cpu().numpy()
            t = torch.from_numpy(np.array(x, dtype=np.float32, copy=True))  # memory-mapped -> RAM
            if ndim == 1 and t.ndim == 2 and t.shape[1] == 1:
                t = t[:, 0]
            if t.ndim != ndim:
                raise TdflowError(f"TD3 data: {name} must be {ndim}-D, got shape {tuple(t.shape)}")
            if not torch.isfinite(t).all():
                raise TdflowError(f"TD3 data: {name} contains NaN or inf")
            return t.to(device)

        o, a, r = conv(obs, "obs", 2), conv(action, "action", 2), conv(reward, "reward", 1)
        o2 = conv(next_obs, "next_obs", 2)
        d = torch.ones_like(r) if discount is None else conv(discount, "discount", 1)
        n = o.shape[0]
        for name, t in (("action", a), ("reward", r), ("next_obs", o2), ("discount", d)):
            if t.shape[0] != n:
                raise TdflowError(f"TD3 data: {name} has {t.shape[0]} rows but obs has {n}")
        if o2.shape[1] != o.shape[1]:
            raise TdflowError(f"TD3 data: next_obs dim {o2.shape[1]} differs from obs dim {o.shape[1]}")
        if n == 0:
            raise TdflowError("TD3 data: no transitions")
        if a.abs().max() > 1.0 + 1e-5:
            raise TdflowError(f"TD3 data: actions must lie in [-1, 1], max |a| = {float(a.abs().max()):.3g}")
        return cls(o, a, r, o2, d)


def nstep_arrays(data: OfflineArrays, n: int, gamma: float) -> OfflineArrays:
    """n-step transitions ``(s_t, a_t, R, s_{t+m}, d)`` with ``R = sum_{k<m} gamma^k r_{t+k}``, ``m <= n``.

    Row ``t + 1`` continues row ``t`` when its ``obs`` equals row ``t``'s ``next_obs`` (the rows of an
    episode are stored in order, as ``tdflow.data.load`` gives them) and row ``t`` is not a termination
    (``discount > 0``); the chain stops at an episode's end, so ``m < n`` there. The critic target
    ``r + gamma * d * Q'(s')`` then reads ``R + gamma^m d_{t+m-1} Q'(s_{t+m})``: ``d = gamma^(m-1)`` times the
    last discount. The actions after ``a_t`` are the data's, not the policy's (the usual uncorrected n-step
    target: faster propagation of sparse rewards, biased towards the data's behaviour for n > 1).
    """
    if n == 1:
        return data
    link = (data.obs[1:] == data.next_obs[:-1]).all(dim=1)  # row j+1 continues row j
    link = torch.cat([link, torch.zeros(1, dtype=torch.bool, device=link.device)])
    num = data.obs.shape[0]
    idx = torch.arange(num, device=data.obs.device)
    reward = data.reward.clone()
    last = idx.clone()  # the row whose next_obs ends the chain
    alive = torch.ones(num, dtype=torch.bool, device=data.obs.device)
    scale = torch.ones(num, device=data.obs.device)  # gamma^(m-1)
    for _ in range(1, n):
        alive = alive & link[last] & (data.discount[last] > 0)
        scale = torch.where(alive, scale * gamma * data.discount[last], scale)
        last = torch.where(alive, last + 1, last)
        reward = reward + torch.where(alive, scale * data.reward[last], torch.zeros_like(reward))
    return OfflineArrays(data.obs, data.action, reward, data.next_obs[last], scale * data.discount[last])


class TD3:
    """Offline TD3(+BC) learner. ``update()`` does one critic step (and an actor step every
    ``policy_delay``); all randomness (init, minibatches, smoothing noise) comes from ``seed``."""

    def __init__(self, data: OfflineArrays, config: TD3Config, seed: int = 0) -> None:
        data = nstep_arrays(data, config.nstep, config.gamma)
        self.data, self.config = data, config
        dev = data.obs.device
        ds, da = data.obs.shape[1], data.action.shape[1]
        # Network init draws from torch's global RNG; fork it so that seeding here leaves the
        # caller's global stream untouched.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.actor = Actor(ds, da, config.hidden).to(dev)
            self.critic = TwinCritic(ds, da, config.hidden, config.critic_layer_norm).to(dev)
        if config.normalize_obs:
            mean = data.obs.mean(0)
            # A floor on std keeps (near-)constant features from being blown up.
            std = data.obs.std(0).clamp_min(1e-3)
            self.actor.obs_mean.copy_(mean)
            self.actor.obs_std.copy_(std)
        self.actor_target = _frozen_copy(self.actor)
        self.critic_target = _frozen_copy(self.critic)
        self.actor_average = _frozen_copy(self.actor) if config.actor_ema is not None else None
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=config.lr_actor)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=config.lr_critic)
        self.generator = torch.Generator(device=dev).manual_seed(seed)
        # Normalise the whole dataset once rather than every minibatch.
        with torch.no_grad():
            self.obs_n = self.actor.normalize(data.obs)
            self.next_obs_n = self.actor.normalize(data.next_obs)
        self.step = 0

    def update(self) -> dict[str, torch.Tensor]:
        """One gradient step; returns detached scalar metrics (no host sync)."""
        c, d = self.config, self.data
        dev = d.obs.device
        idx = torch.randint(d.obs.shape[0], (c.batch_size,), generator=self.generator, device=dev)
        s_n, a, r, s2_n, disc = self.obs_n[idx], d.action[idx], d.reward[idx], self.next_obs_n[idx], d.discount[idx]
        with torch.no_grad():
            a2 = smoothed_action(self.actor_target, s2_n, c.policy_noise, c.noise_clip, self.generator)
            y = critic_target(r, disc, self.critic_target(s2_n, a2), c.gamma, c.min_weight)
        q = self.critic(s_n, a)
        loss_c = critic_loss(q, y)
        self.opt_critic.zero_grad(set_to_none=True)
        loss_c.backward()
        self.opt_critic.step()
        self.step += 1
        out = {"critic_loss": loss_c.detach(), "q": q.detach().mean()}
        if self.step % c.policy_delay == 0:
            out.update(self._actor_step(s_n, a))
            polyak_update(self.actor_target, self.actor, c.tau)
            polyak_update(self.critic_target, self.critic, c.tau)
            if self.actor_average is not None and c.actor_ema is not None:
                polyak_update(self.actor_average, self.actor, c.actor_ema)
        return out

    @property
    def policy_actor(self) -> Actor:
        """The actor a trained policy is made of: the weight average (``config.actor_ema``) or the online actor."""
        return self.actor if self.actor_average is None else self.actor_average

    def _actor_step(self, s_n: torch.Tensor, a: torch.Tensor) -> dict[str, torch.Tensor]:
        self.critic.requires_grad_(False)  # the actor loss must not leave gradients on the critic
        pi = self.actor.forward_normalized(s_n)
        loss_a, bc = actor_loss(self.critic(s_n, pi)[0], pi, a, self.config.alpha_bc)
        self.opt_actor.zero_grad(set_to_none=True)
        loss_a.backward()
        self.opt_actor.step()
        self.critic.requires_grad_(True)
        return {"actor_loss": loss_a.detach(), "bc": bc.detach()}


_M = TypeVar("_M", bound=nn.Module)


def _frozen_copy(module: _M) -> _M:
    m = copy.deepcopy(module)
    m.requires_grad_(False)
    return m


def train_td3(
    data: OfflineArrays,
    config: TD3Config,
    seed: int = 0,
    progress: bool = True,
    log_every: int = 200,
    log_dir: str | os.PathLike[str] | None = None,
    logger: Logger | None = None,
) -> tuple[TD3, dict[str, float]]:
    """Run ``config.steps`` updates with a progress bar (loss, steps/s). Returns (learner, summary).

    Every ``log_every`` steps the latest critic and actor losses, Q, the BC term and steps/s go to ``logger``
    (or a :class:`~tdflow.training.logging.Logger` of ``log_dir``; neither: no curves).
    """
    agent = TD3(data, config, seed=seed)
    log = make_logger(log_dir, logger, config=config.to_dict())
    t0 = time.perf_counter()
    last: dict[str, float] = {}
    actor_m: dict[str, torch.Tensor] = {}  # the latest actor step's metrics (every policy_delay steps)
    bar = progress_bar(range(config.steps), desc="td3", disable=not progress, file=sys.stderr, mininterval=1.0)
    log.start(0)
    try:
        for i in bar:
            m = agent.update()
            if "actor_loss" in m:
                actor_m = {k: m[k] for k in ("actor_loss", "bc")}
            if (i + 1) % log_every == 0 or i + 1 == config.steps:
                last = {k: float(v) for k, v in m.items()}  # host sync only here
                if not math.isfinite(last["critic_loss"]):
                    raise TdflowError(f"TD3 diverged at step {i + 1}: critic loss {last['critic_loss']}")
                sps = (i + 1) / (time.perf_counter() - t0)
                bar.set_postfix(critic=f"{last['critic_loss']:.3g}", q=f"{last['q']:.3g}", sps=f"{sps:.0f}",
                                refresh=False)
                log.log(i + 1, {"critic_loss": last["critic_loss"], "q": last["q"],
                                **{k: float(v) for k, v in actor_m.items()}, "steps_per_s": sps})
    finally:
        log.close()
    wall = time.perf_counter() - t0
    summary = {**last, "train_seconds": wall, "steps_per_second": config.steps / max(wall, 1e-9)}
    return agent, summary
