"""GPI with geometric switching policies (Thakoor et al. 2022, "Generalised Policy Improvement with
Geometric Policy Composition"), on two policy-conditioned GHMs.

A switching policy ``(z1, z2)`` follows ``π_{z1}``; after every step it switches for good to ``π_{z2}``
with probability ``1 − β``. With the switch time ``T`` (``P(T = j) = (1 − β) β^{j−1}``, ``j ≥ 1``)
the return ``Σ_k γ^k r(S_{k+1})`` splits at ``T`` into the part collected under ``π_{z1}`` and the
value of ``π_{z2}`` from ``S_T`` (derivation in ``docs/planning.md``)::

    Q^sw(s, a) = (1 − γβ)^{-1} ( E_{X ~ m^{z1}_{γβ}(·|s,a)}[r(X)]
                                 + (1 − β) γ E_{X ~ m^{z1}_{γβ}(·|s,a)}[V^{z2}(X)] )
    V^{z2}(x)  = (1 − γ)^{-1} E_{Y ~ m^{z2}_γ(·|x, π_{z2}(x))}[r(Y)]

``m_γ`` is the GHM at the task discount ``γ`` and ``m_{γβ}`` a second GHM of the same policy family
trained at discount ``γβ`` (e.g. 0.99 and 0.95, so ``β = 0.95 / 0.99``).

:func:`switching_q` is the formula over two *weighted draw* callables, so that the same code runs on
GHM samples (weights ``1/n``) and on exact tabular successor measures (all states, weights ``m(x)``),
which is how ``tests/planning/test_switching.py`` checks it to 1e-10 against the switching policy's
value on an augmented (state × mode) Markov chain.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from tdflow.configbase import pick_preset, ranged
from tdflow.envs import reward_fn
from tdflow.errors import TdflowError, check_gamma
from tdflow.planning.base import FBLike, GHMLike
from tdflow.planning.gpi import (
    CandidateConfig,
    CandidatePlanner,
    RewardFn,
    check_ghm,
    default_chunk,
    policy_samples,
    to_torch_reward,
)

# draw(x (N, ds), z (N, dz)) -> (points (n, N, ds), weights (n, N)), weights summing to 1 over n:
# a weighted approximation (or the exact discrete support) of m^z(· | x, π_z(x)).
Draw = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def monte_carlo(sampler: Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor], n: int) -> Draw:
    """A :data:`Draw` from a sampler ``(x (N, ds), z (N, dz), n) -> (n, N, ds)``: weights ``1/n``."""
    if n < 1:
        raise TdflowError(f"the number of samples must be >= 1, got {n}")

    def draw(x: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pts = sampler(x, z, n)
        return pts, torch.full(pts.shape[:2], 1.0 / n, dtype=pts.dtype, device=pts.device)

    return draw


def ghm_draw(ghm: GHMLike, act: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], n: int,
             generator: torch.Generator | None, chunk: int = 65_536, ode_steps: int | None = None) -> Draw:
    """``n`` GHM samples of ``m̃(· | x, π_z(x), z)`` per condition, as a :data:`Draw`."""
    return monte_carlo(lambda x, z, k: policy_samples(ghm, act, x, z, k, generator, chunk, ode_steps), n)


def switching_q(obs: torch.Tensor, z1: torch.Tensor, z2: torch.Tensor, draw_switch: Draw, draw_gamma: Draw,
                reward: RewardFn, gamma: float, beta: float) -> torch.Tensor:
    """Value of the switching policies ``(z1, z2)`` started with ``a = π_{z1}(s)`` (module docstring).

    Args:
        obs: ``(B, ds)`` states ``s``.
        z1: ``(B, K1, dz)`` first policies; z2: ``(B, K2, dz)`` policies switched to (every pair is scored).
        draw_switch: draws of ``m^{z1}_{γβ}(· | s, π_{z1}(s))``.
        draw_gamma: draws of ``m^{z2}_γ(· | x, π_{z2}(x))``.
        reward: state reward ``(..., ds) -> (...)``.
        gamma: the task discount ``γ``. beta: the continuation probability ``β`` (switch w.p. ``1 − β``).

    Returns:
        ``(B, K1, K2)`` values ``Q^sw(s, π_{z1}(s))``. The inner draws are made for every outer point and
        every ``z2``: ``B·K1·n_outer·K2`` conditions in one call of ``draw_gamma``.
    """
    gamma = check_gamma(gamma)
    if not 0.0 <= float(beta) <= 1.0:
        raise TdflowError(f"beta must lie in [0, 1], got {beta!r}")
    b, k1, dz = z1.shape
    k2, ds = z2.shape[1], obs.shape[1]
    if z2.shape[0] != b or z2.shape[2] != dz or obs.shape[0] != b:
        raise TdflowError(f"switching_q: obs {tuple(obs.shape)}, z1 {tuple(z1.shape)} and z2 "
                          f"{tuple(z2.shape)} do not agree on the batch or embedding size")
    s = obs[:, None, :].expand(b, k1, ds).reshape(b * k1, ds)
    x, wx = draw_switch(s, z1.reshape(b * k1, dz))  # (N, B*K1, ds), (N, B*K1)
    n = x.shape[0]
    r_first = (wx * to_torch_reward(reward, x).to(wx.dtype)).sum(0)  # E_{m^{z1}_{γβ}}[r]: (B*K1,)
    x_rep = x[:, :, None, :].expand(n, b * k1, k2, ds).reshape(-1, ds)
    z_rep = z2[:, None].expand(b, k1, k2, dz).reshape(1, b * k1, k2, dz).expand(n, -1, -1, -1).reshape(-1, dz)
    y, wy = draw_gamma(x_rep, z_rep)  # (M, N*B*K1*K2, ds)
    v_second = (wy * to_torch_reward(reward, y).to(wy.dtype)).sum(0) / (1.0 - gamma)  # V^{z2}(X)
    ev = (wx[..., None] * v_second.view(n, b * k1, k2)).sum(0)  # E_{m^{z1}_{γβ}}[V^{z2}]: (B*K1, K2)
    q = (r_first[:, None] + (1.0 - beta) * gamma * ev) / (1.0 - gamma * beta)
    return q.view(b, k1, k2)


@dataclass(frozen=True)
class SwitchingConfig(CandidateConfig):
    """Switching-GPI settings: ``K`` candidates give ``K × K`` pairs (diagonal = the plain policies)."""

    num_candidates: int = ranged(16)
    num_outer: int = ranged(16)
    """``N``: samples of ``m^{z1}_{γβ}`` per ``z1`` (outer level)."""
    num_inner: int = ranged(8)
    """``M``: samples of ``m^{z2}_γ`` per outer point and ``z2`` (inner level)."""

    def samples_per_step(self) -> int:
        """GHM samples per state and planning step: ``K·N`` outer + ``K·N·K·M`` inner."""
        k, n = self.num_candidates, self.num_outer
        return k * n + k * n * k * self.num_inner


# Not in the paper. ``paper`` matches GHM-GPI's per-step budget (16·16·16·8 = 32,768 inner samples);
# ``cpu``: 4 candidates (16 pairs) × 8 outer × 4 inner = 512 + 32 samples per planning step, re-planned
# every 4 steps, about GHM-GPI's cpu cost (docs/planning.md has the measured latency).
SWITCHING_PRESETS: dict[str, SwitchingConfig] = {
    "paper": SwitchingConfig(),
    "cpu": SwitchingConfig(num_candidates=4, num_outer=8, num_inner=4, replan_every=4, episodes=3),
    "tiny": SwitchingConfig(num_candidates=2, num_outer=2, num_inner=2, replan_every=1, episodes=1,
                            reward_samples=2_000),
}


def switching_preset(name: str, **overrides: Any) -> SwitchingConfig:
    """The switching-GPI preset ``paper``, ``cpu`` or ``tiny``."""
    return pick_preset(SWITCHING_PRESETS, name, "planner", **overrides)


class SwitchingGPIPlanner(CandidatePlanner):
    """GGPI over switching policies: score all ``(z1, z2)`` candidate pairs, act with ``π_{z1*}``.

    ``(z1*, z2*) = argmax Q^sw(s, π_{z1}(s))`` over the ``K × K`` pairs of one candidate set (``w_r`` and
    ``K − 1`` draws from D(W)); the diagonal ``z1 = z2`` is the never-switching policy ``π_z`` itself,
    so the plain GPI candidates are among the pairs, scored by the same estimator. Re-plans every
    ``cfg.replan_every`` steps (``paper``: every step, the standard GGPI usage).

    Args:
        ghm_gamma: policy-conditioned GHM at the task discount ``γ`` (gives ``V^{z2}``).
        ghm_switch: the same family's GHM at ``γβ < γ`` (gives the pre-switch part); ``β = γβ / γ``.
        fb, task, w_r, seed, obs_pool, reward: as :class:`~tdflow.planning.gpi.GPIPlanner`.
        cfg: :class:`SwitchingConfig`.

    After a run ``pairs`` holds per planning step the ``(E, 2)`` chosen ``(z1, z2)`` indices.
    """

    planner_name = "switching"
    cfg: SwitchingConfig

    def __init__(self, ghm_gamma: GHMLike, ghm_switch: GHMLike, fb: FBLike, task: str, w_r: Any, cfg: SwitchingConfig,
                 seed: int = 0, obs_pool: torch.Tensor | None = None, reward: RewardFn | None = None) -> None:
        if not isinstance(cfg, SwitchingConfig):
            raise TdflowError(f"SwitchingGPIPlanner needs a SwitchingConfig, got {type(cfg).__name__}")
        super().__init__(fb, task, w_r, cfg, seed, obs_pool)
        check_ghm(ghm_gamma, fb, self.domain, "GHM")
        check_ghm(ghm_switch, fb, self.domain, "switch GHM")
        g, gb = float(ghm_gamma.gamma), float(ghm_switch.gamma)
        if not gb < g:
            raise TdflowError(f"the switch GHM's discount ({gb}) must be below the GHM's ({g}): "
                              "it is γβ with β < 1")
        self.ghm_gamma, self.ghm_switch, self.gamma, self.beta = ghm_gamma, ghm_switch, g, gb / g
        self.reward = reward if reward is not None else reward_fn(task)
        self.chunk = cfg.chunk or default_chunk(getattr(ghm_gamma, "device", "cpu"))
        self._gen_seeds = [int(np.random.SeedSequence([self.seed, 1 << 21, i]).generate_state(1)[0])
                           for i in (0, 1)]
        self._ghm_gens = [torch.Generator(device=getattr(m, "device", torch.device("cpu"))).manual_seed(s)
                          for m, s in zip((ghm_switch, ghm_gamma), self._gen_seeds)]

    def reset(self) -> None:
        super().reset()
        self.pairs: list[np.ndarray] = []
        for gen, s in zip(getattr(self, "_ghm_gens", []), getattr(self, "_gen_seeds", [])):
            gen.manual_seed(s)

    def score(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        c = self.cfg
        act, gens = self.fb.act, self._ghm_gens
        draw_switch = ghm_draw(self.ghm_switch, act, c.num_outer, gens[0], self.chunk, c.ode_steps)
        draw_gamma = ghm_draw(self.ghm_gamma, act, c.num_inner, gens[1], self.chunk, c.ode_steps)
        q = switching_q(obs, z, z, draw_switch, draw_gamma, self.reward, self.gamma, self.beta)  # (E, K, K)
        best, z2 = q.max(dim=2)  # (E, K): the best partner z2 of every z1
        z1_star = best.argmax(1, keepdim=True)
        self.pairs.append(torch.cat([z1_star, z2.gather(1, z1_star)], 1).cpu().numpy())
        return best
