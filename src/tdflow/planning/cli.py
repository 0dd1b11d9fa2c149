"""``tdflow plan TASK``: GPI planning in the simulator with a policy-conditioned GHM and its FB model.

Examples::

    tdflow plan maze-loop --ghm models/ghm-maze_g0.99.safetensors --fb policies/fb-maze_s0.safetensors \\
        --preset cpu
    tdflow plan maze-loop --fb policies/fb-maze_s0.safetensors --planner fb-gpi --candidates local
    tdflow plan maze-loop --ghm models/ghm-maze_g0.99.safetensors \\
        --ghm-switch models/ghm-maze_g0.95.safetensors --fb policies/fb-maze_s0.safetensors --planner switching

Planners: the registry's (:mod:`tdflow.planning.registry`) that take FB and GHM files: ``gpi`` (GHM-GPI,
eq. 15), ``gpi-crn`` (the same with common random numbers), ``fb`` (FB's zero-shot ``π_{w_r}``), ``fb-gpi``
(the same candidates scored by FB's ``F^T w_r``), ``switching`` (GPI over geometric switching policies, two
GHMs). A planner's models, config and header line come from its registry entry. ``w_r`` is
inferred from the dataset relabelled for the task (``--preset``'s ``reward_samples`` transitions, 250,000
at ``paper``, capped by the data); the same transitions' states are the goal pool of the ``train``
candidates. Prints the return (mean ± std over the episodes) and the per-planning-step latency.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

import tdflow
from tdflow.cliargs import nonneg_int, out_file, positive_float, positive_int
from tdflow.data import load
from tdflow.devices import resolve_device
from tdflow.envs import make
from tdflow.errors import TdflowError
from tdflow.experiments.stats import bootstrap_ci
from tdflow.planning.base import Planner
from tdflow.planning.gpi import gpi_preset, task_domain
from tdflow.planning.registry import PLANNERS, PlannerInputs, PlannerSpec, get_planner
from tdflow.planning.train_ghm import file_sha256, load_fb_file, resolve_data_dir
from tdflow.policies.cli import DATA_ENV_VAR
from tdflow.policies.evaluate import evaluate_return, format_returns

# The config fields a flag of its own sets; a planner takes those its registry entry lists in ``options``.
PLANNER_OPTIONS = ("num_samples", "num_outer", "num_inner", "common_noise")


def planner_choices() -> list[str]:
    """``--planner``'s choices: every registered planner that ``tdflow plan`` can build (``in_cli``)."""
    return [name for name, spec in PLANNERS.items() if spec.in_cli]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", help="task name, e.g. maze-loop (see `tdflow tasks`)")
    parser.add_argument("--fb", required=True, help="FB model file (`tdflow train-fb`)")
    parser.add_argument("--ghm", default=None,
                        help="policy-conditioned GHM at the task discount (`tdflow train-ghm`)")
    parser.add_argument("--ghm-switch", default=None,
                        help="switching planner: the GHM at the lower discount γβ")
    parser.add_argument("--planner", default="gpi", choices=planner_choices(),
                        help="; ".join(f"{n}: {PLANNERS[n].summary}" for n in planner_choices()) + " (default gpi)")
    parser.add_argument("--candidates", default=None, choices=("random", "local", "train"),
                        help="candidate distribution D(W) (default: the preset's, train)")
    parser.add_argument("--preset", default="cpu", help="planner preset: cpu, paper or tiny (default cpu)")
    parser.add_argument("--episodes", type=positive_int, default=None, help="simulator episodes (default: preset's)")
    parser.add_argument("--num-candidates", type=positive_int, default=None, help="K, w_r included (overrides preset)")
    parser.add_argument("--num-samples", type=positive_int, default=None, help="GHM samples per candidate (gpi)")
    parser.add_argument("--num-outer", type=positive_int, default=None, help="switching: γβ-GHM samples per z1")
    parser.add_argument("--num-inner", type=positive_int, default=None, help="switching: γ-GHM samples per outer one")
    parser.add_argument("--replan-every", type=positive_int, default=None, help="plan every k env steps, holding z*")
    parser.add_argument("--local-scale", type=positive_float, default=None, help="σ of the local U[-σ,σ]^d")
    parser.add_argument("--no-redraw", action="store_true", help="draw the candidates once per episode")
    parser.add_argument("--common-noise", action="store_true",
                        help="gpi: score a state's candidates with the same GHM noise draws (common random numbers)")
    parser.add_argument("--reward-samples", type=positive_int, default=None, help="transitions for w_r (overrides)")
    parser.add_argument("--data", default=None,
                        help=f"offline dataset folder (default: ${DATA_ENV_VAR}/<domain>/rnd if set, else "
                        "datasets/<domain>/rnd)")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="planner seed: candidates, GHM noise, w_r subset")
    parser.add_argument("--eval-seed", type=nonneg_int, default=1000, help="env seed of the first episode (1000)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (default cpu)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--latency-steps", type=positive_int, default=None,
                        help="only time this many env steps from the episodes' start states (no returns)")
    parser.add_argument("--json", type=out_file, default=None, help="also write the results (returns, latency, config) here")


def _config(args: argparse.Namespace, spec: PlannerSpec) -> tuple[Any, Any]:
    """``(the planner's config or None, the run settings)``: the run settings (``episodes``,
    ``reward_samples``) are the planner's config, or the GPI preset's for a planner without one."""
    over: dict[str, Any] = {}
    fields = ("candidates", "episodes", "num_candidates", "replan_every", "local_scale", "reward_samples")
    for field in fields:
        if getattr(args, field) is not None:
            over[field] = getattr(args, field)
    if args.no_redraw:
        over["redraw"] = False
    for flag in PLANNER_OPTIONS:
        value = getattr(args, flag)
        if value is None or value is False:
            continue
        if flag not in spec.options:
            raise TdflowError(f"--{flag.replace('_', '-')} does not apply to --planner {spec.name}")
        over[flag] = value
    cfg = spec.config(args.preset, **over)
    return cfg, (cfg if cfg is not None else gpi_preset(args.preset, **over))


def _load_ghm(path: str | None, flag: str, fb_path: str, device: str) -> Any:
    if path is None:
        raise TdflowError(f"{flag} FILE is required for this planner")
    ghm = tdflow.load(path, device=device)
    want = ghm.meta.get("fb", {}).get("sha256")
    if want is not None and want != file_sha256(fb_path):
        raise TdflowError(f"{path}: this GHM was trained for the policy family of another FB model "
                          f"({ghm.meta['fb'].get('path')}), not {fb_path}")
    return ghm


def infer_task(fb: Any, data_dir: Path, task: str, n: int, seed: int) -> tuple[Any, Any, int]:
    """``w_r`` from up to ``n`` transitions of the dataset relabelled for ``task``, and their states ``s'``.

    Returns:
        ``(w_r (z_dim,), next_obs (n, obs_dim) tensor, n used)``.
    """
    ds = load(data_dir, task=task, progress=False)
    n = min(int(n), len(ds))
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(ds), size=n, replace=False)) if n < len(ds) else np.arange(len(ds))
    next_obs = torch.as_tensor(np.asarray(ds.next_obs[idx], np.float32))
    rewards = torch.as_tensor(np.asarray(ds.reward[idx], np.float32))
    return fb.infer_z(next_obs, rewards), next_obs, n


def _planner(args: argparse.Namespace, spec: PlannerSpec, cfg: Any, fb: Any, w_r: Any, pool: Any,
             device: str) -> Planner:
    """The planner of ``spec``, with the GHM files its registry entry needs loaded on ``device``."""
    ghm = _load_ghm(args.ghm, "--ghm", args.fb, device) if "ghm" in spec.needs else None
    switch = _load_ghm(args.ghm_switch, "--ghm-switch", args.fb, device) if "ghm_switch" in spec.needs else None
    return spec.build(PlannerInputs(args.task, fb, w_r, cfg, args.seed, pool, ghm=ghm, ghm_switch=switch))


def _check_models(args: argparse.Namespace, spec: PlannerSpec) -> None:
    """Refuse GHM files the planner would not read (one line)."""
    if "ghm" not in spec.needs and (args.ghm or args.ghm_switch):
        raise TdflowError(f"--planner {spec.name} uses no GHM; drop --ghm/--ghm-switch")
    if "ghm_switch" not in spec.needs and args.ghm_switch:
        users = [n for n in planner_choices() if "ghm_switch" in PLANNERS[n].needs]
        raise TdflowError(f"--ghm-switch is for --planner {' or '.join(users)}")


def _latency_line(lat: dict[str, Any]) -> str:
    if "actor_steps" in lat:
        return f"no planning; actor {lat['cpu_mean_s'] * 1e3:.2f} ms CPU per step"
    if not lat.get("planning_steps"):
        return "no planning steps"
    e = max(1, lat["episodes_per_step"])
    return (f"planning latency per step ({lat['planning_steps']} steps, {e} episodes per batched call): "
            f"wall {lat['wall_mean_s']:.3f} s (median {lat['wall_median_s']:.3f}, "
            f"max {lat['wall_max_s']:.3f}), "
            f"CPU {lat['cpu_mean_s']:.3f} s; per episode-state {lat['cpu_mean_s'] / e * 1e3:.1f} ms CPU")


def run(args: argparse.Namespace) -> int:
    domain = task_domain(args.task)  # validates the name; refuses the quadruped
    spec = get_planner(args.planner)
    pcfg, cfg = _config(args, spec)
    _check_models(args, spec)
    torch.set_num_threads(max(1, args.threads))
    device = str(resolve_device(args.device, "--device"))
    # FB stays on the CPU: the planners draw candidates with CPU generators; the GHM runs on --device.
    fb = load_fb_file(args.fb, domain, "cpu")
    data_dir = resolve_data_dir(args.data, domain)
    w_r, pool, n = infer_task(fb, data_dir, args.task, cfg.reward_samples, args.seed)
    planner = _planner(args, spec, pcfg, fb, w_r, pool, device)
    print(f"{args.task}: planner {args.planner}, preset {args.preset} ({spec.describe(cfg)}); "
          f"w_r from {n} transitions of {data_dir}")
    if args.latency_steps is not None:
        return _latency_only(args, cfg, pcfg, planner, data_dir, n)
    t0, c0 = time.perf_counter(), time.process_time()
    returns = evaluate_return(planner, args.task, cfg.episodes, seed=args.eval_seed,
                              progress=not args.no_progress)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    lat, choice = planner.latency_summary(), planner.choice_summary()
    ci = bootstrap_ci(np.asarray(returns, np.float64))  # 95 % BCa bootstrap of the mean over episodes
    interval = (f"95 % BCa interval of the mean [{ci.lo:.1f}, {ci.hi:.1f}] (n = {ci.n} episodes)" if ci.has_interval
                else f"no interval of the mean (n = {ci.n} episodes{', all equal' if ci.method == 'equal' else ''})")
    print(f"return over {cfg.episodes} episodes (env seeds {args.eval_seed}..): {format_returns(returns)}, "
          f"{interval}  ({wall:.0f} s wall, {cpu:.0f} s CPU)")
    print(_latency_line(lat) + (f"; w_r chosen {choice['frac_w_r']:.0%} of the time" if choice else ""))
    if args.json:
        result = {"task": args.task, "planner": args.planner, "preset": args.preset,
                  "config": _config_dict(pcfg), "fb": args.fb, "ghm": args.ghm,
                  "ghm_switch": args.ghm_switch, "data": str(data_dir), "reward_samples": n,
                  "seed": args.seed, "eval_seed": args.eval_seed, "returns": np.asarray(returns).tolist(),
                  "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
                  "return_ci95": [ci.lo, ci.hi] if ci.has_interval else None, "return_ci_method": ci.method,
                  "latency": lat, "choices": choice, "eval_seconds": {"wall": wall, "cpu": cpu},
                  "w_r": torch.as_tensor(w_r).tolist()}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


def measure_latency(planner: Planner, task: str, steps: int, episodes: int, seed: int) -> dict[str, Any]:
    """Run ``steps`` env steps of ``episodes`` real episodes (env seeds ``seed..``) and return the planner's
    latency summary; every step is a planning step when ``replan_every = 1``."""
    if steps < 1:
        raise TdflowError(f"--latency-steps must be >= 1, got {steps}")
    envs = [make(task, seed=seed + i) for i in range(episodes)]
    spec = envs[0].spec
    planner.check_compatible(task=task, obs_dim=spec.obs_dim, action_dim=spec.action_dim, source=task)
    obs = np.stack([e.reset() for e in envs])
    for _ in range(steps):
        a = np.asarray(planner(obs), dtype=np.float64)
        obs = np.stack([e.step(ai)[0] for e, ai in zip(envs, a)])
    return planner.latency_summary()


def _latency_only(args: argparse.Namespace, cfg: Any, pcfg: Any, planner: Planner, data_dir: Path, n: int) -> int:
    lat = measure_latency(planner, args.task, args.latency_steps, cfg.episodes, args.eval_seed)
    print(f"{args.latency_steps} env steps of {cfg.episodes} episode(s): " + _latency_line(lat))
    if args.json:
        result = {"task": args.task, "planner": args.planner, "preset": args.preset,
                  "config": _config_dict(pcfg), "fb": args.fb, "ghm": args.ghm,
                  "ghm_switch": args.ghm_switch, "data": str(data_dir), "reward_samples": n,
                  "latency_steps": args.latency_steps, "latency": lat, "threads": args.threads}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


def _config_dict(cfg: Any) -> dict[str, Any] | None:
    """A planner config as the JSON records it (``None`` for a planner without one)."""
    return None if cfg is None else dataclasses.asdict(cfg)
