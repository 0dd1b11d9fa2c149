"""The cache shared by runs: offline data per domain, a TD3 policy per task, Monte-Carlo ground truth.

Layout under the cache folder (``--cache``, default ``$TDFLOW_CACHE`` or ``runs/cache``):
``data/<domain>-<algo>-<steps>-s<seed>-<preset>`` (``metadata.json`` marks a finished collection),
``policies/<task>__<preset>-<steps>-<config hash>__s<seed>__<data tag>.safetensors`` with a JSON summary of its
returns, and ``ground_truth/<key>`` (keyed by the policy file's SHA-256). Every entry is written once, by the
process that prepares a run, and read by any number of row workers.

The OGBench point mazes (docs/ogbench.md) go through the same functions: their data is the local generator's
(``DataSpec.algo`` ``oracle-noisy`` or ``explore``), and their evaluation policy, ``PolicySpec.preset``
``waypoint-bc``, is the maze's waypoint oracle distilled into a policy file
(``policies/<task>__waypoint-bc-<config hash>__s<seed>.safetensors``; it does not depend on the data), with
its success rate in the simulator as the summary.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tdflow import envs
from tdflow.configbase import cache_key_dict
from tdflow.data.collect import CollectConfig, collect
from tdflow.devices import resolve_device
from tdflow.envs import ogbench as og
from tdflow.errors import TdflowError
from tdflow.eval import GroundTruthKey, ground_truth
from tdflow.policies import RandomPolicy, evaluate_return, load_offline, load_policy, preset, train_policy
from tdflow.policies.waypoint import DistillConfig, distill_waypoint
from tdflow.runs.hashing import file_sha256
from tdflow.runs.jsonio import atomic_write_json

if TYPE_CHECKING:  # the specs are the experiments' frozen dataclasses; only their fields are read here
    from tdflow.experiments.presets import DataSpec, EvalSpec, PolicySpec


def default_cache() -> Path:
    """``$TDFLOW_CACHE`` if set, else ``runs/cache``: data, policies and ground truths shared by runs."""
    env = os.environ.get("TDFLOW_CACHE")
    return Path(env).expanduser() if env else Path("runs/cache")


def data_dir(cache: Path, domain: str, spec: DataSpec) -> Path:
    return cache / "data" / f"{domain}-{spec.algo}-{spec.steps}-s{spec.seed}-{spec.preset}"


def ensure_data(domain: str, spec: DataSpec, cache: Path, path: Path | None = None,
                device: str = "auto") -> tuple[Path, float]:
    """The dataset folder for ``domain`` (collected once; ``metadata.json`` marks a finished one). ``device``: where
    a collection's explorer (RND) trains (``auto``, the collector's default: CUDA when there is one)."""
    folder = Path(path) if path is not None else data_dir(cache, domain, spec)
    if (folder / "metadata.json").is_file():
        return folder, 0.0
    if path is not None and folder.exists() and any(folder.rglob("episode_*.npz")):
        return folder, 0.0  # a user-given dataset (e.g. ExORL's) need not carry our metadata
    t0 = time.perf_counter()
    print(f"[data] collecting {spec.steps} {domain} steps ({spec.algo}, {spec.preset}) into {folder}", flush=True)
    collect(CollectConfig(domain, spec.algo, spec.steps, folder, seed=spec.seed, preset=spec.preset, device=device))
    return folder, time.perf_counter() - t0


def data_tag(data: Path) -> str:
    """A short id of a dataset: its folder name and a hash of its metadata (or of its absolute path).

    Why: a policy trained on one dataset must never be reused for another that has the same folder
    name (``demo/data`` recollected with other settings, or two user-given ``--data`` folders).
    """
    meta = data / "metadata.json"
    blob = meta.read_bytes() if meta.is_file() else str(data.resolve()).encode()
    return f"{data.name}-{hashlib.sha256(blob).hexdigest()[:8]}"


def policy_path(cache: Path, task: str, spec: PolicySpec, data: Path) -> Path:
    """Cache file of a TD3 policy, keyed by task, preset, seed, dataset and a hash of the resolved config
    (so that changing a preset's hyper-parameters never reuses a policy trained with the old ones)."""
    cfg = preset(spec.preset, **({} if spec.steps is None else {"steps": spec.steps}))
    cfg_tag = hashlib.sha256(json.dumps(cache_key_dict(cfg), sort_keys=True).encode()).hexdigest()[:8]
    steps = "default" if spec.steps is None else str(spec.steps)
    return cache / "policies" / (f"{task}__{spec.preset}-{steps}-{cfg_tag}__s{spec.seed}__{data_tag(data)}"
                                 ".safetensors")


# The evaluation policy of the OGBench point mazes: the waypoint oracle distilled into a policy file.
WAYPOINT = "waypoint-bc"


def check_policy_fits(task: str, spec: PolicySpec) -> None:
    """One line when ``spec`` cannot make ``task``'s policy: the waypoint oracle exists for the OGBench
    mazes only. (An OGBench task may still get a TD3 policy, trained on its relabelled data.)"""
    if spec.preset == WAYPOINT and og.split(task) is None:
        raise TdflowError(f"task {task}: the {WAYPOINT!r} policy is the OGBench mazes' waypoint oracle; "
                          "this task has none (use a TD3 preset)")


def ensure_policy(task: str, spec: PolicySpec, data: Path, cache: Path, episodes: int = 10,
                  device: str = "cpu") -> tuple[Path, str, dict[str, Any]]:
    """Train (or reuse) the task's TD3 policy (for the OGBench mazes: the distilled waypoint oracle,
    :func:`ensure_waypoint_policy`); returns its path, cache id and a summary with returns. ``device``: where TD3
    trains (its data is put there; the saved policy is a CPU one either way); ``cuda`` without CUDA is one line."""
    check_policy_fits(task, spec)
    if spec.preset == WAYPOINT:
        return ensure_waypoint_policy(task, spec, cache, episodes)
    path = policy_path(cache, task, spec, data)
    info_path = path.with_suffix(".json")
    if path.is_file() and info_path.is_file():
        load_policy(path, task=task)  # wrong task/dims -> one-line TdflowError
        return path, f"file:{path.name}:{file_sha256(path)}", json.loads(info_path.read_text())
    t0 = time.perf_counter()
    cfg = preset(spec.preset, **({} if spec.steps is None else {"steps": spec.steps}))
    print(f"[policy] training TD3 for {task} ({spec.preset}, {cfg.steps} steps)", flush=True)
    dev = str(resolve_device(device, "--device"))
    pol, _ = train_policy(load_offline(data, task, device=dev), task, cfg, seed=spec.seed, progress=sys.stderr.isatty())
    path.parent.mkdir(parents=True, exist_ok=True)
    pol.save(path)
    train_s = time.perf_counter() - t0
    ret = evaluate_return(pol, task, episodes=episodes, seed=1000)
    rnd = evaluate_return(RandomPolicy(envs.task_spec(task).action_dim, seed=0), task, episodes=episodes, seed=1000)
    info = {"task": task, "preset": spec.preset, "steps": cfg.steps, "seed": spec.seed, "train_s": train_s,
            "return_mean": float(np.mean(ret)), "return_std": float(np.std(ret)),
            "random_return_mean": float(np.mean(rnd)), "random_return_std": float(np.std(rnd)),
            "episodes": episodes}
    atomic_write_json(info_path, info)
    return path, f"file:{path.name}:{file_sha256(path)}", info


def waypoint_path(cache: Path, task: str, spec: PolicySpec) -> tuple[Path, DistillConfig]:
    """Cache file of an OGBench task's distilled waypoint oracle, keyed by a hash of the distillation settings
    (``spec.steps`` overrides the default steps), and those settings."""
    cfg = DistillConfig() if spec.steps is None else DistillConfig(steps=spec.steps)
    tag = hashlib.sha256(json.dumps(dataclasses.asdict(cfg), sort_keys=True).encode()).hexdigest()[:8]
    return cache / "policies" / f"{task}__{WAYPOINT}-{tag}__s{spec.seed}.safetensors", cfg


def ensure_waypoint_policy(task: str, spec: PolicySpec, cache: Path,
                           episodes: int = 10) -> tuple[Path, str, dict[str, Any]]:
    """The distilled waypoint oracle of OGBench task ``task`` (cached) and its success rate in the simulator
    over ``episodes`` episodes, beside the undistilled oracle's (``return_mean``: the mean steps at the goal,
    the episode's return under the task's success reward)."""
    path, cfg = waypoint_path(cache, task, spec)
    info_path = path.with_suffix(".json")
    if path.is_file() and info_path.is_file():
        load_policy(path, task=task)  # wrong task/dims -> one-line TdflowError
        return path, f"file:{path.name}:{file_sha256(path)}", json.loads(info_path.read_text())
    t0 = time.perf_counter()
    print(f"[policy] distilling the waypoint oracle of {task} ({cfg.steps} steps)", flush=True)
    pol = distill_waypoint(task, cfg, seed=spec.seed)
    path.parent.mkdir(parents=True, exist_ok=True)
    pol.save(path)
    train_s = time.perf_counter() - t0
    ours = og.success_rate(task, pol, episodes=episodes, seed=1000)
    oracle = og.success_rate(task, og.WaypointPolicy.for_task(task), episodes=episodes, seed=1000)
    info = {"task": task, "policy": WAYPOINT, "config": dataclasses.asdict(cfg), "seed": spec.seed,
            "train_s": train_s, "heldout_mse": pol.meta["train"]["heldout_mse"], "episodes": episodes,
            "success": ours["success"], "first_hit_mean": ours["first_hit_mean"],
            "return_mean": ours["steps_at_goal_mean"], "oracle_success": oracle["success"],
            "oracle_first_hit_mean": oracle["first_hit_mean"]}
    atomic_write_json(info_path, info)
    return path, f"file:{path.name}:{file_sha256(path)}", info


def policy_summary(info: dict[str, Any]) -> str:
    """A policy's summary (:func:`ensure_policy`) in words: a TD3 policy's return against a random policy's,
    or the waypoint oracle's success rate against the undistilled oracle's."""
    if info.get("policy") == WAYPOINT:
        return (f"success {info['success']:.2f} over {info['episodes']} episodes (first hit at step "
                f"{info['first_hit_mean']:.0f}; the oracle itself: {info['oracle_success']:.2f})")
    return (f"return {info['return_mean']:.1f} ± {info['return_std']:.1f} "
            f"(random {info['random_return_mean']:.1f})")


def gt_stem(cache: Path, task: str, policy_id: str, gamma: float, ev: EvalSpec) -> Path:
    key = GroundTruthKey(task=task, policy_id=policy_id, gamma=float(gamma), seed=ev.gt_seed,
                         num_starts=ev.num_starts, num_samples=ev.num_samples, horizon=ev.horizon)
    return cache / "ground_truth" / key.filename()


def ensure_ground_truth(task: str, policy: Any, policy_id: str, gamma: float, ev: EvalSpec, cache: Path) -> Path:
    """Compute (or reuse) the ground truth; returns its cache stem. Corrupt caches raise, never overwrite."""
    ground_truth(task, policy, gamma, seed=ev.gt_seed, policy_id=policy_id, num_starts=ev.num_starts,
                 horizon=ev.horizon, num_samples=ev.num_samples, cache_dir=cache / "ground_truth",
                 # the rollouts are kept for the effective-discount diagnostic, which resamples them at other
                 # discounts (64 x 1001 x ds float32: 1 MB on the maze, 21 MB on the quadruped); a cache written
                 # without them is recomputed once (same key, same samples) and rewritten with them
                 keep_trajectory=True, progress=sys.stderr.isatty())
    return gt_stem(cache, task, policy_id, gamma, ev)
