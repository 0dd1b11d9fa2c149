"""The experiment runner: one JSON row per (task, method, seed, variant), restartable and parallel.

Stages (``run_experiment``):

1. **Prepare** (main process, serially, once per domain/task/gamma; everything cached on disk):
   offline data (``<cache>/data/<domain>-<algo>-<steps>-s<seed>-<preset>``), the task's TD3 policy
   (``<cache>/policies/...safetensors`` + its returns against a random policy) and the Monte-Carlo
   ground truth (``<cache>/ground_truth``; keyed by the policy file's SHA-256).
2. **Rows** (``--jobs`` worker processes, torch threads split between them): train the GHM (saved to
   ``<out>/models/<row>.pt`` with a JSON sidecar before evaluation, so a crash in evaluation loses no
   training), evaluate it, and write ``<out>/rows/<row>.json`` atomically (tmp + rename). A row whose
   JSON exists is skipped; a row whose model exists is only re-evaluated.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tdflow.errors import TdflowError
from tdflow.experiments.presets import DataSpec, EvalSpec, ExperimentPreset, PolicySpec, Variant
from tdflow.hashing import file_sha256

ROW_FORMAT = 1
# What every reader of a row (the runner's skip check, the report) relies on, with its JSON type.
ROW_FIELDS: dict[str, type] = {"experiment": str, "variant": str, "domain": str, "task": str, "method": str,
                               "seed": int, "metrics": dict, "eval": dict}


def check_row_shape(row: Any, path: Path) -> dict[str, Any]:
    """``row`` (parsed from ``path``) if it has the shape of a row, an object with :data:`ROW_FIELDS` of their
    types; else a one-line error naming the file and the field."""
    hint = "delete it to recompute the row"
    if not isinstance(row, dict):
        raise TdflowError(f"{path}: not a row (a JSON {type(row).__name__}, expected an object); {hint}")
    for k, t in ROW_FIELDS.items():
        v = row.get(k)
        if not isinstance(v, t) or (t is int and isinstance(v, bool)):
            got = "missing" if k not in row else f"a {type(v).__name__}"
            raise TdflowError(f"{path}: row field {k!r} is {got}, expected a {t.__name__}; {hint}")
    return row


@dataclass(frozen=True)
class RowKey:
    """What identifies one row of an experiment."""

    experiment: str
    scale: str
    task: str
    method: str
    seed: int
    variant: str

    @property
    def row_id(self) -> str:
        return f"{self.task}__{self.method}__{self.variant}__s{self.seed}"


@dataclass(frozen=True)
class Prepared:
    """Per-(task, gamma) artefacts computed in the prepare stage (paths only: workers reload them)."""

    data_path: str
    policy_path: str
    policy_id: str
    gt_path: str


# ----------------------------------------------------------------------------------------- planning
def seed_range(preset_seeds: int, seeds: int | Sequence[int] | None) -> tuple[int, ...]:
    """The seeds to run: ``None`` = the preset's ``0..preset_seeds-1``; an int ``N`` = ``0..N-1`` (the count
    form); a sequence = exactly those seeds (``--seeds 3,4`` or ``--seeds 0-2``), in that order."""
    if seeds is None or isinstance(seeds, (int, np.integer)):
        n = preset_seeds if seeds is None else int(seeds)
        if n < 1:
            raise TdflowError(f"--seeds must be >= 1, got {n}")
        return tuple(range(n))
    out = tuple(int(s) for s in seeds)
    if not out or any(s < 0 for s in out) or len(set(out)) != len(out):
        raise TdflowError(f"--seeds: need distinct seeds >= 0, got {list(out)}")
    return out


def plan_rows(preset: ExperimentPreset, tasks: list[str] | None = None, methods: list[str] | None = None,
              seeds: int | Sequence[int] | None = None,
              domains: list[str] | None = None) -> list[tuple[RowKey, Variant]]:
    """The rows of ``preset``, optionally restricted to tasks/domains/methods and to ``seeds``
    (:func:`seed_range`: a count ``N`` for ``0..N-1``, or the seeds themselves)."""
    from tdflow import envs
    from tdflow.methods import METHODS

    all_tasks = list(tasks) if tasks else list(preset.tasks)
    known = set(envs.task_names())
    for t in all_tasks:
        if t not in known:
            raise TdflowError(f"unknown task {t!r}; see `tdflow tasks`")
    if domains:
        all_tasks = [t for t in all_tasks if envs.domain_of(t) in domains]
        if not all_tasks:
            raise TdflowError(f"no task of the preset {preset.name} is in domains {', '.join(domains)}")
    use_methods = list(preset.methods) if not methods or methods == ["all"] else list(methods)
    for m in use_methods:
        if m not in METHODS:
            raise TdflowError(f"unknown method {m!r}; choose from {', '.join(METHODS)} or 'all'")
    use_seeds = seed_range(preset.seeds, seeds)
    rows = []
    for task in all_tasks:
        for v in preset.variants:
            for m in use_methods:
                if v.methods is not None and m not in v.methods:
                    continue
                for s in use_seeds:
                    rows.append((RowKey(preset.experiment, preset.scale, task, m, s, v.name), v))
    return rows


# ----------------------------------------------------------------------------------------- caching
def data_dir(cache: Path, domain: str, spec: DataSpec) -> Path:
    return cache / "data" / f"{domain}-{spec.algo}-{spec.steps}-s{spec.seed}-{spec.preset}"


def ensure_data(domain: str, spec: DataSpec, cache: Path, path: Path | None = None) -> tuple[Path, float]:
    """The dataset folder for ``domain`` (collected once; ``metadata.json`` marks a finished one)."""
    from tdflow.data.collect import CollectConfig, collect

    folder = Path(path) if path is not None else data_dir(cache, domain, spec)
    if (folder / "metadata.json").is_file():
        return folder, 0.0
    if path is not None and folder.exists() and any(folder.rglob("episode_*.npz")):
        return folder, 0.0  # a user-given dataset (e.g. ExORL's) need not carry our metadata
    t0 = time.perf_counter()
    print(f"[data] collecting {spec.steps} {domain} steps ({spec.algo}, {spec.preset}) into {folder}", flush=True)
    collect(CollectConfig(domain, spec.algo, spec.steps, folder, seed=spec.seed, preset=spec.preset))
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
    from tdflow.policies import preset

    cfg = preset(spec.preset, **({} if spec.steps is None else {"steps": spec.steps}))
    cfg_tag = hashlib.sha256(json.dumps(dataclasses.asdict(cfg), sort_keys=True).encode()).hexdigest()[:8]
    steps = "default" if spec.steps is None else str(spec.steps)
    return cache / "policies" / (f"{task}__{spec.preset}-{steps}-{cfg_tag}__s{spec.seed}__{data_tag(data)}"
                                 ".safetensors")


def ensure_policy(task: str, spec: PolicySpec, data: Path, cache: Path,
                  episodes: int = 10) -> tuple[Path, str, dict[str, Any]]:
    """Train (or reuse) the task's TD3 policy; returns its path, cache id and a summary with returns."""
    from tdflow.policies import RandomPolicy, evaluate_return, load_offline, load_policy, preset, train_policy

    path = policy_path(cache, task, spec, data)
    info_path = path.with_suffix(".json")
    if path.is_file() and info_path.is_file():
        load_policy(path, task=task)  # wrong task/dims -> one-line TdflowError
        return path, f"file:{path.name}:{file_sha256(path)}", json.loads(info_path.read_text())
    t0 = time.perf_counter()
    cfg = preset(spec.preset, **({} if spec.steps is None else {"steps": spec.steps}))
    print(f"[policy] training TD3 for {task} ({spec.preset}, {cfg.steps} steps)", flush=True)
    pol, _ = train_policy(load_offline(data, task), task, cfg, seed=spec.seed, progress=sys.stderr.isatty())
    path.parent.mkdir(parents=True, exist_ok=True)
    pol.save(path)
    train_s = time.perf_counter() - t0
    ret = evaluate_return(pol, task, episodes=episodes, seed=1000)
    rnd = evaluate_return(RandomPolicy(_action_dim(task), seed=0), task, episodes=episodes, seed=1000)
    info = {"task": task, "preset": spec.preset, "steps": cfg.steps, "seed": spec.seed, "train_s": train_s,
            "return_mean": float(np.mean(ret)), "return_std": float(np.std(ret)),
            "random_return_mean": float(np.mean(rnd)), "random_return_std": float(np.std(rnd)),
            "episodes": episodes}
    atomic_write_json(info_path, info)
    return path, f"file:{path.name}:{file_sha256(path)}", info


def _action_dim(task: str) -> int:
    from tdflow import envs

    return envs.make(task).spec.action_dim


class ObsPolicy:
    """Calls a policy on the observation part ``state[:, :obs_dim]`` of GHM states.

    Why: the quadruped's GHM state (83-D) is the observation (78) followed by the root height and
    quaternion; TD3 policies take observations. For the other domains the slice is the identity.
    """

    def __init__(self, policy: Any, obs_dim: int) -> None:
        self.policy, self.obs_dim = policy, int(obs_dim)

    def __call__(self, states: Any) -> Any:
        return self.policy(states[:, : self.obs_dim])


def gt_stem(cache: Path, task: str, policy_id: str, gamma: float, ev: EvalSpec) -> Path:
    from tdflow.eval import GroundTruthKey

    key = GroundTruthKey(task=task, policy_id=policy_id, gamma=float(gamma), seed=ev.gt_seed,
                         num_starts=ev.num_starts, num_samples=ev.num_samples, horizon=ev.horizon)
    return cache / "ground_truth" / key.filename()


def ensure_ground_truth(task: str, policy: Any, policy_id: str, gamma: float, ev: EvalSpec, cache: Path) -> Path:
    """Compute (or reuse) the ground truth; returns its cache stem. Corrupt caches raise, never overwrite."""
    from tdflow.eval import ground_truth

    ground_truth(task, policy, gamma, seed=ev.gt_seed, policy_id=policy_id, num_starts=ev.num_starts,
                 horizon=ev.horizon, num_samples=ev.num_samples, cache_dir=cache / "ground_truth",
                 # the rollouts are kept for the effective-discount diagnostic, which resamples them at other
                 # discounts (64 x 1001 x ds float32: 1 MB on the maze, 21 MB on the quadruped); a cache written
                 # without them is recomputed once (same key, same samples) and rewritten with them
                 keep_trajectory=True, progress=sys.stderr.isatty())
    return gt_stem(cache, task, policy_id, gamma, ev)


def atomic_write_json(path: Path, obj: Any) -> None:
    """Write JSON to a temporary file in the same folder, then rename (readers never see half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=_jsonable))
    os.replace(tmp, path)


def _jsonable(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if dataclasses.is_dataclass(x):
        return dataclasses.asdict(x)  # type: ignore[arg-type]
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def versions() -> dict[str, str]:
    """Package versions and the git commit, recorded in every row."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("tdflow", "torch", "numpy", "mujoco", "dm-control", "POT"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "missing"
    try:
        out["git"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                    timeout=5, cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        out["git"] = "unknown"
    return out


# ----------------------------------------------------------------------------------------- orchestration
def default_jobs() -> int:
    """Available cores (``sched_getaffinity`` respects cgroup/taskset limits where ``cpu_count`` does not)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def check_out_dir(out: Path, preset: ExperimentPreset) -> None:
    """Record the preset in ``out/preset.json``; refuse an ``out`` that holds another preset's rows."""
    marker = out / "preset.json"
    if marker.is_file():
        old = json.loads(marker.read_text())
        if old.get("name") != preset.name:
            raise TdflowError(f"{out} holds rows of preset {old.get('name')!r}, not {preset.name!r}; use another --out")
        return
    atomic_write_json(marker, {"name": preset.name, "preset": preset.to_dict()})


def prepare(rows: list[tuple[RowKey, Variant]], preset: ExperimentPreset, cache: Path,
            data_paths: dict[str, Path] | None = None,
            episodes: int = 10) -> tuple[dict[tuple[str, float], Prepared], dict[str, dict[str, Any]]]:
    """Data per domain, a policy per task and a ground truth per (task, gamma), all cached; serial."""
    from tdflow import envs
    from tdflow.policies import load_policy

    data: dict[str, Path] = {}
    task_info: dict[str, dict[str, Any]] = {}
    prepared: dict[tuple[str, float], Prepared] = {}
    for key, v in rows:
        domain = envs.domain_of(key.task)
        if domain not in data:
            data[domain], data_s = ensure_data(domain, preset.data, cache, (data_paths or {}).get(domain))
            print(f"[data] {domain}: {data[domain]} ({data_s:.0f} s)", flush=True)
        if key.task not in task_info:
            t0 = time.perf_counter()
            pol_path, pid, info = ensure_policy(key.task, preset.policy, data[domain], cache, episodes)
            task_info[key.task] = {"policy_path": pol_path, "policy_id": pid, "policy": info,
                                   "policy_s": time.perf_counter() - t0}
            print(f"[policy] {key.task}: return {info['return_mean']:.1f} ± {info['return_std']:.1f} "
                  f"(random {info['random_return_mean']:.1f}) ({task_info[key.task]['policy_s']:.0f} s)", flush=True)
        if (key.task, v.gamma) not in prepared:
            ti = task_info[key.task]
            t0 = time.perf_counter()
            pol = load_policy(ti["policy_path"], task=key.task)
            stem = ensure_ground_truth(key.task, pol, ti["policy_id"], v.gamma, preset.eval, cache)
            ti[f"gt_s_g{v.gamma}"] = time.perf_counter() - t0
            print(f"[ground truth] {key.task} gamma={v.gamma}: {stem.name} ({ti[f'gt_s_g{v.gamma}']:.0f} s)", flush=True)
            prepared[(key.task, v.gamma)] = Prepared(str(data[domain]), str(ti["policy_path"]), ti["policy_id"],
                                                      str(stem))
    return prepared, task_info


def run_experiment(preset: ExperimentPreset, out: Path, cache: Path, jobs: int | None = None,
                   tasks: list[str] | None = None, methods: list[str] | None = None,
                   seeds: int | Sequence[int] | None = None,
                   domains: list[str] | None = None, device: str = "cpu",
                   data_paths: dict[str, Path] | None = None, episodes: int = 10,
                   threads: int | None = None, reuse_models: tuple[str, ...] | list[str] = ()) -> dict[str, Any]:
    """Run every unfinished row of ``preset`` into ``out/rows``; returns counts and the rows' ids.

    ``reuse_models``: other run folders; a row whose training fingerprint (task, method, seed, gamma, the
    resolved train/method configs, dataset, policy: ``rows.training_fingerprint``) matches a saved model
    there copies that model instead of training, and is evaluated here (e.g. the horizon sweep's
    gamma = 0.99 row from the quality bench).

    Raises:
        TdflowError: bad input (unknown task/method, a foreign ``out``, a mismatched checkpoint or
            policy, a missing ground-truth file), after the other rows have finished and been written.
    """
    from tdflow.devices import resolve_device
    from tdflow.experiments.rows import RowJob, read_row, row_path, run_row

    resolve_device(device, "--device")  # a bad or unavailable device stops the run before any work
    out, cache = Path(out), Path(cache)
    for d in reuse_models:
        if not (Path(d) / "models").is_dir():
            raise TdflowError(f"--reuse-models {d}: not a run folder (it has no models/ folder)")
        if Path(d).resolve() == out.resolve():
            raise TdflowError(f"--reuse-models {d} is the run folder itself")
    rows = plan_rows(preset, tasks, methods, seeds, domains)
    out.mkdir(parents=True, exist_ok=True)
    check_out_dir(out, preset)
    # Seed-major (stable, so the method/task order holds within a seed): a study stopped part-way has
    # every method at its first seeds rather than every seed of its first methods.
    pending = sorted(((k, v) for k, v in rows if read_row(row_path(out, k), k) is None), key=lambda kv: kv[0].seed)
    print(f"[run] {preset.name}: {len(rows)} rows, {len(rows) - len(pending)} already done, "
          f"{len(pending)} to run -> {out}", flush=True)
    if preset.note:
        print(f"[run] {preset.note}", flush=True)
    if pending:
        print(f"[run] training curves as they run: {out}/logs/<row>/metrics.csv (and TensorBoard)", flush=True)
    summary: dict[str, Any] = {"total": len(rows), "skipped": len(rows) - len(pending), "done": [], "failed": []}
    if not pending:
        return summary
    prepared, task_info = prepare(pending, preset, cache, data_paths, episodes)
    atomic_write_json(out / "tasks.json", {**_read_json(out / "tasks.json"), **task_info})
    n_jobs = max(1, min(jobs or default_jobs(), len(pending)))
    # One torch thread per job by default, even with spare cores: on the shared 2-core machine two
    # OpenMP threads per process under contention made 30 tiny training steps take 420 s instead of ~6 s.
    threads = max(1, threads or 1)
    job_list = [RowJob(k, v, preset, prepared[(k.task, v.gamma)], str(out), threads,
                       _device_for(device, i), progress=n_jobs == 1 and sys.stderr.isatty(),
                       extra=(("policy_returns", task_info[k.task]["policy"]),),
                       reuse_models=tuple(str(d) for d in reuse_models))
                for i, (k, v) in enumerate(pending)]
    results = _dispatch(job_list, n_jobs, run_row)
    for r in results:
        (summary["done"] if r["status"] == "done" else summary["failed"]).append(r)
    if summary["failed"]:
        first = summary["failed"][0]
        raise TdflowError(f"{len(summary['failed'])} of {len(pending)} rows failed (finished rows are kept); "
                          f"first: {first['row_id']}: {first['error']}")
    return summary


def _read_json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text()) if path.is_file() else {}


def _device_for(device: str, i: int) -> str:
    """Row ``i``'s device: round-robin over the visible GPUs for ``cuda`` / ``auto`` (``auto`` without CUDA is
    the CPU; ``cuda`` without CUDA is a one-line TdflowError, as every ``--device``)."""
    import torch

    from tdflow.devices import resolve_device

    dev = resolve_device(device, "--device")
    if dev.type != "cuda" or device not in ("cuda", "auto"):
        return str(dev)
    return f"cuda:{i % torch.cuda.device_count()}"


def _dispatch(jobs: list[Any], n_jobs: int, fn: Any) -> list[dict[str, Any]]:
    """Run ``fn`` over ``jobs``: inline for one job, else in ``n_jobs`` spawned processes."""
    results = []
    if n_jobs == 1:
        for j in jobs:
            results.append(fn(j))
            _print_result(results[-1], len(results), len(jobs))
        return results
    import multiprocessing as mp

    # spawn, not fork: forking a process that already runs torch/OpenMP threads can deadlock
    with ProcessPoolExecutor(max_workers=n_jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(fn, j) for j in jobs]
        for f in as_completed(futures):
            results.append(f.result())
            _print_result(results[-1], len(results), len(jobs))
    return results


def _print_result(r: dict[str, Any], i: int, n: int) -> None:
    if r["status"] != "done":
        print(f"[{i}/{n}] {r['row_id']}: FAILED: {r['error']}", flush=True)
        return
    m, t = r["row"]["metrics"], r["row"]["timings"]
    nll = "n/a" if m.get("nll") is None else f"{m['nll']:.3f}"
    if m.get("nll_standardized") is not None:
        nll += f" (std. {m['nll_standardized']:.3f})"
    emd = m.get("emd_euclidean")
    print(f"[{i}/{n}] {r['row_id']}: EMD(euclid) {emd if emd is None else f'{emd:.4f}'} NLL {nll} "
          f"MSE(V) {m.get('mse_v', float('nan')):.3g} (train {t['train_s']:.0f} s, eval {t['eval_s']:.0f} s)",
          flush=True)
