"""The OGBench point mazes through the ogbench package's own simulator (never mocked)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tdflow import envs
from tdflow.envs import ogbench as og
from tdflow.errors import TdflowError

pytest.importorskip("ogbench")

MEDIUM = "ogbench-pointmaze-medium"


def test_names_resolve_and_specs():
    assert og.task_names() == [f"{d}-task{k}" for d in og.DOMAINS for k in range(1, 6)]
    assert envs.all_task_names()[-10:] == og.task_names() and len(envs.task_names()) == 23
    assert envs.domain_of(f"{MEDIUM}-task3") == MEDIUM
    env = envs.make("ogbench-pointmaze-large-task2", seed=0)
    s = env.spec
    assert (s.obs_dim, s.action_dim, s.physics_dim, s.state_dim, s.episode_len) == (2, 2, 4, 2, 1000)
    with pytest.raises(TdflowError, match="did you mean ogbench-pointmaze-medium-task1"):
        envs.make("ogbench-pointmaze-medum-task1")


def test_tasks_come_from_the_package():
    import ogbench

    u = ogbench.make_env_and_datasets("pointmaze-medium-navigate-v0", env_only=True).unwrapped
    info = og.maze_info(MEDIUM)
    for k, t in enumerate(u.task_infos):
        np.testing.assert_allclose(info.goals[k], t["goal_xy"])
        np.testing.assert_allclose(info.starts[k], t["init_xy"])
    assert info.goal_tol == u._goal_tol == 1.0


def test_seeded_starts_and_reset_to():
    a, b = envs.make(f"{MEDIUM}-task1", seed=3), envs.make(f"{MEDIUM}-task1", seed=3)
    np.testing.assert_array_equal(a.reset(), b.reset())
    info = og.maze_info(MEDIUM)
    assert np.abs(a.observation() - info.starts[0]).max() <= info.start_noise
    for _ in range(5):
        a.step([0.3, -0.7])
    state, obs = a.get_state(), a.observation()
    np.testing.assert_array_equal(b.reset_to(state), obs)
    np.testing.assert_array_equal(a.step([1, 1])[0], b.step([1, 1])[0])
    with pytest.raises(TdflowError, match="physics state must have shape"):
        b.reset_to(np.zeros(3))


def test_reward_fn_matches_the_simulators_success_on_an_oracle_rollout():
    name = f"{MEDIUM}-task3"  # the shortest task: the oracle reaches the goal in ~100 steps
    env, pol = envs.make(name, seed=0), og.WaypointPolicy.for_task(name)
    obs = env.reset()
    states, states32, sim = [], [], []
    for _ in range(200):
        obs, r, _ = env.step(pol(obs))
        states.append(envs.ghm_state(MEDIUM, env.observation64()[None])[0])  # float64: exact
        states32.append(obs)
        sim.append(r)
    f = envs.reward_fn(name)
    ours = f(np.array(states))
    np.testing.assert_array_equal(ours, np.array(sim))
    # float32 observations (what data sets store) flip the indicator only right at the success distance
    assert (f(np.array(states32)) != ours).sum() <= 2
    assert 0 < ours.sum() < len(ours)  # reached the goal and stayed
    t = f(torch.tensor(np.array(states32)).reshape(10, 20, 2))
    assert t.shape == (10, 20) and t.dtype == torch.float32
    np.testing.assert_array_equal(t.reshape(-1).numpy(), f(np.array(states32)))
    np.testing.assert_array_equal(f(torch.tensor(np.array(states))).numpy(), ours)
    with pytest.raises(TdflowError, match="last dim 2"):
        f(np.zeros((3, 4)))


def test_oracle_reaches_every_medium_goal():
    for name in og.task_names()[:5]:
        assert og.success_rate(name, og.WaypointPolicy.for_task(name), episodes=2)["success"] == 1.0, name
