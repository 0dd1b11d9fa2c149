"""The experiment runner: one JSON row per (task, method, seed, variant), restartable and parallel.

Stages (``run_experiment``):

1. **Prepare** (main process, serially, once per domain/task/gamma; everything cached on disk):
   offline data (``<cache>/data/<domain>-<algo>-<steps>-s<seed>-<preset>``), the task's TD3 policy
   (``<cache>/policies/...safetensors`` + its returns against a random policy) and the Monte-Carlo
   ground truth (``<cache>/ground_truth``; keyed by the policy file's SHA-256).
2. **Rows** (on an executor, :mod:`tdflow.runs.executors`: ``--jobs`` local processes by default, or Ray
   tasks with ``--executor ray``; one torch thread each by default): train the GHM (saved to
   ``<out>/models/<row>.safetensors`` with a JSON sidecar before evaluation, so a crash in evaluation loses no
   training), evaluate it, and write ``<out>/rows/<row>.json`` atomically (tmp + rename). A row whose
   JSON exists is skipped; a row whose model exists is only re-evaluated (the row store, :mod:`tdflow.runs.store`).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdflow import envs
from tdflow.config import NetConfig, TrainConfig, field_names
from tdflow.devices import resolve_device
from tdflow.errors import TdflowError
from tdflow.experiments.presets import ExperimentPreset, Variant
from tdflow.experiments.rows import ObsPolicy, Prepared, RowJob, run_row
from tdflow.methods import METHODS, get_method
from tdflow.policies import load_policy
from tdflow.progress import _duration, is_terminal, progress_bar
from tdflow.runs.cache import (
    check_policy_fits,
    ensure_data,
    ensure_ground_truth,
    ensure_policy,
    policy_summary,
)
from tdflow.runs.executors import Executor, LocalExecutor, Result, RowFn
from tdflow.runs.jsonio import atomic_write_json, read_json
from tdflow.runs.store import ROW_FORMAT, RowKey, check_out_dir, check_row_shape, read_row, row_path
from tdflow.training.settings import check_settings

# Old import paths of names that moved to tdflow.runs (used by tests and scripts that predate it).
__all__ = ["ROW_FORMAT", "ObsPolicy", "Prepared", "RowKey", "atomic_write_json", "check_row_shape",
           "plan_rows", "prepare", "run_experiment", "seed_range"]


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
    all_tasks = list(tasks) if tasks else list(preset.tasks)
    known = set(envs.all_task_names())  # the built-in tasks and OGBench's point mazes
    for t in all_tasks:
        if t not in known:
            raise TdflowError(f"unknown task {t!r}; see `tdflow tasks`")
        check_policy_fits(t, preset.policy)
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


def with_settings(preset: ExperimentPreset, settings: dict[str, Any]) -> ExperimentPreset:
    """``preset`` with ``--set FIELD=VALUE`` overrides on top of its GHM settings (the preset's and each method's).

    A field of ``TrainConfig``/``NetConfig`` applies to every method, a field of a method's config to the
    methods that have it. Each method's resulting settings go through ``tdflow.config.apply_overrides`` and the
    range checks of ``tdflow.validation``, as in ``tdflow.train``. Refused with one line: a field no method of
    the preset knows, a value out of range, a field the experiment's variants vary, and ``seed`` / ``gamma`` /
    ``method`` / ``preset`` (use ``--seeds``, the experiment, ``--methods``, ``--preset``).
    """
    if not settings:
        return preset
    for k in settings:
        if k in ("seed", "gamma", "method", "preset"):
            raise TdflowError(f"--set {k}=...: {k} is not a training setting here; use "
                              f"{ {'seed': '--seeds', 'gamma': 'the experiment', 'method': '--methods'}.get(k, '--preset')}")
        varied = [v.name for v in preset.variants if k in dict(v.overrides)]
        if varied:
            raise TdflowError(f"--set {k}=...: experiment {preset.experiment} varies {k} over its rows "
                              f"({', '.join(varied)})")
    shared_fields = field_names(TrainConfig) | field_names(NetConfig)
    shared = {k: v for k, v in settings.items() if k in shared_fields}
    per_method: dict[str, dict[str, Any]] = {}
    for m in preset.methods:
        own = field_names(get_method(m).config_cls)
        per_method[m] = {k: v for k, v in settings.items() if k in own}
    unknown = [k for k in settings if k not in shared and not any(k in o for o in per_method.values())]
    if unknown:
        valid = sorted(shared_fields - {"net"} | {k for m in preset.methods for k in field_names(get_method(m).config_cls)})
        raise TdflowError(f"--set {unknown[0]}=...: unknown field; valid names: {', '.join(valid)}")
    method_overrides = dict(preset.method_overrides)
    new_methods = []
    for m in preset.methods:
        mine = {**{k: v for k, v in dict(method_overrides.get(m, ())).items() if k not in settings}, **per_method[m]}
        if mine:
            new_methods.append((m, tuple(mine.items())))
    out = dataclasses.replace(preset, ghm_overrides=(*preset.ghm_overrides, *shared.items()),
                              method_overrides=tuple(new_methods), settings=tuple(settings.items()))
    for m in out.methods:  # what tdflow.train would check, before any work
        check_settings(out.ghm_preset, m, out.row_overrides(m, Variant("")))
    return out


# ----------------------------------------------------------------------------------------- orchestration
def default_jobs() -> int:
    """Available cores (``sched_getaffinity`` respects cgroup/taskset limits where ``cpu_count`` does not)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def prepare(rows: list[tuple[RowKey, Variant]], preset: ExperimentPreset, cache: Path,
            data_paths: dict[str, Path] | None = None, episodes: int = 10,
            device: str | None = None) -> tuple[dict[tuple[str, float], Prepared], dict[str, dict[str, Any]]]:
    """Data per domain, a policy per task and a ground truth per (task, gamma), all cached; serial.

    ``device``: where the data collection's explorer and the TD3 policies train (``None``: each one's default,
    :func:`tdflow.runs.cache.ensure_data` and :func:`~tdflow.runs.cache.ensure_policy`). The ground truth is
    simulated, on the CPU."""
    on = {} if device is None else {"device": device}
    data: dict[str, Path] = {}
    task_info: dict[str, dict[str, Any]] = {}
    prepared: dict[tuple[str, float], Prepared] = {}
    for key, v in rows:
        domain = envs.domain_of(key.task)
        if domain not in data:
            data[domain], data_s = ensure_data(domain, preset.data, cache, (data_paths or {}).get(domain), **on)
            print(f"[data] {domain}: {data[domain]} ({data_s:.0f} s)", flush=True)
        if key.task not in task_info:
            t0 = time.perf_counter()
            pol_path, pid, info = ensure_policy(key.task, preset.policy, data[domain], cache, episodes, **on)
            task_info[key.task] = {"policy_path": pol_path, "policy_id": pid, "policy": info,
                                   "policy_s": time.perf_counter() - t0}
            print(f"[policy] {key.task}: {policy_summary(info)} ({task_info[key.task]['policy_s']:.0f} s)", flush=True)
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
                   threads: int | None = None, reuse_models: tuple[str, ...] | list[str] = (),
                   executor: Executor | None = None) -> dict[str, Any]:
    """Run every unfinished row of ``preset`` into ``out/rows``; returns counts and the rows' ids.

    ``executor``: where the rows run (:mod:`tdflow.runs.executors`); default a :class:`LocalExecutor` with
    ``jobs`` processes. With a Ray executor ``out`` and ``cache`` must be on a path every node sees, and the
    device is checked on the node that runs the row (a head without a GPU may run a GPU sweep).

    ``reuse_models``: other run folders; a row whose training fingerprint (task, method, seed, gamma, the
    resolved train/method configs, dataset, policy: ``runs.store.training_fingerprint``) matches a saved model
    there copies that model instead of training, and is evaluated here (e.g. the horizon sweep's
    gamma = 0.99 row from the quality bench).

    Raises:
        TdflowError: bad input (unknown task/method, a foreign ``out``, a mismatched checkpoint or
            policy, a missing ground-truth file), after the other rows have finished and been written.
    """
    local = executor is None or isinstance(executor, LocalExecutor)
    if local:
        resolve_device(device, "--device")  # a bad or unavailable device stops the run before any work
    out, cache = Path(out), Path(cache)
    for d in reuse_models:
        if not (Path(d) / "models").is_dir():
            raise TdflowError(f"--reuse-models {d}: not a run folder (it has no models/ folder)")
        if Path(d).resolve() == out.resolve():
            raise TdflowError(f"--reuse-models {d} is the run folder itself")
    rows = plan_rows(preset, tasks, methods, seeds, domains)
    out.mkdir(parents=True, exist_ok=True)
    check_out_dir(out, preset.name, preset.to_dict(), dict(preset.settings))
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
    # Locally every stage runs on --device: the data collection's explorer and the TD3 policy here, the GHMs in
    # the rows. With Ray the head prepares with each stage's own default (it may have no GPU; the rows check
    # --device on their nodes).
    prepared, task_info = prepare(pending, preset, cache, data_paths, episodes,
                                  str(resolve_device(device, "--device")) if local else None)
    atomic_write_json(out / "tasks.json", {**read_json(out / "tasks.json"), **task_info})
    executor = executor_for(executor, jobs, len(pending))
    if isinstance(executor, LocalExecutor) and (slots := gpu_slots(device)):
        executor = executor.on_devices(slots)  # each row takes a free GPU when it starts (where["device"])
    inline = isinstance(executor, LocalExecutor) and executor.jobs == 1
    # One torch thread per job by default, even with spare cores: on the shared 2-core machine two
    # OpenMP threads per process under contention made 30 tiny training steps take 420 s instead of ~6 s.
    threads = max(1, threads or 1)
    row_device = str(resolve_device(device, "--device")) if local else device
    job_list = [RowJob(k, v, preset, prepared[(k.task, v.gamma)], str(out), threads, row_device,
                       progress=inline and sys.stderr.isatty(), extra=(("policy_returns", task_info[k.task]["policy"]),),
                       reuse_models=tuple(str(d) for d in reuse_models))
                for k, v in pending]
    results = _dispatch(job_list, executor)
    for r in results:
        (summary["done"] if r["status"] == "done" else summary["failed"]).append(r)
    raise_failed(summary["failed"], len(pending))
    return summary


def executor_for(executor: Executor | None, jobs: int | None, pending: int) -> Executor:
    """``executor``, or by default a :class:`LocalExecutor` of ``jobs`` processes (default: the available
    cores), never more than the ``pending`` rows."""
    if executor is not None:
        return executor
    return LocalExecutor(max(1, min(jobs or default_jobs(), pending)))


def raise_failed(failed: list[Result], total: int) -> None:
    """One line for the rows that failed (their results, of ``total`` dispatched), once every other row has
    finished and been written; nothing when none failed."""
    if failed:
        first = failed[0]
        raise TdflowError(f"{len(failed)} of {total} rows failed (finished rows are kept); "
                          f"first: {first['row_id']}: {first['error']}")


def gpu_slots(device: str, count: Callable[[], int] | None = None) -> tuple[str, ...]:
    """The GPUs a local run's rows share: every visible one (``count()`` of them) for ``cuda`` / ``auto`` on a
    machine with CUDA, none otherwise (``cpu``, ``auto`` without CUDA, one named ``cuda:N``); ``cuda`` without
    CUDA is a one-line TdflowError, as every ``--device``. The executor gives each row a free one
    (:class:`tdflow.runs.executors.DeviceSlots`)."""
    dev = resolve_device(device, "--device")
    if dev.type != "cuda" or device not in ("cuda", "auto"):
        return ()
    return tuple(f"cuda:{i}" for i in range((count or torch.cuda.device_count)()))


def _dispatch(jobs: list[RowJob], executor: Executor) -> list[Result]:
    return dispatch(jobs, executor)


def dispatch(jobs: Sequence[Any], executor: Executor, fn: RowFn = run_row,
             line: Callable[[Result], str] | None = None, desc: str = "[run] rows") -> list[Result]:
    """Run the row jobs on ``executor`` with the row function ``fn``, one progress line per finished row (and a
    periodic status line when stderr is not a terminal). Any row kind goes through here: ``fn`` keeps the
    executor's contract (module-level, never raises, writes its own row) and ``line`` says a result in one
    line (default :func:`row_line`, an experiment row's)."""
    progress = RowProgress(len(jobs), line, desc)
    try:
        return executor.run(fn, jobs, progress.finished)
    finally:
        progress.close()


class RowProgress:
    """One line per finished row: its metrics, the time since the run began and an estimate of the rest.

    The estimate is the mean wall time per finished row so far times the rows left (rows run in parallel
    finish in bursts, so it settles after the first round). When stderr is not a terminal, a status line
    (:func:`tdflow.progress.progress_bar`) also says every ``$TDFLOW_PROGRESS_INTERVAL`` seconds how far the
    run is, so a log shows the run is alive while long rows train.
    """

    def __init__(self, total: int, line: Callable[[Result], str] | None = None, desc: str = "[run] rows") -> None:
        self.total, self.n, self.t0 = total, 0, time.monotonic()
        self.line = line or row_line
        self.status = None if is_terminal(sys.stderr) else progress_bar(total=total, desc=desc, unit="row")

    def eta(self, now: float | None = None) -> tuple[float, float | None]:
        """Seconds elapsed, and the estimated seconds left (None before the first row ends)."""
        elapsed = (time.monotonic() if now is None else now) - self.t0
        if self.n == 0:
            return elapsed, None
        return elapsed, elapsed / self.n * (self.total - self.n)

    def finished(self, r: Result) -> None:
        self.n += 1
        elapsed, left = self.eta()
        when = f"{_duration(elapsed)} elapsed" + ("" if self.n == self.total or left is None
                                                  else f", ~{_duration(left)} left")
        print(f"[{self.n}/{self.total}] {self.line(r)} [{when}]", flush=True)
        if self.status is not None:
            self.status.update(1)

    def close(self) -> None:
        if self.status is not None:
            self.status.close()


def row_line(r: Result) -> str:
    """A finished row in one line: its id and metrics, or its error."""
    if r["status"] != "done":
        return f"{r['row_id']}: FAILED: {r['error']}"
    m, t = r["row"]["metrics"], r["row"]["timings"]
    nll = "n/a" if m.get("nll") is None else f"{m['nll']:.3f}"
    if m.get("nll_standardized") is not None:
        nll += f" (std. {m['nll_standardized']:.3f})"
    emd = m.get("emd_euclidean")
    return (f"{r['row_id']}: EMD(euclid) {emd if emd is None else f'{emd:.4f}'} NLL {nll} "
            f"MSE(V) {m.get('mse_v', float('nan')):.3g} (train {t['train_s']:.0f} s, eval {t['eval_s']:.0f} s)")
