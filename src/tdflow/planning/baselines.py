"""The paper's two GPI baselines (§6.2): FB zero-shot and FB-GPI.

* **FB**: follow ``π_{w_r}`` (FB's zero-shot policy for the task) at every step.
* **FB-GPI**: the same candidates as GHM-GPI (``w_r`` and ``K − 1`` draws from D(W)), scored by FB's
  own value ``Q_FB(s, π_z(s); z) = F(s, π_z(s), z)ᵀ w_r`` (no generation), act with the best.

FB-GPI scores with the projected ``w_r`` (the sphere point the actor sees); the argmax does not depend on
the norm of ``w_r`` because the score is linear in it.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from tdflow.errors import TdflowError
from tdflow.planning.base import FBLike
from tdflow.planning.candidates import project_w_r
from tdflow.planning.gpi import CandidatePlanner, GPIConfig, _check_fb
from tdflow.policies.base import Policy


def fb_values(fb: FBLike, obs: torch.Tensor, z: torch.Tensor, w_r: torch.Tensor) -> torch.Tensor:
    """FB-GPI scores ``F(s, π_z(s), z)ᵀ w_r``: ``obs (E, ds), z (E, K, dz), w_r (dz,) -> (E, K)``."""
    e, k, dz = z.shape
    s = obs[:, None, :].expand(e, k, obs.shape[1]).reshape(e * k, obs.shape[1])
    zf = z.reshape(e * k, dz)
    a = fb.act(s, zf)
    q = fb.q_value(s, a, zf, w_r[None].expand(e * k, dz))
    return torch.as_tensor(q, dtype=torch.float32).reshape(e, k)


class FBGPIPlanner(CandidatePlanner):
    """FB-GPI: :class:`~tdflow.planning.gpi.CandidatePlanner` with FB's own Q as the score.

    Same arguments as :class:`~tdflow.planning.gpi.GPIPlanner` minus the GHM; same candidates for the
    same seed (``cfg.num_candidates``, ``cfg.candidates``, ``cfg.redraw``, ``cfg.replan_every``).
    """

    planner_name = "fb-gpi"

    def __init__(self, fb: FBLike, task: str, w_r: Any, cfg: GPIConfig, seed: int = 0,
                 obs_pool: torch.Tensor | None = None) -> None:
        super().__init__(fb, task, w_r, cfg, seed, obs_pool)

    def score(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return fb_values(self.fb, obs, z, self.w_r)


class FBZeroShot(Policy):
    """FB's zero-shot policy ``π_{w_r}`` for ``E`` lockstep episodes, with the planners' checks and records.

    ``latency`` holds, per step, the wall and CPU seconds of the actor call (for the same report as the
    planners; there is no planning).
    """

    planner_name = "fb"

    def __init__(self, fb: FBLike, task: str, w_r: Any) -> None:
        self.domain, self.spec = _check_fb(fb, task)
        self.fb, self.task = fb, task
        self.obs_dim, self.action_dim = int(fb.obs_dim), int(fb.action_dim)
        self.w_r = project_w_r(fb, w_r)
        self.reset()

    def reset(self) -> None:
        self.latency: list[tuple[float, float]] = []

    def check_compatible(self, task: str, obs_dim: int, action_dim: int, source: str = "env") -> None:
        if task != self.task:
            raise TdflowError(f"{source}: this policy is FB's zero-shot policy for {self.task!r}, "
                              f"not {task!r}")
        if (int(obs_dim), int(action_dim)) != (self.obs_dim, self.action_dim):
            raise TdflowError(f"{source}: obs/action dims ({obs_dim}, {action_dim}) differ from the FB "
                              f"model's ({self.obs_dim}, {self.action_dim})")
        self.reset()

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        wall, cpu = time.perf_counter(), time.process_time()
        a = torch.as_tensor(self.fb.act(obs, self.w_r[None].expand(obs.shape[0], -1))).float()
        self.latency.append((time.perf_counter() - wall, time.process_time() - cpu))
        return a

    def latency_summary(self) -> dict[str, float]:
        if not self.latency:
            return {"planning_steps": 0}
        lat = np.asarray(self.latency)
        return {"planning_steps": 0, "actor_steps": int(lat.shape[0]), "wall_mean_s": float(lat[:, 0].mean()),
                "cpu_mean_s": float(lat[:, 1].mean())}

    def choice_summary(self) -> dict[str, float]:
        return {}
