"""``tdflow bench ogbench --preset cpu``: OGBench pointmaze-medium end to end (docs/ogbench.md).

1. Data: ``tdflow collect ogbench-pointmaze-medium --algo oracle-noisy`` (OGBench's navigate recipe,
   generated locally in the package's simulator), cached under ``<cache>/data``.
2. Evaluation policies: the waypoint oracle of each of the maze's 5 tasks, distilled into a tdflow policy
   file (:mod:`tdflow.policies.waypoint`); its success rate on each task, in the simulator.
3. Monte-Carlo ground truth of the row tasks' policies (:func:`tdflow.eval.ground_truth`, cached).
4. GHM rows (TD²-CFM and TD-CFM by default, 3 seeds) through the experiment rows (``tdflow.experiments.rows``:
   training, checkpoints, evaluation of EMD, NLL and MSE(V), one JSON per row; finished rows are skipped).
5. The table (mean and 95 % BCa interval over seeds; values only below 3 seeds) and, with ``--report DIR``,
   ``DIR/ogbench-pointmaze-medium-<preset>.md`` and ``.csv``.

The rows' preparation lives here, not in ``tdflow run``: the runner trains a TD3 policy per task, while this
benchmark's evaluation policies are the maze's oracles.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdflow.data.collect import CollectConfig, collect
from tdflow.envs.ogbench import WaypointPolicy, success_rate
from tdflow.eval import ground_truth
from tdflow.eval.ground_truth import GroundTruthKey
from tdflow.experiments.presets import TD2_CFM_CPU as _TD2_CPU
from tdflow.experiments.presets import DataSpec, EvalSpec, ExperimentPreset, PolicySpec, Variant
from tdflow.experiments.report import load_rows
from tdflow.experiments.rows import Prepared, RowJob, RowKey, run_row
from tdflow.experiments.stats import bootstrap_ci
from tdflow.policies import load_policy
from tdflow.policies.waypoint import DistillConfig, distill_waypoint

DOMAIN = "ogbench-pointmaze-medium"
TASKS = tuple(f"{DOMAIN}-task{k}" for k in range(1, 6))
METHODS = ("td2-cfm", "td-cfm")
_NET = (("batch_size", 128), ("widths", (128, 128, 128)), ("cond_widths", (128, 128)))

# cpu: sized from measured costs on a 2-core AVX2 EPYC shared with other jobs (docs/ogbench.md): 1000 GHM steps
# (the demo's net: batch 128, 128 wide; its horizon curriculum 10 -> 100 over the first half, since short runs
# gain from it), TD²-CFM's bootstrap in 2 midpoint steps (as every cpu preset), 100k navigate steps, 32 starts
# x 256 samples. The rows run on task3, the task whose goal is nearest its start (~85 steps): at 1500 steps a
# TD²-CFM row on task1 (goal ~145 steps away) had an effective horizon of 42 steps and put no mass at the goal.
PRESETS: dict[str, ExperimentPreset] = {
    "cpu": ExperimentPreset(
        "ogbench", "cpu", tasks=(TASKS[2],), methods=METHODS, seeds=3, variants=(Variant("g0.99", 0.99),),
        ghm_preset="cpu", ghm_overrides=(("steps", 1000), *_NET, ("horizon_warmup", 0.5), ("gamma_start", 0.9)),
        method_overrides=(("td2-cfm", _TD2_CPU),),
        data=DataSpec(algo="oracle-noisy", steps=100_000, preset="cpu"), policy=PolicySpec("waypoint-bc"),
        eval=EvalSpec(num_starts=32, num_samples=256, horizon=1000, keep_samples=0),
        note="ogbench cpu: pointmaze-medium task3, 1000 GHM steps (batch 128, 128 wide, horizon curriculum "
             "10 -> 100 over the first half; TD²-CFM's bootstrap in 2 midpoint steps), 100k oracle-noisy steps, "
             "waypoint oracle distilled to a policy file, 32 starts x 256 samples"),
    # paper: the paper's GHM settings (Table 5: 3M steps, batch 1024, width 512) and protocol (64 x 2048) on all
    # 5 tasks, with OGBench's dataset size (1M navigate transitions). Not run here.
    "paper": ExperimentPreset(
        "ogbench", "paper", tasks=TASKS, methods=METHODS, seeds=3, variants=(Variant("g0.99", 0.99),),
        ghm_preset="paper", data=DataSpec(algo="oracle-noisy", steps=1_000_000, preset="paper"),
        policy=PolicySpec("waypoint-bc"), eval=EvalSpec(keep_samples=0),
        note="ogbench paper: pointmaze-medium tasks 1-5, the paper's GHM settings (Table 5), 1M oracle-noisy "
             "steps (OGBench's navigate size), 64 starts x 2048 samples, horizon 1000, 3 seeds"),
    "tiny": ExperimentPreset(
        "ogbench", "tiny", tasks=(TASKS[0],), methods=METHODS, seeds=1, variants=(Variant("g0.99", 0.99),),
        ghm_preset="tiny", ghm_overrides=(("steps", 20),), data=DataSpec(algo="oracle-noisy", steps=1000, preset="tiny"),
        policy=PolicySpec("waypoint-bc", steps=50),
        eval=EvalSpec(num_starts=2, num_samples=32, horizon=30, keep_samples=0),
        note="ogbench tiny: for tests only; the numbers mean nothing"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=tuple(PRESETS), default="cpu", help="cpu (default), paper or tiny (tests)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default: the preset's, 3)")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma list of GHM methods (default td2-cfm,td-cfm)")
    parser.add_argument("--out", default=None, help="run folder (default runs/ogbench-<preset>)")
    parser.add_argument("--cache", default=None, help="cache folder (default $TDFLOW_CACHE or runs/cache)")
    parser.add_argument("--device", default="cpu", help="torch device of the GHMs (default cpu)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per task for the success rates (default 10)")
    parser.add_argument("--report", default=None, metavar="DIR", help="also write the markdown and csv report into DIR")
    parser.add_argument("--report-only", action="store_true", help="only print (and write) the report of the rows there")


def data_folder(cache: Path, spec: DataSpec) -> Path:
    return cache / "data" / f"{DOMAIN}-{spec.algo}-{spec.steps}-s{spec.seed}"


def ensure_data(cache: Path, spec: DataSpec) -> tuple[Path, float]:
    """The navigate dataset (collected once; ``metadata.json`` marks a finished one)."""
    folder = data_folder(cache, spec)
    if (folder / "metadata.json").is_file():
        return folder, 0.0
    t0 = time.perf_counter()
    print(f"[data] collecting {spec.steps} {DOMAIN} steps ({spec.algo}) into {folder}", flush=True)
    collect(CollectConfig(DOMAIN, spec.algo, spec.steps, folder, seed=spec.seed), progress=sys.stderr.isatty())
    return folder, time.perf_counter() - t0


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def ensure_policy(task: str, spec: PolicySpec, cache: Path, episodes: int) -> tuple[Path, str, dict[str, Any]]:
    """The distilled waypoint oracle of ``task`` (cached by its settings) and its measured success rate."""
    cfg = DistillConfig() if spec.steps is None else DistillConfig(steps=spec.steps)
    tag = hashlib.sha256(json.dumps(asdict(cfg), sort_keys=True).encode()).hexdigest()[:8]
    path = cache / "policies" / f"{task}__waypoint-bc-{tag}__s{spec.seed}.safetensors"
    info_path = path.with_suffix(".json")
    if path.is_file() and info_path.is_file():
        load_policy(path, task=task)
        return path, f"file:{path.name}:{_sha(path)}", json.loads(info_path.read_text())
    t0 = time.perf_counter()
    print(f"[policy] distilling the waypoint oracle of {task} ({cfg.steps} steps)", flush=True)
    pol = distill_waypoint(task, cfg, seed=spec.seed)
    pol.save(path)
    train_s = time.perf_counter() - t0
    ours = success_rate(task, pol, episodes=episodes, seed=1000)
    oracle = success_rate(task, WaypointPolicy.for_task(task), episodes=episodes, seed=1000)
    info = {"task": task, "policy": "waypoint-bc", "config": asdict(cfg), "seed": spec.seed, "train_s": train_s,
            "heldout_mse": pol.meta["train"]["heldout_mse"], "episodes": episodes,
            "success": ours["success"], "first_hit_mean": ours["first_hit_mean"],
            "return_mean": ours["steps_at_goal_mean"], "oracle_success": oracle["success"],
            "oracle_first_hit_mean": oracle["first_hit_mean"]}
    info_path.write_text(json.dumps(info, indent=1))
    return path, f"file:{path.name}:{_sha(path)}", info


def run_rows(preset: ExperimentPreset, out: Path, cache: Path, methods: list[str], seeds: int, device: str,
             threads: int, episodes: int) -> dict[str, dict[str, Any]]:
    """Prepare and run every unfinished row; returns the policy summaries of the 5 tasks."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "preset.json").write_text(json.dumps({"name": preset.name, "preset": preset.to_dict()}, indent=1,
                                                default=str))
    data, data_s = ensure_data(cache, preset.data)
    print(f"[data] {data} ({data_s:.0f} s)", flush=True)
    policies = {t: ensure_policy(t, preset.policy, cache, episodes) for t in TASKS}
    summary = {t: {**info, "path": str(p), "policy_id": pid} for t, (p, pid, info) in policies.items()}
    (out / "tasks.json").write_text(json.dumps(summary, indent=1))
    for t, info in summary.items():
        print(f"[policy] {t}: success {info['success']:.2f} over {info['episodes']} episodes "
              f"(first hit at step {info['first_hit_mean']:.0f}; the oracle itself: {info['oracle_success']:.2f})",
              flush=True)
    ev = preset.eval
    for task in preset.tasks:
        for v in preset.variants:
            path, pid, info = policies[task]
            t0 = time.perf_counter()
            ground_truth(task, load_policy(path, task=task), v.gamma, seed=ev.gt_seed, policy_id=pid,
                         num_starts=ev.num_starts, horizon=ev.horizon, num_samples=ev.num_samples,
                         cache_dir=cache / "ground_truth", keep_trajectory=True, progress=sys.stderr.isatty())
            key = GroundTruthKey(task=task, policy_id=pid, gamma=float(v.gamma), seed=ev.gt_seed,
                                 num_starts=ev.num_starts, num_samples=ev.num_samples, horizon=ev.horizon)
            stem = cache / "ground_truth" / key.filename()
            print(f"[ground truth] {task} gamma={v.gamma}: {stem.name} ({time.perf_counter() - t0:.0f} s)", flush=True)
            prep = Prepared(str(data), str(path), pid, str(stem))
            for seed in range(seeds):  # seed-major: a run stopped part-way has every method at its first seeds
                for m in methods:
                    key_ = RowKey(preset.experiment, preset.scale, task, m, seed, v.name)
                    if (out / "rows" / f"{key_.row_id}.json").is_file():
                        print(f"[row] {key_.row_id}: done before", flush=True)
                        continue
                    job = RowJob(key_, v, preset, prep, str(out), threads, device, progress=sys.stderr.isatty(),
                                 extra=(("policy_returns", info),))
                    t0 = time.perf_counter()
                    r = run_row(job)
                    if r["status"] != "done":
                        print(f"[row] {key_.row_id}: FAILED: {r['error']}", flush=True)
                        continue
                    m_ = r["row"]["metrics"]
                    print(f"[row] {key_.row_id}: EMD {m_.get('emd_euclidean'):.4f} NLL {m_.get('nll'):.3f} "
                          f"MSE(V) {m_.get('mse_v'):.4g} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return summary


def _git() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5,
                              cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def report_lines(out: Path, preset: ExperimentPreset) -> tuple[list[str], list[dict[str, Any]]]:
    """The markdown report and the per-row csv records of the rows in ``out``."""
    rows = sorted(load_rows(out), key=lambda r: (r["method"], r["seed"]))
    tasks = json.loads((out / "tasks.json").read_text()) if (out / "tasks.json").is_file() else {}
    recs = [{"task": r["task"], "method": r["method"], "seed": r["seed"],
             **{k: r["metrics"].get(k) for k in ("emd_euclidean", "emd_sqeuclidean", "nll", "mse_v", "v_ghm_mean",
                                                 "v_mc_mean")},
             "train_s": round(r["timings"]["train_s"], 1), "eval_s": round(r["timings"]["eval_s"], 1),
             "git": r.get("versions", {}).get("git")} for r in rows]
    lines = [f"# OGBench pointmaze-medium, preset {preset.scale}", "",
             f"Generated by `tdflow bench ogbench --preset {preset.scale}` on {time.strftime('%Y-%m-%d')} at commit "
             f"{_git()} (rows record their own commit in the csv). {preset.note}.", "",
             "## Evaluation policies (distilled waypoint oracles): success rate in the simulator", "",
             "| task | success | episodes | mean first-hit step | the oracle itself |", "|---|---|---|---|---|"]
    for t, i in tasks.items():
        lines.append(f"| {t} | {i['success']:.2f} | {i['episodes']} | {i['first_hit_mean']:.0f} | "
                     f"{i['oracle_success']:.2f} |")
    lines += ["", "## GHMs against the Monte-Carlo ground truth (gamma 0.99)", ""]
    if rows:
        ev = rows[0]["eval"]
        lines.append(f"{ev['num_starts']} starts x {ev['num_samples']} samples, horizon {ev['horizon']}. Mean [95 % "
                     f"BCa interval over seeds]; with fewer than 3 seeds the values and no interval.")
    lines += ["", "| method | n | EMD (W1) | NLL | MSE(V) |", "|---|---|---|---|---|"]
    means: dict[str, float] = {}
    cis: dict[str, Any] = {}
    for m in dict.fromkeys(r["method"] for r in recs):
        cells = []
        sel = [r for r in recs if r["method"] == m]
        for k in ("emd_euclidean", "nll", "mse_v"):
            vals = np.array([r[k] for r in sel if r[k] is not None], dtype=np.float64)
            cells.append(bootstrap_ci(vals).format(with_n=False) if len(vals) else "—")
            if k == "mse_v" and len(vals):
                means[m] = float(vals.mean())
                cis[m] = bootstrap_ci(vals)
        lines.append(f"| {m} | {len(sel)} | " + " | ".join(cells) + " |")
    lines += ["", "Per seed:", "", "| method | seed | EMD (W1) | NLL | MSE(V) | V̂ mean | V_MC mean | train s | eval s |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in recs:
        lines.append(f"| {r['method']} | {r['seed']} | {r['emd_euclidean']:.4f} | {r['nll']:.3f} | {r['mse_v']:.4g} | "
                     f"{r['v_ghm_mean']:.3f} | {r['v_mc_mean']:.3f} | {r['train_s']:.0f} | {r['eval_s']:.0f} |")
    if "td2-cfm" in means and "td-cfm" in means:
        a, b = means["td2-cfm"], means["td-cfm"]
        ratio = f"; ratio TD-CFM / TD²-CFM = {b / a:.3g}" if a > 0 else ""
        x, y = cis["td2-cfm"], cis["td-cfm"]
        if x.has_interval and y.has_interval:
            sep = ("the 95 % intervals are disjoint" if x.hi < y.lo or y.hi < x.lo
                   else "the 95 % intervals overlap, so the seeds do not separate the two")
        else:
            sep = "no intervals (fewer than 3 seeds)"
        lines += ["", f"Acceptance: TD²-CFM's mean MSE(V) {a:.4g} {'<' if a < b else '>='} TD-CFM's {b:.4g} "
                      f"({'met' if a < b else 'NOT met'}{ratio}); {sep}."]
    return lines, recs


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    torch.set_flush_denormal(True)
    preset = PRESETS[args.preset]
    out = Path(args.out) if args.out else Path("runs") / f"ogbench-{args.preset}"
    if not args.report_only:
        env_cache = os.environ.get("TDFLOW_CACHE")
        cache = Path(args.cache) if args.cache else Path(env_cache).expanduser() if env_cache else Path("runs/cache")
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        run_rows(preset, out, cache, methods, args.seeds or preset.seeds, args.device, args.threads, args.episodes)
    lines, recs = report_lines(out, preset)
    print("\n" + "\n".join(lines))
    if args.report:
        d = Path(args.report)
        d.mkdir(parents=True, exist_ok=True)
        stem = d / f"{DOMAIN}-{args.preset}"
        stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
        with open(stem.with_suffix(".csv"), "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(recs[0]) if recs else ["task"])
            w.writeheader()
            w.writerows(recs)
        print(f"\nreport: {stem.with_suffix('.md')} and {stem.with_suffix('.csv')}")
    return 0
