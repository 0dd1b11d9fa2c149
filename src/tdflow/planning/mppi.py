"""MPPI with a learned one-step model: the planning baseline of paper §6.4 (Table 9).

At every planning step, for each of ``E`` lockstep episodes, starting from the mean ``μ`` ``(H, da)``
(the previous plan shifted in time; zeros at the first step) and ``σ = init_std``:

for ``num_rounds`` rounds:

1. sample ``K = num_candidates`` action sequences ``A_k = clip(μ + σ ⊙ ε_k, −1, 1)``,
   ``ε_k ~ N(0, I)`` (with ``include_mean``, candidate 0 is ``μ`` itself);
2. roll all ``E · K`` of them out with the model in one batch, ``ŝ_{h+1} = f(ŝ_h, a_h)``;
3. score ``J_k = Σ_{h<H} γ^h r(ŝ_{h+1}, a_h)`` with the task's reward function (the env pays
   ``r(s_{t+1}, a_t)``; the actions feed the maze reach tasks' control term);
4. keep the ``M = num_elites`` best (stable sort: ties go to the lower index) and set
   ``w_m = softmax_m((J_m − max J) / (temperature · (std_m J_m + 1e-8)))``,
   ``μ ← Σ_m w_m A_m``, ``σ ← clip(sqrt(Σ_m w_m (A_m − μ)²), min_std, max_std)``.

The temperature is in units of the elites' return spread, so one value works across tasks whose
returns differ in scale; when every elite scores the same (no reward in reach), the weights are
uniform. The planner then executes ``μ[0], …, μ[replan_every − 1]`` over the next env steps and
replans from ``μ`` shifted by ``replan_every`` (the tail filled with zeros).

Episode ``e`` of a batch draws its noise from its own generator seeded ``seed + e``, so a batch of
``E`` episodes plans exactly as ``E`` planners with seeds ``seed, seed + 1, …`` run one by one
(up to the model's float rounding across batch sizes).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from tdflow.configbase import FrozenConfig, pick_preset, ranged
from tdflow.envs import make, reward_fn
from tdflow.errors import TdflowError
from tdflow.planning.base import DynamicsLike
from tdflow.planning.latency import latency_summary
from tdflow.policies.base import Policy
from tdflow.policies.evaluate import evaluate_return

# paper §6.4: 128 for the maze, 32 for locomotion. OGBench's point mazes (no paper value) take the maze's: they are
# 2-D point masses too, with goals ~80-150 steps from their starts, beyond a 32-step horizon.
DEFAULT_HORIZON = {"maze": 128, "ogbench-pointmaze-medium": 128, "ogbench-pointmaze-large": 128}
LOCOMOTION_HORIZON = 32


@dataclass(frozen=True)
class MPPIConfig(FrozenConfig):
    """MPPI settings (defaults = the ``paper`` preset)."""

    horizon: int | None = ranged(None)
    """Planning horizon H; None: 128 for the maze and OGBench's point mazes, 32 for the other domains
    (paper §6.4)."""
    num_candidates: int = ranged(256)
    num_rounds: int = ranged(10)
    num_elites: int = ranged(64)
    temperature: float = ranged(0.5, lo=0.0, lo_open=True)
    """Softmax temperature over the elites, in units of their return std (see the module docstring)."""
    gamma: float = ranged(0.99, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    init_std: float = ranged(1.0, lo=0.0, lo_open=True)
    """σ at the start of every planning step (the mean is warm-started; the std is not)."""
    min_std: float = ranged(0.05, lo=0.0, lo_open=True)
    max_std: float = ranged(1.0, lo=0.0, lo_open=True)
    replan_every: int = ranged(1)
    """Plan every this many env steps and execute the planned means in between (1 = MPC)."""
    include_mean: bool = True
    """Candidate 0 of every round is the current mean, so a round never loses the best-so-far mean."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.num_elites > self.num_candidates:
            raise TdflowError(f"MPPIConfig.num_elites ({self.num_elites}) exceeds num_candidates "
                              f"({self.num_candidates})")
        if self.horizon is not None and self.replan_every > self.horizon:
            raise TdflowError(f"MPPIConfig.replan_every ({self.replan_every}) exceeds horizon "
                              f"({self.horizon})")
        if not self.min_std <= self.max_std:
            raise TdflowError(f"MPPIConfig: need min_std <= max_std, got {self.min_std!r}, "
                              f"{self.max_std!r}")
        if not self.min_std <= self.init_std <= self.max_std:
            raise TdflowError(f"MPPIConfig.init_std must lie in [min_std, max_std], got {self.init_std!r}")

    def horizon_for(self, domain: str) -> int:
        """The horizon used in ``domain`` (``horizon`` if set, else the paper's per-domain value)."""
        h = self.horizon if self.horizon is not None else DEFAULT_HORIZON.get(domain, LOCOMOTION_HORIZON)
        if self.replan_every > h:
            raise TdflowError(f"MPPIConfig.replan_every ({self.replan_every}) exceeds the {domain} "
                              f"horizon ({h})")
        return h


# paper: exactly §6.4 (256 / 10 / 64, H = 128 maze, 32 others), replanning every step.
# cpu: sized so that one 1000-step maze episode takes about a minute of one core with the cpu
# dynamics model (measured in docs/mppi.md): a quarter of the candidates and elites, 3 rounds,
# the paper's horizon, replanning every 8 steps. tiny: tests.
PRESETS: dict[str, MPPIConfig] = {
    "paper": MPPIConfig(),
    "cpu": MPPIConfig(num_candidates=64, num_rounds=3, num_elites=16, replan_every=8),
    "tiny": MPPIConfig(horizon=8, num_candidates=16, num_rounds=2, num_elites=4, replan_every=2),
}


def preset(name: str, **overrides: Any) -> MPPIConfig:
    """Named config with overrides, e.g. ``preset("cpu", replan_every=4)``."""
    return pick_preset(PRESETS, name, "MPPI", **overrides)


def _config(cfg: MPPIConfig | str) -> MPPIConfig:
    if isinstance(cfg, MPPIConfig):
        return cfg
    if isinstance(cfg, str):
        return preset(cfg)
    raise TdflowError(f"MPPI config must be an MPPIConfig or a preset name, got {type(cfg).__name__}")


def elite_update(values: torch.Tensor, actions: torch.Tensor,
                 cfg: MPPIConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """One refinement of ``(μ, σ)`` from scored candidates (step 4 of the module docstring).

    Args:
        values: returns ``J`` ``(E, K)``. actions: candidates ``(E, K, H, da)``.

    Returns:
        ``(mean, std)``, each ``(E, H, da)``.
    """
    order = torch.sort(values, dim=1, descending=True, stable=True).indices[:, : cfg.num_elites]
    j = torch.gather(values, 1, order)  # (E, M), best first
    a = torch.gather(actions, 1, order[:, :, None, None].expand(-1, -1, *actions.shape[2:]))
    scale = cfg.temperature * (j.std(dim=1, keepdim=True, unbiased=False) + 1e-8)
    w = torch.softmax((j - j[:, :1]) / scale, dim=1)[:, :, None, None]
    mean = (w * a).sum(1)
    std = (w * (a - mean[:, None]) ** 2).sum(1).sqrt().clamp(cfg.min_std, cfg.max_std)
    return mean, std


def model_returns(predict: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], reward: Callable[..., Any],
                  obs: torch.Tensor, actions: torch.Tensor, gamma: float) -> torch.Tensor:
    """Discounted model returns ``J = Σ_h γ^h r(ŝ_{h+1}, a_h)`` with ``ŝ_0 = obs`` and
    ``ŝ_{h+1} = predict(ŝ_h, a_h)`` (sequential in time, batched over all ``N`` sequences).

    Args:
        obs: start states ``(N, ds)``. actions: ``(N, H, da)``. reward: ``r(states (N, H, ds),
            actions (N, H, da)) -> (N, H)`` (e.g. ``tdflow.envs.reward_fn(task)``).

    Returns:
        ``(N,)`` float32.
    """
    s, states = obs, []
    for t in range(actions.shape[1]):
        s = predict(s, actions[:, t])
        states.append(s)
    r = torch.as_tensor(reward(torch.stack(states, 1), actions), dtype=torch.float32, device=actions.device)
    discount = gamma ** torch.arange(actions.shape[1], dtype=torch.float32, device=r.device)
    return (r * discount).sum(-1)


def mppi_plan(predict: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], reward: Callable[..., Any],
              obs: torch.Tensor, mean: torch.Tensor, cfg: MPPIConfig,
              generators: list[torch.Generator]) -> torch.Tensor:
    """``cfg.num_rounds`` rounds of sampling, scoring and elite refinement (module docstring, steps 1–4).

    Args:
        predict, reward: as in :func:`model_returns`.
        obs: current states ``(E, ds)``. mean: initial mean ``(E, H, da)`` (the warm start).
        generators: one ``torch.Generator`` per row of ``obs`` (row ``e`` draws from ``generators[e]``).

    Returns:
        The refined mean ``(E, H, da)``; its first action is what the planner executes.
    """
    (e, h, da), k = mean.shape, cfg.num_candidates
    if len(generators) != e:
        raise TdflowError(f"mppi_plan: need one generator per episode ({e}), got {len(generators)}")
    std = torch.full_like(mean, cfg.init_std)
    start = obs.repeat_interleave(k, dim=0)  # (E*K, ds), episode-major like the candidates
    for _ in range(cfg.num_rounds):
        eps = torch.stack([torch.randn(k, h, da, generator=g) for g in generators]).to(mean.device)
        cand = (mean[:, None] + std[:, None] * eps).clamp(-1.0, 1.0)  # (E, K, H, da)
        if cfg.include_mean:
            cand[:, 0] = mean
        values = model_returns(predict, reward, start, cand.reshape(e * k, h, da), cfg.gamma).reshape(e, k)
        mean, std = elite_update(values, cand, cfg)
    return mean


class MPPIPlanner(Policy):
    """A stateful batched policy that plans with ``model`` for ``task``.

    ``planner(obs (E, obs_dim)) -> actions (E, action_dim)`` in [-1, 1] (numpy or torch, as every
    :class:`~tdflow.policies.base.Policy`); consecutive calls are consecutive env steps of the same
    ``E`` episodes. :meth:`reset` starts new episodes (clears the warm start and re-seeds).

    Args:
        model: anything with ``obs_dim``, ``action_dim`` and ``predict(obs (N, ds), action (N, da))
            -> next_obs (N, ds)`` on torch tensors (e.g. :class:`~tdflow.planning.dynamics.DynamicsModel`).
        task: the task whose ``tdflow.envs.reward_fn`` scores the predicted states.
        cfg: an :class:`MPPIConfig` or a preset name. seed: episode ``e`` uses seed ``seed + e``.

    Attributes:
        stats: ``plans`` (planning calls), ``plan_wall_s`` / ``plan_cpu_s`` (their total wall and
            process CPU seconds) since the last reset.
        latency: ``(wall_s, cpu_s)`` per planning call since the last reset (:meth:`latency_summary`).
    """

    def __init__(self, model: DynamicsLike, task: str, cfg: MPPIConfig | str = "cpu", seed: int = 0) -> None:
        self.cfg = _config(cfg)
        env = make(task)
        spec = env.spec
        if spec.domain == "quadruped" or spec.state_dim != spec.obs_dim:
            raise TdflowError("MPPI plans on env observations, but the quadruped rewards need the root "
                              "height and quaternion of its GHM state, which its observation lacks; "
                              "use maze, walker or cheetah")
        for name in ("obs_dim", "action_dim", "predict"):
            if not hasattr(model, name):
                raise TdflowError(f"MPPIPlanner: model has no {name!r} "
                                  "(need obs_dim, action_dim and predict)")
        self.model, self.task, self.seed = model, task, int(seed)
        self.obs_dim, self.action_dim = int(model.obs_dim), int(model.action_dim)
        self.check_compatible(task, spec.obs_dim, spec.action_dim, source=f"MPPIPlanner({task})")
        self.horizon = self.cfg.horizon_for(spec.domain)
        self.reward = reward_fn(task)
        self.reset()

    def _device(self) -> torch.device:
        dev = getattr(self.model, "device", None)
        return dev if isinstance(dev, torch.device) else torch.device("cpu")

    def reset(self) -> None:
        """Forget the warm start and the episode count; re-seed (the planner is as new)."""
        self._mean: torch.Tensor | None = None  # (E, H, da): the current plan
        self._offset = 0  # env steps executed from the current plan
        self._gens: list[torch.Generator] = []
        self.stats = {"plans": 0, "plan_wall_s": 0.0, "plan_cpu_s": 0.0}
        self.latency: list[tuple[float, float]] = []  # (wall, CPU) seconds per planning call
        self._episodes = 0

    def check_compatible(self, task: str | None = None, obs_dim: int | None = None,
                         action_dim: int | None = None, source: str = "MPPI planner") -> None:
        """Raise a one-line TdflowError if the planner does not plan for ``task`` / these dims."""
        if task is not None and task != self.task:
            raise TdflowError(f"{source}: the MPPI planner plans for {self.task!r}, not {task!r}")
        if obs_dim is not None and int(obs_dim) != self.obs_dim:
            raise TdflowError(f"{source}: the dynamics model's obs_dim is {self.obs_dim}, env has {obs_dim}")
        if action_dim is not None and int(action_dim) != self.action_dim:
            raise TdflowError(f"{source}: the dynamics model's action_dim is {self.action_dim}, "
                              f"env has {action_dim}")

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        e = obs.shape[0]
        if self._mean is None:
            self._gens = [torch.Generator().manual_seed(self.seed + i) for i in range(e)]
            warm = torch.zeros(e, self.horizon, self.action_dim, device=obs.device)
        elif self._mean.shape[0] != e:
            raise TdflowError(f"MPPIPlanner: planning for {self._mean.shape[0]} episodes, got a batch "
                              f"of {e}; call reset() to start new episodes")
        if self._mean is None or self._offset >= self.cfg.replan_every:
            if self._mean is not None:
                k = self._offset
                warm = torch.cat([self._mean[:, k:], torch.zeros_like(self._mean[:, :k])], dim=1)
            t0, c0 = time.perf_counter(), time.process_time()
            self._mean = self.plan(obs, warm)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            self.stats["plans"] += 1
            self.stats["plan_wall_s"] += wall
            self.stats["plan_cpu_s"] += cpu
            self.latency.append((wall, cpu))
            self._episodes = e
            self._offset = 0
        action = self._mean[:, self._offset]
        self._offset += 1
        return action

    def latency_summary(self) -> dict[str, float]:
        """Per planning call (all ``E`` episodes together): mean / median / max wall and CPU seconds, as
        the GPI planners report it (:func:`~tdflow.planning.latency.latency_summary`)."""
        return latency_summary(self.latency, self._episodes)

    def choice_summary(self) -> dict[str, float]:
        """``{}``: MPPI refines one plan, it does not choose among candidates."""
        return {}

    def plan(self, obs: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """Refine ``mean`` ``(E, H, da)`` from states ``obs`` ``(E, ds)``; returns the new ``(E, H, da)``."""
        return mppi_plan(self.model.predict, self.reward, obs, mean, self.cfg, self._gens)


def evaluate_mppi(model: DynamicsLike, task: str, episodes: int = 3, seed: int = 0, cfg: MPPIConfig | str = "cpu",
                  progress: bool = True, info: dict[str, Any] | None = None) -> np.ndarray:
    """Undiscounted simulator returns ``(episodes,)`` of MPPI on ``task`` (env seeds ``seed, seed + 1, …``).

    The planner (row ``e`` seeded ``seed + e``) is reset first; :func:`~tdflow.policies.evaluate_return`
    runs the episodes in lockstep with a progress bar over env steps. If ``info`` is a dict it receives
    the planner's ``stats`` plus ``wall_s`` / ``cpu_s`` of the whole evaluation.
    """
    planner = MPPIPlanner(model, task, cfg, seed=seed)
    planner.reset()
    t0, c0 = time.perf_counter(), time.process_time()
    returns = evaluate_return(planner, task, episodes=episodes, seed=seed, progress=progress)
    if info is not None:
        info.update(planner.stats, wall_s=time.perf_counter() - t0, cpu_s=time.process_time() - c0)
    return returns
