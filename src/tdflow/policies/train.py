"""From an offline dataset folder to a saved, frozen TD3 policy for one task."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tdflow.data import load
from tdflow.envs import domain_of, reward_fn, task_spec
from tdflow.errors import TdflowError
from tdflow.policies.io import TD3Policy
from tdflow.policies.td3 import OfflineArrays, TD3Config, train_td3
from tdflow.training.logging import Logger

REWARD_MODES = ("online", "exorl")
_CHUNK = 200_000


def load_offline(path: str | Path, task: str, device: str = "cpu", reward: str = "online") -> OfflineArrays:
    """Load an ExORL-format dataset with rewards for ``task`` (``tdflow.data.load``).

    Args:
        reward: ``"online"`` (default): ``r(s', a)`` with the recorded action as control, i.e. the reward
            the simulator pays (metamotivo's relabelling); ``"exorl"``: the dataset's ExORL relabelling,
            where ctrl = 0 so the maze reach tasks' ``small_control`` term is always 1. The two differ
            only for tasks whose reward depends on the action (the maze reach tasks).

    Returns float32 tensors obs/action/next_obs ``(N, ·)``, reward and discount ``(N,)``.
    """
    if reward not in REWARD_MODES:
        raise TdflowError(f"reward mode must be one of {', '.join(REWARD_MODES)}, got {reward!r}")
    ds = load(path, task=task)
    r = ds.reward
    if reward == "online" and ds.domain == "maze":  # DMC rewards here ignore the action
        fn = reward_fn(task)
        r = np.concatenate([
            np.asarray(fn(np.asarray(ds.next_state[i:i + _CHUNK], np.float64), np.asarray(ds.action[i:i + _CHUNK])))
            for i in range(0, len(ds), _CHUNK)
        ])
    return OfflineArrays.from_arrays(ds.obs, ds.action, r, ds.next_obs, ds.discount, device=device)


def train_policy(
    data: OfflineArrays, task: str, config: TD3Config, seed: int = 0, progress: bool = True,
    log_dir: str | Path | None = None, logger: Logger | None = None,
) -> tuple[TD3Policy, dict[str, float]]:
    """Train TD3(+BC) on ``data`` and wrap the actor as a frozen CPU :class:`TD3Policy` for ``task``.

    ``log_dir`` / ``logger``: where the training curves go (:func:`~tdflow.policies.td3.train_td3`)."""
    spec = task_spec(task)
    if data.obs.shape[1] != spec.obs_dim or data.action.shape[1] != spec.action_dim:
        raise TdflowError(
            f"{task}: dataset has obs_dim {data.obs.shape[1]}, action_dim {data.action.shape[1]}; "
            f"the env has {spec.obs_dim}, {spec.action_dim}"
        )
    agent, summary = train_td3(data, config, seed=seed, progress=progress, log_dir=log_dir, logger=logger)
    actor = agent.policy_actor.to("cpu")
    meta: dict[str, Any] = {
        "task": task,
        "domain": domain_of(task),
        "algo": "td3+bc" if config.alpha_bc > 0 else "td3",
        "config": config.to_dict(),
        "seed": int(seed),
        "num_transitions": int(data.obs.shape[0]),
        "normalization": {"mean": actor.obs_mean.tolist(), "std": actor.obs_std.tolist()},
        "train": {k: float(v) for k, v in summary.items() if np.isfinite(v)},
    }
    return TD3Policy(actor, meta), summary
