"""Task names: the maze and DMC tasks, the OGBench point mazes, and ``resolve`` (a name -> its domain and task).

A module of its own, below the ``Env`` wrapper (``envs/registry.py``) and the rewards (``envs/rewards.py``),
which both split task names with :func:`resolve` and import it at module top.
"""

from __future__ import annotations

import difflib

from tdflow.envs import dmc
from tdflow.envs import ogbench as og
from tdflow.errors import TdflowError

# The maze tasks (docs/worlds.md §3): the four corner reaches first (``rewards.MAZE_GOALS``), then the rest.
MAZE_TASKS: tuple[str, ...] = ("reach_top_left", "reach_top_right", "reach_bottom_left", "reach_bottom_right",
                               "reach_bottom_left_long", "loop", "square", "fast_slow")
_NAMES: tuple[str, ...] = tuple(f"maze-{t}" for t in MAZE_TASKS) + tuple(dmc.DMC_BUILDERS)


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
