"""Task names: the maze and DMC tasks, the OGBench point mazes, and ``resolve`` (a name -> its domain and task).

A module of its own, below the ``Env`` wrapper (``envs/registry.py``) and the rewards (``envs/rewards.py``),
which both split task names with :func:`resolve` and import it at module top. It also holds the built-in
domains' static sizes (:data:`DOMAIN_DIMS`), so that names, specs and GHM-state shapes are known without
importing MuJoCo: training on stored data (FB, GHMs) then runs on a machine without the simulator.
"""

from __future__ import annotations

import difflib

from tdflow.envs import ogbench as og
from tdflow.errors import TdflowError

# The maze tasks (docs/worlds.md §3): the four corner reaches first (``rewards.MAZE_GOALS``), then the rest.
MAZE_TASKS: tuple[str, ...] = ("reach_top_left", "reach_top_right", "reach_bottom_left", "reach_bottom_right",
                               "reach_bottom_left_long", "loop", "square", "fast_slow")
# The DMC tasks (docs/worlds.md §7), suite tasks first; ``tdflow.envs.dmc.DMC_BUILDERS`` builds them in this
# order (tests/envs check that the two agree).
DMC_TASKS: tuple[str, ...] = (
    "walker-stand", "walker-walk", "walker-run", "walker-flip", "walker-spin",
    "cheetah-run", "cheetah-run_backward", "cheetah-walk", "cheetah-walk_backward", "cheetah-flip",
    "cheetah-flip_backward",
    "quadruped-walk", "quadruped-run", "quadruped-stand", "quadruped-jump",
)
_NAMES: tuple[str, ...] = tuple(f"maze-{t}" for t in MAZE_TASKS) + DMC_TASKS

# Per built-in domain: (obs_dim, action_dim, physics_dim = nq + nv + na, state_dim, episode_len), as the
# simulator reports them (tests/envs compare every task's built env with this table). state_dim is the GHM
# state of ``ghm_state``: the observation, plus root height and quaternion (5) for the quadruped.
DOMAIN_DIMS: dict[str, tuple[int, int, int, int, int]] = {
    "maze": (4, 2, 4, 4, 1000),
    "walker": (24, 6, 18, 24, 1000),
    "cheetah": (17, 6, 18, 17, 1000),
    "quadruped": (78, 12, 57, 78 + 5, 1000),
}


def task_names() -> list[str]:
    """All 23 task names, ``"<domain>-<task>"``, grouped by domain."""
    return list(_NAMES)


def all_task_names() -> list[str]:
    """The 23 built-in tasks, then the 10 OGBench point-maze tasks (the ``ogbench`` extra; docs/ogbench.md)."""
    return [*_NAMES, *og.task_names()]


def resolve(name: str) -> tuple[str, str]:
    """``"walker-run"`` -> ``("walker", "run")``, ``"ogbench-pointmaze-medium-task1"`` ->
    ``("ogbench-pointmaze-medium", "task1")``; unknown names raise with the closest matches."""
    external = og.split(name)
    if external is not None:
        return external
    if name not in _NAMES:
        close = difflib.get_close_matches(str(name), [*_NAMES, *og.task_names()], n=3, cutoff=0.5)
        hint = f"; did you mean {', '.join(close)}?" if close else f"; run `tdflow tasks` to list all {len(_NAMES)}"
        raise TdflowError(f"unknown task {name!r}{hint}")
    domain, task = name.split("-", 1)
    return domain, task


def domain_of(name: str) -> str:
    """The domain of a task name (``"maze-loop"`` -> ``"maze"``)."""
    return resolve(name)[0]
