"""The few things ``tdflow.data`` needs from ``tdflow.envs``, in one place.

``tdflow.envs`` is imported lazily (it pulls in dm_control and MuJoCo), so that reading and writing
episode files stays cheap.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from tdflow.errors import TdflowError

# the built-in domains, then OGBench's point mazes (tdflow.envs.ogbench; the ``ogbench`` extra)
OGBENCH_DOMAINS: tuple[str, ...] = ("ogbench-pointmaze-medium", "ogbench-pointmaze-large")
DOMAINS: tuple[str, ...] = ("maze", "walker", "cheetah", "quadruped", *OGBENCH_DOMAINS)
# ExORL's dataset folder names (datasets/DOMAIN/ALGO/buffer) -> tdflow domains.
EXORL_DOMAINS: dict[str, str] = {"point_mass_maze": "maze", "maze": "maze", "walker": "walker",
                                 "cheetah": "cheetah", "quadruped": "quadruped"}


def _envs() -> Any:
    # start-up cost: tdflow.envs loads MuJoCo and dm_control; reading data needs neither
    import tdflow.envs

    return tdflow.envs


def check_domain(domain: str) -> str:
    """Return ``domain`` if it is one of :data:`DOMAINS`, else raise."""
    if domain not in DOMAINS:
        raise TdflowError(f"unknown domain {domain!r}; choose from {', '.join(DOMAINS)}")
    return domain


def check_task(task: str, domain: str | None = None) -> str:
    """Full task name (``"loop"`` + domain ``maze`` -> ``"maze-loop"``); unknown names raise."""
    if domain is not None and "-" not in task:
        task = f"{check_domain(domain)}-{task}"
    _envs().domain_of(task)  # raises TdflowError "unknown task ..." with suggestions
    return task


def domain_of(task: str) -> str:
    """Domain of a full task name."""
    return str(_envs().domain_of(task))


def collect_task(domain: str) -> str:
    """The task whose env the collectors run: the first task of the domain (rewards are relabelled
    later, and every task of a domain has the same dynamics)."""
    check_domain(domain)
    return next(t for t in _envs().all_task_names() if domain_of(t) == domain)


def make_env(domain: str, seed: int) -> Any:
    """A ``tdflow.envs.Env`` of the domain's collection task."""
    return _envs().make(collect_task(domain), seed=seed)


@cache
def domain_dims(domain: str) -> tuple[int, int, int]:
    """``(obs_dim, action_dim, physics_dim)`` of a domain, read from its env spec (OGBench's point mazes: known
    without building one, so that a dataset's domain is inferred without the optional package)."""
    if domain in OGBENCH_DOMAINS:
        return 2, 2, 4
    spec = _envs().task_spec(collect_task(domain))
    return int(spec.obs_dim), int(spec.action_dim), int(spec.physics_dim)


def ghm_state(domain: str, obs: np.ndarray, physics: np.ndarray, dtype: Any = np.float32) -> np.ndarray:
    """GHM states ``(N, state_dim)`` of observations ``(N, obs_dim)`` and physics ``(N, physics_dim)``."""
    return np.asarray(_envs().ghm_state(domain, np.asarray(obs), np.asarray(physics)), dtype)


def reward_fn(task: str) -> Callable[..., Any]:
    """``tdflow.envs.reward_fn(task)`` (batched over GHM states, ctrl = 0 when actions are None)."""
    return _envs().reward_fn(task)


def throughput(domain: str, steps: int = 2000) -> float:
    """Simulator-only steps/s of a domain (random actions), measured by ``tdflow.envs``."""
    return float(_envs().throughput(domain, steps))


@cache
def envs_hash() -> str:
    """Short hash of the ``tdflow.envs`` sources and assets; derived caches (GHM states, relabelled
    rewards) carry it in their names, so a change to a reward or state definition invalidates them."""
    # start-up cost: tdflow.envs loads MuJoCo and dm_control; reading data needs neither
    import tdflow.envs

    root = Path(tdflow.envs.__file__).parent
    h = hashlib.sha1()
    for f in sorted([*root.glob("*.py"), *root.glob("assets/*.xml")]):
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:10]
