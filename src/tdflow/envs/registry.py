"""Task names, the ``Env`` wrapper, ``make`` and the GHM state representation.

``Env`` drives a dm_control ``Environment``'s physics and task with the same step as
``dm_control.rl.control.Environment.step`` (``before_step`` -> ``physics.step(n_sub_steps)`` ->
``after_step`` -> reward and observation of the post-step physics), so that it can also start an
episode from any stored physics state (:meth:`Env.reset_to`), which the dm_control loop cannot.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata
import os
import re
import time
from types import ModuleType
from typing import TYPE_CHECKING, Any

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402

from tdflow.envs import ogbench as og  # noqa: E402
from tdflow.envs.names import DOMAIN_DIMS, all_task_names, resolve  # noqa: E402
from tdflow.envs.spec import EnvSpec  # noqa: E402
from tdflow.errors import TdflowError  # noqa: E402

if TYPE_CHECKING:
    from dm_control.rl import control

DOMAINS = ("maze", "walker", "cheetah", "quadruped")
_STATE_DIMS = {d: dims[3] for d, dims in DOMAIN_DIMS.items()}


def _simulator(domain: str) -> ModuleType:
    """The module that builds ``domain``'s simulator (``envs.maze`` or ``envs.dmc``), imported on first use.

    MuJoCo and dm_control load here and nowhere at import time, so that everything that reads stored data
    only (FB and GHM training, the toy worlds' benches) runs on a machine that lacks them.
    """
    try:
        return importlib.import_module("tdflow.envs." + ("maze" if domain == "maze" else "dmc"))
    except ImportError as e:
        raise TdflowError(f"the {domain} simulator needs MuJoCo and dm_control, which failed to import ({e}); "
                          f"install tdflow's pinned versions ({_simulator_pins()})") from e


def _simulator_pins() -> str:
    """tdflow's own requirement lines for dm-control and mujoco (its installed metadata), e.g. ``dm-control==X``."""
    try:
        requires = importlib.metadata.requires("tdflow") or []
    except importlib.metadata.PackageNotFoundError:  # run from a source tree that was never installed
        requires = []
    pins = [r for r in requires if re.split(r"[=<>!~;\[ ]", r, maxsplit=1)[0].lower() in ("dm-control", "mujoco")]
    return ", ".join(pins) or "dm-control, mujoco"


def domains() -> list[str]:
    """The four domains: maze, walker, cheetah, quadruped."""
    return list(DOMAINS)


def _flatten(obs: dict[str, Any], dtype: Any = np.float32) -> np.ndarray:
    """Concatenate the OrderedDict's entries in insertion order (as ``flat_observation=True``)."""
    return np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in obs.values()]).astype(dtype)


class Env:
    """One task: MuJoCo physics + dm_control task, stepped with agent actions in [-1, 1]."""

    def __init__(self, name: str, dm_env: control.Environment) -> None:
        self.physics = dm_env.physics
        self.task = dm_env.task
        self.physics.legacy_step = True  # post-step position/velocity fields up to date, as dm_control
        self._n_sub_steps = int(round(dm_env.control_timestep() / self.physics.timestep()))
        lo, hi = self.physics.model.actuator_ctrlrange.T.copy()
        self._ctrl_lo, self._ctrl_half = lo, (hi - lo) / 2.0
        self._t: int | None = None  # steps taken this episode; None before the first reset
        domain, task = resolve(name)
        m = self.physics.model
        self.spec = EnvSpec(
            name=name, domain=domain, task=task,
            obs_dim=int(_flatten(self.task.get_observation(self.physics)).shape[0]),
            action_dim=int(m.nu), physics_dim=int(m.nq + m.nv + m.na),
            # time_limit / (physics dt * n_sub_steps), as dm_control computes it; not exposed publicly.
            state_dim=_STATE_DIMS[domain], episode_len=int(round(dm_env._step_limit)),
        )

    def observation(self) -> np.ndarray:
        """The flat float32 observation ``(obs_dim,)`` of the current physics."""
        return _flatten(self.task.get_observation(self.physics))

    def observation64(self) -> np.ndarray:
        """The same observation in float64, without storage rounding (used by ``tasks --check``)."""
        return _flatten(self.task.get_observation(self.physics), np.float64)

    def reset(self) -> np.ndarray:
        """Start an episode from the task's seeded initial-state distribution; returns ``(obs_dim,)``."""
        self._t = 0
        with self.physics.reset_context():
            self.task.initialize_episode(self.physics)
        return self.observation()

    def reset_to(self, physics_state: np.ndarray) -> np.ndarray:
        """Start an episode from a stored ``(physics_dim,)`` state (qpos, qvel, act); returns obs.

        Like ExORL relabelling: ``mj_resetData`` (ctrl = 0, solver warm-start cleared), the state, then
        ``mj_forward``.
        """
        state = np.asarray(physics_state, dtype=np.float64)
        if state.shape != (self.spec.physics_dim,):
            raise TdflowError(
                f"{self.spec.name}.reset_to: physics state must have shape ({self.spec.physics_dim},), "
                f"got {state.shape}"
            )
        self._t = 0
        with self.physics.reset_context():
            self.physics.set_state(state)
        return self.observation()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool]:
        """Apply ``action`` (``(action_dim,)`` in [-1, 1]; clipped) for one control step.

        Returns:
            ``(obs (obs_dim,) float32, reward r(s_{t+1}, a_t), last)``; ``last`` is True at the
            time limit (a time-out; no task terminates early).
        """
        if self._t is None or self._t >= self.spec.episode_len:
            raise TdflowError(f"{self.spec.name}.step: the episode is over or not started; call reset()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (self.spec.action_dim,):
            raise TdflowError(f"{self.spec.name}.step: action must have shape ({self.spec.action_dim},), "
                              f"got {np.shape(action)}")
        a = np.clip(a, -1.0, 1.0)
        # action_scale.Wrapper: [-1, 1] -> ctrlrange affinely (the identity except for the quadruped).
        ctrl = self._ctrl_lo + (a + 1.0) * self._ctrl_half
        self.task.before_step(ctrl, self.physics)
        self.physics.step(self._n_sub_steps)
        self.task.after_step(self.physics)
        reward = float(self.task.get_reward(self.physics))
        self._t += 1
        return self.observation(), reward, self._t >= self.spec.episode_len

    def get_state(self) -> np.ndarray:
        """The physics state ``(physics_dim,)`` float64 = concat(qpos, qvel, act) (ExORL ``physics``)."""
        return np.array(self.physics.get_state(), dtype=np.float64)

    def ghm_state(self) -> np.ndarray:
        """The GHM state ``(state_dim,)`` of the current physics (float32 observation part)."""
        return ghm_state(self.spec.domain, self.observation()[None], self.get_state()[None])[0]

    def close(self) -> None:
        """Free the simulator's native MuJoCo data (``Physics.free``); the env cannot be stepped afterwards.
        Closing twice is harmless."""
        self.physics.free()


def make(name: str, seed: int = 0, reward_variant: str | None = None) -> Env:
    """Build task ``name`` (see :func:`task_names`) with its initial-state RNG seeded by ``seed``.

    ``reward_variant`` is for the maze reach tasks: ``"meta"`` (default, margin 0.09) or ``"exorl"``.
    """
    domain, task = resolve(name)
    if domain in og.DOMAINS:
        if reward_variant not in (None, "default"):
            raise TdflowError(f"reward_variant {reward_variant!r} is only defined for the maze reach tasks")
        return og.OGBenchEnv(name, seed)  # type: ignore[return-value]  # the same interface as Env
    if domain == "maze":
        return Env(name, _simulator(domain).make_maze(task, seed, reward_variant))
    if reward_variant not in (None, "default"):
        raise TdflowError(f"reward_variant {reward_variant!r} is only defined for the maze reach tasks")
    return Env(name, _simulator(domain).DMC_BUILDERS[name](seed))


@functools.cache
def task_spec(name: str) -> EnvSpec:
    """The :class:`EnvSpec` of task ``name`` without keeping an environment. A built-in task's comes from
    :data:`tdflow.envs.names.DOMAIN_DIMS` (no simulator is built, so no MuJoCo is needed); an OGBench task's
    environment is built once, read and closed. The spec depends on neither the seed nor the reward variant,
    so it is cached per name."""
    domain, task = resolve(name)
    if domain in DOMAIN_DIMS:
        obs_dim, action_dim, physics_dim, state_dim, episode_len = DOMAIN_DIMS[domain]
        return EnvSpec(name=name, domain=domain, task=task, obs_dim=obs_dim, action_dim=action_dim,
                       physics_dim=physics_dim, state_dim=state_dim, episode_len=episode_len)
    env = make(name)
    try:
        return env.spec
    finally:
        env.close()


def ghm_state(domain: str, obs: Any, physics: Any = None) -> np.ndarray:
    """The states a GHM models and ``reward_fn`` consumes, ``(N, state_dim)`` float64.

    Args:
        domain: maze, walker, cheetah or quadruped.
        obs: flat observations ``(N, obs_dim)`` (or one ``(obs_dim,)``).
        physics: physics states ``(N, physics_dim)`` (ExORL ``physics``); needed for the quadruped only.

    maze / walker / cheetah: the observation itself (every reward is a function of it). quadruped: the
    78-D observation followed by the root height ``qpos[2]`` and root quaternion ``qpos[3:7]``
    (83-D), which make the jump reward's COM height computable by forward kinematics. OGBench point mazes:
    the observation, the 2-D position (docs/ogbench.md).
    """
    if domain in og.DOMAINS:
        return og.ghm_state(obs)
    if domain not in DOMAINS:
        raise TdflowError(f"unknown domain {domain!r}; choose from {', '.join(DOMAINS)}")
    o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
    want = _STATE_DIMS[domain] - (5 if domain == "quadruped" else 0)
    if o.ndim != 2 or o.shape[1] != want:
        raise TdflowError(f"ghm_state({domain}): obs must have shape (N, {want}), got {np.shape(obs)}")
    if domain != "quadruped":
        return o
    if physics is None:
        raise TdflowError("ghm_state(quadruped): needs the physics states (root height and quaternion)")
    p = np.atleast_2d(np.asarray(physics, dtype=np.float64))
    if p.ndim != 2 or p.shape[0] != o.shape[0] or p.shape[1] < 7:
        raise TdflowError(f"ghm_state(quadruped): physics must have shape ({o.shape[0]}, 57), got {p.shape}")
    return np.concatenate([o, p[:, 2:7]], axis=1)


def walls(domain: str) -> np.ndarray | None:
    """The walls of a maze domain seen from above, from its env definition: ``(W, 4)`` rows
    ``(x_min, x_max, y_min, y_max)`` in the GHM state's ``(x, y)`` (one per wall geom; an outer wall of the
    point-mass maze is a segment, of zero width). None for a domain without walls (the DMC bodies).

    ``maze``: :func:`tdflow.envs.maze.wall_boxes`; an OGBench point maze: its wall blocks
    (:meth:`tdflow.envs.ogbench.MazeInfo.wall_boxes`; needs the ``ogbench`` extra).
    """
    if domain == "maze":
        return _simulator(domain).wall_boxes()
    if domain in og.DOMAINS:
        return og.maze_info(domain).wall_boxes()
    if domain not in DOMAINS:
        raise TdflowError(f"unknown domain {domain!r}; choose from {', '.join(DOMAINS + og.DOMAINS)}")
    return None


def throughput(domain: str, steps: int = 2000, seed: int = 0) -> float:
    """Simulator steps per second of ``domain`` (its first task) under uniform random actions,
    resets included; the wrapper's overhead is part of the measurement."""
    if domain not in DOMAINS and domain not in og.DOMAINS:
        raise TdflowError(f"unknown domain {domain!r}; choose from {', '.join(DOMAINS + og.DOMAINS)}")
    name = next(n for n in all_task_names() if n.startswith(domain + "-"))
    env, rng = make(name, seed), np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, size=(steps, env.spec.action_dim))
    env.reset()
    start = time.perf_counter()
    for a in actions:
        if env.step(a)[2]:
            env.reset()
    return steps / (time.perf_counter() - start)
