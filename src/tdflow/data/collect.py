"""Reward-free data collection into ExORL-format episodes (``tdflow collect``).

Runs a domain's environment for ``steps`` control steps with an explorer (``random``: uniform
actions, ExORL's ``random`` dataset; ``rnd``: the DDPG+RND agent of :mod:`tdflow.data.rnd`) and writes
every finished episode to ``OUT/buffer/episode_XXXXXX_LEN.npz``, like ExORL's
``datasets/DOMAIN/ALGO/buffer``. ``OUT/metadata.json`` records the settings, the library versions
(local data are only self-consistent across MuJoCo versions) and the measured throughput.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdflow.data import envs_adapter as ea
from tdflow.data.exorl import make_episode, write_episode
from tdflow.data.ogbench import collect_ogbench
from tdflow.data.results import CollectResult, versions
from tdflow.data.rnd import EpisodeReplay, RNDAgent, RNDConfig, get_preset
from tdflow.devices import resolve_device
from tdflow.errors import TdflowError
from tdflow.progress import progress_bar
from tdflow.training.logging import Logger, make_logger

ALGOS = ("rnd", "random")
# OGBench's point mazes have their own generator (tdflow.data.ogbench, OGBench's data recipe)
OGBENCH_ALGOS = ("oracle-noisy", "explore")


@dataclass(frozen=True)
class CollectConfig:
    """What to collect.

    Attributes:
        domain: maze, walker, cheetah or quadruped.
        algo: ``rnd`` or ``random``.
        steps: total environment steps (transitions) to store.
        out: output folder; episodes go to ``out/buffer``.
        seed: seeds the env's initial states, the agent and the action noise.
        preset: rnd preset (``cpu`` or ``urlb``); recorded but unused for ``random``.
        device: torch device for the rnd agent (``auto``: cuda if available).
        episode_len: truncate episodes to this many steps (default: the env's 1000).
        overrides: RNDConfig fields to replace in the preset (for tests and sweeps).
        sim_steps: steps of the separate simulator-only throughput measurement (0: skip it).
    """

    domain: str
    algo: str
    steps: int
    out: Path
    seed: int = 0
    preset: str = "cpu"
    device: str = "auto"
    episode_len: int | None = None
    overrides: dict[str, Any] = field(default_factory=dict)
    sim_steps: int = 2000


def _check(cfg: CollectConfig) -> None:
    ea.check_domain(cfg.domain)
    if cfg.algo not in ALGOS:
        raise TdflowError(f"unknown collection algo {cfg.algo!r}; choose from {', '.join(ALGOS)}")
    if cfg.steps < 1:
        raise TdflowError(f"--steps must be >= 1, got {cfg.steps}")
    if cfg.episode_len is not None and cfg.episode_len < 1:
        raise TdflowError(f"episode_len must be >= 1, got {cfg.episode_len}")
    buffer = Path(cfg.out) / "buffer"
    if buffer.is_dir() and any(buffer.glob("episode_*.npz")):
        raise TdflowError(f"{buffer}: already holds episodes; choose an empty --out folder")


class _Explorer:
    """Chooses actions and learns (rnd) or not (random), behind one interface."""

    def __init__(self, cfg: CollectConfig, obs_dim: int, action_dim: int, episode_len: int) -> None:
        self.action_dim, self.rng = action_dim, np.random.default_rng(cfg.seed)
        self.agent: RNDAgent | None = None
        self.rnd_cfg: RNDConfig | None = None
        if cfg.algo == "rnd":
            self.rnd_cfg = get_preset(cfg.preset, **cfg.overrides)
            self.device = resolve_device(cfg.device, "--device")
            self.agent = RNDAgent(obs_dim, action_dim, self.rnd_cfg, cfg.seed, self.device)
            self.replay = EpisodeReplay(obs_dim, action_dim, episode_len, self.rnd_cfg.replay_size,
                                        self.rnd_cfg.nstep, self.rnd_cfg.gamma)
        self.metrics: dict[str, float] = {}
        self.num_updates = 0
        self._sums: dict[str, float] = {}  # the update metrics since the last logged row
        self._count = 0

    def act(self, obs: np.ndarray, step: int) -> np.ndarray:
        if self.agent is None:
            return self.rng.uniform(-1.0, 1.0, self.action_dim).astype(np.float32)
        return self.agent.act(obs, step, self.rng)

    def after_step(self, step: int) -> None:
        """Update every ``update_every_steps`` steps once past the seed frames (``step`` = steps done)."""
        c = self.rnd_cfg
        if self.agent is None or c is None or step < c.num_seed_frames or self.replay.num_episodes == 0:
            return
        if step % c.update_every_steps == 0:
            batch = self.replay.sample(c.batch_size, self.rng)
            obs, action, next_obs, discount = (torch.as_tensor(x, device=self.device) for x in batch)
            self.metrics = self.agent.update(obs, action, next_obs, discount)
            self.num_updates += 1
            for k, v in self.metrics.items():
                self._sums[k] = self._sums.get(k, 0.0) + v
            self._count += 1

    def mean_metrics(self) -> dict[str, float]:
        """The update metrics averaged since the last call (empty before the first update, or for random)."""
        out = {k: v / self._count for k, v in self._sums.items()} if self._count else {}
        self._sums, self._count = {}, 0
        return out

    def end_episode(self, observation: np.ndarray, action: np.ndarray) -> None:
        if self.agent is not None and observation.shape[0] > self.replay.nstep:
            self.replay.add(observation, action)


def collect(cfg: CollectConfig, progress: bool = True, log_dir: str | Path | None = None,
            logger: Logger | None = None) -> CollectResult:
    """Collect ``cfg.steps`` transitions into ``cfg.out`` (see the module docstring).

    ``log_dir`` / ``logger``: where the explorer's curves go, one row per episode at its last environment step:
    the RND, critic and actor losses and the intrinsic reward averaged over the episode's updates, the
    number of updates and episodes so far and env steps/s (a :class:`~tdflow.training.logging.Logger` of
    ``log_dir``, or ``logger``; neither: none).
    """
    if cfg.domain in ea.OGBENCH_DOMAINS:
        return collect_ogbench(cfg, progress)
    _check(cfg)
    out = Path(cfg.out)
    buffer = out / "buffer"
    env = ea.make_env(cfg.domain, cfg.seed)
    spec = env.spec
    episode_len = min(cfg.episode_len or spec.episode_len, spec.episode_len)
    explorer = _Explorer(cfg, spec.obs_dim, spec.action_dim, episode_len)
    step, index = 0, 0
    log = make_logger(log_dir, logger, config={"domain": cfg.domain, "algo": cfg.algo, "steps": cfg.steps,
                                               "seed": cfg.seed, "preset": cfg.preset, **cfg.overrides})
    start = time.perf_counter()
    bar = progress_bar(total=cfg.steps, desc=f"collect {cfg.domain}/{cfg.algo}", unit="step", disable=not progress,
               mininterval=1.0, smoothing=0.05)
    log.start(0)
    try:
        while step < cfg.steps:
            length = min(episode_len, cfg.steps - step)  # the last episode may be shorter
            obs_rows = np.zeros((length + 1, spec.obs_dim), np.float32)
            act_rows = np.zeros((length + 1, spec.action_dim), np.float32)
            rew_rows = np.zeros((length + 1, 1), np.float32)
            phys_rows = np.zeros((length + 1, spec.physics_dim), np.float64)
            obs_rows[0], phys_rows[0] = env.reset(), env.get_state()  # row 0: reset, zero action, reward 0
            for k in range(1, length + 1):
                a = explorer.act(obs_rows[k - 1], step)
                obs, reward, _ = env.step(a)
                obs_rows[k], act_rows[k], rew_rows[k], phys_rows[k] = obs, a, reward, env.get_state()
                step += 1
                explorer.after_step(step)
            write_episode(buffer, index, make_episode(obs_rows, act_rows, rew_rows, phys_rows))
            explorer.end_episode(obs_rows, act_rows)
            index += 1
            bar.update(length)
            if explorer.metrics:
                bar.set_postfix(intr=f"{explorer.metrics['intr_reward']:.2f}", upd=explorer.num_updates)
            log.log(step, {**explorer.mean_metrics(), "updates": explorer.num_updates, "episodes": index,
                           "steps_per_s": step / (time.perf_counter() - start)})
    finally:
        bar.close()
        log.close()
    wall = time.perf_counter() - start
    sim = ea.throughput(cfg.domain, cfg.sim_steps) if cfg.sim_steps > 0 else None
    meta = _metadata(cfg, explorer, spec, index, wall, sim)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metadata.json").write_text(json.dumps(meta, indent=2))
    return CollectResult(buffer, index, step, wall, step / wall, sim, meta)


def _metadata(cfg: CollectConfig, explorer: _Explorer, spec: Any, num_episodes: int, wall: float,
              sim: float | None) -> dict[str, Any]:
    return {
        "format": "exorl",
        "domain": cfg.domain,
        "env": spec.name,
        "algo": cfg.algo,
        "preset": cfg.preset if cfg.algo == "rnd" else None,
        "seed": cfg.seed,
        "steps": cfg.steps,
        "num_episodes": num_episodes,
        "episode_len": cfg.episode_len or spec.episode_len,
        "rnd_config": asdict(explorer.rnd_cfg) if explorer.rnd_cfg is not None else None,
        "num_updates": explorer.num_updates,
        "device": str(explorer.device) if explorer.agent is not None else "cpu",
        "torch_threads": torch.get_num_threads(),
        "versions": versions(),
        "wall_s": round(wall, 2),
        "steps_per_s": round(cfg.steps / wall, 1),
        "sim_steps_per_s": round(sim, 1) if sim is not None else None,
        "command": " ".join(sys.argv),
    }
