"""From an offline dataset folder to a saved, frozen TD3 policy for one task."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tdflow.errors import TdflowError
from tdflow.policies.io import TD3Policy
from tdflow.policies.td3 import OfflineArrays, TD3Config, train_td3


def load_offline(path: str | Path, task: str, device: str = "cpu") -> OfflineArrays:
    """Load an ExORL-format dataset with rewards relabelled for ``task`` (``tdflow.data.load``).

    Returns float32 tensors obs/action/next_obs and reward ``(N,)`` = r(s', a) for ``task``.
    """
    from tdflow import data as tdata

    if not hasattr(tdata, "load"):
        raise TdflowError("tdflow.data.load is not available in this build")
    ds = tdata.load(path, task=task)
    missing = [k for k in ("obs", "action", "next_obs", "reward") if getattr(ds, k, None) is None]
    if missing:
        raise TdflowError(f"{path}: dataset lacks {', '.join(missing)} for task {task!r}")
    discount = getattr(ds, "discount", None)
    return OfflineArrays.from_arrays(ds.obs, ds.action, ds.reward, ds.next_obs, discount, device=device)


def train_policy(
    data: OfflineArrays, task: str, config: TD3Config, seed: int = 0, progress: bool = True
) -> tuple[TD3Policy, dict[str, float]]:
    """Train TD3(+BC) on ``data`` and wrap the actor as a frozen CPU :class:`TD3Policy` for ``task``."""
    from tdflow.envs import domain_of, make

    spec = make(task).spec
    if data.obs.shape[1] != spec.obs_dim or data.action.shape[1] != spec.action_dim:
        raise TdflowError(
            f"{task}: dataset has obs_dim {data.obs.shape[1]}, action_dim {data.action.shape[1]}; "
            f"the env has {spec.obs_dim}, {spec.action_dim}"
        )
    agent, summary = train_td3(data, config, seed=seed, progress=progress)
    actor = agent.actor.to("cpu")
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
