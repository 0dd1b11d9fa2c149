"""One row of an experiment, run in a worker process: train (or reload) the GHM, evaluate, write JSON.

Everything a worker needs travels as paths (:class:`RowJob`), so workers reload the cached data,
policy and ground truth instead of receiving large pickles, and a missing cache file is reported as a
one-line error naming it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tdflow.config import get_preset
from tdflow.errors import TdflowError
from tdflow.experiments.presets import ExperimentPreset, Variant
from tdflow.experiments.runner import (
    ROW_FORMAT,
    ObsPolicy,
    Prepared,
    RowKey,
    atomic_write_json,
    check_row_shape,
    data_tag,
    versions,
)
from tdflow.training.checkpoint import checkpoint_step, resume_cadence
from tdflow.training.precision import trained_config


@dataclass(frozen=True)
class RowJob:
    """A row to compute and where its inputs are."""

    key: RowKey
    variant: Variant
    preset: ExperimentPreset
    prep: Prepared
    out: str
    threads: int = 1
    device: str = "cpu"
    progress: bool = False
    extra: tuple[tuple[str, Any], ...] = ()  # task-level facts copied into the row (policy returns, ...)
    reuse_models: tuple[str, ...] = ()  # other run folders whose identically trained GHMs this row may reuse


def row_path(out: Path, key: RowKey) -> Path:
    return out / "rows" / f"{key.row_id}.json"


def model_path(out: Path, key: RowKey) -> Path:
    return out / "models" / f"{key.row_id}.pt"


def read_row(path: Path, key: RowKey) -> dict[str, Any] | None:
    """A finished row for ``key`` at ``path``, or None if there is none. A row of another key raises."""
    if not path.is_file():
        return None
    try:
        row = json.loads(path.read_text())
    except ValueError as e:
        raise TdflowError(f"{path}: corrupt row file ({e}); delete it to recompute the row") from None
    if not isinstance(row, dict):
        check_row_shape(row, path)  # raises: not an object
    if row.get("format") != ROW_FORMAT or row.get("key") != dataclasses.asdict(key):
        raise TdflowError(f"{path}: holds row {row.get('key')}, expected {dataclasses.asdict(key)}; "
                          "use another --out for another preset")
    return check_row_shape(row, path)


def run_row(job: RowJob) -> dict[str, Any]:
    """Worker entry point: never raises; returns ``{"row_id", "status": "done"|"error", ...}``."""
    import torch

    torch.set_num_threads(max(1, job.threads))
    torch.set_flush_denormal(True)
    try:
        row = compute_row(job)
        return {"row_id": job.key.row_id, "status": "done", "row": row}
    except TdflowError as e:
        return {"row_id": job.key.row_id, "status": "error", "error": str(e)}
    except Exception as e:  # noqa: BLE001 - one failing row must not take the other workers' rows down
        return {"row_id": job.key.row_id, "status": "error", "error": f"{type(e).__name__}: {e}"}


def load_inputs(job: RowJob) -> tuple[Any, Any, Any]:
    """The env spec, the checked policy and the checked ground truth of a row."""
    from tdflow import envs
    from tdflow.eval import GroundTruth
    from tdflow.policies import load_policy

    spec = envs.make(job.key.task).spec
    policy = load_policy(job.prep.policy_path, task=job.key.task, obs_dim=spec.obs_dim, action_dim=spec.action_dim)
    gt = GroundTruth.load(job.prep.gt_path)  # a missing/corrupt cache file -> one-line TdflowError
    if gt.task != job.key.task or abs(gt.gamma - job.variant.gamma) > 1e-12 or gt.state_dim != spec.state_dim:
        raise TdflowError(f"ground truth {job.prep.gt_path} is for {gt.task} gamma={gt.gamma} "
                          f"(state_dim {gt.state_dim}), not {job.key.task} gamma={job.variant.gamma}")
    return spec, policy, gt


def check_model(ghm: Any, path: Path, key: RowKey, spec: Any, gamma: float) -> None:
    """A reloaded GHM must be this row's: same task, method, dimensions and gamma (else one-line error)."""
    meta = _sidecar(path)
    if meta.get("key") not in (None, dataclasses.asdict(key)):
        raise TdflowError(f"{path}: checkpoint belongs to row {meta['key'].get('task')}/"
                          f"{meta['key'].get('method')}, not {key.task}/{key.method}; delete it or use another --out")
    got = (ghm.state_dim, ghm.action_dim)
    if got != (spec.state_dim, spec.action_dim):
        raise TdflowError(f"{path}: checkpoint has state_dim {got[0]}, action_dim {got[1]}; task {key.task} "
                          f"has {spec.state_dim}, {spec.action_dim}")
    if ghm.meta.get("method") != key.method or abs(ghm.gamma - gamma) > 1e-12:
        raise TdflowError(f"{path}: checkpoint is {ghm.meta.get('method')} gamma={ghm.gamma}, "
                          f"expected {key.method} gamma={gamma}")


# Settings that change how a run is logged and checkpointed, never what it trains (resume is bit for bit).
_CADENCE_FIELDS = ("log_every", "checkpoint_every")


def training_fingerprint(task: str, method: str, seed: int, gamma: float, train_config: dict[str, Any],
                         method_config: dict[str, Any], data: str, policy_id: str) -> str:
    """A hash of everything that decides a row's trained GHM, and of nothing else.

    Two rows of different experiments with the same fingerprint train the same network (training is
    deterministic under a seed, and the log/checkpoint cadences do not change it: tested), e.g. the horizon
    sweep's gamma = 0.99 row and the quality bench's TD²-CFM row, or the ODE-steps ablation's 10-step row
    and either. The configs are the *resolved* ``train_config``/``method_config`` (as a GHM's meta saves
    them), so a preset whose defaults changed since a model was trained never matches it. The dataset
    enters by :func:`~tdflow.experiments.runner.data_tag` (folder name + metadata hash), so a copied or
    moved cache still matches; the policy by its file's SHA-256. The device is not part of it (a GHM
    trained on a GPU may be reused in a CPU run; the row records where its model came from).
    """
    train = {k: v for k, v in train_config.items() if k not in _CADENCE_FIELDS}
    payload = {"task": task, "method": method, "seed": int(seed), "gamma": float(gamma),
               "train_config": train, "method_config": method_config,
               "data": data_tag(Path(data)) if Path(data).is_dir() else str(data), "policy_id": policy_id}
    # through JSON first, so tuples (a fresh config) and lists (read back from a JSON file) agree
    blob = json.dumps(json.loads(json.dumps(payload)), sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def job_fingerprint(job: RowJob) -> str:
    """The fingerprint of the GHM that ``job`` would train (its configs resolved, nothing trained; ``amp="auto"``
    resolved for the job's device, as a model's own fingerprint sees the precision it ran in)."""
    from tdflow.api import expected_configs
    from tdflow.devices import resolve_device
    from tdflow.training.precision import resolve_amp

    overrides = job.preset.row_overrides(job.key.method, job.variant)
    train_config, method_config = expected_configs(job.preset.ghm_preset, job.key.method, overrides)
    train_config["amp"] = resolve_amp(train_config["amp"], resolve_device(job.device), announce=False)
    return training_fingerprint(job.key.task, job.key.method, job.key.seed, job.variant.gamma, train_config,
                                method_config, job.prep.data_path, job.prep.policy_id)


def _model_fingerprint(ghm: Any, job: RowJob) -> str:
    """The fingerprint of a GHM as trained (from its saved configs, with the precision it ran in)."""
    return training_fingerprint(job.key.task, job.key.method, job.key.seed, ghm.gamma, trained_config(ghm.meta),
                                ghm.meta["method_config"], job.prep.data_path, job.prep.policy_id)


def row_fingerprint(row: dict[str, Any]) -> str | None:
    """The fingerprint of a finished row JSON, from the configs its model was actually trained with
    (rows written before fingerprints existed included); None for a row without them."""
    try:
        meta = row["ghm_meta"]
        return training_fingerprint(row["task"], row["method"], row["seed"], row["gamma"], trained_config(meta),
                                    meta["method_config"], row["inputs"]["data"], row["inputs"]["policy_id"])
    except (KeyError, TypeError):
        return None


def find_reusable_model(dirs: tuple[str, ...], fingerprint: str) -> Path | None:
    """A saved GHM in one of the run folders ``dirs`` trained exactly as ``fingerprint`` says, or None.

    Looks at the model sidecars (which carry the fingerprint since it exists) and at finished row JSONs
    (older runs), in the order given.
    """
    for d in map(Path, dirs):
        for side in sorted((d / "models").glob("*.json")):
            try:
                meta = json.loads(side.read_text())
            except ValueError:
                continue
            if meta.get("fingerprint") == fingerprint and side.with_suffix(".pt").is_file():
                return side.with_suffix(".pt")
        for row_file in sorted((d / "rows").glob("*.json")):
            try:
                row = json.loads(row_file.read_text())
            except ValueError:
                continue
            model = d / "models" / f"{row_file.stem}.pt"
            if model.is_file() and row_fingerprint(row) == fingerprint:
                return model
    return None


def train_or_load(job: RowJob, spec: Any, policy: Any) -> tuple[Any, float, bool]:
    """The row's GHM: reloaded from ``models/`` when present (checked), else trained and saved first."""
    import tdflow
    from tdflow.data import load

    out, key, v = Path(job.out), job.key, job.variant
    path = model_path(out, key)
    # Only a row with nothing of its own and somewhere to look resolves its configs and scans other folders.
    fingerprint = job_fingerprint(job) if job.reuse_models and not path.is_file() else None
    source = find_reusable_model(job.reuse_models, fingerprint) if fingerprint else None
    if source is not None:
        # The same training, already done in another run folder: copy its model (never move or link it, so
        # neither folder depends on the other) and evaluate it here under this experiment's protocol.
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, path)
        atomic_write_json(path.with_suffix(".json"), {"key": dataclasses.asdict(key), "task": key.task,
                                                      "state_dim": spec.state_dim, "train_s": 0.0,
                                                      "fingerprint": fingerprint, "reused_from": str(source)})
        print(f"[reuse] {key.row_id}: the model of {source} (same training fingerprint {fingerprint})", flush=True)
        training_checkpoint(out, key).unlink(missing_ok=True)  # a part-trained copy of the same run, now moot
    if path.is_file():
        ghm = tdflow.load(path, device=job.device)
        check_model(ghm, path, key, spec, v.gamma)
        return ghm, 0.0, True
    t0 = time.perf_counter()
    data = load(job.prep.data_path, task=key.task).transitions()
    overrides = job.preset.row_overrides(key.method, v)
    # A training checkpoint every ~5 % of the run, so a row stopped part-way (Ctrl-C, a session's end, a
    # crash) continues from it on the next `tdflow run`, bit for bit as if it had not stopped (tested).
    ckpt = training_checkpoint(out, key)
    steps = int(overrides.get("steps", get_preset(job.preset.ghm_preset).steps))
    resumed_from = checkpoint_step(ckpt)
    if resumed_from is not None:
        print(f"[resume] {key.row_id}: from its training checkpoint at step {resumed_from}/{steps}", flush=True)
    ghm = tdflow.train(data, ObsPolicy(policy, spec.obs_dim), method=key.method, gamma=v.gamma, seed=key.seed,
                       device=job.device, preset=job.preset.ghm_preset, progress=job.progress,
                       log_dir=out / "logs" / key.row_id, checkpoint=ckpt, resume=True,
                       **resume_cadence(job.preset.ghm_preset, overrides), **overrides)
    train_s = time.perf_counter() - t0
    path.parent.mkdir(parents=True, exist_ok=True)
    ghm.save(path)
    atomic_write_json(path.with_suffix(".json"), {"key": dataclasses.asdict(key), "task": key.task,
                                                  "state_dim": spec.state_dim, "train_s": train_s,
                                                  "resumed_from_step": resumed_from,
                                                  "fingerprint": _model_fingerprint(ghm, job)})
    ckpt.unlink(missing_ok=True)  # the saved model replaces it (the checkpoint also holds optimiser state)
    return ghm, train_s, False


def _sidecar(path: Path) -> dict[str, Any]:
    side = path.with_suffix(".json")
    return json.loads(side.read_text()) if side.is_file() else {}


def training_checkpoint(out: Path, key: RowKey) -> Path:
    return Path(out) / "checkpoints" / f"{key.row_id}.ckpt"


def keep_samples(ghm: Any, gt: Any, job: RowJob, num: int) -> str | None:
    """Model and ground-truth samples of the first ``num`` starts, for the figures (maze only)."""
    import torch

    if num <= 0 or not job.key.task.startswith("maze-"):
        return None
    k = min(num, gt.num_starts)
    g = torch.Generator(device=ghm.device).manual_seed(10_000 + job.key.seed)
    x = ghm.sample(gt.start_states[:k], gt.start_actions[:k], gt.num_samples, generator=g)
    path = Path(job.out) / "samples" / f"{job.key.row_id}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    np.savez(tmp, model=x.cpu().numpy().transpose(1, 0, 2), truth=gt.samples[:k], start=gt.start_states[:k])
    tmp.replace(path)
    return str(path)


_SCALARS = ("emd_sqeuclidean", "emd_euclidean", "nll", "nll_standardized", "state_log_scale", "mse_v",
            "mse_v_gt_samples", "v_ghm_mean", "v_mc_mean",
            # the effective-discount diagnostic (tdflow.eval.effective_discount); the curve: row["effective_discount"]
            "effective_gamma", "effective_horizon", "effective_horizon_ratio", "effective_gamma_at_edge")


def compute_row(job: RowJob) -> dict[str, Any]:
    """Train/reload, evaluate and write the row JSON atomically; returns the row."""
    import torch

    from tdflow.eval import evaluate

    started = time.strftime("%Y-%m-%dT%H:%M:%S")
    spec, policy, gt = load_inputs(job)
    ghm, train_s, reused = train_or_load(job, spec, policy)
    ev = job.preset.eval
    t0 = time.perf_counter()
    gen = torch.Generator(device=ghm.device).manual_seed(job.key.seed)
    res = evaluate(ghm, gt, num_samples=ev.num_samples, metrics=ev.metrics, generator=gen, progress=job.progress)
    eval_s = time.perf_counter() - t0
    samples = keep_samples(ghm, gt, job, ev.keep_samples)
    side = _sidecar(model_path(Path(job.out), job.key))
    row = {
        "format": ROW_FORMAT, "key": dataclasses.asdict(job.key), **dataclasses.asdict(job.key),
        "domain": job.key.task.split("-", 1)[0], "gamma": job.variant.gamma,
        "variant_overrides": dict(job.variant.overrides), "preset": job.preset.name, "preset_note": job.preset.note,
        "ghm_preset": job.preset.ghm_preset, "ghm_overrides": job.preset.row_overrides(job.key.method, Variant("")),
        "ghm_meta": {k: ghm.meta.get(k) for k in ("step", "ema", "train_config", "method_config", "amp_resolved")
                     if k in ghm.meta},
        "eval": {"num_starts": gt.num_starts, "num_samples": ev.num_samples, "horizon": gt.key.horizon,
                 "paper_protocol": gt.num_starts == 64 and ev.num_samples == 2048 and gt.key.horizon == 1000},
        "metrics": {k: res.get(k) for k in _SCALARS if k in res},
        "per_start": {k: np.asarray(v).tolist() for k, v in res.get("per_start", {}).items()},
        "notes": res.get("notes", []), "samples_file": samples,
        "effective_discount": res.get("effective_discount"),
        # train_s is this process's training time; after a resume it covers the steps since resumed_from_step.
        "timings": {"train_s": train_s, "eval_s": eval_s, "model_reused": reused,
                    "resumed_from_step": side.get("resumed_from_step"), "reused_from": side.get("reused_from")},
        "train_fingerprint": _model_fingerprint(ghm, job),
        "inputs": {"data": job.prep.data_path, "policy": job.prep.policy_path, "policy_id": job.prep.policy_id,
                   "ground_truth": job.prep.gt_path, **dict(job.extra)},
        "versions": versions(), "device": str(ghm.device), "threads": job.threads,
        "started": started, "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    atomic_write_json(row_path(Path(job.out), job.key), row)
    if job.progress:
        print(f"[row] {job.key.row_id} done", file=sys.stderr)
    return row
