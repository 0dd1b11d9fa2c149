"""``EnvSpec``: the static facts of one task (a module of its own, imported by every world)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EnvSpec:
    """Static facts about one task.

    Attributes:
        name, domain, task: ``"walker-run"``, ``"walker"``, ``"run"``.
        obs_dim: flat observation size. action_dim: actuators (agent actions in [-1, 1]).
        physics_dim: ``nq + nv + na`` (``get_state``). state_dim: GHM state size (``ghm_state``).
        episode_len: steps per episode (1000 for every task).
    """

    name: str
    domain: str
    task: str
    obs_dim: int
    action_dim: int
    physics_dim: int
    state_dim: int
    episode_len: int
