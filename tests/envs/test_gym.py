"""The Gymnasium wrapper steps exactly as tdflow.envs does, for the maze, OGBench's point mazes and the toy worlds."""

from __future__ import annotations

import os
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

gymnasium = pytest.importorskip("gymnasium")

import tdflow.gym  # noqa: E402
from tdflow import envs  # noqa: E402
from tdflow.errors import TdflowError  # noqa: E402


def _check(env: object) -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "unbounded Box" advice: the observations are unbounded
        check_env(env, skip_render_check=True)


def test_maze_round_trip_matches_the_tdflow_env() -> None:
    env = tdflow.gym.make("maze-loop")
    _check(env)
    assert env.observation_space.shape == (4,) and env.action_space.shape == (2,)
    assert env.action_space.low.tolist() == [-1.0, -1.0] and env.action_space.high.tolist() == [1.0, 1.0]
    ref = envs.make("maze-loop", seed=7)
    obs, info = env.reset(seed=7)
    np.testing.assert_array_equal(obs, ref.reset())
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    np.testing.assert_array_equal(info["physics"], ref.get_state())
    actions = np.random.default_rng(0).uniform(-1, 1, (25, 2)).astype(np.float32)
    start = None
    for k, a in enumerate(actions):
        obs, reward, terminated, truncated, info = env.step(a)
        r_obs, r_reward, _ = ref.step(a)
        np.testing.assert_array_equal(obs, r_obs)
        assert reward == r_reward and terminated is False and truncated is False
        np.testing.assert_array_equal(info["state"], ref.ghm_state())
        if k == 9:
            start = (info["physics"].copy(), obs.copy())
    # reset to a stored physics state, then the same actions give the same states
    assert start is not None
    obs, _ = env.reset(options={"physics": start[0]})
    np.testing.assert_array_equal(obs, start[1])


def test_episode_end_is_a_truncation_and_step_after_it_raises() -> None:
    env = tdflow.gym.make("maze-loop")
    env.reset(seed=0)
    env.env.spec = envs.EnvSpec(**{**env.env.spec.__dict__, "episode_len": 3})  # a short episode
    flags = [env.step(np.zeros(2))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]
    with pytest.raises(TdflowError, match="the episode is over"):
        env.step(np.zeros(2))


def test_every_world_registers_with_gymnasium() -> None:
    ids = tdflow.gym.register_all()
    assert len(ids) == len(envs.all_task_names()) + 2 and "tdflow/maze-loop-v0" in ids
    assert "tdflow/ogbench-pointmaze-large-task3-v0" in ids
    assert tdflow.gym.register_all() == ids  # idempotent
    env = gymnasium.make("tdflow/walker-run-v0")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (24,) and env.action_space.shape == (6,)
    with pytest.raises(TdflowError, match="unknown task"):
        tdflow.gym.make("maze-lop")


@pytest.mark.parametrize("name", ["ogbench-pointmaze-medium-task1", "ogbench-pointmaze-large-task4"])
def test_ogbench_tasks_match_the_tdflow_env(name: str) -> None:
    pytest.importorskip("ogbench")
    env = tdflow.gym.make(name)
    _check(env)
    assert env.observation_space.shape == (2,) and env.action_space.shape == (2,)
    ref = envs.make(name, seed=5)
    obs, info = env.reset(seed=5)
    np.testing.assert_array_equal(obs, ref.reset())
    assert obs.dtype == np.float32 and info["physics"].shape == (4,)
    for a in np.random.default_rng(1).uniform(-1, 1, (20, 2)).astype(np.float32):
        obs, reward, terminated, truncated, info = env.step(a)
        r_obs, r_reward, _ = ref.step(a)
        np.testing.assert_array_equal(obs, r_obs)
        np.testing.assert_array_equal(info["state"], ref.ghm_state())
        assert reward == r_reward and terminated is False and truncated is False
    physics, last = info["physics"].copy(), obs.copy()
    np.testing.assert_array_equal(env.reset(options={"physics": physics})[0], last)
    env.close()
    ref.close()
    assert f"tdflow/{name}-v0" in tdflow.gym.register_all()
    registered = gymnasium.make(f"tdflow/{name}-v0")
    assert registered.reset(seed=5)[0].shape == (2,)
    registered.close()


@pytest.mark.parametrize("name", tdflow.gym.TOY_WORLDS)
def test_toy_worlds(name: str) -> None:
    env = tdflow.gym.make(name, episode_len=5)
    _check(env)
    obs, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    np.testing.assert_array_equal(obs, again)
    assert obs.shape == env.observation_space.shape
    truncated = [env.step(env.action_space.sample())[3] for _ in range(5)]
    assert truncated == [False] * 4 + [True]
    with pytest.raises(TdflowError, match="episode is over"):
        env.step(env.action_space.sample())
    with pytest.raises(TdflowError, match="episode_len"):
        tdflow.gym.make(name, episode_len=0)
