"""tdflow.envs: the point-mass maze, the DMC walker / cheetah / quadruped tasks (docs/worlds.md) and OGBench's
point mazes (docs/ogbench.md; the ``ogbench`` extra).

Public API::

    env = make("maze-loop", seed=0)           # Env with .spec (EnvSpec), reset, step, get_state, reset_to
    task_names(), domains(), domain_of(name)   # the 23 built-in tasks and their 4 domains
    all_task_names()                           # ... and the 10 OGBench point-maze tasks
    ghm_state(domain, obs, physics)            # (N, state_dim): what GHMs model
    reward_fn(name, variant=None)(states, actions=None) -> rewards (N,)
    throughput(domain, steps)                  # simulator steps/s
    walls(domain)                              # (W, 4) wall boxes (x_min, x_max, y_min, y_max) of a maze, else None
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "disable")  # before dm_control is imported anywhere below

from tdflow.envs.names import all_task_names, domain_of, task_names  # noqa: E402
from tdflow.envs.registry import DOMAINS, Env, EnvSpec, domains, ghm_state, make, task_spec, throughput, walls  # noqa: E402
from tdflow.envs.rewards import reward_fn  # noqa: E402
from tdflow.envs.tolerance import tolerance  # noqa: E402

__all__ = [
    "DOMAINS", "Env", "EnvSpec", "all_task_names", "domain_of", "domains", "ghm_state", "make", "reward_fn", "task_names",
    "task_spec", "throughput", "tolerance", "walls",
]
