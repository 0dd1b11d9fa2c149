"""One row of an experiment, run in a worker process: train (or reload) the GHM, evaluate, write JSON.

Everything a worker needs travels as paths (:class:`RowJob`), so workers reload the cached data,
policy and ground truth instead of receiving large pickles, and a missing cache file is reported as a
one-line error naming it.
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

import tdflow
from tdflow.api import expected_configs
from tdflow.config import get_preset
from tdflow.data import load
from tdflow.devices import resolve_device
from tdflow.envs import domain_of, task_spec
from tdflow.errors import TdflowError
from tdflow.eval import GroundTruth, evaluate
from tdflow.experiments.presets import ExperimentPreset, Variant
from tdflow.policies import load_policy
from tdflow.runs.jsonio import atomic_write_json
from tdflow.runs.store import (
    ROW_FORMAT,
    RowKey,
    check_model_provenance,
    find_reusable_model,
    model_path,
    read_row,
    saved_model,
    sidecar,
    training_checkpoint,
    training_fingerprint,
    versions,
    write_row,
)
from tdflow.training.checkpoint import checkpoint_step, resume_cadence
from tdflow.training.precision import flush_denormals, resolve_amp, trained_config

# read_row: its old import path (tests/reliability read rows through this module)
__all__ = ["RowJob", "Prepared", "ObsPolicy", "run_row", "compute_row", "read_row", "job_fingerprint"]


@dataclass(frozen=True)
class Prepared:
    """Per-(task, gamma) artefacts computed in the prepare stage (paths only: workers reload them)."""

    data_path: str
    policy_path: str
    policy_id: str
    gt_path: str


class ObsPolicy:
    """Calls a policy on the observation part ``state[:, :obs_dim]`` of GHM states.

    Why: the quadruped's GHM state (83-D) is the observation (78) followed by the root height and
    quaternion; TD3 policies take observations. For the other domains the slice is the identity.
    """

    def __init__(self, policy: Any, obs_dim: int) -> None:
        self.policy, self.obs_dim = policy, int(obs_dim)

    def __call__(self, states: Any) -> Any:
        return self.policy(states[:, : self.obs_dim])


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


@flush_denormals()
def run_row(job: RowJob, where: dict[str, Any] | None = None) -> dict[str, Any]:
    """Worker entry point (an executor's row function): never raises; returns
    ``{"row_id", "status": "done"|"error", ...}``. ``where``: the executor, node and attempt, kept in the row;
    its ``device``, when the executor gives one (the GPU slot this row took), is where the row runs."""
    if where and where.get("device"):
        job = dataclasses.replace(job, device=str(where["device"]))
    torch.set_num_threads(max(1, job.threads))
    try:
        row = compute_row(job, where)
        return {"row_id": job.key.row_id, "status": "done", "row": row}
    except TdflowError as e:
        return {"row_id": job.key.row_id, "status": "error", "error": str(e)}
    except Exception as e:  # noqa: BLE001 - one failing row must not take the other workers' rows down
        return {"row_id": job.key.row_id, "status": "error", "error": f"{type(e).__name__}: {e}"}


def load_inputs(job: RowJob) -> tuple[Any, Any, Any]:
    """The env spec, the checked policy and the checked ground truth of a row."""
    spec = task_spec(job.key.task)
    policy = load_policy(job.prep.policy_path, task=job.key.task, obs_dim=spec.obs_dim, action_dim=spec.action_dim)
    gt = GroundTruth.load(job.prep.gt_path)  # a missing/corrupt cache file -> one-line TdflowError
    if gt.task != job.key.task or abs(gt.gamma - job.variant.gamma) > 1e-12 or gt.state_dim != spec.state_dim:
        raise TdflowError(f"ground truth {job.prep.gt_path} is for {gt.task} gamma={gt.gamma} "
                          f"(state_dim {gt.state_dim}), not {job.key.task} gamma={job.variant.gamma}")
    return spec, policy, gt


def check_model(ghm: Any, path: Path, key: RowKey, spec: Any, gamma: float) -> None:
    """A reloaded GHM must be this row's: same task, method, dimensions and gamma (else one-line error)."""
    meta = sidecar(path)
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


def job_fingerprint(job: RowJob) -> str:
    """The fingerprint of the GHM that ``job`` would train (its configs resolved, nothing trained; ``amp="auto"``
    resolved for the job's device, as a model's own fingerprint sees the precision it ran in)."""
    overrides = job.preset.row_overrides(job.key.method, job.variant)
    train_config, method_config = expected_configs(job.preset.ghm_preset, job.key.method, overrides)
    train_config["amp"] = resolve_amp(train_config["amp"], resolve_device(job.device), announce=False)
    return training_fingerprint(job.key.task, job.key.method, job.key.seed, job.variant.gamma, train_config,
                                method_config, job.prep.data_path, job.prep.policy_id)


def _model_fingerprint(ghm: Any, job: RowJob) -> str:
    """The fingerprint of a GHM as trained (from its saved configs, with the precision it ran in)."""
    return training_fingerprint(job.key.task, job.key.method, job.key.seed, ghm.gamma, trained_config(ghm.meta),
                                ghm.meta["method_config"], job.prep.data_path, job.prep.policy_id)


def train_or_load(job: RowJob, spec: Any, policy: Any) -> tuple[Any, float, bool]:
    """The row's GHM: reloaded from ``models/`` when present (checked: its row, sizes, and that it was trained
    with the settings this row asks for), else trained (resuming its checkpoint) and saved first."""
    out, key, v = Path(job.out), job.key, job.variant
    path = saved_model(out, key) or model_path(out, key)  # a model of an older run folder is a .pt file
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
        check_model_provenance(path, job_fingerprint(job))
        return ghm, 0.0, True
    t0 = time.perf_counter()
    data = load(job.prep.data_path, task=key.task).transitions()
    overrides = job.preset.row_overrides(key.method, v)
    # A training checkpoint every ~5 % of the run, so a row stopped part-way (Ctrl-C, a job scheduler's time
    # limit, a crash) continues from it on the next `tdflow run`, bit for bit as if it had not stopped (tested).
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


def keep_samples(ghm: Any, gt: Any, job: RowJob, num: int) -> str | None:
    """Model and ground-truth samples of the first ``num`` starts, for the figures (maze only)."""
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


def compute_row(job: RowJob, where: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train/reload, evaluate and write the row JSON atomically; returns the row."""
    started = time.strftime("%Y-%m-%dT%H:%M:%S")
    spec, policy, gt = load_inputs(job)
    ghm, train_s, reused = train_or_load(job, spec, policy)
    ev = job.preset.eval
    t0 = time.perf_counter()
    gen = torch.Generator(device=ghm.device).manual_seed(job.key.seed)
    res = evaluate(ghm, gt, num_samples=ev.num_samples, metrics=ev.metrics, generator=gen, progress=job.progress)
    eval_s = time.perf_counter() - t0
    samples = keep_samples(ghm, gt, job, ev.keep_samples)
    side = sidecar(model_path(Path(job.out), job.key))
    row = {
        "format": ROW_FORMAT, "key": dataclasses.asdict(job.key), **dataclasses.asdict(job.key),
        "domain": domain_of(job.key.task), "gamma": job.variant.gamma,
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
        # where it ran: the executor, its node (Ray's node id, the host name locally) and the attempt
        "executor": dict(where or {"executor": "inline"}),
    }
    write_row(Path(job.out), job.key, row)
    if job.progress:
        print(f"[row] {job.key.row_id} done", file=sys.stderr)
    return row
