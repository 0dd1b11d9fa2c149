"""Monte-Carlo ground truth for the successor measure (paper §5.3, Appendix C.1), cached on disk.

Protocol:
1. Draw ``num_starts`` (64) start states from the task's initial distribution: ``make(task, seed)``
   and ``reset()`` repeated, recording the exact physics state of each.
2. From each exact physics state roll out the deterministic policy for ``horizon`` (1,000) steps.
   The ``num_starts`` environments run in lockstep, so the policy is called once per step on a batch.
3. Resample ``num_samples`` (2,048) states per rollout with replacement at offsets
   ``t ~ Geometric(1−γ)`` truncated to ``{1..H}`` (:mod:`tdflow.eval.geometric`).

Rewards: ``rewards[i, k] = reward_fn(task)(S_{k+1})`` (ctrl = 0; see ``docs/evaluation.md``) and
``returns[i] = Σ_{k=0}^{H−1} γ^k rewards[i, k]`` (``Ṽ_MC``). The simulator's own per-step rewards,
which see ``ctrl = a_k``, are kept as ``sim_rewards`` for reference and checks.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdflow import envs
from tdflow.errors import TdflowError, check_gamma
from tdflow.eval.geometric import resample_trajectories
from tdflow.progress import progress_bar
from tdflow.runs.hashing import file_sha256
from tdflow.training.checkpoint import remove_dead_temporaries

# Bump when the content or meaning of a cache file changes, so stale caches are never reused.
CACHE_VERSION = 1
DEFAULT_CACHE_DIR = Path(os.environ.get("TDFLOW_CACHE", "~/.cache/tdflow")).expanduser() / "ground_truth"

Policy = Callable[[Any], Any]

# Arrays stored in the npz; None-able ones may be absent.
_ARRAYS = ("start_physics", "start_obs", "start_states", "start_actions", "samples", "offsets",
           "rewards", "sim_rewards", "returns")
_OPTIONAL_ARRAYS = ("trajectory",)


@dataclass(frozen=True)
class GroundTruthKey:
    """Everything that determines a ground truth; its JSON is the cache key."""

    task: str
    policy_id: str
    gamma: float
    seed: int
    num_starts: int
    num_samples: int
    horizon: int
    version: int = CACHE_VERSION

    def filename(self) -> str:
        """A readable, filesystem-safe stem with a hash of the full key (policy ids may be paths)."""
        digest = hashlib.sha256(json.dumps(dataclasses.asdict(self), sort_keys=True).encode()).hexdigest()
        pid = re.sub(r"[^A-Za-z0-9._-]+", "_", self.policy_id)[-40:]
        return (f"{self.task}__{pid}__g{self.gamma!r}__s{self.seed}__{self.num_starts}x{self.num_samples}"
                f"__h{self.horizon}__{digest[:12]}")


@dataclass(frozen=True)
class GroundTruth:
    """Monte-Carlo ground truth for ``num_starts`` start states ``S = num_starts``, ``N = num_samples``.

    Attributes:
        key: the :class:`GroundTruthKey`.
        start_physics: ``(S, physics_dim)`` float64, exact simulator states ``s_0``.
        start_obs: ``(S, obs_dim)`` float32 observations of ``s_0``.
        start_states: ``(S, ds)`` float32 GHM states of ``s_0`` (what a GHM is conditioned on).
        start_actions: ``(S, da)`` float32, ``π(s_0)``.
        samples: ``(S, N, ds)`` float32 GHM states ``S_t``, ``t ~ Geometric(1−γ)`` on ``{1..H}``.
        offsets: ``(S, N)`` int64 stopping times ``t`` of ``samples``.
        rewards: ``(S, H)`` float64 ``reward_fn(task)(S_{k+1})`` with ctrl = 0.
        sim_rewards: ``(S, H)`` float64 rewards returned by ``Env.step`` (ctrl = ``a_k``).
        returns: ``(S,)`` float64 ``Ṽ_MC = Σ_k γ^k rewards[:, k]``.
        trajectory: ``(S, H+1, ds)`` float32 GHM states ``S_0..S_H``, or None if not kept.
    """

    key: GroundTruthKey
    start_physics: np.ndarray
    start_obs: np.ndarray
    start_states: np.ndarray
    start_actions: np.ndarray
    samples: np.ndarray
    offsets: np.ndarray
    rewards: np.ndarray
    sim_rewards: np.ndarray
    returns: np.ndarray
    trajectory: np.ndarray | None = None

    @property
    def gamma(self) -> float:
        return self.key.gamma

    @property
    def task(self) -> str:
        return self.key.task

    @property
    def num_starts(self) -> int:
        return int(self.samples.shape[0])

    @property
    def num_samples(self) -> int:
        return int(self.samples.shape[1])

    @property
    def state_dim(self) -> int:
        return int(self.samples.shape[2])

    def save(self, path: str | Path) -> Path:
        """Write ``<path>.npz`` and the JSON sidecar ``<path>.json`` atomically (tmp + rename).

        The sidecar is written last and holds the npz's SHA-256, so a half-written or altered npz is
        detected on load instead of being used.
        """
        stem = _stem(path)
        stem.parent.mkdir(parents=True, exist_ok=True)
        arrays = {n: getattr(self, n) for n in _ARRAYS}
        if self.trajectory is not None:
            arrays["trajectory"] = self.trajectory
        npz, meta = _with(stem, ".npz"), _with(stem, ".json")
        # what killed saves of this ground truth left behind (their process is gone) goes first
        remove_dead_temporaries(stem.parent, f".{glob.escape(stem.name)}.*.tmp.*",
                                re.compile(rf"\.{re.escape(stem.name)}\.(?P<pid>\d+)\.tmp\.(?:npz|json)"))
        tmp = stem.with_name(f".{stem.name}.{os.getpid()}.tmp.npz")
        tmp_json = stem.with_name(f".{stem.name}.{os.getpid()}.tmp.json")
        try:
            np.savez(tmp, **arrays)
            digest = file_sha256(tmp)
            os.replace(tmp, npz)
            sidecar = {"key": dataclasses.asdict(self.key), "npz_sha256": digest,
                       "shapes": {n: list(a.shape) for n, a in arrays.items()},
                       "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                       "mean_return": float(self.returns.mean())}
            tmp_json.write_text(json.dumps(sidecar, indent=1))
            os.replace(tmp_json, meta)
        finally:  # a save that failed partway (disk full) leaves no temporary file
            tmp.unlink(missing_ok=True)
            tmp_json.unlink(missing_ok=True)
        return npz

    @classmethod
    def load(cls, path: str | Path) -> GroundTruth:
        """Load a ground truth written by :meth:`save` (``path`` with or without ``.npz``/``.json``).

        Raises:
            TdflowError: a file is missing, unreadable, fails its checksum or has inconsistent shapes.
        """
        stem = _stem(path)
        npz, meta = _with(stem, ".npz"), _with(stem, ".json")
        for p in (npz, meta):
            if not p.is_file():
                raise TdflowError(f"ground truth file {p} does not exist")
        try:
            sidecar = json.loads(meta.read_text())
            key = GroundTruthKey(**sidecar["key"])
            digest = sidecar["npz_sha256"]
        except (ValueError, KeyError, TypeError) as e:
            raise TdflowError(f"ground truth sidecar {meta} is corrupt ({type(e).__name__}: {e}); "
                              "delete it to recompute") from None
        if file_sha256(npz) != digest:
            raise TdflowError(f"ground truth file {npz} does not match the checksum in {meta.name} "
                              "(corrupt or overwritten); delete both to recompute")
        try:
            with np.load(npz, allow_pickle=False) as data:
                arrays = {n: data[n] for n in _ARRAYS}
                for n in _OPTIONAL_ARRAYS:
                    arrays[n] = data[n] if n in data.files else None
        except (OSError, ValueError, KeyError) as e:
            raise TdflowError(f"ground truth file {npz} is unreadable ({e}); delete it to recompute") from None
        gt = cls(key=key, **arrays)
        gt._check_shapes(str(npz))
        return gt

    def _check_shapes(self, where: str) -> None:
        S, N, ds = self.samples.shape
        H = self.key.horizon
        want = {"samples": (self.key.num_starts, self.key.num_samples), "offsets": (S, N),
                "rewards": (S, H), "sim_rewards": (S, H), "returns": (S,), "start_states": (S, ds)}
        for name, shape in want.items():
            got = getattr(self, name).shape[: len(shape)]
            if got != shape:
                raise TdflowError(f"ground truth {where}: {name} has shape {got}, expected {shape}")
        if self.trajectory is not None and self.trajectory.shape != (S, H + 1, ds):
            raise TdflowError(f"ground truth {where}: trajectory has shape {self.trajectory.shape}, "
                              f"expected {(S, H + 1, ds)}")


def _stem(path: str | Path) -> Path:
    """``path`` without a trailing ``.npz``/``.json`` (stems contain dots, e.g. ``g0.99``)."""
    p = Path(path).expanduser()
    return p.with_name(p.name[: -len(p.suffix)]) if p.suffix in (".npz", ".json") else p


def _with(stem: Path, suffix: str) -> Path:
    return stem.with_name(stem.name + suffix)


def _check_positive(value: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise TdflowError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def call_policy(policy: Policy, obs: np.ndarray, action_dim: int, policy_id: str, step: int) -> np.ndarray:
    """Call a batched policy on ``obs (N, obs_dim)`` float32 and validate ``(N, action_dim)`` finite."""
    a = policy(obs)
    if isinstance(a, torch.Tensor):
        a = a.detach().cpu().numpy()
    a = np.asarray(a, dtype=np.float64)
    if a.shape != (obs.shape[0], action_dim):
        raise TdflowError(f"policy {policy_id!r} returned actions of shape {a.shape} at step {step}, "
                          f"expected {(obs.shape[0], action_dim)}")
    if not np.isfinite(a).all():
        raise TdflowError(f"policy {policy_id!r} returned NaN or inf actions at step {step}")
    return a


def rollout(task: str, policy: Policy, num_starts: int, horizon: int, seed: int = 0,
            policy_id: str = "policy", progress: bool = True) -> dict[str, np.ndarray]:
    """Draw start states and roll the policy out from each, all environments in lockstep.

    Returns:
        dict with ``start_physics (S, physics_dim)``, ``start_obs (S, obs_dim)``,
        ``start_actions (S, da)``, ``trajectory (S, H+1, ds)`` GHM states ``S_0..S_H`` (float32) and
        ``sim_rewards (S, H)``.
    """
    domain = envs.domain_of(task)  # unknown task names raise TdflowError here
    drawer = envs.make(task, seed=seed)
    spec = drawer.spec
    if horizon > spec.episode_len:
        raise TdflowError(f"horizon {horizon} exceeds the episode length {spec.episode_len} of {task}")
    start_physics = np.empty((num_starts, spec.physics_dim))
    for i in range(num_starts):
        drawer.reset()
        start_physics[i] = drawer.get_state()
    # One environment per start so that each keeps its own simulator state between policy calls.
    worlds = [envs.make(task, seed=seed + 1 + i) for i in range(num_starts)]
    obs = np.stack([w.reset_to(start_physics[i]) for i, w in enumerate(worlds)]).astype(np.float32)
    start_obs = obs.copy()
    phys = np.stack([w.get_state() for w in worlds])
    traj = np.empty((num_starts, horizon + 1, spec.state_dim), dtype=np.float32)
    traj[:, 0] = envs.ghm_state(domain, obs, phys)
    sim_rewards = np.empty((num_starts, horizon))
    start_actions = None
    for k in progress_bar(range(horizon), desc=f"ground truth {task}", unit="step", disable=not progress,
                  file=sys.stderr, mininterval=1.0):
        a = call_policy(policy, obs, spec.action_dim, policy_id, k)
        if k == 0:
            start_actions = a.astype(np.float32)
        for i, w in enumerate(worlds):
            o, r, _ = w.step(a[i])
            obs[i] = o
            sim_rewards[i, k] = r
        phys = np.stack([w.get_state() for w in worlds])
        traj[:, k + 1] = envs.ghm_state(domain, obs, phys)
    assert start_actions is not None
    return {"start_physics": start_physics, "start_obs": start_obs, "start_actions": start_actions,
            "trajectory": traj, "sim_rewards": sim_rewards}


def compute_ground_truth(key: GroundTruthKey, policy: Policy, keep_trajectory: bool = True,
                         progress: bool = True) -> GroundTruth:
    """Run the protocol for ``key`` (no cache). See :func:`ground_truth`."""
    roll = rollout(key.task, policy, key.num_starts, key.horizon, key.seed, key.policy_id, progress)
    traj = roll["trajectory"]
    S, H1, ds = traj.shape
    reward = envs.reward_fn(key.task)
    rewards = np.asarray(reward(traj[:, 1:].reshape(-1, ds)), dtype=np.float64).reshape(S, H1 - 1)
    discounts = key.gamma ** np.arange(H1 - 1, dtype=np.float64)
    rng = np.random.default_rng([key.seed, 0x67726F756E64])  # stream separate from the env seeds
    samples, offsets = resample_trajectories(traj, key.gamma, key.num_samples, rng)
    return GroundTruth(key=key, start_physics=roll["start_physics"], start_obs=roll["start_obs"],
                       start_states=traj[:, 0].copy(), start_actions=roll["start_actions"],
                       samples=samples.astype(np.float32), offsets=offsets, rewards=rewards,
                       sim_rewards=roll["sim_rewards"], returns=rewards @ discounts,
                       trajectory=traj if keep_trajectory else None)


def ground_truth(task: str, policy: Policy, gamma: float, seed: int = 0, policy_id: str = "policy",
                 num_starts: int = 64, horizon: int = 1000, num_samples: int = 2048,
                 cache_dir: str | Path | None = DEFAULT_CACHE_DIR, keep_trajectory: bool = True,
                 progress: bool = True) -> GroundTruth:
    """Monte-Carlo ground truth of ``m^π(·|s_0, π(s_0))`` for ``num_starts`` start states, cached.

    Args:
        task: task name, e.g. ``"maze-loop"``.
        policy: deterministic batched policy ``obs (N, obs_dim) -> action (N, da)`` (numpy or torch).
        gamma: discount in (0, 1).
        seed: seed of the start-state draw (and of the resampling stream).
        policy_id: a name that identifies ``policy`` in the cache key; **it must change whenever
            the policy does**, or a stale cache is reused.
        num_starts, horizon, num_samples: the protocol sizes (paper: 64, 1000, 2048).
        cache_dir: directory of the cache, or None to disable caching.
        keep_trajectory: store the ``(S, H+1, ds)`` rollout states (off for big domains).
        progress: show a progress bar over the rollout steps.

    Returns:
        The :class:`GroundTruth`, loaded from ``cache_dir`` if a file for the same key exists.
    """
    key = GroundTruthKey(task=str(task), policy_id=str(policy_id), gamma=check_gamma(gamma),
                         seed=int(seed), num_starts=_check_positive(num_starts, "num_starts"),
                         num_samples=_check_positive(num_samples, "num_samples"),
                         horizon=_check_positive(horizon, "horizon"))

    envs.domain_of(key.task)  # validate the name before touching the cache
    path = None if cache_dir is None else Path(cache_dir).expanduser() / key.filename()
    if path is not None and _with(path, ".json").is_file():
        gt = GroundTruth.load(path)
        if gt.key != key:
            raise TdflowError(f"ground truth cache {path}.json holds key {gt.key}, expected {key}")
        if not keep_trajectory or gt.trajectory is not None:
            return gt
    gt = compute_ground_truth(key, policy, keep_trajectory=keep_trajectory, progress=progress)
    if path is not None:
        gt.save(path)
    return gt
