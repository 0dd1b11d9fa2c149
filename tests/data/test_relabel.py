"""Relabelled rewards equal the simulator's reward of s' after ExORL's reset-to-physics (ctrl = 0)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import tdflow.envs as envs
from tdflow.data import load


def simulator_relabel(task: str, physics: np.ndarray) -> np.ndarray:
    """ExORL relabelling done by the simulator itself: reset to each stored state (ctrl = 0) and ask
    the task for its reward."""
    env = envs.make(task, seed=0)
    out = np.empty(len(physics))
    for i, p in enumerate(physics):
        env.reset_to(p)
        out[i] = env.task.get_reward(env.physics)
    return out


@pytest.mark.parametrize("task", ["maze-reach_top_left", "maze-loop", "maze-fast_slow",
                                  "maze-reach_bottom_left_long"])
def test_maze_relabel_matches_simulator(maze_dir: Path, task: str) -> None:
    ds = load(maze_dir, task=task)
    assert ds.task == task and ds.reward.dtype == np.float32
    expected = simulator_relabel(task, np.asarray(ds.next_physics))
    # float32 storage of the observation limits agreement to ~1e-6 of the reward scale
    np.testing.assert_allclose(ds.reward, expected, rtol=1e-4, atol=1e-5)


def test_short_task_name_and_reach_near_goal(maze_dir: Path) -> None:
    ds = load(maze_dir, task="reach_top_left", domain="maze")  # "reach_top_left" -> maze-reach_top_left
    assert ds.task == "maze-reach_top_left"
    # The data start in the top-left room, next to this goal, so the reward is not all zero:
    # the comparison above is not vacuous.
    assert float(np.max(ds.reward)) > 1e-3


@pytest.mark.parametrize("task", ["cheetah-run", "cheetah-flip"])
def test_dmc_relabel_matches_simulator(cheetah_dir: Path, task: str) -> None:
    ds = load(cheetah_dir, task=task)
    expected = simulator_relabel(task, np.asarray(ds.next_physics))
    assert np.abs(expected).max() > 1e-4  # non-trivial rewards
    np.testing.assert_allclose(ds.reward, expected, rtol=1e-4, atol=1e-5)


def test_relabel_is_cached(maze_dir: Path) -> None:
    ds = load(maze_dir, task="maze-square")
    files = sorted(p.name for p in ds.cache.glob("reward_maze-square_*.npy"))
    assert len(files) == 1
    again = load(maze_dir, task="maze-square")
    assert isinstance(again.reward, np.memmap) and np.array_equal(again.reward, ds.reward)
