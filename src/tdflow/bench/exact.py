"""``tdflow bench exact``: every method on worlds whose successor measure is known exactly.

For each method it trains a GHM on the world's off-policy dataset with ``tdflow.train`` and reports,
on conditioning points drawn from the policy's occupancy (never the training set):
KL(m ‖ m̃)/dim (flows and diffusion), the EMD to exact samples, and that EMD's ratio to the one-step
predictor's (the exact P(.|s, a), i.e. a perfect gamma = 0 model), next to the best constant
Gaussian's EMD and the finite-sample floor (EMD between two exact sample sets).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

import tdflow
from tdflow.cliargs import parse_set
from tdflow.envs.toy import ExactWorld, RingWorld, make_world
from tdflow.errors import TdflowError
from tdflow.eval import exact as ex
from tdflow.methods import METHODS
from tdflow.training.settings import check_settings


@dataclass(frozen=True)
class ExactBenchConfig:
    world: str = "linear-gaussian"
    gamma: float = 0.95
    steps: int = 2_500
    dataset_size: int = 100_000
    eval_points: int = 32
    eval_samples: int = 512
    seed: int = 0
    preset: str = "cpu"


# Sized so that all seven methods train in about 30 minutes on 2 CPU cores (measured: docs/methods.md).
BENCH_NET = {"widths": (128, 128), "cond_widths": (128,), "time_freq_dim": 64, "time_widths": (64, 64)}


def baselines(world: ExactWorld, s: torch.Tensor, a: torch.Tensor, gamma: float, n: int, seed: int) -> dict:
    """EMDs of the one-step predictor, the best constant Gaussian and the two-sample floor."""
    g = torch.Generator().manual_seed(seed + 1)
    one = ex.emd_to_exact(world, lambda s_, a_, n_: world.one_step_sample(s_, a_, n_, g), s, a, gamma, n, g)
    mean, cov = ex.fit_constant_gaussian(world, s, a, gamma, 4 * n, g)
    const = ex.emd_to_exact(world, ex.gaussian_sampler(mean, cov, g), s, a, gamma, n, g)
    floor = ex.emd_to_exact(world, lambda s_, a_, n_: world.successor_sample(s_, a_, gamma, n_, g), s, a, gamma, n, g)
    return {"one_step": one, "constant_gaussian": const, "floor": floor}


def evaluate_ghm(ghm: tdflow.GHM, world: ExactWorld, s: torch.Tensor, a: torch.Tensor, gamma: float, n: int,
                 seed: int, kl_samples: int | None = None) -> dict:
    """KL/dim (if the model has a density) and EMD of one GHM against the exact successor measure."""
    g = torch.Generator().manual_seed(seed + 2)
    out: dict[str, Any] = {"emd": ex.emd_to_exact(world, lambda s_, a_, n_: ghm.sample(s_, a_, n_, seed=seed), s, a, gamma, n, g)}
    if ghm.has_density:
        out["kl_per_dim"] = ex.kl_per_dim(world, ghm.log_prob, s, a, gamma, kl_samples or n, g)
    if isinstance(world, RingWorld):  # the mass on each mode against the exact weights
        out["modes"] = ex.ring_mode_test(world, ghm.sample(s, a, n, seed=seed + 3), s, a, gamma)
    return out


def _setup(cfg: ExactBenchConfig):
    world = make_world(cfg.world)
    s, a = ex.evaluation_points(world, cfg.eval_points, torch.Generator().manual_seed(10_000 + cfg.seed))
    return world, s, a


def run_one(cfg: ExactBenchConfig, method: str, progress: bool = True, threads: int | None = None,
            **overrides) -> dict:
    """Train one method on the world's dataset and evaluate it (a separate process can run this)."""
    if threads is not None:
        torch.set_num_threads(threads)
    world, s, a = _setup(cfg)
    data = world.dataset(cfg.dataset_size, seed=cfg.seed)
    t0, c0 = time.perf_counter(), time.process_time()
    ghm = tdflow.train(data, world.policy, method=method, gamma=cfg.gamma, steps=cfg.steps, seed=cfg.seed,
                       device="cpu", preset=cfg.preset, progress=progress, **overrides)
    res = {"method": method, "train_seconds": time.perf_counter() - t0, "train_cpu_seconds": time.process_time() - c0,
           "ema": ghm.meta["ema"]}
    res.update(evaluate_ghm(ghm, world, s, a, cfg.gamma, cfg.eval_samples, cfg.seed))
    return res


def run_exact(cfg: ExactBenchConfig, methods: list[str], progress: bool = True, jobs: int = 1,
              **overrides) -> dict:
    """Train and evaluate ``methods`` (``jobs`` at a time, one thread each when ``jobs > 1``).

    Returns ``{"config": ..., "baselines": ..., "rows": [...]}``.
    """
    world, s, a = _setup(cfg)
    base = baselines(world, s, a, cfg.gamma, cfg.eval_samples, cfg.seed)
    if jobs > 1:
        with ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
            futures = [pool.submit(run_one, cfg, m, False, 1, **overrides) for m in methods]
            rows = [f.result() for f in futures]
    else:
        rows = [run_one(cfg, m, progress, **overrides) for m in methods]
    for r in rows:
        r["emd_ratio_one_step"] = r["emd"] / base["one_step"]
    return {"config": asdict(cfg), "baselines": base, "rows": rows}


def format_table(result: dict) -> str:
    b = result["baselines"]
    c = result["config"]
    lines = [f"world={c['world']} gamma={c['gamma']} steps={c['steps']} seed={c['seed']} preset={c['preset']} "
             f"eval={c['eval_points']} points x {c['eval_samples']} samples",
             f"baselines (EMD, sq. Euclidean): one-step {b['one_step']:.4f} | constant Gaussian "
             f"{b['constant_gaussian']:.4f} | two-sample floor {b['floor']:.4f}",
             f"{'method':10s} {'KL/dim':>9s} {'EMD':>9s} {'EMD/one-step':>13s} {'ema':>7s} {'train s':>8s} {'cpu s':>7s}"]
    for r in result["rows"]:
        kl = f"{r['kl_per_dim']:.4f}" if "kl_per_dim" in r else "—"
        lines.append(f"{r['method']:10s} {kl:>9s} {r['emd']:9.4f} {r['emd_ratio_one_step']:13.3f} "
                     f"{r['ema']:7.4f} {r['train_seconds']:8.1f} {r['train_cpu_seconds']:7.1f}")
    if any("modes" in r for r in result["rows"]):
        lines.append(f"ring modes: {'method':10s} {'TV':>6s} {'off ring':>8s} {'modes hit':>9s} {'p<0.01':>7s} "
                     f"{'median p':>9s}  (chi-square per condition against the exact blob weights)")
        for r in result["rows"]:
            if "modes" in r:
                m = r["modes"]
                lines.append(f"            {r['method']:10s} {m['tv']:6.3f} {m['off_ring']:8.3f} {m['modes_hit']:9.2f} "
                             f"{m['frac_p_below_0.01']:7.2f} {m['median_p']:9.2g}")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = ExactBenchConfig()
    p.add_argument("--world", default=d.world, choices=["linear-gaussian", "ring"],
                   help=f"the exact world (default {d.world})")
    p.add_argument("--gamma", type=float, default=d.gamma, help=f"discount in (0, 1) (default {d.gamma})")
    p.add_argument("--steps", type=int, default=d.steps, help=f"training steps per method (default {d.steps})")
    p.add_argument("--methods", default="all", help="comma-separated names, or 'all' (mc-cfm excluded: needs MC data)")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed of the data, training and evaluation (default {d.seed})")
    p.add_argument("--preset", default=d.preset, help=f"tdflow.config preset the methods train with (default {d.preset})")
    p.add_argument("--eval-points", type=int, default=d.eval_points,
                   help=f"(s, a) conditions the exact successor measure is compared at (default {d.eval_points})")
    p.add_argument("--eval-samples", type=int, default=d.eval_samples,
                   help=f"model and exact samples per condition (default {d.eval_samples})")
    p.add_argument("--amp", default="auto", choices=["auto", "none", "bf16"],
                   help="training precision (TrainConfig.amp; auto = bf16 where the hardware runs it faster)")
    p.add_argument("--ema", type=float, default=None, help="target rate (default: auto_ema)")
    p.add_argument("--horizon-warmup", type=float, default=0.0,
                   help="horizon curriculum over this fraction of the steps (TrainConfig.horizon_warmup; 0 = off)")
    p.add_argument("--gamma-start", type=float, default=0.9, help="the curriculum's first discount")
    p.add_argument("--jobs", type=int, default=2, help="methods trained in parallel (one thread each)")
    p.add_argument("--paper-net", action="store_true", help="use the preset's network instead of the bench's")
    p.add_argument("--out", type=Path, default=None, help="write the result as JSON here")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="FIELD=VALUE",
                   help="override one training, network or method setting (checked by tdflow.train), e.g. "
                        "--set lr=1e-4 (repeatable; values are JSON where they parse)")


def run(args: argparse.Namespace) -> int:
    methods = [m for m in METHODS if m != "mc-cfm"] if args.methods == "all" else args.methods.split(",")
    cfg = ExactBenchConfig(world=args.world, gamma=args.gamma, steps=args.steps, seed=args.seed,
                           preset=args.preset, eval_points=args.eval_points, eval_samples=args.eval_samples)
    overrides: dict[str, Any] = {} if args.paper_net else dict(BENCH_NET)
    overrides["amp"] = args.amp
    if args.ema is not None:
        overrides["ema"] = args.ema
    if args.horizon_warmup > 0:
        overrides.update(horizon_warmup=args.horizon_warmup, gamma_start=args.gamma_start)
    settings = parse_set(args.settings)
    for reserved in ("steps", "seed", "gamma", "method", "preset"):
        if reserved in settings:
            raise TdflowError(f"--set {reserved}=...: use --{reserved.replace('method', 'methods')} instead")
    overrides.update(settings)
    for m in methods:  # every method's settings checked before any training, as tdflow.train checks them
        check_settings(cfg.preset, m, overrides)
    result = run_exact(cfg, methods, jobs=args.jobs, **overrides)
    print(format_table(result))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    return 0
