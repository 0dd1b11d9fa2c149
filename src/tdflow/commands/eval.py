"""``tdflow eval --model DIR --task TASK``: score a saved GHM against Monte-Carlo ground truth in a tdflow world.

The ground truth is the paper's protocol (``tdflow.eval.ground_truth``: ``--num-starts`` start states of the
task, the policy rolled out ``--horizon`` steps from each, ``--num-samples`` states per start at geometric
offsets), cached like ``tdflow ground-truth``'s; the metrics are those of ``tdflow run``'s rows
(``tdflow.eval.evaluate``: EMD, NLL, MSE(V), the effective discount). The policy and the task default to
the ones ``tdflow train`` recorded in ``DIR/model.json``. Results go to ``DIR/eval-<task>.json`` (or ``--out``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

import tdflow
from tdflow import envs
from tdflow.cliargs import nonneg_int, out_dir, out_file, positive_int
from tdflow.commands.common import read_sidecar, resolve_model, write_json
from tdflow.errors import TdflowError
from tdflow.eval import evaluate
from tdflow.eval.ground_truth import DEFAULT_CACHE_DIR, ground_truth
from tdflow.eval.metrics import METRICS
from tdflow.experiments.stats import bootstrap_ci
from tdflow.policies.spec import resolve_policy


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, metavar="PATH",
                        help="a folder written by `tdflow train` (or DIR/model, or a saved GHM file)")
    parser.add_argument("--task", default=None,
                        help="the tdflow task to score in, e.g. maze-loop (default: the one given to `tdflow train`)")
    parser.add_argument("--policy", default=None, metavar="SPEC",
                        help="the GHM's policy (default: the one `tdflow train` recorded); same forms as train's")
    parser.add_argument("--num-starts", type=positive_int, default=64, help="start states (default 64, the paper's)")
    parser.add_argument("--num-samples", type=positive_int, default=2048,
                        help="ground-truth and model samples per start (default 2048, the paper's)")
    parser.add_argument("--horizon", type=positive_int, default=1000, help="rollout steps per start (default 1000)")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="seed of the start states and of the model's samples")
    parser.add_argument("--metrics", default=",".join(METRICS),
                        help=f"comma list of {', '.join(METRICS)} (default all)")
    parser.add_argument("--cache", type=out_dir, default=str(DEFAULT_CACHE_DIR),
                        help=f"ground-truth cache folder (default {DEFAULT_CACHE_DIR})")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (default cpu)")
    parser.add_argument("--out", type=out_file, default=None, metavar="FILE",
                        help="where to write the results JSON (default: eval-<task>.json next to the model)")


def _interval(values: Any) -> str:
    """``mean`` with a 95 % BCa interval over the start states, or the reason there is none."""
    v = np.asarray(values, np.float64)
    return bootstrap_ci(v[np.isfinite(v)]).format(4)


def run(args: argparse.Namespace) -> int:
    for name in ("num_starts", "num_samples", "horizon"):
        if getattr(args, name) < 1:
            raise TdflowError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    metrics = tuple(m.strip() for m in args.metrics.split(",") if m.strip())
    unknown = [m for m in metrics if m not in METRICS]
    if not metrics or unknown:
        raise TdflowError(f"--metrics {args.metrics!r}: choose from {', '.join(METRICS)}")
    path = resolve_model(args.model)
    side = read_sidecar(path)
    task = args.task or side.get("task")
    if not task:
        raise TdflowError(f"--model {args.model}: no task recorded with it; pass --task (a tdflow task: "
                          f"`tdflow tasks`)")
    envs.domain_of(task)  # an unknown task (not a tdflow world) is one line naming the closest ones
    spec = envs.task_spec(task)
    ghm = tdflow.load(path, device=args.device)
    if (ghm.state_dim, ghm.action_dim) != (spec.state_dim, spec.action_dim):
        raise TdflowError(f"{path}: the GHM's states have {ghm.state_dim} dims and its actions {ghm.action_dim}; "
                          f"task {task}'s have {spec.state_dim} and {spec.action_dim}")
    policy_spec = args.policy or side.get("policy", {}).get("spec")
    if not policy_spec:
        raise TdflowError(f"--model {args.model}: no policy recorded with it; pass --policy")
    resolved = resolve_policy(policy_spec, spec.obs_dim, spec.action_dim)
    recorded = side.get("policy", {}).get("id")
    if recorded and recorded != resolved.policy_id:
        print(f"tdflow: note: the policy {policy_spec} (id {resolved.policy_id}) differs from the one the GHM was "
              f"trained for (id {recorded}); the score is against this policy's ground truth",
              file=sys.stderr, flush=True)
    progress = sys.stderr.isatty()
    t0 = time.perf_counter()
    gt = ground_truth(task, resolved.policy, ghm.gamma, seed=args.seed, policy_id=resolved.policy_id,
                      num_starts=args.num_starts, horizon=args.horizon, num_samples=args.num_samples,
                      cache_dir=args.cache, progress=progress)
    gt_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    gen = torch.Generator(device=ghm.device).manual_seed(args.seed)
    res = evaluate(ghm, gt, num_samples=args.num_samples, metrics=metrics, generator=gen, progress=progress)
    eval_s = time.perf_counter() - t0
    per = res.get("per_start", {})
    print(f"{task}: {ghm!r}")
    print(f"ground truth: {gt.num_starts} starts x {gt.num_samples} samples, horizon {gt.key.horizon}, "
          f"gamma {gt.gamma} ({gt_s:.1f} s); metrics {eval_s:.1f} s; intervals: 95 % BCa over the n = "
          f"{gt.num_starts} start states")
    rows = [("EMD (W1, euclidean)", "emd_euclidean", "emd_euclidean"),
            ("EMD (squared euclidean)", "emd_sqeuclidean", "emd_sqeuclidean"),
            ("NLL (per dim)", "nll", "nll"),
            ("MSE(V)", "mse_v", None)]
    for label, key, per_key in rows:
        if key in res and res[key] is not None:
            extra = ""
            if per_key is not None and per_key in per:
                extra = f"   {_interval(per[per_key])}"
            elif key == "mse_v" and "v_ghm" in per:
                extra = f"   {_interval((np.asarray(per['v_ghm']) - np.asarray(per['v_mc'])) ** 2)}"
            print(f"  {label:<26} {res[key]:.4g}{extra}")
    if res.get("v_ghm_mean") is not None:
        print(f"  {'V_GHM / V_MC (mean)':<26} {res['v_ghm_mean']:.4g} / {res['v_mc_mean']:.4g}")
    if res.get("effective_gamma") is not None:
        print(f"  {'effective gamma':<26} {res['effective_gamma']:.4g} (trained for {ghm.gamma})")
    for note in res.get("notes", []):
        print(f"  note: {note}")
    out = Path(args.out) if args.out else path.parent / f"eval-{task}.json"
    scalars = {k: v for k, v in res.items() if isinstance(v, (int, float)) or v is None}
    write_json(out, {"task": task, "model": str(path), "policy": {"spec": policy_spec, "id": resolved.policy_id},
                     "gamma": ghm.gamma, "ground_truth": {"num_starts": gt.num_starts, "num_samples": gt.num_samples,
                                                          "horizon": gt.key.horizon, "seed": args.seed},
                     "metrics": scalars, "notes": res.get("notes", []),
                     "per_start": {k: np.asarray(v).tolist() for k, v in per.items()},
                     "timings": {"ground_truth_s": gt_s, "eval_s": eval_s}})
    print(f"wrote {out}")
    return 0
