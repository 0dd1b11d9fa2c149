"""GPI planning over a policy-conditioned GHM (paper eq. 15, §6.2).

At a planning step in state ``s`` every candidate embedding ``z`` (``w_r`` and ``K − 1`` draws from
D(W), :mod:`tdflow.planning.candidates`) is scored by the GHM's Q estimate of its own first action::

    Q̂(s, π_z(s); z) = (1 − γ)^{-1} · mean_{i=1..M} r(X_i),   X_i ~ m̃(· | s, π_z(s), z)    (eq. 2)

and the agent acts with ``π_{z*}(s)``, ``z* = argmax_z Q̂``. The candidates of all ``E`` lockstep
episodes and all their ``M`` samples go through the GHM as one batch, cut into network calls of at most
``chunk`` rows (memory on a GPU, cache on the CPU: :func:`default_chunk`); there is no Python loop over
candidates.

:class:`CandidatePlanner` holds what the GHM planner, the FB-GPI baseline
(:mod:`tdflow.planning.baselines`) and the switching planner (:mod:`tdflow.planning.switching`) share:
the candidate draws (one random stream per episode, so episode ``e``'s candidates do not depend on how
many episodes run beside it), re-planning every ``replan_every`` steps while holding ``z*``, the
compatibility checks and the per-step latency record. Subclasses only define :meth:`score`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from tdflow.configbase import FrozenConfig, pick_preset, ranged
from tdflow.envs import domain_of, reward_fn, task_spec
from tdflow.errors import TdflowError
from tdflow.planning.base import FBLike, GHMLike
from tdflow.planning.candidates import CANDIDATE_KINDS, draw_candidates, project_w_r
from tdflow.planning.latency import latency_summary
from tdflow.policies.base import Policy

RewardFn = Callable[[torch.Tensor], Any]


@dataclass(frozen=True)
class CandidateConfig(FrozenConfig):
    """What every candidate planner shares (the GPI presets below set all of it)."""

    num_candidates: int = ranged(256)
    """``K``: candidates per planning step, ``w_r`` included (paper: 256 = w_r + 255 draws)."""
    candidates: str = ranged("train", choices=CANDIDATE_KINDS, what="the candidate distribution D(W)")
    """D(W): ``random``, ``local`` or ``train`` (paper Fig. 3 reports all three)."""
    local_scale: float = ranged(1.0, lo=0.0, lo_open=True)
    """σ of the ``local`` perturbation ``project(w_r + U[−σ, σ]^d)`` (not given by the paper)."""
    redraw: bool = True
    """Draw fresh candidates at every planning step (True) or once per episode (False)."""
    replan_every: int = ranged(1)
    """Plan every this many env steps and hold ``z*`` in between (the paper plans every step)."""
    episodes: int = ranged(100)
    """Evaluation episodes of 1,000 steps (paper: 100)."""
    ode_steps: int | None = ranged(None)
    """GHM sampling steps; ``None`` = the method's default (10 midpoint steps, dt = 0.1, Table 5)."""
    chunk: int | None = ranged(None)
    """Most GHM rows (conditions × samples) per network call; ``None`` = :func:`default_chunk`."""
    reward_samples: int = ranged(250_000)
    """Reward-labelled transitions for ``w_r = E[B(S') R]`` (Table 8; capped by the dataset)."""


@dataclass(frozen=True)
class GPIConfig(CandidateConfig):
    """GHM-GPI settings; defaults are the paper's (256 candidates × 128 samples, every step)."""

    num_samples: int = ranged(128)
    """``M``: GHM samples per candidate (paper: 128)."""
    common_noise: bool = False
    """Score all candidates of a state with the same ``M`` GHM source-noise draws (common random numbers;
    beyond the paper, which does not say; see :func:`ghm_values`)."""


# ``cpu``: sized from the measured cost of the ``cpu``-preset GHM (SMALL_NET) on one core of the project
# machine, about 1.2k GHM samples per CPU second (docs/planning.md): 24 candidates × 16 samples = 384
# samples per planning step, re-planned every 4 steps, is about 0.3 s CPU per planning step, i.e. about
# 1.5 min of CPU for one 1,000-step maze episode (the simulator's share is negligible).
GPI_PRESETS: dict[str, GPIConfig] = {
    "paper": GPIConfig(),
    "cpu": GPIConfig(num_candidates=24, num_samples=16, replan_every=4, episodes=5),
    "tiny": GPIConfig(num_candidates=4, num_samples=4, replan_every=1, episodes=1, reward_samples=2_000),
}


def default_chunk(device: Any) -> int:
    """GHM rows per network call: 1,024 on the CPU, 65,536 on a GPU.

    Measured on one core of the project machine (256 candidates × 128 samples, cpu-preset GHM): 11.3 s CPU
    per planning step with 1,024-row calls, 12.0 s with 512, 13.6 s with 2,048, 14.7 s with 4,096 and
    19.8 s with 65,536 (activations beyond the cache); on a GPU large batches are what is fast.
    """
    return 1024 if torch.device(device).type == "cpu" else 65_536


def gpi_preset(name: str, **overrides: Any) -> GPIConfig:
    """The GHM-GPI preset ``paper``, ``cpu`` or ``tiny`` (also used by FB-GPI)."""
    return pick_preset(GPI_PRESETS, name, "planner", **overrides)


# ----------------------------------------------------------------------------------------------------
# Pure scoring


def to_torch_reward(reward: RewardFn, x: torch.Tensor) -> torch.Tensor:
    """``reward(x)`` for ``x (..., ds)`` as a tensor ``(...)`` on ``x``'s device, in ``x``'s float dtype."""
    r = reward(x)
    r = r if isinstance(r, torch.Tensor) else torch.as_tensor(np.asarray(r, dtype=np.float64))
    r = r.to(device=x.device, dtype=x.dtype if x.is_floating_point() else torch.float32)
    if r.shape != x.shape[:-1]:
        raise TdflowError(f"reward returned shape {tuple(r.shape)} for states of shape {tuple(x.shape)}")
    return r


def policy_samples(ghm: GHMLike, act: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x: torch.Tensor,
                   z: torch.Tensor, n: int, generator: torch.Generator | None, chunk: int = 65_536,
                   ode_steps: int | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
    """Samples of ``m̃(· | x, π_z(x), z)``: ``x (N, ds), z (N, dz) -> (n, N, ds)`` on ``x``'s device.

    ``act`` is the policy family ``π_z`` (``fb.act``). The ``N`` conditions are cut into chunks of
    ``max(1, chunk // n)`` so that a network call sees at most ``chunk`` rows (or ``n`` when ``n > chunk``).
    ``noise`` ``(n, N, noise_dim)`` fixes the samples' source noise (``GHM.sample``); ``None`` draws it.
    """
    a = act(x, z)
    per = max(1, int(chunk) // int(n))
    rows = max(int(chunk), int(n))
    xs = x.split(per)
    noises: Any = [None] * len(xs) if noise is None else noise.split(per, dim=1)
    out = [ghm.sample(xc, ac, n, z=zc, generator=generator, num_steps=ode_steps, chunk=rows, noise=ec)
           for xc, ac, zc, ec in zip(xs, a.split(per), z.split(per), noises)]
    return torch.cat(out, dim=1).to(x.device)


def ghm_values(ghm: GHMLike, act: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], reward: RewardFn,
               obs: torch.Tensor, z: torch.Tensor, num_samples: int, generator: torch.Generator | None = None,
               chunk: int = 65_536, ode_steps: int | None = None, common_noise: bool = False) -> torch.Tensor:
    """GHM value of each candidate (eq. 15): ``(1 − γ)^{-1} mean_i r(X_i)``, ``X_i ~ m̃(·|s,π_z(s),z)``.

    Args:
        ghm: policy-conditioned GHM (``sample(obs, action, n, z=...)``, ``gamma``).
        act: the policy family ``π_z(s)``: ``(N, ds), (N, dz) -> (N, da)``.
        reward: batched state reward ``(..., ds) -> (...)`` (torch in, torch or numpy out).
        obs: ``(E, ds)`` states, one per episode. z: ``(E, K, dz)`` candidates per state.
        num_samples: ``M`` GHM samples per candidate.
        common_noise: give the ``K`` candidates of a state the same ``M`` source-noise draws (common random
            numbers). Each value keeps its distribution; the noise shared by all candidates no longer moves
            their ranking, so the argmax is less driven by sampling noise at a small ``M`` (beyond the paper).

    Returns:
        ``(E, K)`` float32 values on ``obs``'s device.
    """
    e, k, dz = z.shape
    s = obs[:, None, :].expand(e, k, obs.shape[1]).reshape(e * k, obs.shape[1])
    noise = None
    if common_noise:
        d = ghm.method.noise_dim(ghm.state_dim)
        dev = generator.device if generator is not None else obs.device
        xi = torch.randn(num_samples, e, 1, d, generator=generator, device=dev)
        noise = xi.expand(num_samples, e, k, d).reshape(num_samples, e * k, d)
    x = policy_samples(ghm, act, s, z.reshape(e * k, dz), num_samples, generator, chunk, ode_steps, noise)
    r = to_torch_reward(reward, x)  # (M, E*K)
    return (r.mean(0) / (1.0 - float(ghm.gamma))).view(e, k).to(device=obs.device, dtype=torch.float32)


# ----------------------------------------------------------------------------------------------------
# Planners


def task_domain(task: str) -> str:
    """Domain of ``task``; quadruped is refused because its GHM state is not the observation."""
    domain = domain_of(task)
    if domain == "quadruped":
        raise TdflowError(f"{task}: GHM planning needs the GHM state to equal the observation; the "
                          "quadruped's GHM state adds the root height and quaternion from the physics "
                          "(envs.ghm_state), which a policy does not see")
    return domain


def _check_fb(fb: FBLike, task: str) -> tuple[str, Any]:
    """The task's domain and env spec, after checking FB's domain and dims against them."""
    domain = task_domain(task)
    spec = task_spec(task)
    fb_domain = getattr(fb, "domain", domain)  # a stand-in without a domain is taken to be the task's
    if fb_domain != domain:
        raise TdflowError(f"the FB model is for domain {fb_domain!r}, but task {task!r} is in {domain!r}")
    if (int(fb.obs_dim), int(fb.action_dim)) != (spec.obs_dim, spec.action_dim):
        raise TdflowError(f"the FB model has obs/action dims ({fb.obs_dim}, {fb.action_dim}); "
                          f"{task} has ({spec.obs_dim}, {spec.action_dim})")
    return domain, spec


def check_ghm(ghm: GHMLike, fb: FBLike, domain: str, name: str = "GHM") -> None:
    """A policy-conditioned GHM usable with ``fb`` in ``domain`` (state = observation), else TdflowError."""
    meta = getattr(ghm, "meta", {})
    if meta.get("domain") not in (None, domain):
        raise TdflowError(f"the {name} was trained on domain {meta['domain']!r}, not {domain!r}")
    z_dim = int(meta.get("z_dim", 0))
    if z_dim == 0:
        raise TdflowError(f"the {name} is not policy-conditioned (train it with `tdflow train-ghm`)")
    if z_dim != int(fb.z_dim):
        raise TdflowError(f"the {name} is conditioned on z of width {z_dim}, "
                          f"the FB model has z_dim {fb.z_dim}")
    if (int(ghm.state_dim), int(ghm.action_dim)) != (int(fb.obs_dim), int(fb.action_dim)):
        raise TdflowError(f"the {name} has state/action dims ({ghm.state_dim}, {ghm.action_dim}); "
                          f"the FB model has ({fb.obs_dim}, {fb.action_dim})")


def _episode_generator(seed: int, episode: int, stream: int) -> torch.Generator:
    # Episode e of a planner seeded s draws from the stream of seed s + e (as evaluate_return seeds env e
    # with seed + e), so it equals episode 0 of a planner seeded s + e.
    state = np.random.SeedSequence([int(seed) + int(episode), int(stream)]).generate_state(1, np.uint64)[0]
    return torch.Generator().manual_seed(int(state) & ((1 << 63) - 1))


class CandidatePlanner(Policy):
    """A stateful batched policy that re-chooses an FB embedding ``z*`` among candidates and acts ``π_{z*}``.

    Call it on the ``(E, obs_dim)`` observations of ``E`` lockstep episodes (as
    :func:`tdflow.policies.evaluate.evaluate_return` does); it returns ``(E, action_dim)``. Step ``t`` of
    the episodes re-plans when ``t % replan_every == 0``; in between ``z*`` is held and the action is
    ``π_{z*}`` of the current observation. :meth:`reset` (also run by :meth:`check_compatible`, which
    ``evaluate_return`` calls before its episodes) starts new episodes with the original random streams.

    Attributes after a run: ``latency`` (per planning step: wall and CPU seconds for all ``E``
    episodes, candidates + scoring + argmax), ``choices`` (per planning step: ``(E,)`` chosen candidate
    indices; 0 = ``w_r``), ``last_candidates`` ``(E, K, dz)`` and ``last_values`` ``(E, K)`` (the candidates
    and scores of the last planning step).
    """

    planner_name = "candidates"

    def __init__(self, fb: FBLike, task: str, w_r: Any, cfg: CandidateConfig, seed: int = 0,
                 obs_pool: torch.Tensor | None = None) -> None:
        if not isinstance(cfg, CandidateConfig):
            raise TdflowError(f"cfg must be a planner config, got {type(cfg).__name__}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise TdflowError(f"seed must be a non-negative integer, got {seed!r}")
        self.domain, self.spec = _check_fb(fb, task)
        self.fb, self.task, self.cfg, self.seed = fb, task, cfg, int(seed)
        self.obs_dim, self.action_dim = int(fb.obs_dim), int(fb.action_dim)
        self.w_r = project_w_r(fb, w_r)
        if cfg.candidates == "train" and obs_pool is not None:
            obs_pool = torch.as_tensor(obs_pool, dtype=torch.float32)
        self.obs_pool = obs_pool
        # a probe draw now, so that a D(W) that cannot be drawn (e.g. ``train`` without a pool) fails here
        draw_candidates(cfg.candidates, fb, self.w_r, 2, torch.Generator().manual_seed(0), obs_pool,
                        cfg.local_scale)
        self.reset()

    # ------------------------------------------------------------------ to override
    def score(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Values ``(E, K)`` of the candidates ``z (E, K, dz)`` in the states ``obs (E, obs_dim)``."""
        raise NotImplementedError

    # ------------------------------------------------------------------ policy contract
    def reset(self) -> None:
        """Forget the episodes: step 0, no ``z*``, fresh per-episode random streams, empty records."""
        self.t = 0
        self.num_envs: int | None = None
        self.z_star: torch.Tensor | None = None
        self._z: torch.Tensor | None = None
        self._gens: list[torch.Generator] = []
        self.latency: list[tuple[float, float]] = []
        self.choices: list[np.ndarray] = []
        self.last_values: torch.Tensor | None = None
        self.last_candidates: torch.Tensor | None = None

    def check_compatible(self, task: str, obs_dim: int, action_dim: int, source: str = "env") -> None:
        """Refuse an env whose task or dims differ from the planner's; then :meth:`reset`."""
        if task != self.task:
            raise TdflowError(f"{source}: this planner maximises the reward of {self.task!r}, not {task!r}")
        if (int(obs_dim), int(action_dim)) != (self.obs_dim, self.action_dim):
            raise TdflowError(f"{source}: obs/action dims ({obs_dim}, {action_dim}) differ from the "
                              f"planner's ({self.obs_dim}, {self.action_dim})")
        self.reset()

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        e = obs.shape[0]
        if self.num_envs is None:
            self.num_envs = e
            self._gens = [_episode_generator(self.seed, i, 0) for i in range(e)]
        elif e != self.num_envs:
            raise TdflowError(f"the planner runs {self.num_envs} episodes in lockstep but got {e} "
                              "observations; call reset() before starting a new set of episodes")
        if self.t % self.cfg.replan_every == 0:
            self._plan(obs)
        self.t += 1
        assert self.z_star is not None
        return torch.as_tensor(self.fb.act(obs, self.z_star)).float()

    # ------------------------------------------------------------------ internals
    def _candidates(self) -> torch.Tensor:
        """``(E, K, dz)`` candidates of this planning step (fresh, or the episode's if not ``redraw``)."""
        if self._z is None or self.cfg.redraw:
            self._z = torch.stack([
                draw_candidates(self.cfg.candidates, self.fb, self.w_r, self.cfg.num_candidates, g,
                                self.obs_pool, self.cfg.local_scale) for g in self._gens])
        return self._z

    def _plan(self, obs: torch.Tensor) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        z = self._candidates()
        values = self.score(obs, z)
        if values.shape != z.shape[:2]:
            raise TdflowError(f"{type(self).__name__}.score returned {tuple(values.shape)}, "
                              f"expected {tuple(z.shape[:2])}")
        idx = values.argmax(dim=1)
        self.z_star = z[torch.arange(z.shape[0]), idx]
        self.last_values, self.last_candidates = values, z
        self.choices.append(idx.cpu().numpy())
        self.latency.append((time.perf_counter() - wall, time.process_time() - cpu))

    def latency_summary(self) -> dict[str, float]:
        """Per planning step (all ``E`` episodes together): mean / median / max wall and CPU seconds."""
        return latency_summary(self.latency, self.num_envs or 0)

    def choice_summary(self) -> dict[str, float]:
        """How often ``w_r`` itself (candidate 0) won, over all planning steps and episodes."""
        if not self.choices:
            return {}
        c = np.concatenate(self.choices)
        return {"frac_w_r": float((c == 0).mean()), "decisions": int(c.size)}


class GPIPlanner(CandidatePlanner):
    """GHM-GPI (eq. 15): score each candidate by the policy-conditioned GHM and act with the best.

    Args:
        ghm: a policy-conditioned GHM of ``fb``'s policy family (``tdflow train-ghm``), state = observation.
        fb: the FB model (``tdflow.fb.FBModel`` interface: ``act``, ``project``, ``sample_z``, ...).
        task: e.g. ``"maze-loop"``; its ``reward_fn`` scores the GHM samples.
        w_r: ``(z_dim,)`` FB task embedding (``fb.infer_z``); projected onto the sphere.
        cfg: :class:`GPIConfig` (``gpi_preset("paper" | "cpu" | "tiny")``).
        seed: seeds the candidate draws (one stream per episode) and the GHM noise.
        obs_pool: ``(N, obs_dim)`` dataset observations for the ``train`` candidates.
        reward: override of ``reward_fn(task)`` (tests).
    """

    planner_name = "gpi"
    cfg: GPIConfig

    def __init__(self, ghm: GHMLike, fb: FBLike, task: str, w_r: Any, cfg: GPIConfig, seed: int = 0,
                 obs_pool: torch.Tensor | None = None, reward: RewardFn | None = None) -> None:
        if not isinstance(cfg, GPIConfig):
            raise TdflowError(f"GPIPlanner needs a GPIConfig, got {type(cfg).__name__}")
        super().__init__(fb, task, w_r, cfg, seed, obs_pool)
        check_ghm(ghm, fb, self.domain)
        self.ghm = ghm
        self.chunk = cfg.chunk or default_chunk(getattr(ghm, "device", "cpu"))
        self.reward = reward if reward is not None else reward_fn(task)
        dev = getattr(ghm, "device", torch.device("cpu"))
        self._ghm_gen = torch.Generator(device=dev)
        self._ghm_seed = int(np.random.SeedSequence([self.seed, 1 << 20]).generate_state(1)[0])
        self._ghm_gen.manual_seed(self._ghm_seed)

    def reset(self) -> None:
        super().reset()
        if hasattr(self, "_ghm_gen"):
            self._ghm_gen.manual_seed(self._ghm_seed)

    def score(self, obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return ghm_values(self.ghm, self.fb.act, self.reward, obs, z, self.cfg.num_samples, self._ghm_gen,
                          self.chunk, self.cfg.ode_steps, self.cfg.common_noise)
