"""``tdflow train-policy TASK``: train an offline TD3(+BC) evaluation policy, save it, report returns.

Example::

    tdflow train-policy maze-loop --data datasets/maze/rnd --preset cpu --out policies/maze-loop.safetensors

After training it prints the policy's return over ``--episodes`` simulator episodes next to a uniform
random policy's return on the same start states (mean ± std) with TD3's mean as a multiple of it, and for a
maze task the scripted controller's (:mod:`tdflow.policies.scripted`) with TD3's mean as a percentage of it.
``--model FILE`` evaluates a saved policy the same way, with no training (e.g. on more episodes)::

    tdflow train-policy quadruped-walk --model policies/quadruped-walk_s0.safetensors --episodes 50
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdflow.cliargs import int_list, nonneg_float, nonneg_int, out_file, parse_set, positive_int
from tdflow.devices import resolve_device
from tdflow.envs import domain_of, task_spec
from tdflow.errors import TdflowError
from tdflow.experiments.stats import ratio_of_means_ci
from tdflow.policies.base import RandomPolicy
from tdflow.policies.evaluate import evaluate_return, format_returns
from tdflow.policies.io import load_policy
from tdflow.policies.scripted import ScriptedMazePolicy
from tdflow.policies.td3 import preset
from tdflow.policies.train import load_offline, train_policy
from tdflow.training.logging import Logger, add_logging_arguments, log_dir_beside

DATA_ENV_VAR = "TDFLOW_DATA"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", help="task name, e.g. maze-loop (see `tdflow tasks`)")
    parser.add_argument("--data", default=None,
                        help=f"offline dataset folder (default: ${DATA_ENV_VAR}/<domain>/rnd if set, else "
                        "datasets/<domain>/rnd, where `tdflow collect` writes by default)")
    parser.add_argument("--reward", default="online", choices=("online", "exorl"),
                        help="online: r(s', a) with the recorded action (default); exorl: ctrl = 0 relabelling")
    parser.add_argument("--model", default=None, metavar="FILE",
                        help="evaluate this saved policy file (of `--out`) on the task instead of training one; "
                             "--seed (the random policy's) defaults to the file's training seed")
    parser.add_argument("--preset", default=None,
                        help="TD3 preset: cpu, cpu-n5 (5-step targets), cpu-ln (cpu-n5 with LayerNorm critics, gamma "
                             "0.995, alpha_bc 0.2; docs/policies.md) or paper (default cpu)")
    parser.add_argument("--steps", type=positive_int, default=None, help="gradient steps (overrides the preset)")
    parser.add_argument("--bc", type=nonneg_float, default=None, help="alpha_bc, the BC weight (0 = plain TD3)")
    parser.add_argument("--batch-size", type=positive_int, default=None, help="minibatch size (overrides the preset)")
    parser.add_argument("--hidden", type=int_list(), default=None, help="MLP widths, e.g. 256,256 (overrides)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override one TD3Config field of the preset, e.g. --set tau=0.04 (repeatable; values "
                             "are JSON where they parse; unknown fields and out-of-range values are refused)")
    parser.add_argument("--out", type=out_file, default=None, help="policy file (default: policies/<task>_s<seed>.safetensors)")
    parser.add_argument("--seed", type=nonneg_int, default=None,
                        help="training seed, also the random policy's (default 0)")
    parser.add_argument("--episodes", type=nonneg_int, default=10, help="evaluation episodes (default 10; 0 = skip)")
    parser.add_argument("--eval-seed", type=nonneg_int, default=1000, help="env seed of the first evaluation episode")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (default cpu)")
    parser.add_argument("--threads", type=positive_int, default=1,
                        help="torch CPU threads (default 1: small MLPs gain little, and shared cores lose a lot)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", type=out_file, default=None, help="also write the results (returns, timings) to this JSON file")
    add_logging_arguments(parser, "logs/<policy file name> beside the policy file")


def default_data_dir(domain: str) -> Path:
    """Where ``--data`` defaults to: ``$TDFLOW_DATA/<domain>/rnd`` if set, else ``datasets/<domain>/rnd``."""
    root = os.environ.get(DATA_ENV_VAR)
    return (Path(root) if root else Path("datasets")) / domain / "rnd"


def _config(args: argparse.Namespace) -> Any:
    overrides: dict[str, Any] = {}
    if args.steps is not None:
        overrides["steps"] = args.steps
    if args.bc is not None:
        overrides["alpha_bc"] = args.bc
    if args.batch_size is not None:
        overrides["batch_size"] = args.batch_size
    if args.hidden is not None:
        overrides["hidden"] = tuple(args.hidden)
    # --set last, so it wins over the named flags; TD3Config's declared ranges check every field
    overrides.update(parse_set(getattr(args, "set", [])))
    return preset(args.preset or "cpu", **overrides)


# options that only mean something when training (their argparse defaults are None / [])
_TRAINING_OPTIONS = ("data", "preset", "steps", "bc", "batch_size", "hidden", "set", "out", "log_dir", "wandb")


def _train(args: argparse.Namespace, domain: str, config: Any, seed: int, device: str) -> tuple[Any, Path, Any]:
    """Train TD3 on the task's offline data as the arguments say and save it: ``(policy, file, summary)``."""
    data_dir = Path(args.data) if args.data else default_data_dir(domain)
    if not data_dir.exists():
        raise TdflowError(f"{data_dir}: dataset not found; pass --data DIR or set ${DATA_ENV_VAR} "
                          f"(make one with `tdflow collect {domain} --algo rnd --steps 200000 --out DIR`)")
    out = Path(args.out) if args.out else Path("policies") / f"{args.task}_s{seed}.safetensors"
    log_dir = Path(args.log_dir) if args.log_dir else log_dir_beside(out)
    logger = Logger(log_dir, wandb=args.wandb, name=f"td3-{args.task}-s{seed}", config=config.to_dict())
    data = load_offline(data_dir, args.task, device=device, reward=args.reward)
    print(f"{args.task}: {data.obs.shape[0]} transitions from {data_dir}; preset {args.preset or 'cpu'}: "
          f"{config.steps} steps, batch {config.batch_size}, hidden {config.hidden}, alpha_bc {config.alpha_bc}")
    policy, summary = train_policy(data, args.task, config, seed=seed, progress=not args.no_progress,
                                   logger=logger)
    policy.meta["data"] = str(data_dir)
    policy.save(out)
    print(f"saved {out}  ({summary['train_seconds']:.0f} s, {summary['steps_per_second']:.0f} steps/s); "
          f"curves in {log_dir / 'metrics.csv'}")
    return policy, out, summary


def refuse_training_options(args: argparse.Namespace, options: tuple[str, ...], what: str,
                            also: list[str] | None = None) -> None:
    """With ``--model``: one line naming every training option given (those of ``options`` away from their
    argparse default None / False / [], and ``also``)."""
    given = [o for o in options if getattr(args, o) not in (None, False, [])] + (also or [])
    if given:
        flags = ", ".join("--" + o.replace("_", "-") for o in given)
        raise TdflowError(f"--model evaluates a saved {what}; it takes no training option ({flags})")


def _interval(ci: Any, unit: str, scale: float = 1.0) -> str:
    """``", 95 % CI [lo, hi]unit"`` of a :class:`~tdflow.experiments.stats.CI` (nothing when it has none)."""
    if not ci.has_interval:
        return ""
    digits = 0 if scale != 1.0 else 2
    return f", 95 % CI [{ci.lo * scale:.{digits}f}, {ci.hi * scale:.{digits}f}]{unit}"


def _ends(ci: Any) -> list[float] | None:
    return [ci.lo, ci.hi] if ci.has_interval else None  # JSON has no NaN


def run(args: argparse.Namespace) -> int:
    domain = domain_of(args.task)  # validates the task name first
    if args.model is not None:
        refuse_training_options(args, _TRAINING_OPTIONS, "policy", ["reward"] if args.reward != "online" else [])
        if not Path(args.model).is_file():
            raise TdflowError(f"--model {args.model}: no such file (a policy file of `tdflow train-policy --out`)")
    td3_config = None if args.model is not None else _config(args)  # refused before any data is read

    device = str(resolve_device(args.device, "--device"))
    torch.set_num_threads(max(1, args.threads))
    if args.model is not None:
        policy = load_policy(args.model, task=args.task, device=device)
        seed = int(policy.meta.get("seed", 0)) if args.seed is None else args.seed
        out, summary = Path(args.model), dict(policy.meta.get("train", {}))
        config: dict[str, Any] = policy.meta.get("config", {})
        print(f"{args.task}: evaluating {out} (trained seed {policy.meta.get('seed', '?')})")
    else:
        seed = 0 if args.seed is None else args.seed
        assert td3_config is not None
        policy, out, summary = _train(args, domain, td3_config, seed, device)
        config = td3_config.to_dict()
    result: dict[str, Any] = {"task": args.task, "policy": str(out), "config": config, **summary,
                              "seed": seed, "eval_seed": args.eval_seed, "episodes": args.episodes}
    if args.episodes > 0:
        spec = task_spec(args.task)
        t0 = time.perf_counter()
        r_td3 = evaluate_return(policy, args.task, args.episodes, seed=args.eval_seed)
        r_rand = evaluate_return(RandomPolicy(spec.action_dim, seed=seed), args.task, args.episodes,
                                 seed=args.eval_seed)
        r_mean, rand_mean = float(np.mean(r_td3)), float(np.mean(r_rand))
        versus = ""
        if rand_mean > 0:  # a multiple of random, with its interval over the episodes of both
            ci = ratio_of_means_ci(r_td3, r_rand)
            versus = f"(TD3 = {r_mean / rand_mean:.2f}× it{_interval(ci, '×')})   "
            result.update(td3_over_random=r_mean / rand_mean, td3_over_random_ci=_ends(ci))
        if domain == "maze":
            r_scr = evaluate_return(ScriptedMazePolicy(args.task), args.task, args.episodes, seed=args.eval_seed)
            share = 100.0 * r_mean / float(np.mean(r_scr))
            ci = ratio_of_means_ci(r_td3, r_scr)
            versus = f"scripted {format_returns(r_scr)} (TD3 = {share:.0f} % of it{_interval(ci, ' %', 100)})   "
            result.update(scripted_returns=r_scr.tolist(), scripted_mean=float(np.mean(r_scr)),
                          td3_over_scripted=share / 100.0, td3_over_scripted_ci=_ends(ci))
        print(f"return over {args.episodes} episodes (env seeds {args.eval_seed}..):  "
              f"TD3 {format_returns(r_td3)}   random {format_returns(r_rand)}   {versus}"
              f"({time.perf_counter() - t0:.0f} s)")
        result.update(td3_returns=r_td3.tolist(), random_returns=r_rand.tolist(), td3_mean=r_mean,
                      random_mean=rand_mean)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0
