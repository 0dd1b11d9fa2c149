"""The scripted maze controllers: they beat a random policy clearly on every task, in the real simulator."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdflow.envs import make
from tdflow.envs.names import MAZE_TASKS
from tdflow.errors import TdflowError
from tdflow.policies import RandomPolicy, evaluate_return
from tdflow.policies.scripted import ScriptedMazePolicy, descent_steps, track

STEPS = 400  # of the 1000 in an episode: enough to reach every goal (bottom_right and the long tour last)


def _partial_returns(policy, task: str, seeds: range, steps: int = STEPS) -> np.ndarray:
    """Sum of the simulator's rewards over the first ``steps`` steps of the episodes at env ``seeds``."""
    out = []
    for seed in seeds:
        env = make(task, seed=seed)
        obs, total = env.reset(), 0.0
        for _ in range(steps):
            obs, r, _ = env.step(np.asarray(policy(obs[None]), np.float64)[0])
            total += r
        out.append(total)
    return np.asarray(out)


@pytest.mark.parametrize("short", MAZE_TASKS)
def test_scripted_beats_random(short: str) -> None:
    task = f"maze-{short}"
    seeds = range(7000, 7002)  # neither the validation (5000-5009) nor the reporting (1000-1009) seeds
    scripted = _partial_returns(ScriptedMazePolicy(task), task, seeds)
    rand = _partial_returns(RandomPolicy(2, seed=0), task, seeds)
    # Every episode, not just the mean: 50 reward units (a reach goal held for 50 of the 400 steps) above the
    # random walk's best episode. Measured: 68-368 for the scripted episodes, at most 89 for the random ones.
    assert scripted.min() > rand.max() + 50.0, (scripted, rand)


def test_through_evaluate_return() -> None:
    r = evaluate_return(ScriptedMazePolicy("maze-square"), "maze-square", episodes=1, seed=7000)
    assert r.shape == (1,) and r[0] > 800.0  # ~950 measured; a random walk gets ~10


def test_actions_and_tracking() -> None:
    pol = ScriptedMazePolicy("maze-loop")
    obs = np.random.default_rng(0).uniform(-0.29, 0.29, size=(64, 4)).astype(np.float32)
    obs[:, 2:] *= 0.3
    a = pol(obs)
    assert a.shape == (64, 2) and a.dtype == np.float32 and np.abs(a).max() <= 1.0
    assert np.array_equal(a, pol(obs.copy()))  # stateless and deterministic
    assert isinstance(pol(torch.from_numpy(obs)), torch.Tensor)
    # The tracker holds a steady velocity with the exact constant control: v = 0.1 u.
    np.testing.assert_allclose(track(np.array([[0.05, -0.1]]), np.array([[0.05, -0.1]])), [[0.5, -1.0]])
    assert descent_steps(0.0) == 0 and descent_steps(0.015) == 18


def test_wrong_task() -> None:
    with pytest.raises(TdflowError, match="maze tasks only"):
        ScriptedMazePolicy("walker-run")
    with pytest.raises(TdflowError, match="cannot run maze-square"):
        evaluate_return(ScriptedMazePolicy("maze-loop"), "maze-square", episodes=1)
