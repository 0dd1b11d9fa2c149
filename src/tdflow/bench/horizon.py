"""``tdflow bench horizon``: estimating V at horizon 100 (gamma = 0.99) with a GHM against rolling out a
learned one-step model (the paper's efficiency argument, measured).

World: :class:`tdflow.envs.toy.LinearGaussianWorld` (exact successor measure), evaluation policy ``π``.
Reward: a Gaussian bump ``r(x) = exp(-|x - c|² / (2 σ²))``. For start states ``s`` with ``a = π(s)``:

- true ``V(s) = E_{X ~ m^π(.|s, a)} r(X) / (1 - γ)`` from ``true_samples`` exact successor samples;
- GHM: TD²-CFM trained at ``γ``, ``V = ghm.q_value(r, s, a, n)`` with a 10-step midpoint sample
  (20 network evaluations per sample, whatever the horizon);
- one-step model: an MLP Gaussian dynamics model ``p(s' | s, a)`` (trained by NLL on the same data),
  rolled out for ``H`` steps under ``π`` with geometric weighting ``V = Σ_{k=1..H} γ^{k-1} r(S_k)``
  (``H`` network evaluations per sample); ``H = 100`` misses ``γ^100 = 37%`` of the discounted mass,
  so ``H = 460`` (1%) is run as well;
- the same rollouts through the exact simulator (an oracle one-step model: only the truncation error).

Reported: time per V estimate (one state, ``n`` samples) and the mean absolute error over the states.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import torch
from torch import nn

import tdflow
from tdflow.cliargs import parse_set
from tdflow.envs.toy import LinearGaussianWorld
from tdflow.errors import TdflowError, check_gamma
from tdflow.progress import progress_bar
from tdflow.training.settings import check_settings


@dataclass(frozen=True)
class HorizonConfig:
    gamma: float = 0.99
    ghm_steps: int = 6000
    ghm_train_ode_steps: int = 2
    """TD²-CFM's bootstrap midpoint steps (the paper: 10; the cpu presets' 2, docs/methods.md)."""
    horizon_warmup: float = 0.5
    """The GHM's horizon curriculum (``TrainConfig.horizon_warmup``; 0 = off), from ``gamma_start``. With 2
    bootstrap steps and 6k steps it cut the GHM's mean |V error| from 15.4 (2k steps, 10 bootstrap steps, no
    curriculum) to 3.05 (docs/performance.md)."""
    gamma_start: float = 0.9
    model_steps: int = 2000
    dataset_size: int = 50_000
    width: int = 64
    batch_size: int = 128
    eval_points: int = 16
    samples: int = 256
    """Samples (GHM) / rollouts (one-step models) per V estimate."""
    true_samples: int = 20_000
    horizons: tuple[int, ...] = (100, 460)
    ode_steps: int = 10
    reward_center: tuple[float, float] = (0.3, 0.3)
    reward_sigma: float = 0.4
    timing_repeats: int = 3
    """Each estimate is timed this many times (the best is reported; the error is the first's)."""
    seed: int = 0
    ghm_settings: tuple[tuple[str, Any], ...] = ()
    """``--set`` overrides of the GHM's training (applied after the settings above)."""


def bump_reward(center: torch.Tensor, sigma: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """``r(x) = exp(-|x - c|² / (2 σ²))`` batched: ``(N, d) -> (N,)``."""
    def r(x: torch.Tensor) -> torch.Tensor:
        return torch.exp(-((x.float() - center) ** 2).sum(-1) / (2.0 * sigma**2))
    return r


class GaussianDynamics(nn.Module):
    """``s' ~ N(s + μ(s, a), diag σ(s, a)²)``: an MLP with two hidden layers of ``width`` (SiLU)."""

    def __init__(self, state_dim: int, action_dim: int, width: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(state_dim + action_dim, width), nn.SiLU(), nn.Linear(width, width),
                                 nn.SiLU(), nn.Linear(width, 2 * state_dim))

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean ``(B, d)`` and log-std ``(B, d)`` of ``s'``."""
        delta, log_std = self.net(torch.cat([s, a], -1)).chunk(2, -1)
        return s + delta, log_std.clamp(-7.0, 2.0)

    def sample(self, s: torch.Tensor, a: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        mean, log_std = self(s, a)
        return mean + log_std.exp() * torch.randn(mean.shape, generator=generator)


def train_dynamics(data: tdflow.Transitions, steps: int, width: int, batch_size: int, seed: int,
                   progress: bool = True) -> GaussianDynamics:
    """Fit :class:`GaussianDynamics` by Gaussian NLL (Adam, lr 1e-3) on ``data``."""
    torch.manual_seed(seed)
    model = GaussianDynamics(data.state_dim, data.action_dim, width)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(seed)
    for _ in progress_bar(range(steps), desc="one-step model", disable=not progress, mininterval=0.5):
        idx = torch.randint(0, data.obs.shape[0], (batch_size,), generator=g)
        mean, log_std = model(data.obs[idx], data.action[idx])
        z = (data.next_obs[idx] - mean) / log_std.exp()
        loss = (0.5 * z * z + log_std).sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return model.eval()


@torch.no_grad()
def rollout_value(step: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], policy: Callable[[Any], Any],
                  reward: Callable[[torch.Tensor], torch.Tensor], s: torch.Tensor, a: torch.Tensor, gamma: float,
                  horizon: int, n: int) -> torch.Tensor:
    """``V(s) ≈ mean over n rollouts of Σ_{k=1..H} γ^{k-1} r(S_k)``, ``S_1 ~ step(s, a)``: ``(B,)``."""
    x = step(s.repeat(n, 1), a.repeat(n, 1))
    total = reward(x)
    for k in range(1, horizon):
        x = step(x, policy(x))
        total = total + gamma**k * reward(x)
    return total.view(n, s.shape[0]).mean(0)


def _timed(fn: Callable[[], torch.Tensor], repeats: int) -> tuple[torch.Tensor, float]:
    """First result of ``fn`` and its best wall time over ``repeats`` calls (the machine is shared)."""
    out, best = None, math.inf
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        v = fn()
        best = min(best, time.perf_counter() - t0)
        out = v if out is None else out
    assert out is not None  # fn ran at least once
    return out, best


def run_horizon(cfg: HorizonConfig, progress: bool = True) -> dict:
    """Train both models and compare their V estimates with the exact one; returns JSON-ready rows."""
    gamma = check_gamma(cfg.gamma)
    if min(cfg.horizons) < 1 or cfg.samples < 1 or cfg.eval_points < 1:
        raise TdflowError(f"horizons, samples and eval_points must be >= 1, got {cfg.horizons}, "
                          f"{cfg.samples}, {cfg.eval_points}")
    world = LinearGaussianWorld()
    data = world.dataset(cfg.dataset_size, seed=cfg.seed)
    reward = bump_reward(torch.tensor(cfg.reward_center, dtype=torch.float32), cfg.reward_sigma)
    g = torch.Generator().manual_seed(10_000 + cfg.seed)
    s = world.reset_states(cfg.eval_points, g)
    a = world.policy(s)
    x_true = world.successor_sample(s, a, gamma, cfg.true_samples, g)
    v_true = reward(x_true.reshape(-1, world.state_dim)).view(cfg.true_samples, -1).mean(0) / (1.0 - gamma)

    t0 = time.perf_counter()
    w = cfg.width
    settings: dict[str, Any] = dict(batch_size=cfg.batch_size, widths=(w, w), cond_widths=(w,), time_freq_dim=64,
                                    time_widths=(64,), train_ode_steps=cfg.ghm_train_ode_steps,
                                    horizon_warmup=cfg.horizon_warmup, gamma_start=cfg.gamma_start)
    settings.update(cfg.ghm_settings)  # --set comes last
    ghm = tdflow.train(data, world.policy, method="td2-cfm", gamma=gamma, steps=cfg.ghm_steps, seed=cfg.seed,
                       device="cpu", preset="cpu", progress=progress, **settings)
    ghm_train_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = train_dynamics(data, cfg.model_steps, w, cfg.batch_size, cfg.seed, progress)
    model_train_s = time.perf_counter() - t0

    rows = []

    def add(name: str, evals: int, v: torch.Tensor, seconds: float, train_s: float | None) -> None:
        err = (v.float() - v_true).abs()
        rows.append({"estimator": name, "net_evals_per_sample": evals, "ms_per_estimate": 1e3 * seconds / len(s),
                     "mean_abs_error": float(err.mean()), "max_abs_error": float(err.max()),
                     "train_seconds": train_s})

    v, dt = _timed(lambda: ghm.q_value(reward, s, a, cfg.samples, seed=cfg.seed, num_steps=cfg.ode_steps),
                   cfg.timing_repeats)
    add(f"GHM td2-cfm ({cfg.ode_steps} midpoint steps)", 2 * cfg.ode_steps, v, dt, ghm_train_s)
    gm = torch.Generator().manual_seed(cfg.seed + 1)
    for h in cfg.horizons:
        v, dt = _timed(partial(rollout_value, lambda x, u: model.sample(x, u, gm), world.policy, reward, s, a,
                               gamma, h, cfg.samples), cfg.timing_repeats)
        add(f"one-step model rollout H={h}", h, v, dt, model_train_s)
    for h in cfg.horizons:
        v, dt = _timed(partial(rollout_value, lambda x, u: world.step(x, u, gm), world.policy, reward, s, a,
                               gamma, h, cfg.samples), cfg.timing_repeats)
        add(f"exact simulator rollout H={h}", h, v, dt, None)
    return {"config": asdict(cfg), "mean_abs_true_v": float(v_true.abs().mean()),
            "truncation_mass": {str(h): gamma**h for h in cfg.horizons}, "rows": rows}


def format_table(result: dict) -> str:
    c = result["config"]
    out = [f"linear-gaussian world, gamma={c['gamma']} (horizon {1 / (1 - c['gamma']):.0f}), {c['eval_points']} "
           f"states, {c['samples']} samples per estimate, mean |V_true| = {result['mean_abs_true_v']:.3f}",
           f"{'estimator':40s} {'evals/sample':>12s} {'ms/estimate':>11s} {'mean|err|':>9s} {'max|err|':>9s} "
           f"{'train s':>8s}"]
    for r in result["rows"]:
        tr = "—" if r["train_seconds"] is None else f"{r['train_seconds']:.0f}"
        out.append(f"{r['estimator']:40s} {r['net_evals_per_sample']:12d} {r['ms_per_estimate']:11.2f} "
                   f"{r['mean_abs_error']:9.3f} {r['max_abs_error']:9.3f} {tr:>8s}")
    return "\n".join(out)


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = HorizonConfig()
    p.add_argument("--gamma", type=float, default=d.gamma, help=f"discount of the GHM (default {d.gamma})")
    p.add_argument("--ghm-steps", type=int, default=d.ghm_steps, help=f"GHM training steps (default {d.ghm_steps})")
    p.add_argument("--ghm-ode-steps", type=int, default=d.ghm_train_ode_steps,
                   help=f"TD²-CFM bootstrap midpoint steps in training (default {d.ghm_train_ode_steps})")
    p.add_argument("--horizon-warmup", type=float, default=d.horizon_warmup,
                   help=f"GHM horizon-curriculum fraction of the steps, 0 = off (default {d.horizon_warmup})")
    p.add_argument("--gamma-start", type=float, default=d.gamma_start,
                   help=f"discount the curriculum starts from (default {d.gamma_start})")
    p.add_argument("--model-steps", type=int, default=d.model_steps,
                   help=f"training steps of the one-step models (default {d.model_steps})")
    p.add_argument("--width", type=int, default=d.width, help=f"hidden width of every network (default {d.width})")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"training batch size (default {d.batch_size})")
    p.add_argument("--eval-points", type=int, default=d.eval_points,
                   help=f"start states whose value is estimated (default {d.eval_points})")
    p.add_argument("--samples", type=int, default=d.samples,
                   help=f"GHM samples / one-step-model rollouts per value estimate (default {d.samples})")
    p.add_argument("--true-samples", type=int, default=d.true_samples,
                   help=f"exact samples per start for the reference value (default {d.true_samples})")
    p.add_argument("--horizons", default=",".join(map(str, d.horizons)), help="comma-separated rollout lengths")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed of data, training and estimates (default {d.seed})")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--json", type=Path, default=None, help="write the result as JSON here")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="FIELD=VALUE",
                   help="override one setting of the GHM (TD²-CFM) on top of the flags above, checked as "
                        "tdflow.train checks it, e.g. --set lr=1e-4 (repeatable)")


def run(args: argparse.Namespace) -> int:
    try:
        horizons = tuple(int(h) for h in args.horizons.split(","))
    except ValueError:
        raise TdflowError(f"--horizons must be comma-separated integers, got {args.horizons!r}") from None
    for name in ("ghm_steps", "model_steps", "width", "batch_size"):
        if getattr(args, name) < 1:
            raise TdflowError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    cfg = HorizonConfig(gamma=args.gamma, ghm_steps=args.ghm_steps, ghm_train_ode_steps=args.ghm_ode_steps,
                        horizon_warmup=args.horizon_warmup, gamma_start=args.gamma_start,
                        model_steps=args.model_steps, width=args.width,
                        batch_size=args.batch_size,
                        eval_points=args.eval_points, samples=args.samples, true_samples=args.true_samples,
                        horizons=horizons, seed=args.seed, ghm_settings=tuple(parse_set(args.settings).items()))
    for reserved in ("steps", "seed", "gamma", "method", "preset"):
        if reserved in dict(cfg.ghm_settings):
            raise TdflowError(f"--set {reserved}=...: not a setting of this bench's GHM (see --help)")
    check_settings("cpu", "td2-cfm", dict(cfg.ghm_settings))  # as tdflow.train checks it, before any work
    result = run_horizon(cfg)
    print(format_table(result))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return 0
