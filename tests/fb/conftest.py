"""Fixtures for the FB tests: small real maze data from the simulator (nothing mocked)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


def maze_walk(episodes: int, seed: int, switch: float = 0.1, task: str = "maze-reach_top_left"):
    """Transitions of a sticky uniform-random walk (new action with prob ``switch``) in the real maze.

    Returns a ``tdflow.Transitions`` of env observations ``(N, 4)`` and actions ``(N, 2)``.
    """
    from tdflow.envs import make
    from tdflow.types import Transitions

    env, rng = make(task, seed=seed), np.random.default_rng(seed)
    obs, act, nxt = [], [], []
    for _ in range(episodes):
        o, last, a = env.reset(), False, rng.uniform(-1, 1, 2)
        while not last:
            if rng.random() < switch:
                a = rng.uniform(-1, 1, 2)
            o2, _, last = env.step(a)
            obs.append(o), act.append(a), nxt.append(o2)
            o = o2
    return Transitions(np.array(obs, np.float32), np.array(act, np.float32), np.array(nxt, np.float32))


@pytest.fixture(scope="session")
def maze_data():
    """4 episodes (4,000 transitions) of a sticky random walk in the maze."""
    return maze_walk(episodes=4, seed=0)


@pytest.fixture(scope="session")
def tiny_fb(maze_data):
    """A tiny FB model trained 50 steps on ``maze_data`` (goal_prob 0.5, d = 16)."""
    from tdflow.fb import train_fb

    return train_fb(maze_data, "maze", preset="tiny", steps=50, seed=0, progress=False)


@pytest.fixture(scope="session")
def walk():
    """The :func:`maze_walk` generator, for tests that need another size."""
    return maze_walk
