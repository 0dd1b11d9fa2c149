"""Returns of a policy in the simulator (the real env; nothing is mocked)."""

from __future__ import annotations

import sys
from contextlib import ExitStack
from typing import Any

import numpy as np
import torch

from tdflow.envs import make
from tdflow.errors import TdflowError
from tdflow.progress import progress_bar


def evaluate_return(
    policy: Any, task: str, episodes: int = 10, seed: int = 0, progress: bool = False
) -> np.ndarray:
    """Undiscounted return of ``policy`` over ``episodes`` full episodes of ``task``.

    Episode ``i`` runs in ``make(task, seed=seed + i)``; all episodes advance in lockstep so the
    policy is called once per step on an ``(episodes, obs_dim)`` numpy batch. The envs are closed when it
    returns or raises.

    Returns:
        ``(episodes,)`` float64 returns (sum of the env's rewards over ``episode_len`` steps).
    """
    if int(episodes) < 1:
        raise TdflowError(f"episodes must be >= 1, got {episodes!r}")
    # Every env built is closed on the way out, after the episodes or an error (of the policy, of a step,
    # of building a later env); an ExitStack closes the others even if one close raises.
    with ExitStack() as stack:
        envs = []
        for i in range(int(episodes)):
            env = make(task, seed=seed + i)
            stack.callback(env.close)
            envs.append(env)
        spec = envs[0].spec
        check = getattr(policy, "check_compatible", None)
        if check is not None:
            check(task=task, obs_dim=spec.obs_dim, action_dim=spec.action_dim, source=f"evaluate_return({task})")
        obs = np.stack([e.reset() for e in envs])
        returns = np.zeros(len(envs))
        done = False
        bar = stack.enter_context(progress_bar(total=spec.episode_len, desc=f"eval {task}", disable=not progress,
                                               file=sys.stderr, leave=False))
        while not done:
            action = policy(obs)
            if isinstance(action, torch.Tensor):
                action = action.cpu().numpy()
            action = np.asarray(action, dtype=np.float64).reshape(len(envs), spec.action_dim)
            steps = [e.step(a) for e, a in zip(envs, action)]
            obs = np.stack([s[0] for s in steps])
            returns += [s[1] for s in steps]
            done = all(s[2] for s in steps)
            bar.update(1)
    return returns


def format_returns(returns: np.ndarray) -> str:
    """``"mean ± std"`` (population std over episodes)."""
    r = np.asarray(returns, dtype=np.float64)
    return f"{r.mean():.1f} ± {r.std():.1f}"
