"""``tdflow ground-truth TASK --gamma G``: compute (or reuse) and summarise a cached MC ground truth."""

from __future__ import annotations

import argparse
import hashlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from tdflow import envs
from tdflow.cliargs import discount, nonneg_int, out_dir, positive_int
from tdflow.errors import TdflowError
from tdflow.eval.ground_truth import DEFAULT_CACHE_DIR, ground_truth
from tdflow.policies.io import load_policy


class ConstantPolicy:
    """``π(s) = a`` for every state (e.g. ``const:1,0`` pushes the maze ball towards +x)."""

    def __init__(self, action: np.ndarray) -> None:
        self.action = np.asarray(action, dtype=np.float32)

    def __call__(self, obs: Any) -> np.ndarray:
        return np.tile(self.action, (np.shape(obs)[0], 1))


class UniformRandomPolicy:
    """Uniform actions in [-1, 1]; seeded, but **not** deterministic in the state (a baseline only:
    the ground truth is then one sampled trajectory per start, not the policy's successor measure)."""

    def __init__(self, action_dim: int, seed: int) -> None:
        self.action_dim = action_dim
        self.rng = np.random.default_rng([seed, 0x706F6C])

    def __call__(self, obs: Any) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, (np.shape(obs)[0], self.action_dim)).astype(np.float32)


def resolve_policy(spec: str, task: str, seed: int) -> tuple[Callable[[Any], Any], str]:
    """``zero`` | ``random`` | ``const:a1,a2,...`` | a policy file path -> ``(policy, policy_id)``."""
    action_dim = envs.task_spec(task).action_dim
    if spec == "zero":
        return ConstantPolicy(np.zeros(action_dim)), "zero"
    if spec == "random":
        return UniformRandomPolicy(action_dim, seed), f"random-{seed}"
    if spec.startswith("const:"):
        try:
            a = np.array([float(v) for v in spec[len("const:"):].split(",")])
        except ValueError:
            raise TdflowError(f"--policy {spec!r}: const:a1,a2,... needs numbers") from None
        if a.shape != (action_dim,) or not np.isfinite(a).all():
            raise TdflowError(f"--policy {spec!r}: {task} needs {action_dim} finite action values")
        return ConstantPolicy(a), "const:" + ",".join(repr(float(v)) for v in a)
    path = Path(spec).expanduser()
    if not path.is_file():
        raise TdflowError(f"--policy {spec!r}: not zero/random/const:... and no such policy file")
    # The file's hash is part of the id, so retraining into the same path never reuses a stale cache.
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    return load_policy(path, task=task), f"file:{path.name}:{digest}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("task", help="task name, e.g. maze-loop (see `tdflow tasks`)")
    parser.add_argument("--gamma", type=discount, required=True, help="discount in (0, 1), e.g. 0.99")
    parser.add_argument("--policy", default="zero",
                        help="zero | random | const:a1,a2,... | path to a trained policy file (default zero)")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="seed of the start-state draw (default 0)")
    parser.add_argument("--cache", type=out_dir, default=str(DEFAULT_CACHE_DIR),
                        help=f"cache directory (default {DEFAULT_CACHE_DIR})")
    parser.add_argument("--num-starts", type=positive_int, default=64, help="start states (paper: 64)")
    parser.add_argument("--num-samples", type=positive_int, default=2048, help="samples per start (paper: 2048)")
    parser.add_argument("--horizon", type=positive_int, default=1000, help="rollout steps (paper: 1000)")
    parser.add_argument("--no-trajectory", action="store_true", help="do not store the per-step rollout states")


def run(args: argparse.Namespace) -> int:
    policy, policy_id = resolve_policy(args.policy, args.task, args.seed)
    t0 = time.perf_counter()
    gt = ground_truth(args.task, policy, args.gamma, seed=args.seed, policy_id=policy_id,
                      num_starts=args.num_starts, horizon=args.horizon, num_samples=args.num_samples,
                      cache_dir=args.cache, keep_trajectory=not args.no_trajectory)
    dt = time.perf_counter() - t0
    path = Path(args.cache).expanduser() / gt.key.filename()
    print(f"{gt.task} policy={policy_id} gamma={gt.gamma} starts={gt.num_starts} "
          f"samples={gt.num_samples} horizon={gt.key.horizon} state_dim={gt.state_dim}")
    print(f"V_MC: mean {gt.returns.mean():.4f}  min {gt.returns.min():.4f}  max {gt.returns.max():.4f}")
    print(f"cache: {path}.npz  ({dt:.1f} s)")
    return 0
