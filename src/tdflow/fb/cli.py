"""``tdflow train-fb DOMAIN``: pre-train FB on a reward-free dataset, save it, report zero-shot returns.

Example::

    tdflow train-fb maze --data datasets/maze/rnd --preset cpu --out policies/fb-maze_s0.safetensors

After training it prints the orthonormality error of B on the data and, for every task of the domain,
the return of ``pi_{w_r}`` (``w_r`` inferred from up to ``reward_samples`` reward-relabelled
transitions) over ``--episodes`` simulator episodes next to a uniform random policy's return on the
same start states (mean ± std). ``--model FILE`` evaluates a saved model the same way without training
(e.g. on other start states); ``tdflow report --fb`` tabulates the ``--json`` files of several seeds.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdflow.cliargs import nonneg_int, out_file, positive_float, positive_int
from tdflow.data import load
from tdflow.data.formats import detect_format
from tdflow.data.ogbench import read_ogbench_arrays
from tdflow.devices import resolve_device
from tdflow.envs import all_task_names, ghm_state, reward_fn, task_spec
from tdflow.envs.ogbench import DOMAINS as OGBENCH_DOMAINS
from tdflow.envs.ogbench import MAZES as OGBENCH_MAZES
from tdflow.errors import TdflowError
from tdflow.fb.config import FB_DOMAINS, get_fb_preset, parse_fb_set
from tdflow.fb.model import load_fb
from tdflow.fb.train import train_fb
from tdflow.policies.base import RandomPolicy
from tdflow.policies.cli import DATA_ENV_VAR, default_data_dir, refuse_training_options
from tdflow.policies.evaluate import evaluate_return
from tdflow.training.logging import Logger, add_logging_arguments, log_dir_beside
from tdflow.types import Transitions

ORTHO_SAMPLES = 20_000  # dataset states on which the orthonormality error is measured


LOG_EVERY = 100  # steps between logged losses (and the checkpoints, which go on logged steps)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("domain", help=", ".join(FB_DOMAINS))
    parser.add_argument("--data", default=None,
                        help=f"offline dataset folder (default: ${DATA_ENV_VAR}/<domain>/rnd if set, else "
                        "datasets/<domain>/rnd, where `tdflow collect` writes by default; for the ogbench-* "
                        "domains .../<domain>/oracle-noisy, the local generator's OGBench navigate data, or one of "
                        "OGBench's own dataset files, e.g. pointmaze-medium-navigate-v0.npz)")
    parser.add_argument("--preset", default=None, help="FB preset: cpu, paper or tiny (default cpu)")
    parser.add_argument("--model", default=None,
                        help="evaluate this saved FB model file (`tdflow train-fb --out`) instead of training one: "
                             "the same table and --json; takes no training option")
    parser.add_argument("--steps", type=positive_int, default=None, help="gradient steps (overrides the preset)")
    parser.add_argument("--max-seconds", type=positive_float, default=None,
                        help="wall-clock budget of the training updates: stop after the first step past it and "
                             "evaluate the model reached (default: run all the steps)")
    parser.add_argument("--checkpoint", type=out_file, default=None,
                        help="training checkpoint file (networks, optimisers, RNG), written every --checkpoint-every "
                             "steps, when --max-seconds stops training and at the end")
    parser.add_argument("--checkpoint-every", type=positive_int, default=None,
                        help=f"steps between checkpoints, a multiple of {LOG_EVERY} (default: a 20th of the steps)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from --checkpoint if it exists (the same data, seed and settings; --steps "
                             "may be raised), bit for bit the run that was not stopped")
    parser.add_argument("--batch-size", type=positive_int, default=None, help="minibatch size (overrides the preset)")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="any other FBConfig field, e.g. --set lr_f=3e-4 (repeatable)")
    parser.add_argument("--out", type=out_file, default=None,
                        help="model file (default: policies/fb-<domain>_s<seed>.safetensors)")
    parser.add_argument("--seed", type=nonneg_int, default=None,
                        help="training seed (default 0); it also seeds the random baseline and the reward subsample "
                             "(with --model: default the model's training seed)")
    parser.add_argument("--episodes", type=nonneg_int, default=10,
                        help="evaluation episodes per task (default 10; 0 = skip)")
    parser.add_argument("--eval-seed", type=nonneg_int, default=1000,
                        help="env seed of the first evaluation episode")
    parser.add_argument("--tasks", default=None,
                        help="comma-separated subset of the domain's tasks (default all)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (default cpu)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", type=out_file, default=None,
                        help="also write the results (returns, timings) to this JSON file")
    add_logging_arguments(parser, "logs/<model file name> beside the model file")


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if args.batch_size is not None:
        out["batch_size"] = args.batch_size
    return {**out, **parse_fb_set(args.set)}


def _tasks(domain: str, subset: str | None) -> list[str]:
    tasks = [t for t in all_task_names() if t.startswith(domain + "-")]
    if subset is None:
        return tasks
    chosen = [t if t.startswith(domain + "-") else f"{domain}-{t}" for t in subset.split(",")]
    bad = [t for t in chosen if t not in tasks]
    if bad:
        raise TdflowError(f"--tasks: {', '.join(bad)} not tasks of {domain}; choose from {', '.join(tasks)}")
    return chosen


def data_default(domain: str) -> tuple[Path, str]:
    """Where ``--data`` defaults to for ``domain``, and the ``tdflow collect`` algo that makes it (the OGBench
    mazes have no RND data: their reward-free data is the local generator's ``oracle-noisy``)."""
    algo = "oracle-noisy" if domain in OGBENCH_DOMAINS else "rnd"
    return default_data_dir(domain).parent / algo, algo


@dataclass(frozen=True, eq=False)  # arrays: no element-wise __eq__
class FBData:
    """The reward-free data FB trains on, and its rewards for a task.

    Either a folder of episodes (``tdflow.data.load``: the built-in domains' ExORL data, or an OGBench maze's from
    the local generator), relabelled from the stored physics; or, for an OGBench maze, one of OGBench's own
    dataset files (``.npz``, ``tdflow.data.ogbench.read_ogbench_arrays``), whose rewards are the task's
    ``reward_fn`` on the GHM states of ``next_obs`` (the position, which is the observation).
    ``obs``, ``next_obs``: ``(N, obs_dim)``; ``action``: ``(N, action_dim)``.
    """

    path: Path
    domain: str
    obs: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray

    @classmethod
    def read(cls, path: Path, domain: str) -> FBData:
        if path.is_file() and domain in OGBENCH_DOMAINS:
            if detect_format(path) != "ogbench":
                raise TdflowError(f"{path}: not an OGBench dataset file (observations, actions, terminals); "
                                  "pass one, or a folder of episodes")
            # the arrays do not say which maze a file is of (both are 2-D); the name of OGBench's files does
            other = [m for d, m in OGBENCH_MAZES.items() if d != domain and m in path.name]
            if other:
                raise TdflowError(f"{path}: an OGBench {other[0]} file, not {domain}'s")
            a = read_ogbench_arrays(path)
            return cls(path, domain, a["obs"], a["action"], a["next_obs"])
        if path.is_file():
            raise TdflowError(f"{path}: --data is a folder of episodes (a dataset file is for the OGBench mazes)")
        ds = load(path, domain=domain)
        return cls(path, domain, ds.obs, ds.action, ds.next_obs)

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    def rewards(self, task: str) -> np.ndarray:
        """``(N,)`` float32: the reward of each transition's ``s'`` for ``task``."""
        if self.path.is_file():
            return np.asarray(reward_fn(task)(ghm_state(self.domain, self.next_obs)), np.float32)
        return np.asarray(load(self.path, task=task, progress=False).reward, np.float32)


def zero_shot(fb: Any, data: FBData, task: str, episodes: int, eval_seed: int, seed: int) -> dict[str, Any]:
    """Infer ``w_r`` for ``task`` from the relabelled dataset; evaluate ``pi_{w_r}`` and a random policy."""
    all_rewards = data.rewards(task)
    n = min(fb.config.reward_samples, len(data))
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(len(data), size=n, replace=False)) if n < len(data) else np.arange(len(data))
    rewards = all_rewards[idx]
    row: dict[str, Any] = {"task": task, "reward_samples": int(n), "reward_mean": float(rewards.mean())}
    try:
        w = fb.infer_z(np.asarray(data.next_obs[idx]), rewards)
    except TdflowError as e:  # no reward in the data: nothing to infer, said so in the table
        row["error"] = str(e)
        return row
    row["w_r"] = w.tolist()
    if episodes > 0:
        spec = task_spec(task)
        r_fb = evaluate_return(fb.policy(w), task, episodes, seed=eval_seed)
        r_rand = evaluate_return(RandomPolicy(spec.action_dim, seed=seed), task, episodes, seed=eval_seed)
        row.update(fb_returns=r_fb.tolist(), random_returns=r_rand.tolist(), fb_mean=float(r_fb.mean()),
                   fb_std=float(r_fb.std()), random_mean=float(r_rand.mean()), random_std=float(r_rand.std()))
    return row


# options that only mean something when training (their argparse defaults are None / False / [])
_TRAINING_OPTIONS = ("preset", "steps", "max_seconds", "checkpoint", "checkpoint_every", "resume", "batch_size", "set",
                     "out", "log_dir", "wandb")


def _config(args: argparse.Namespace, domain: str) -> Any:
    """The FBConfig the training options name (a bad preset or --set is a one-line error)."""
    steps = {"steps": args.steps} if args.steps else {}
    return get_fb_preset(domain, args.preset or "cpu", **steps, **_overrides(args))


def _train(args: argparse.Namespace, domain: str, config: Any, ds: FBData, data_dir: Path, seed: int,
           device: str) -> Any:
    """Train FB with ``config`` as the arguments say and save it: ``(model, model file)``."""
    preset = args.preset or "cpu"
    out = Path(args.out) if args.out else Path("policies") / f"fb-{domain}_s{seed}.safetensors"
    log_dir = Path(args.log_dir) if args.log_dir else log_dir_beside(out)
    logger = Logger(log_dir, wandb=args.wandb, name=f"fb-{domain}-s{seed}", config=config.to_dict())
    data = Transitions(*(torch.from_numpy(np.array(x)) for x in (ds.obs, ds.action, ds.next_obs)))
    print(f"{domain}: {len(data)} transitions from {data_dir}; preset {preset}: {config.steps} steps, "
          f"batch {config.batch_size}, d {config.z_dim}, gamma {config.gamma}, goal_prob {config.goal_prob}")
    fb = train_fb(data, domain, preset=config, seed=seed, device=device, progress=not args.no_progress,
                  logger=logger, log_every=LOG_EVERY, max_seconds=args.max_seconds, checkpoint=args.checkpoint,
                  checkpoint_every=args.checkpoint_every, resume=args.resume)
    fb.meta["data"] = str(data_dir)
    fb.save(out)
    tr = fb.meta["train"]
    stopped = f", stopped by --max-seconds at step {tr['steps']}" if tr["steps"] < config.steps else ""
    if tr["resumed_from"]:
        stopped += f", resumed from step {tr['resumed_from']} of {args.checkpoint}"
    if "average_from" in tr and tr["steps"] >= tr["average_from"]:
        stopped += f"; the model is the average of the networks from step {tr['average_from']} on"
    print(f"saved {out}  (train {tr['train_seconds']:.0f} s wall, {tr['cpu_seconds']:.0f} s CPU, "
          f"{tr['steps_per_second']:.1f} steps/s{stopped}); curves in {log_dir / 'metrics.csv'}")
    return fb, out


def run(args: argparse.Namespace) -> int:
    if args.domain not in FB_DOMAINS:
        raise TdflowError(f"unknown domain {args.domain!r}; choose from {', '.join(FB_DOMAINS)}")
    domain = args.domain
    if args.model is not None:
        refuse_training_options(args, _TRAINING_OPTIONS, "FB model")
        if not Path(args.model).is_file():
            raise TdflowError(f"--model {args.model}: no such file (an FB model file of `tdflow train-fb --out`)")
    if args.resume and args.checkpoint is None:
        raise TdflowError("--resume needs --checkpoint PATH (the file to continue from)")
    if args.checkpoint_every is not None and args.checkpoint_every % LOG_EVERY:
        raise TdflowError(f"--checkpoint-every must be a multiple of {LOG_EVERY} (checkpoints go on logged steps), "
                          f"got {args.checkpoint_every}")
    tasks = _tasks(domain, args.tasks)
    config: Any = None if args.model is not None else _config(args, domain)  # refused before the data is read
    device = str(resolve_device(args.device, "--device"))
    torch.set_num_threads(max(1, args.threads))
    default_dir, algo = data_default(domain)
    data_dir = Path(args.data) if args.data else default_dir
    if not data_dir.exists():
        raise TdflowError(f"{data_dir}: dataset not found; pass --data DIR or set ${DATA_ENV_VAR} "
                          f"(make one with `tdflow collect {domain} --algo {algo} --steps 200000 --out DIR`)")
    t_start, c_start = time.perf_counter(), time.process_time()
    preset: str | None = None  # a model file does not record the preset it was trained at
    if args.model is not None:
        fb = load_fb(args.model, domain=domain, device=device)
        seed = int(fb.meta.get("seed", 0)) if args.seed is None else args.seed
        out, config = Path(args.model), fb.config
        ds = FBData.read(data_dir, domain)
        print(f"{domain}: evaluating {out} (trained {fb.meta.get('train', {}).get('steps', '?')} steps, "
              f"seed {fb.meta.get('seed', '?')}) with {len(ds)} transitions of {data_dir} for w_r")
    else:
        seed = 0 if args.seed is None else args.seed
        ds = FBData.read(data_dir, domain)
        fb, out = _train(args, domain, config, ds, data_dir, seed, device)
        preset = args.preset or "cpu"
    tr = fb.meta.get("train", {})
    fb.to("cpu")
    g = np.random.default_rng(seed)
    sample = np.sort(g.choice(len(ds), size=min(ORTHO_SAMPLES, len(ds)), replace=False))
    ortho = fb.orthonormality_error(np.asarray(ds.next_obs[sample]))
    print(f"orthonormality error ||E[B B^T] - I||_F / sqrt(d) on {len(sample)} dataset states: {ortho:.3f}")
    result: dict[str, Any] = {"domain": domain, "model": str(out), "preset": preset, "seed": seed,
                              "trained_seed": fb.meta.get("seed", seed), "config": config.to_dict(), "train": tr,
                              "orthonormality_error": ortho, "ortho_samples": int(len(sample)),
                              "eval_seed": args.eval_seed, "episodes": args.episodes, "tasks": []}
    t0 = time.perf_counter()
    for task in tasks:
        row = zero_shot(fb, ds, task, args.episodes, args.eval_seed, seed)
        result["tasks"].append(row)
        if "error" in row:
            print(f"  {task:32s} no w_r: {row['error']}")
        elif args.episodes > 0:
            print(f"  {task:32s} FB pi_w_r {row['fb_mean']:7.1f} ± {row['fb_std']:5.1f}   "
                  f"random {row['random_mean']:7.1f} ± {row['random_std']:5.1f}")
    result["eval_seconds"] = time.perf_counter() - t0
    result["total_seconds"] = time.perf_counter() - t_start
    result["total_cpu_seconds"] = time.process_time() - c_start
    if args.episodes > 0:
        print(f"zero-shot returns over {args.episodes} episodes (env seeds {args.eval_seed}..), "
              f"{result['eval_seconds']:.0f} s")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0
