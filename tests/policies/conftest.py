"""Shared fixtures: a small real maze dataset generated in the simulator (nothing mocked)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


def maze_rollouts(task: str, episodes: int, seed: int, switch: float = 0.1) -> dict[str, np.ndarray]:
    """Transitions of a sticky uniform-random walk (new action with prob ``switch``) in the real maze.

    Returns obs / next_obs ``(N, 4)``, action ``(N, 2)``, reward ``(N,)`` = env reward r(s', a), and
    the physics states ``(N + episodes, 4)`` row-aligned per episode for ExORL files.
    """
    from tdflow.envs import make

    env = make(task, seed=seed)
    rng = np.random.default_rng(seed)
    out: dict[str, list[np.ndarray]] = {"obs": [], "action": [], "next_obs": [], "reward": []}
    for _ in range(episodes):
        o, last = env.reset(), False
        a = rng.uniform(-1, 1, 2)
        while not last:
            if rng.random() < switch:
                a = rng.uniform(-1, 1, 2)
            o2, r, last = env.step(a)
            for k, v in (("obs", o), ("action", a), ("next_obs", o2), ("reward", r)):
                out[k].append(np.asarray(v))
            o = o2
    return {k: np.asarray(v, dtype=np.float32) for k, v in out.items()}


@pytest.fixture(scope="session")
def maze_small() -> dict[str, np.ndarray]:
    """4 episodes (4,000 transitions) of maze-reach_top_left."""
    return maze_rollouts("maze-reach_top_left", episodes=4, seed=0)


@pytest.fixture(autouse=True, scope="session")
def _one_thread() -> None:
    """The CI machine's cores are shared: OpenMP with >1 thread under contention is many times slower."""
    import torch

    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def rollouts():
    """The :func:`maze_rollouts` generator, for tests that need another task or size."""
    return maze_rollouts
