"""OGBench's point mazes (``pointmaze-medium``, ``pointmaze-large``) as tdflow worlds (docs/ogbench.md).

The simulator is the ``ogbench`` package's own environment (``ogbench.make_env_and_datasets(...,
env_only=True)``, an optional extra: ``pip install 'tdflow[ogbench]'``): its MuJoCo model, maze, step and
success test. This module only drives it with tdflow's :class:`~tdflow.envs.registry.Env` contract.

* Names: domains ``ogbench-pointmaze-medium`` / ``ogbench-pointmaze-large``, tasks ``<domain>-task1`` ..
  ``<domain>-task5``: OGBench's five evaluation tasks of that maze (start cell, goal cell), read from the
  package's ``task_infos``.
* State: the 2-D position ``(x, y)`` = OGBench's observation = ``qpos``. The point's step sets
  ``qpos += 0.2 * a`` and zeroes ``qvel`` before integrating, so the next position depends on the position
  and the action only: the position is the whole Markov state, and the GHM state is the observation.
* Reward of task k: ``1{||(x, y) - g_k|| <= tol}`` of the post-step position, with OGBench's goal ``g_k``
  (the goal cell's centre, without the evaluation noise, as OGBench's single-task variants) and its success
  distance ``tol`` (1.0 for the point). It is OGBench's ``info["success"]``; the simulator's reward
  returned by :meth:`OGBenchEnv.step` is that flag, and :func:`reward` reproduces it on GHM states.
* Episodes: 1000 steps (OGBench's time limit), no termination at the goal (a GHM models the policy's
  discounted future, which goes on after the goal). Starts: the task's start cell centre plus OGBench's
  uniform noise of +-``unit/4`` per axis, drawn from a seeded generator (the package draws it from numpy's
  global RNG, which is not seed-reproducible).
"""

from __future__ import annotations

import os
import tempfile
from collections import deque
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402

from tdflow.envs.spec import EnvSpec  # noqa: E402
from tdflow.errors import TdflowError  # noqa: E402

# tdflow domain -> OGBench environment (dataset) prefix
MAZES: dict[str, str] = {"ogbench-pointmaze-medium": "pointmaze-medium", "ogbench-pointmaze-large": "pointmaze-large"}
DOMAINS: tuple[str, ...] = tuple(MAZES)
NUM_TASKS = 5
TASKS: tuple[str, ...] = tuple(f"task{k}" for k in range(1, NUM_TASKS + 1))
OBS_DIM = ACTION_DIM = STATE_DIM = 2
PHYSICS_DIM = 4  # qpos (2) + qvel (2)


def task_names() -> list[str]:
    """The 10 task names ``ogbench-pointmaze-{medium,large}-task{1..5}``."""
    return [f"{d}-{t}" for d in DOMAINS for t in TASKS]


def split(name: str) -> tuple[str, str] | None:
    """``"ogbench-pointmaze-medium-task1"`` -> ``("ogbench-pointmaze-medium", "task1")``; None if not ours."""
    domain, _, task = str(name).rpartition("-")
    if domain in MAZES and task in TASKS:
        return domain, task
    return None


def require_ogbench() -> Any:
    """The ``ogbench`` module, or a one-line error naming the extra that installs it."""
    try:
        # optional dependency: the ogbench extra
        import ogbench
    except ImportError:
        raise TdflowError("the OGBench worlds need the optional package 'ogbench': pip install 'tdflow[ogbench]'") from None
    return ogbench


def make_ogbench_env(domain: str, **kwargs: Any) -> Any:
    """The package's own gymnasium environment of ``domain`` (navigate variant), unwrapped."""
    if domain not in MAZES:
        raise TdflowError(f"unknown OGBench domain {domain!r}; choose from {', '.join(DOMAINS)}")
    ogbench = require_ogbench()
    env = ogbench.make_env_and_datasets(f"{MAZES[domain]}-navigate-v0", env_only=True, **kwargs)
    release_maze_xml(env)
    return env


def release_maze_xml(env: Any) -> None:
    """Remove the maze XML that the package wrote for ``env``, and close the descriptor it left open on it.

    Why: the package's maze environment writes its generated MJCF with ``tempfile.mkstemp`` and builds the
    model from that path (``MujocoEnv.fullpath``); it never removes the file and drops mkstemp's descriptor,
    so every environment built leaves one file in the temp folder and one open descriptor (ground truth and
    success rates build one environment per episode). The model is compiled by then, and the package never
    reads the file again, so it goes. Only a ``.xml`` directly in the temp folder is touched, never one of
    the package's own assets.
    """
    path = getattr(env.unwrapped, "fullpath", None)
    if not path:
        return
    p = Path(path)
    if p.suffix != ".xml" or p.parent.resolve() != Path(tempfile.gettempdir()).resolve() or not p.is_file():
        return
    for fd in _descriptors_on(p):
        os.close(fd)
    p.unlink(missing_ok=True)


def _descriptors_on(path: Path) -> list[int]:
    """This process's open file descriptors on ``path`` (matched by device and inode; empty where the system
    lists no descriptors: neither ``/proc/self/fd`` nor ``/dev/fd``)."""
    st = os.stat(path)
    target = (st.st_dev, st.st_ino)
    listing = next((d for d in ("/proc/self/fd", "/dev/fd") if os.path.isdir(d)), None)
    if listing is None:
        return []
    out = []
    for name in os.listdir(listing):
        try:
            fd = int(name)
            s = os.fstat(fd)
        except (ValueError, OSError):  # the listing's own descriptor, already closed
            continue
        if (s.st_dev, s.st_ino) == target:
            out.append(fd)
    return out


@dataclass(frozen=True)
class MazeInfo:
    """The facts of one OGBench maze, read from the package's environment.

    Attributes:
        domain: tdflow domain. maze_map: ``(rows, cols)`` int array, 1 = wall. unit: cell size.
        offset: ``(offset_x, offset_y)``: cell ``(i, j)`` has centre ``(j unit - offset_x, i unit - offset_y)``.
        goal_tol: OGBench's success distance. start_noise: half-width of the uniform start noise per axis.
        starts, goals: ``(5, 2)`` task start / goal cell centres; start_cells, goal_cells: their ``(i, j)``.
        episode_len: OGBench's time limit (steps).
    """

    domain: str
    maze_map: np.ndarray
    unit: float
    offset: tuple[float, float]
    goal_tol: float
    start_noise: float
    start_cells: tuple[tuple[int, int], ...]
    goal_cells: tuple[tuple[int, int], ...]
    starts: np.ndarray
    goals: np.ndarray
    episode_len: int

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        """``(N, 2)`` positions -> ``(N, 2)`` int cells ``(i, j)`` (the package's ``xy_to_ij``)."""
        xy = np.atleast_2d(xy)
        i = np.floor((xy[:, 1] + self.offset[1] + 0.5 * self.unit) / self.unit).astype(np.int64)
        j = np.floor((xy[:, 0] + self.offset[0] + 0.5 * self.unit) / self.unit).astype(np.int64)
        return np.stack([np.clip(i, 0, self.maze_map.shape[0] - 1), np.clip(j, 0, self.maze_map.shape[1] - 1)], 1)

    def centre(self, ij: Any) -> np.ndarray:
        """Cell ``(i, j)`` (or ``(N, 2)`` cells) -> centre position(s)."""
        ij = np.asarray(ij, dtype=np.float64)
        return np.stack([ij[..., 1] * self.unit - self.offset[0], ij[..., 0] * self.unit - self.offset[1]], -1)

    def wall_boxes(self) -> np.ndarray:
        """The walls seen from above: ``(W, 4)`` rows ``(x_min, x_max, y_min, y_max)``, one per wall cell of
        ``maze_map`` (row-major), each the package's wall block: a ``unit`` square on the cell's centre."""
        c = self.centre(np.argwhere(self.maze_map == 1))
        h = self.unit / 2.0
        return np.stack([c[:, 0] - h, c[:, 0] + h, c[:, 1] - h, c[:, 1] + h], 1)

    def free_cells(self) -> np.ndarray:
        """``(F, 2)`` the ``(i, j)`` of every free cell, row-major."""
        return np.argwhere(self.maze_map == 0)

    def distances_to(self, goal_cell: tuple[int, int]) -> np.ndarray:
        """Breadth-first distances (in cells, 4-neighbourhood) from every cell to ``goal_cell``; -1 = walls /
        unreachable."""
        rows, cols = int(self.maze_map.shape[0]), int(self.maze_map.shape[1])
        dist = np.full((rows, cols), -1, dtype=np.int64)
        dist[goal_cell] = 0
        queue = deque([goal_cell])
        while queue:
            i, j = queue.popleft()
            for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                n = (i + di, j + dj)
                if (0 <= n[0] < rows and 0 <= n[1] < cols and self.maze_map[n] == 0
                        and dist[n] < 0):
                    dist[n] = dist[i, j] + 1
                    queue.append(n)
        return dist

    def next_cells(self, goal_cell: tuple[int, int]) -> np.ndarray:
        """``(rows, cols, 2)``: for each free cell, the neighbouring cell one step closer to ``goal_cell``
        (the goal cell and unreachable cells map to themselves); ties go to the first of up, down, left, right."""
        dist = self.distances_to(goal_cell)
        nxt = np.stack(list(np.indices(self.maze_map.shape)), -1)
        for i, j in self.free_cells():
            if dist[i, j] <= 0:
                continue
            for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                n = (i + di, j + dj)
                if dist[n] == dist[i, j] - 1:
                    nxt[i, j] = n
                    break
        return nxt


@cache
def maze_info(domain: str) -> MazeInfo:
    """The :class:`MazeInfo` of ``domain``, from one instance of the package's environment."""
    env = make_ogbench_env(domain)
    u = env.unwrapped
    unit = float(u._maze_unit)
    offset = (float(u._offset_x), float(u._offset_y))
    # the package's centre convention, checked against our formula on its own cells
    for ij in ((1, 1), (2, 3)):
        if not np.allclose(u.ij_to_xy(ij), (ij[1] * unit - offset[0], ij[0] * unit - offset[1])):
            raise TdflowError(f"ogbench {MAZES[domain]}: unexpected cell geometry (ij_to_xy); update tdflow.envs.ogbench")
    infos = list(u.task_infos)
    if len(infos) != NUM_TASKS:
        raise TdflowError(f"ogbench {MAZES[domain]} has {len(infos)} evaluation tasks, expected {NUM_TASKS}")
    start_cells = tuple(tuple(int(c) for c in t["init_ij"]) for t in infos)
    goal_cells = tuple(tuple(int(c) for c in t["goal_ij"]) for t in infos)
    info = MazeInfo(
        domain=domain, maze_map=np.array(u.maze_map, dtype=np.int64), unit=unit, offset=offset,
        goal_tol=float(u._goal_tol), start_noise=float(u._noise) * unit / 4.0,
        start_cells=start_cells, goal_cells=goal_cells,  # type: ignore[arg-type]
        starts=np.array([t["init_xy"] for t in infos], dtype=np.float64),
        goals=np.array([t["goal_xy"] for t in infos], dtype=np.float64),
        episode_len=int(env.spec.max_episode_steps),
    )
    env.close()
    return info


def task_index(task: str) -> int:
    """``"task3"`` -> 2 (0-based)."""
    if task not in TASKS:
        raise TdflowError(f"OGBench task {task!r} unknown; choose from {', '.join(TASKS)}")
    return TASKS.index(task)


def reward(domain: str, task: str, states: Any) -> Any:
    """OGBench's success of task ``task`` on GHM states ``(..., 2)``: ``1{||xy - goal|| <= tol}`` as float
    (numpy float64 for numpy input; torch input keeps its dtype and device)."""
    info = maze_info(domain)
    gx, gy = info.goals[task_index(task)]
    is_torch = type(states).__module__.startswith("torch")
    if not is_torch:
        states = np.asarray(states, dtype=np.float64)
    if states.shape[-1] != STATE_DIM:
        raise TdflowError(f"{domain}-{task} reward: states must have last dim 2, got shape {tuple(states.shape)}")
    dist = ((states[..., 0] - gx) ** 2 + (states[..., 1] - gy) ** 2) ** 0.5
    hit = dist <= info.goal_tol
    return hit.to(states.dtype) if is_torch else hit.astype(np.float64)


class OGBenchEnv:
    """One OGBench point-maze task with tdflow's ``Env`` interface (``reset``, ``step``, ``get_state``,
    ``reset_to``, ``observation``, ``ghm_state``, ``spec``)."""

    def __init__(self, name: str, seed: int = 0) -> None:
        parts = split(name)
        if parts is None:
            raise TdflowError(f"unknown OGBench task {name!r}")
        self.domain, self.task = parts
        self.info = maze_info(self.domain)
        self._k = task_index(self.task)
        # terminate_at_goal=False: the episode goes on after the goal (tdflow worlds never end early)
        self._gym = make_ogbench_env(self.domain, terminate_at_goal=False)
        self.env = self._gym.unwrapped  # stepped directly; tdflow keeps the time limit itself
        self.env.set_goal(goal_xy=self.info.goals[self._k].copy())
        self._rng = np.random.default_rng(seed)
        self._t: int | None = None
        self.spec = EnvSpec(name=name, domain=self.domain, task=self.task, obs_dim=OBS_DIM, action_dim=ACTION_DIM,
                            physics_dim=PHYSICS_DIM, state_dim=STATE_DIM, episode_len=self.info.episode_len)

    @property
    def goal(self) -> np.ndarray:
        """The task's goal position ``(2,)``."""
        return self.info.goals[self._k].copy()

    def observation(self) -> np.ndarray:
        """OGBench's observation (the position) as float32 ``(2,)``."""
        return np.asarray(self.env.get_ob(), dtype=np.float32)

    def observation64(self) -> np.ndarray:
        return np.asarray(self.env.get_ob(), dtype=np.float64)

    def _set(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        self._t = 0
        self.env.set_state(np.asarray(qpos, np.float64), np.asarray(qvel, np.float64))
        return self.observation()

    def reset(self) -> np.ndarray:
        """Start at the task's start cell plus OGBench's uniform noise (seeded), at rest; returns obs."""
        noise = self._rng.uniform(-self.info.start_noise, self.info.start_noise, size=2)
        return self._set(self.info.starts[self._k] + noise, np.zeros(2))

    def reset_to(self, physics_state: np.ndarray) -> np.ndarray:
        """Start from a stored ``(4,)`` state ``(qpos, qvel)``; returns obs."""
        state = np.asarray(physics_state, dtype=np.float64)
        if state.shape != (PHYSICS_DIM,):
            raise TdflowError(f"{self.spec.name}.reset_to: physics state must have shape (4,), got {state.shape}")
        return self._set(state[:2], state[2:])

    def reset_xy(self, xy: np.ndarray) -> np.ndarray:
        """Start at position ``xy`` at rest (the collectors' episode starts); returns obs."""
        return self._set(np.asarray(xy, np.float64), np.zeros(2))

    def step(self, action: Any) -> tuple[np.ndarray, float, bool]:
        """One OGBench step with ``action`` ``(2,)`` clipped to [-1, 1]; returns ``(obs, success, last)``."""
        if self._t is None or self._t >= self.spec.episode_len:
            raise TdflowError(f"{self.spec.name}.step: the episode is over or not started; call reset()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,):
            raise TdflowError(f"{self.spec.name}.step: action must have shape (2,), got {np.shape(action)}")
        _, _, _, _, step_info = self.env.step(np.clip(a, -1.0, 1.0))
        self._t += 1
        return self.observation(), float(step_info["success"]), self._t >= self.spec.episode_len

    def get_state(self) -> np.ndarray:
        """``(4,)`` float64: ``qpos, qvel``."""
        return np.concatenate([self.env.data.qpos, self.env.data.qvel]).astype(np.float64)

    def ghm_state(self) -> np.ndarray:
        return self.observation().astype(np.float64)

    def close(self) -> None:
        self._gym.close()


def ghm_state(obs: Any) -> np.ndarray:
    """GHM states of OGBench point-maze observations: the observations, ``(N, 2)`` float64."""
    o = np.atleast_2d(np.asarray(obs, dtype=np.float64))
    if o.ndim != 2 or o.shape[1] != STATE_DIM:
        raise TdflowError(f"ghm_state(ogbench point maze): obs must have shape (N, 2), got {np.shape(obs)}")
    return o


class WaypointPolicy:
    """A deterministic oracle for one task: head for the centre of the next cell on a shortest cell path to
    the goal cell, and inside the goal cell for the goal itself (tdflow's own controller, from the maze).

    ``policy(obs (N, 2)) -> action (N, 2)`` in [-1, 1], numpy or torch in, the same out. The action is the
    direction to the waypoint scaled so that one step (``0.2 a``) covers at most ``gain`` of the way.
    """

    def __init__(self, domain: str, goal_xy: np.ndarray, goal_cell: tuple[int, int], gain: float = 1.0) -> None:
        self.info = maze_info(domain)
        self.goal = np.asarray(goal_xy, np.float64)
        self.goal_cell = tuple(goal_cell)
        self.next = self.info.next_cells(self.goal_cell)  # type: ignore[arg-type]
        self.gain = float(gain)
        self.obs_dim, self.action_dim = OBS_DIM, ACTION_DIM

    @classmethod
    def for_task(cls, name: str, gain: float = 1.0) -> WaypointPolicy:
        parts = split(name)
        if parts is None:
            raise TdflowError(f"unknown OGBench task {name!r}")
        info = maze_info(parts[0])
        k = task_index(parts[1])
        return cls(parts[0], info.goals[k], info.goal_cells[k], gain)

    def waypoints(self, xy: np.ndarray) -> np.ndarray:
        """``(N, 2)`` positions -> ``(N, 2)`` the waypoint each one heads for."""
        cells = self.info.cell_of(xy)
        nxt = self.next[cells[:, 0], cells[:, 1]]
        target = self.info.centre(nxt)
        at_goal = (cells == np.asarray(self.goal_cell)).all(1)
        target[at_goal] = self.goal
        return target

    def act_np(self, xy: np.ndarray) -> np.ndarray:
        xy = np.atleast_2d(np.asarray(xy, np.float64))
        d = self.waypoints(xy) - xy
        return np.clip(self.gain * d / 0.2, -1.0, 1.0)

    def __call__(self, obs: Any) -> Any:
        if type(obs).__module__.startswith("torch"):
            # start-up cost: torch is imported only for torch inputs
            import torch

            a = self.act_np(obs.detach().cpu().double().numpy())
            return torch.as_tensor(a, dtype=obs.dtype if obs.is_floating_point() else torch.float32, device=obs.device)
        single = np.ndim(obs) == 1
        a = self.act_np(np.asarray(obs, np.float64)).astype(np.float32)
        return a[0] if single else a


def success_rate(name: str, policy: Any, episodes: int = 10, seed: int = 1000) -> dict[str, float]:
    """OGBench's success of ``policy`` on task ``name``: the fraction of ``episodes`` (each from the task's start
    distribution) that reach the goal within the time limit, plus the mean first-hit step and steps at goal."""
    worlds = [OGBenchEnv(name, seed=seed + i) for i in range(int(episodes))]
    obs = np.stack([w.reset() for w in worlds])
    first = np.full(len(worlds), -1)
    at_goal = np.zeros(len(worlds))
    for t in range(worlds[0].spec.episode_len):
        a = np.asarray(policy(obs.astype(np.float32)), np.float64)
        steps = [w.step(a[i]) for i, w in enumerate(worlds)]
        obs = np.stack([s[0] for s in steps])
        hit = np.array([s[1] for s in steps])
        at_goal += hit
        first[(first < 0) & (hit > 0)] = t + 1
    for w in worlds:
        w.close()
    reached = first > 0
    return {"success": float(reached.mean()), "episodes": float(len(worlds)),
            "first_hit_mean": float(first[reached].mean()) if reached.any() else float("nan"),
            "steps_at_goal_mean": float(at_goal.mean())}
