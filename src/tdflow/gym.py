"""Gymnasium environments for every tdflow world (needs the ``gym`` extra: ``pip install 'tdflow[gym]'``).

::

    import tdflow.gym
    env = tdflow.gym.make("maze-loop", seed=0)        # any of the 33 tasks (`tdflow tasks`)
    obs, info = env.reset(seed=0)                      # info: "physics" (exact simulator state), "state" (GHM)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    env = tdflow.gym.make("ogbench-pointmaze-medium-task1")   # OGBench's point mazes (the ogbench extra)
    env = tdflow.gym.make("toy-ring")                  # the exact toy worlds: toy-linear-gaussian, toy-ring
    tdflow.gym.register_all()                          # gymnasium.make("tdflow/maze-loop-v0") and the like

Tasks step exactly as :class:`tdflow.envs.Env` (actions in [-1, 1], clipped; episodes of 1,000 steps that end
in a time-out, so ``terminated`` is always False and ``truncated`` is True on the last step). The OGBench tasks
are :class:`tdflow.envs.ogbench.OGBenchEnv` (the ``ogbench`` package's simulator, no termination at the goal;
the reward is OGBench's success; docs/ogbench.md).
``reset(options={"physics": state})`` starts from a stored physics state, as ``Env.reset_to`` does.
The toy worlds are reward-free (reward 0) and run ``episode_len`` steps (default 100) from their start
distribution. Observations are float32; the GHM state of each step is ``info["state"]``.

Importing this module without gymnasium raises a one-line :class:`~tdflow.errors.TdflowError` naming the extra.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from tdflow import envs
from tdflow.envs import toy
from tdflow.errors import TdflowError

try:
    import gymnasium
    from gymnasium import spaces
except ImportError:
    raise TdflowError("tdflow.gym needs the optional package 'gymnasium': pip install 'tdflow[gym]'") from None

TOY_WORLDS: tuple[str, ...] = ("toy-linear-gaussian", "toy-ring")
NAMESPACE = "tdflow"


def names() -> list[str]:
    """Every world :func:`make` builds: the 23 built-in tasks, the 10 OGBench tasks (they need the ``ogbench``
    extra to build), then the toy worlds."""
    return [*envs.all_task_names(), *TOY_WORLDS]


class TaskEnv(gymnasium.Env):
    """A tdflow task (:func:`tdflow.envs.make`) as a ``gymnasium.Env``."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, task: str, seed: int = 0, reward_variant: str | None = None) -> None:
        self._task, self._variant = task, reward_variant
        self.env = envs.make(task, seed=seed, reward_variant=reward_variant)
        spec = self.env.spec
        self.observation_space = spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (spec.action_dim,), np.float32)

    @property
    def spec_tdflow(self) -> Any:
        """The task's :class:`tdflow.envs.EnvSpec`."""
        return self.env.spec

    def _info(self) -> dict[str, Any]:
        return {"physics": self.env.get_state(), "state": self.env.ghm_state()}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:  # the task's start-state RNG is seeded when the task is built
            self._close_task()
            self.env = envs.make(self._task, seed=int(seed), reward_variant=self._variant)
        if options and options.get("physics") is not None:
            obs = self.env.reset_to(np.asarray(options["physics"], np.float64))
        else:
            obs = self.env.reset()
        return obs, self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs, reward, last = self.env.step(action)
        return obs, float(reward), False, bool(last), self._info()

    def _close_task(self) -> None:
        # the DMC/maze Env frees its MuJoCo data, an OGBench task closes the package's own gymnasium environment
        self.env.close()

    def close(self) -> None:
        self._close_task()
        super().close()


class ToyEnv(gymnasium.Env):
    """An exact toy world (:mod:`tdflow.envs.toy`) as a reward-free ``gymnasium.Env``."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, world: Any, episode_len: int = 100, seed: int = 0) -> None:
        if isinstance(episode_len, bool) or not isinstance(episode_len, int) or episode_len < 1:
            raise TdflowError(f"episode_len must be an integer >= 1, got {episode_len!r}")
        self.world, self.episode_len = world, episode_len
        self._generator = torch.Generator().manual_seed(int(seed))
        self._state: Any = None
        self._t = 0
        self.observation_space = spaces.Box(-np.inf, np.inf, (world.state_dim,), np.float32)
        # the ring world clips its action to [-1, 1]; the linear-Gaussian world takes any real action
        bound = 1.0 if world.name == "ring" else np.inf
        self.action_space = spaces.Box(-bound, bound, (world.action_dim,), np.float32)

    def _obs(self) -> np.ndarray:
        return np.asarray(self._state[0].numpy(), np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self._generator.manual_seed(int(seed))
        self._state, self._t = self.world.reset_states(1, self._generator), 0
        return self._obs(), {"state": self._obs()}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None or self._t >= self.episode_len:
            raise TdflowError(f"{self.world.name}: the episode is over or not started; call reset()")
        a = np.asarray(action, np.float64).reshape(1, -1)
        self._state = self.world.step(self._state, a, self._generator)
        self._t += 1
        return self._obs(), 0.0, False, self._t >= self.episode_len, {"state": self._obs()}


def make(name: str, seed: int = 0, **kwargs: Any) -> gymnasium.Env:
    """A gymnasium environment of world ``name`` (:func:`names`); ``kwargs`` go to :class:`TaskEnv`
    (``reward_variant``) or :class:`ToyEnv` (``episode_len``) and, for the toy worlds, ``config``."""
    if name in TOY_WORLDS:
        config = kwargs.pop("config", None)
        world = toy.LinearGaussianWorld(config) if name == "toy-linear-gaussian" else toy.RingWorld(config)
        return ToyEnv(world, seed=seed, **kwargs)
    return TaskEnv(name, seed=seed, **kwargs)


def register_all() -> list[str]:
    """Register every world with gymnasium as ``tdflow/<name>-v0`` (idempotent); returns the ids."""
    ids = []
    for name in names():
        env_id = f"{NAMESPACE}/{name}-v0"
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="tdflow.gym:make", kwargs={"name": name})
        ids.append(env_id)
    return ids
