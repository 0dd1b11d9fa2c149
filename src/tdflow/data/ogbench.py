"""OGBench data: the local generator (``tdflow collect ogbench-pointmaze-medium --algo oracle-noisy|explore``)
and the reader / writer of OGBench's dataset files (docs/ogbench.md).

**Generator.** Written from OGBench's published description of its point-maze datasets, not from its
scripts, and run in the package's own simulator (:mod:`tdflow.envs.ogbench`):

* ``oracle-noisy`` (OGBench's ``navigate``): each episode starts in a free cell chosen uniformly (plus
  the start noise), and a noisy expert travels to a goal cell chosen uniformly; on reaching it (OGBench's
  success distance) it picks the next goal. The expert steers for the next cell centre on a shortest cell
  path (the last leg: the goal itself) at full speed (a unit-length action), and Gaussian noise of standard
  deviation ``noise`` (0.2) is added to every action.
* ``explore`` (OGBench's ``explore``): a random direction (uniform on the circle) at full speed, held for
  ``hold`` (10) steps and then drawn anew, plus Gaussian noise of standard deviation ``explore_noise``
  (0.5): wide coverage, no goal-directed behaviour.

Episodes are 1000 steps (OGBench's), written as tdflow's native ExORL-format episodes
(``OUT/buffer/episode_XXXXXX_1000.npz``, physics = ``qpos, qvel``) with ``OUT/metadata.json``.

**OGBench files.** A dataset file is one ``.npz`` of trajectories laid end to end: ``observations (N, ds)``,
``actions (N, da)``, ``terminals (N,)`` (1 on the last row of each trajectory: a time-out, not an absorbing
state), and ``qpos``, ``qvel`` (and, for some environments, ``button_states``). Row ``t`` and ``t + 1`` of a
trajectory make the transition ``(observations[t], actions[t], observations[t + 1])``; the last row of a
trajectory starts none (``ogbench.load_dataset``'s "regular" layout). A file that also holds
``next_observations`` is taken row by row as it stands. :func:`read_ogbench` gives the
``Transitions``; OGBench's ``terminals`` cut trajectories and are not reported as terminal transitions.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np

from tdflow.data.exorl import find_buffer, list_episodes, make_episode, read_episode, write_episode
from tdflow.data.loaded import LoadedData, checked_transitions
from tdflow.data.npzfile import open_npz
from tdflow.data.results import CollectResult, versions
from tdflow.errors import TdflowError
from tdflow.progress import progress_bar

ALGOS: tuple[str, ...] = ("oracle-noisy", "explore")
REQUIRED: tuple[str, ...] = ("observations", "actions", "terminals")


@dataclass(frozen=True)
class Recipe:
    """The generator's settings (recorded in ``metadata.json``)."""

    episode_len: int = 1000
    noise: float = 0.2  # oracle-noisy: std of the Gaussian action noise
    hold: int = 10  # explore: steps a random direction is held
    explore_noise: float = 0.5  # explore: std of the Gaussian action noise


def is_ogbench_domain(domain: str) -> bool:
    # start-up cost: tdflow.envs loads MuJoCo and dm_control; reading data needs neither
    from tdflow.envs.ogbench import DOMAINS

    return domain in DOMAINS


# ---------------------------------------------------------------------------------------------- generator
class _Expert:
    """The noisy expert of ``oracle-noisy``: a shortest cell path to a random goal cell, replanned per goal."""

    def __init__(self, info: Any, rng: np.random.Generator, noise: float) -> None:
        self.info, self.rng, self.noise = info, rng, noise
        self.free = info.free_cells()
        self._next: dict[tuple[int, int], np.ndarray] = {}
        self.new_goal()

    def new_goal(self) -> None:
        cell = self.free[self.rng.integers(len(self.free))]
        self.goal_cell = (int(cell[0]), int(cell[1]))
        self.goal = self.info.centre(self.goal_cell)
        if self.goal_cell not in self._next:
            self._next[self.goal_cell] = self.info.next_cells(self.goal_cell)

    def act(self, xy: np.ndarray) -> np.ndarray:
        if np.linalg.norm(xy - self.goal) <= self.info.goal_tol:
            self.new_goal()
        cell = self.info.cell_of(xy)[0]
        if (cell == np.asarray(self.goal_cell)).all():
            target = self.goal
        else:
            target = self.info.centre(self._next[self.goal_cell][cell[0], cell[1]])
        d = target - xy
        n = np.linalg.norm(d)
        a = d / n if n > 1e-9 else np.zeros(2)
        return np.clip(a + self.rng.normal(0.0, self.noise, 2), -1.0, 1.0)


class _Explorer:
    """``explore``: a random full-speed direction held for ``hold`` steps, plus Gaussian noise."""

    def __init__(self, rng: np.random.Generator, hold: int, noise: float) -> None:
        self.rng, self.hold, self.noise, self.t = rng, hold, noise, 0
        self.direction = np.zeros(2)

    def act(self, xy: np.ndarray) -> np.ndarray:
        if self.t % self.hold == 0:
            angle = self.rng.uniform(0.0, 2.0 * np.pi)
            self.direction = np.array([np.cos(angle), np.sin(angle)])
        self.t += 1
        return np.clip(self.direction + self.rng.normal(0.0, self.noise, 2), -1.0, 1.0)


def collect_ogbench(cfg: Any, progress: bool = True, recipe: Recipe | None = None) -> Any:
    """Run the generator for ``cfg`` (a :class:`tdflow.data.collect.CollectConfig` of an OGBench domain)."""
    # start-up cost: tdflow.envs loads MuJoCo and dm_control; reading data needs neither
    from tdflow.envs import ogbench as og

    recipe = recipe or Recipe()
    if cfg.algo not in ALGOS:
        raise TdflowError(f"unknown collection algo {cfg.algo!r} for {cfg.domain}; choose from {', '.join(ALGOS)}")
    if cfg.steps < 1:
        raise TdflowError(f"--steps must be >= 1, got {cfg.steps}")
    out = Path(cfg.out)
    buffer = out / "buffer"
    if buffer.is_dir() and any(buffer.glob("episode_*.npz")):
        raise TdflowError(f"{buffer}: already holds episodes; choose an empty --out folder")
    episode_len = min(cfg.episode_len or recipe.episode_len, recipe.episode_len)
    env = og.OGBenchEnv(f"{cfg.domain}-task1", seed=cfg.seed)
    info, rng = env.info, np.random.default_rng([cfg.seed, 0x6F67])
    free = info.free_cells()
    step, index = 0, 0
    start = time.perf_counter()
    bar = progress_bar(total=cfg.steps, desc=f"collect {cfg.domain}/{cfg.algo}", unit="step", disable=not progress,
                       mininterval=1.0, smoothing=0.05)
    while step < cfg.steps:
        length = min(episode_len, cfg.steps - step)
        cell = free[rng.integers(len(free))]
        xy0 = info.centre(cell) + rng.uniform(-info.start_noise, info.start_noise, 2)
        agent: Any = (_Expert(info, rng, recipe.noise) if cfg.algo == "oracle-noisy"
                      else _Explorer(rng, recipe.hold, recipe.explore_noise))
        obs_rows = np.zeros((length + 1, og.OBS_DIM), np.float32)
        act_rows = np.zeros((length + 1, og.ACTION_DIM), np.float32)
        rew_rows = np.zeros((length + 1, 1), np.float32)
        phys_rows = np.zeros((length + 1, og.PHYSICS_DIM), np.float64)
        obs_rows[0], phys_rows[0] = env.reset_xy(xy0), env.get_state()
        for k in range(1, length + 1):
            a = agent.act(env.get_state()[:2]).astype(np.float32)
            obs, reward, _ = env.step(a)
            obs_rows[k], act_rows[k], rew_rows[k], phys_rows[k] = obs, a, reward, env.get_state()
            step += 1
        write_episode(buffer, index, make_episode(obs_rows, act_rows, rew_rows, phys_rows))
        index += 1
        bar.update(length)
    bar.close()
    wall = time.perf_counter() - start
    env.close()
    sim = og_throughput(cfg.domain, cfg.sim_steps) if cfg.sim_steps > 0 else None

    meta = {"format": "exorl", "domain": cfg.domain, "env": f"{og.MAZES[cfg.domain]}-navigate-v0 (ogbench)",
            "algo": cfg.algo, "recipe": recipe.__dict__, "seed": cfg.seed, "steps": cfg.steps,
            "num_episodes": index, "episode_len": episode_len,
            "versions": {**versions(), "ogbench": version("ogbench")}, "wall_s": round(wall, 2),
            "steps_per_s": round(cfg.steps / wall, 1), "sim_steps_per_s": None if sim is None else round(sim, 1),
            "command": " ".join(sys.argv)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "metadata.json").write_text(json.dumps(meta, indent=2))
    return CollectResult(buffer, index, step, wall, step / wall, sim, meta)


def og_throughput(domain: str, steps: int = 2000, seed: int = 0) -> float:
    """Simulator steps/s of an OGBench maze under uniform random actions (episode resets included)."""
    # start-up cost: tdflow.envs loads MuJoCo and dm_control; reading data needs neither
    from tdflow.envs.registry import throughput

    return throughput(domain, steps, seed)


# ---------------------------------------------------------------------------------------------- files
def looks_like_ogbench(names: list[str]) -> bool:
    """Whether an ``.npz``'s member names are OGBench's layout (observations, actions, terminals, and
    ``qpos`` or no ``next_observations``)."""
    return set(REQUIRED) <= set(names) and ("qpos" in names or "next_observations" not in names)


def _array(where: Path, name: str, a: np.ndarray, n: int | None, ndim: int) -> np.ndarray:
    if a.dtype.kind not in "biuf":
        raise TdflowError(f"{where}: {name} must be a real numeric array, got dtype {a.dtype}")
    if ndim == 1 and a.ndim == 2 and a.shape[1] == 1:
        a = a.reshape(-1)
    if a.ndim != ndim:
        raise TdflowError(f"{where}: {name} must be {ndim}-D, got shape {a.shape}")
    if n is not None and a.shape[0] != n:
        raise TdflowError(f"{where}: {name} has {a.shape[0]} rows but observations has {n}")
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        bad = int(np.flatnonzero(~np.isfinite(a.reshape(a.shape[0], -1)).any(1))[0])
        raise TdflowError(f"{where}: {name} contains NaN or inf (first at row {bad})")
    return a


def read_ogbench_arrays(path: str | Path) -> dict[str, np.ndarray]:
    """The checked arrays of an OGBench dataset file as transitions: ``obs``, ``action``, ``next_obs``
    (and ``qpos``, ``qvel``, ``next_qpos``, ``next_qvel`` where the file has them), one row per transition."""
    p = Path(path)
    with open_npz(p) as z:
        names = list(z.files)
        for k in REQUIRED:
            if k not in names:
                raise TdflowError(f"{p}: missing array {k!r} of OGBench's layout (has {', '.join(sorted(names))})")
        raw = {k: z[k] for k in (*REQUIRED, "next_observations", "qpos", "qvel") if k in names}
    obs = _array(p, "observations", raw["observations"], None, 2)
    n = obs.shape[0]
    if n == 0:
        raise TdflowError(f"{p}: observations has no rows")
    action = _array(p, "actions", raw["actions"], n, 2)
    term = _array(p, "terminals", raw["terminals"], n, 1)
    if not np.isin(term, (0, 1)).all():
        raise TdflowError(f"{p}: terminals must hold 0/1 (1 ends a trajectory), got values such as "
                          f"{term[~np.isin(term, (0, 1))][0]!r}")
    extra: dict[str, np.ndarray] = {k: _array(p, k, raw[k], n, 2) for k in ("qpos", "qvel") if k in raw}
    if "next_observations" in raw:  # already one transition per row
        nxt = _array(p, "next_observations", raw["next_observations"], n, 2)
        return {"obs": obs, "action": action, "next_obs": nxt, **extra}
    ends = term.astype(bool)
    if not ends[-1]:
        raise TdflowError(f"{p}: terminals must be 1 on the last row (every trajectory ends with a 1), "
                          f"got 0 at row {n - 1}")
    keep = ~ends  # rows that start a transition (the next row is in the same trajectory)
    if not keep.any():
        raise TdflowError(f"{p}: every row ends a trajectory (terminals all 1): no transitions")
    nxt_rows = np.flatnonzero(keep) + 1
    out = {"obs": obs[keep], "action": action[keep], "next_obs": obs[nxt_rows]}
    for k, a in extra.items():
        out[k], out[f"next_{k}"] = a[keep], a[nxt_rows]
    return out


def read_ogbench(path: str | Path) -> LoadedData:
    """An OGBench dataset file as :class:`~tdflow.data.loaded.LoadedData` (format ``"ogbench"``)."""
    p = Path(path)
    arrays = read_ogbench_arrays(p)
    return LoadedData(checked_transitions(p, arrays["obs"], arrays["action"], arrays["next_obs"]), "ogbench", p)


def save_ogbench(path: str | Path, episodes_folder: str | Path) -> Path:
    """Write a tdflow episode folder (an OGBench domain's, from ``tdflow collect``) in OGBench's dataset layout:
    each episode's states ``s_0 .. s_L`` as rows, its actions ``a_0 .. a_{L-1}`` (the last row's action is
    zero: it starts no transition), ``terminals`` 1 on each last row, ``qpos`` and ``qvel``."""
    obs, act, term, qpos, qvel = [], [], [], [], []
    for f in list_episodes(find_buffer(episodes_folder)):
        ep = read_episode(f)
        rows = ep.observation.shape[0]
        obs.append(ep.observation)
        act.append(np.concatenate([ep.action[1:], np.zeros((1, ep.action.shape[1]), np.float32)]))
        t = np.zeros(rows, np.float32)
        t[-1] = 1.0
        term.append(t)
        nq = ep.physics.shape[1] // 2
        qpos.append(ep.physics[:, :nq])
        qvel.append(ep.physics[:, nq:])
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp.npz")
    np.savez_compressed(tmp, observations=np.concatenate(obs), actions=np.concatenate(act),
                        terminals=np.concatenate(term), qpos=np.concatenate(qpos), qvel=np.concatenate(qvel))
    tmp.replace(p)
    return p
