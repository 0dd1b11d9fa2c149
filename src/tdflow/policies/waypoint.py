"""The evaluation policy of the OGBench point-maze tasks: the waypoint oracle, distilled into a policy file.

:class:`tdflow.envs.ogbench.WaypointPolicy` (a shortest cell path to the task's goal, steering for the next
cell centre) is a scripted controller. The experiment rows load every evaluation policy from a tdflow
policy file (``tanh(MLP((obs - mean) / std))``, :mod:`tdflow.policies.io`), so the oracle is distilled into
one by regression: positions drawn uniformly over the maze's free space (the point's reachable part of each
free cell), the oracle's actions as targets, mean squared error on the tanh output. The file's metadata says
what it is (``algo = "waypoint-bc"``); its success rate is measured in the simulator
(:func:`tdflow.envs.ogbench.success_rate`), never assumed from the oracle's.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from tdflow.envs import domain_of
from tdflow.envs.ogbench import WaypointPolicy
from tdflow.policies.io import TD3Policy
from tdflow.policies.td3 import Actor

POINT_RADIUS = 0.7  # the point's sphere (OGBench's point.xml): how close its centre gets to a wall


@dataclass(frozen=True)
class DistillConfig:
    """Regression settings (the defaults: ~30 CPU-s per task)."""

    steps: int = 1500
    batch_size: int = 1024
    hidden: tuple[int, ...] = (256, 256)
    lr: float = 1e-3
    gain: float = 1.0


def free_space_samples(info: Any, n: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, 2)`` positions uniform over the free cells, each within ``unit/2 - POINT_RADIUS`` of its centre."""
    free = info.free_cells()
    cells = free[rng.integers(len(free), size=n)]
    half = info.unit / 2 - POINT_RADIUS
    return info.centre(cells) + rng.uniform(-half, half, size=(n, 2))


def distill_waypoint(task: str, config: DistillConfig | None = None, seed: int = 0) -> TD3Policy:
    """The waypoint oracle of OGBench task ``task`` as a frozen tdflow policy (see the module docstring)."""
    cfg = config or DistillConfig()
    oracle = WaypointPolicy.for_task(task, gain=cfg.gain)
    info = oracle.info
    rng = np.random.default_rng([seed, 0x6270])
    g = torch.Generator().manual_seed(seed)
    actor = Actor(2, 2, cfg.hidden)
    probe = free_space_samples(info, 65536, rng)
    actor.obs_mean.copy_(torch.as_tensor(probe.mean(0), dtype=torch.float32))
    actor.obs_std.copy_(torch.as_tensor(probe.std(0), dtype=torch.float32))
    with torch.no_grad():  # a seeded initialisation
        for p in actor.net.parameters():
            if p.ndim == 2:
                torch.nn.init.kaiming_uniform_(p, a=5 ** 0.5, generator=g)
            else:
                p.uniform_(-0.05, 0.05, generator=g)
    opt = torch.optim.Adam(actor.net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.steps)
    loss = torch.zeros(())
    for _ in range(cfg.steps):
        xy = free_space_samples(info, cfg.batch_size, rng)
        target = torch.as_tensor(oracle.act_np(xy), dtype=torch.float32)
        loss = ((actor(torch.as_tensor(xy, dtype=torch.float32)) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    actor.eval()
    test = free_space_samples(info, 8192, rng)
    with torch.no_grad():
        err = (actor(torch.as_tensor(test, dtype=torch.float32)).numpy() - oracle.act_np(test)) ** 2
    meta = {"task": task, "domain": domain_of(task), "algo": "waypoint-bc", "config": asdict(cfg), "seed": int(seed),
            "train": {"final_loss": float(loss.detach()), "heldout_mse": float(err.mean())}}
    return TD3Policy(actor, meta)
