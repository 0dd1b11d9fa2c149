"""``tdflow bench exact``: every method on worlds whose successor measure is known exactly.

For each method it trains a GHM on the world's off-policy dataset with ``tdflow.train`` and reports,
on conditioning points drawn from the policy's occupancy (never the training set):
KL(m ‖ m̃)/dim (flows and diffusion), the EMD to exact samples, and that EMD's ratio to the one-step
predictor's (the exact P(.|s, a), i.e. a perfect gamma = 0 model), next to the best constant
Gaussian's EMD and the finite-sample floor (EMD between two exact sample sets).

Each (world, method, seed, settings) training + evaluation is one row of a row store (``runs.store``) under
``--run-dir`` (default ``runs/bench-exact``), run by an executor (``runs.executors``: ``--jobs`` local processes,
or Ray tasks with ``--executor ray``): ``rows/<world>__<method>__<settings hash>__s<seed>.json``, written
atomically. A second run with the same settings skips the finished rows (and a killed row resumes from its
training checkpoint); other settings are other rows, so one folder holds any number of settings.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

import tdflow
from tdflow.api import expected_configs
from tdflow.cliargs import out_dir, parse_set
from tdflow.devices import resolve_device
from tdflow.envs.toy import ExactWorld, RingWorld, make_world
from tdflow.errors import TdflowError
from tdflow.eval import exact as ex
from tdflow.experiments.cli import add_executor_arguments, executor_from
from tdflow.experiments.runner import dispatch, executor_for, raise_failed
from tdflow.methods import METHODS, get_method
from tdflow.runs.executors import Executor, LocalExecutor, Result
from tdflow.runs.store import (
    ROW_FORMAT,
    RowKey,
    read_row,
    row_path,
    training_fingerprint,
    versions,
    write_row,
)
from tdflow.training.checkpoint import resume_cadence
from tdflow.training.settings import check_settings
from tdflow.types import Transitions


@dataclass(frozen=True)
class ExactBenchConfig:
    world: str = "linear-gaussian"
    gamma: float = 0.95
    steps: int = 2_500
    dataset_size: int = 100_000
    eval_points: int = 32
    eval_samples: int = 512
    seed: int = 0
    preset: str = "cpu"
    device: str = "cpu"  # where the methods train; evaluation (exact samples, EMD, tests) runs on the CPU


# Sized so that all seven methods train in about 30 minutes on 2 CPU cores (measured: docs/methods.md).
BENCH_NET = {"widths": (128, 128), "cond_widths": (128,), "time_freq_dim": 64, "time_widths": (64, 64)}


def baselines(world: ExactWorld, s: torch.Tensor, a: torch.Tensor, gamma: float, n: int, seed: int) -> dict:
    """EMDs of the one-step predictor, the best constant Gaussian and the two-sample floor."""
    g = torch.Generator().manual_seed(seed + 1)
    one = ex.emd_to_exact(world, lambda s_, a_, n_: world.one_step_sample(s_, a_, n_, g), s, a, gamma, n, g)
    mean, cov = ex.fit_constant_gaussian(world, s, a, gamma, 4 * n, g)
    const = ex.emd_to_exact(world, ex.gaussian_sampler(mean, cov, g), s, a, gamma, n, g)
    floor = ex.emd_to_exact(world, lambda s_, a_, n_: world.successor_sample(s_, a_, gamma, n_, g), s, a, gamma, n, g)
    return {"one_step": one, "constant_gaussian": const, "floor": floor}


def evaluate_ghm(ghm: tdflow.GHM, world: ExactWorld, s: torch.Tensor, a: torch.Tensor, gamma: float, n: int,
                 seed: int, kl_samples: int | None = None) -> dict:
    """KL/dim (if the model has a density) and EMD of one GHM against the exact successor measure."""
    g = torch.Generator().manual_seed(seed + 2)
    # a GHM trained on a GPU answers on its device; the exact side and the metrics are CPU tensors
    out: dict[str, Any] = {"emd": ex.emd_to_exact(world, lambda s_, a_, n_: ghm.sample(s_, a_, n_, seed=seed).cpu(),
                                                  s, a, gamma, n, g)}
    if ghm.has_density:
        out["kl_per_dim"] = ex.kl_per_dim(world, lambda *xs, **kw: ghm.log_prob(*xs, **kw).cpu(), s, a, gamma,
                                          kl_samples or n, g)
    if isinstance(world, RingWorld):  # the mass on each mode against the exact weights
        out["modes"] = ex.ring_mode_test(world, ghm.sample(s, a, n, seed=seed + 3).cpu(), s, a, gamma)
    return out


def exact_future_data(world: ExactWorld, data: Transitions, gamma: float, seed: int) -> Transitions:
    """MC-CFM's training pairs on an exact world: the dataset's ``(s, a)`` with ``next_obs`` replaced by one exact
    sample ``X ~ m^π(·|s, a)`` each (``world.successor_sample``), the data convention of ``tdflow.methods.mc_cfm``.

    This is the *oracle* of the bench: the same conditions, network and budget as the TD methods, but regression
    on exact targets, so no bootstrap and no compounding of the model's own errors. Only an exact world can give
    it for off-policy ``(s, a)`` (a simulator's Monte-Carlo futures need on-policy rollouts from each state)."""
    g = torch.Generator().manual_seed(20_000 + seed)
    future = world.successor_sample(data.obs, data.action, gamma, 1, g)[0]
    return Transitions(obs=data.obs, action=data.action, next_obs=future.to(data.obs.dtype))


def _setup(cfg: ExactBenchConfig):
    world = make_world(cfg.world)
    s, a = ex.evaluation_points(world, cfg.eval_points, torch.Generator().manual_seed(10_000 + cfg.seed))
    return world, s, a


def run_one(cfg: ExactBenchConfig, method: str, progress: bool = True, threads: int | None = None,
            checkpoint: Path | None = None, **overrides) -> dict:
    """Train one method on the world's dataset and evaluate it (a separate process can run this).

    ``checkpoint``: a training checkpoint every ~5 % of the steps there, resumed from if it exists (a row
    whose worker died continues where it stopped; the cadence does not change what is trained)."""
    if threads is not None:
        torch.set_num_threads(threads)
    world, s, a = _setup(cfg)
    data = world.dataset(cfg.dataset_size, seed=cfg.seed)
    if get_method(method).trains_on_futures:  # the oracle regresses on exact futures (see exact_future_data)
        data = exact_future_data(world, data, cfg.gamma, cfg.seed)
    if checkpoint is not None:  # a --set checkpoint_every=... of the user's wins over the ~5 % cadence
        overrides = {**resume_cadence(cfg.preset, {**overrides, "steps": cfg.steps}), **overrides,
                     "checkpoint": checkpoint, "resume": True}
    t0, c0 = time.perf_counter(), time.process_time()
    ghm = tdflow.train(data, world.policy, method=method, gamma=cfg.gamma, steps=cfg.steps, seed=cfg.seed,
                       device=cfg.device, preset=cfg.preset, progress=progress, **overrides)
    res = {"method": method, "train_seconds": time.perf_counter() - t0, "train_cpu_seconds": time.process_time() - c0,
           "ema": ghm.meta["ema"]}
    res.update(evaluate_ghm(ghm, world, s, a, cfg.gamma, cfg.eval_samples, cfg.seed))
    return res


# ------------------------------------------------------------------------------------------- rows
# What a finished row must hold (runs.store.check_row_shape), with its JSON type.
EXACT_ROW_FIELDS: dict[str, type] = {"world": str, "method": str, "seed": int, "result": dict}


@dataclass(frozen=True)
class ExactJob:
    """One row: a method trained and evaluated on the world of ``cfg`` with ``overrides``."""

    key: RowKey
    out: str
    cfg: ExactBenchConfig
    method: str
    overrides: tuple[tuple[str, Any], ...]
    fingerprint: str
    progress: bool = False
    threads: int | None = 1


def exact_key(cfg: ExactBenchConfig, method: str, overrides: dict[str, Any]) -> tuple[RowKey, str]:
    """The row key of ``method`` under ``cfg`` and ``overrides``, and its training fingerprint.

    The key's variant is a hash of the training fingerprint (``runs.store.training_fingerprint``: the resolved
    configs as requested, the world's dataset and policy) and the evaluation's size, so changed settings make a
    new row instead of reusing one; ``amp="auto"`` stays unresolved (what the hardware picks is not a setting).
    """
    train, mcfg = expected_configs(cfg.preset, method, {**overrides, "steps": cfg.steps})
    fp = training_fingerprint(cfg.world, method, cfg.seed, cfg.gamma, train, mcfg,
                              f"exact:{cfg.world}:{cfg.dataset_size}", f"exact:{cfg.world}")
    blob = json.dumps({"train": fp, "eval_points": cfg.eval_points, "eval_samples": cfg.eval_samples}, sort_keys=True)
    variant = hashlib.sha256(blob.encode()).hexdigest()[:12]
    return RowKey("bench-exact", cfg.preset, cfg.world, method, cfg.seed, variant), fp


def exact_row(job: ExactJob, where: dict[str, Any] | None = None) -> Result:
    """The bench's row function on an executor (``runs.executors``' contract): never raises, writes its row."""
    try:
        out = Path(job.out)
        ckpt = out / "checkpoints" / f"{job.key.row_id}.ckpt"
        res = run_one(job.cfg, job.method, job.progress, job.threads, checkpoint=ckpt, **dict(job.overrides))
        row = {"format": ROW_FORMAT, "key": asdict(job.key), "world": job.cfg.world, "method": job.method,
               "seed": job.cfg.seed, "config": asdict(job.cfg), "overrides": dict(job.overrides),
               "train_fingerprint": job.fingerprint, "result": res, "versions": versions(),
               "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
               # where it ran: the executor, its node (Ray's node id, the host name locally) and the attempt
               "executor": dict(where or {"executor": "inline"})}
        write_row(out, job.key, row)
        ckpt.unlink(missing_ok=True)  # the row replaces it
        return {"row_id": job.key.row_id, "status": "done", "row": row}
    except TdflowError as e:
        return {"row_id": job.key.row_id, "status": "error", "error": str(e)}
    except Exception as e:  # noqa: BLE001 - one failing row must not take the other workers' rows down
        return {"row_id": job.key.row_id, "status": "error", "error": f"{type(e).__name__}: {e}"}


def _line(r: Result) -> str:
    if r["status"] != "done":
        return f"{r['row_id']}: FAILED: {r['error']}"
    res = r["row"]["result"]
    return f"{r['row_id']}: EMD {res['emd']:.4f} (train {res['train_seconds']:.0f} s)"


def run_exact(cfg: ExactBenchConfig, methods: list[str], progress: bool = True, jobs: int = 1,
              run_dir: Path | str | None = None, executor: Executor | None = None, **overrides) -> dict:
    """Train and evaluate ``methods`` as rows of the row store in ``run_dir`` (finished rows are read back, not
    rerun; ``None``: a temporary folder, nothing kept), on ``executor`` (default ``jobs`` local processes, one
    thread each when ``jobs > 1``).

    Returns ``{"config": ..., "baselines": ..., "rows": [...]}``.
    """
    world, s, a = _setup(cfg)
    base = baselines(world, s, a, cfg.gamma, cfg.eval_samples, cfg.seed)
    with contextlib.ExitStack() as stack:
        out = (Path(run_dir) if run_dir is not None
               else Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="tdflow-exact-"))))
        results: dict[str, dict[str, Any]] = {}
        pending: list[tuple[str, RowKey, str]] = []
        for m in methods:
            key, fp = exact_key(cfg, m, overrides)
            row = read_row(row_path(out, key), key, EXACT_ROW_FIELDS)
            if row is None:
                pending.append((m, key, fp))
            else:
                results[m] = row["result"]
        if run_dir is not None:
            print(f"[exact] {cfg.world}: {len(methods)} rows, {len(methods) - len(pending)} already done, "
                  f"{len(pending)} to run -> {out}", flush=True)
        if pending:
            executor = executor_for(executor, jobs, len(pending))
            # `jobs == 1` inline: this process's threads and its progress bar, as the bench always ran; otherwise
            # one thread per row and no bar, also where a lone pending row ends up inline (the same numbers as in
            # a worker process, as the bench gave with --jobs > 1)
            solo = jobs <= 1 and isinstance(executor, LocalExecutor) and executor.jobs == 1
            job_list = [ExactJob(k, str(out), cfg, m, tuple(overrides.items()), fp, progress and solo,
                                 None if solo else 1) for m, k, fp in pending]
            done = dispatch(job_list, executor, exact_row, _line, "[exact] rows")
            raise_failed([r for r in done if r["status"] != "done"], len(pending))
            results.update({r["row"]["method"]: r["row"]["result"] for r in done})
    rows = [dict(results[m]) for m in methods]
    for r in rows:
        r["emd_ratio_one_step"] = r["emd"] / base["one_step"]
    return {"config": asdict(cfg), "baselines": base, "rows": rows}


def format_table(result: dict) -> str:
    b = result["baselines"]
    c = result["config"]
    lines = [f"world={c['world']} gamma={c['gamma']} steps={c['steps']} seed={c['seed']} preset={c['preset']} "
             f"eval={c['eval_points']} points x {c['eval_samples']} samples",
             f"baselines (EMD, sq. Euclidean): one-step {b['one_step']:.4f} | constant Gaussian "
             f"{b['constant_gaussian']:.4f} | two-sample floor {b['floor']:.4f}",
             f"{'method':10s} {'KL/dim':>9s} {'EMD':>9s} {'EMD/one-step':>13s} {'ema':>7s} {'train s':>8s} {'cpu s':>7s}"]
    for r in result["rows"]:
        kl = f"{r['kl_per_dim']:.4f}" if "kl_per_dim" in r else "—"
        lines.append(f"{r['method']:10s} {kl:>9s} {r['emd']:9.4f} {r['emd_ratio_one_step']:13.3f} "
                     f"{r['ema']:7.4f} {r['train_seconds']:8.1f} {r['train_cpu_seconds']:7.1f}")
    if any("modes" in r for r in result["rows"]):
        lines.append(f"ring modes: {'method':10s} {'TV':>6s} {'off ring':>8s} {'modes hit':>9s} {'p<0.01':>7s} "
                     f"{'median p':>9s} {'unif mix':>8s} {'TV left':>7s}  (chi-square per condition against the "
                     "exact blob weights; the uniform component's share and the TV once it is allowed for)")
        for r in result["rows"]:
            if "modes" in r:
                m = r["modes"]
                mix = (f"{m['uniform_mix']:8.3f} {m['tv_unmixed']:7.3f}" if "uniform_mix" in m  # rows of before
                       else f"{'—':>8s} {'—':>7s}")
                lines.append(f"            {r['method']:10s} {m['tv']:6.3f} {m['off_ring']:8.3f} {m['modes_hit']:9.2f} "
                             f"{m['frac_p_below_0.01']:7.2f} {m['median_p']:9.2g} {mix}")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = ExactBenchConfig()
    p.add_argument("--world", default=d.world, choices=["linear-gaussian", "ring"],
                   help=f"the exact world (default {d.world})")
    p.add_argument("--gamma", type=float, default=d.gamma, help=f"discount in (0, 1) (default {d.gamma})")
    p.add_argument("--steps", type=int, default=d.steps, help=f"training steps per method (default {d.steps})")
    p.add_argument("--methods", default="all", help="comma-separated names, or 'all' (every method but mc-cfm; name mc-cfm for "
                        "the oracle: flow matching on exact successor samples at the dataset's conditions)")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed of the data, training and evaluation (default {d.seed})")
    p.add_argument("--preset", default=d.preset, help=f"tdflow.config preset the methods train with (default {d.preset})")
    p.add_argument("--eval-points", type=int, default=d.eval_points,
                   help=f"(s, a) conditions the exact successor measure is compared at (default {d.eval_points})")
    p.add_argument("--eval-samples", type=int, default=d.eval_samples,
                   help=f"model and exact samples per condition (default {d.eval_samples})")
    p.add_argument("--amp", default="auto", choices=["auto", "none", "bf16"],
                   help="training precision (TrainConfig.amp; auto = bf16 where the hardware runs it faster)")
    p.add_argument("--ema", type=float, default=None, help="target rate (default: auto_ema)")
    p.add_argument("--horizon-warmup", type=float, default=0.0,
                   help="horizon curriculum over this fraction of the steps (TrainConfig.horizon_warmup; 0 = off)")
    p.add_argument("--gamma-start", type=float, default=0.9, help="the curriculum's first discount")
    p.add_argument("--jobs", type=int, default=2,
                   help="rows (methods) run in parallel with --executor local, one thread each (default 2)")
    p.add_argument("--paper-net", action="store_true", help="use the preset's network instead of the bench's")
    p.add_argument("--device", default=d.device,
                   help="where the methods train: cpu, cuda or auto (default cpu); the evaluation runs on the CPU")
    p.add_argument("--out", type=Path, default=None, help="write the result as JSON here")
    p.add_argument("--run-dir", type=out_dir, default=None,
                   help="row store of the runs: one JSON row per (world, method, seed, settings); a rerun skips "
                        "finished rows (default runs/bench-exact)")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="FIELD=VALUE",
                   help="override one training, network or method setting (checked by tdflow.train), e.g. "
                        "--set lr=1e-4 (repeatable; values are JSON where they parse)")
    add_executor_arguments(p)


def run(args: argparse.Namespace) -> int:
    methods = ([m for m, cls in METHODS.items() if not cls.trains_on_futures] if args.methods == "all"
               else args.methods.split(","))
    cfg = ExactBenchConfig(world=args.world, gamma=args.gamma, steps=args.steps, seed=args.seed,
                           preset=args.preset, eval_points=args.eval_points, eval_samples=args.eval_samples,
                           device=str(resolve_device(args.device, "--device")))
    overrides: dict[str, Any] = {} if args.paper_net else dict(BENCH_NET)
    overrides["amp"] = args.amp
    if args.ema is not None:
        overrides["ema"] = args.ema
    if args.horizon_warmup > 0:
        overrides.update(horizon_warmup=args.horizon_warmup, gamma_start=args.gamma_start)
    settings = parse_set(args.settings)
    for reserved in ("steps", "seed", "gamma", "method", "preset"):
        if reserved in settings:
            raise TdflowError(f"--set {reserved}=...: use --{reserved.replace('method', 'methods')} instead")
    overrides.update(settings)
    for m in methods:  # every method's settings checked before any training, as tdflow.train checks them
        check_settings(cfg.preset, m, overrides)
    run_dir = Path(args.run_dir) if args.run_dir else Path("runs") / "bench-exact"
    result = run_exact(cfg, methods, jobs=args.jobs, run_dir=run_dir, executor=executor_from(args, args.jobs),
                       **overrides)
    print(format_table(result))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2))
    return 0
