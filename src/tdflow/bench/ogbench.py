"""``tdflow bench ogbench --preset cpu [--maze medium|large]``: an OGBench point maze end to end (docs/ogbench.md).

1. Data: ``tdflow collect ogbench-pointmaze-<maze> --algo oracle-noisy`` (OGBench's navigate recipe,
   generated locally in the package's simulator), cached under ``<cache>/data`` (:func:`tdflow.runs.cache.ensure_data`).
2. Evaluation policies: the waypoint oracle of each of the maze's 5 tasks, distilled into a tdflow policy
   file (:func:`tdflow.runs.cache.ensure_waypoint_policy`); its success rate on each task, in the simulator.
3. Monte-Carlo ground truth of the row tasks' policies (:func:`tdflow.runs.cache.ensure_ground_truth`, cached).
4. GHM rows (TD²-CFM and TD-CFM by default, 3 seeds) through the experiment rows (``tdflow.experiments.rows``:
   training, checkpoints, evaluation of EMD, NLL and MSE(V), one JSON per row; finished rows are skipped).
5. The table (mean and 95 % BCa interval over seeds; values only below 3 seeds) and, with ``--report DIR``,
   ``DIR/ogbench-pointmaze-<maze>-<preset>.md`` and ``.csv``.

The run folder (``--out``) may hold both mazes' rows: ``tasks.json`` holds the policies of both, and each maze
records its preset in ``preset-<maze>.json`` (:func:`record_preset`; another preset of that maze is refused).

The presets are the ``ogbench`` (medium) and ``ogbench-large`` experiments of ``tdflow run``
(:mod:`tdflow.experiments.presets`), and the preparation is the runner's cache; the benchmark adds the success
table of all 5 tasks' policies and the acceptance line of TD²-CFM against TD-CFM.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdflow.cliargs import seed_list
from tdflow.devices import resolve_device
from tdflow.envs.ogbench import require_ogbench
from tdflow.errors import TdflowError
from tdflow.experiments.cli import add_set_argument, settings_from
from tdflow.experiments.presets import OGBENCH_MAZES, ExperimentPreset, get_preset, ogbench_tasks
from tdflow.experiments.report import load_rows
from tdflow.experiments.rows import Prepared, RowJob, RowKey, run_row
from tdflow.experiments.runner import seed_range
from tdflow.experiments.stats import bootstrap_ci
from tdflow.methods import METHODS as METHODS_ALL
from tdflow.policies import load_policy
from tdflow.runs.cache import default_cache, ensure_data, ensure_ground_truth, ensure_policy, policy_summary
from tdflow.runs.jsonio import atomic_write_json, read_json
from tdflow.runs.store import check_out_dir
from tdflow.training.precision import flush_denormals

METHODS = ("td2-cfm", "td-cfm")
SCALES = ("cpu", "paper", "tiny")
# --maze -> the experiment of tdflow run whose presets this benchmark runs
MAZE_EXPERIMENTS: dict[str, str] = {OGBENCH_MAZES[e].removeprefix("ogbench-pointmaze-"): e for e in OGBENCH_MAZES}


def bench_preset(maze: str, scale: str) -> ExperimentPreset:
    """The preset of ``--maze`` at ``--preset`` (the experiment ``ogbench`` or ``ogbench-large``)."""
    return get_preset(MAZE_EXPERIMENTS[maze], scale)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=SCALES, default="cpu", help="cpu (default), paper or tiny (tests)")
    parser.add_argument("--maze", choices=tuple(MAZE_EXPERIMENTS), default="medium",
                        help="which OGBench point maze: medium (default) or large")
    parser.add_argument("--seeds", type=seed_list, default=None, metavar="N|a,b|a-b",
                        help="N: seeds 0..N-1; or the seeds themselves, e.g. 3,4 or 0-2 or 0-2,7 (default: the "
                             "preset's, 3)")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma list of GHM methods (default td2-cfm,td-cfm)")
    parser.add_argument("--out", default=None,
                        help="run folder (default runs/ogbench-<preset>, for the large maze runs/ogbench-large-<preset>)")
    parser.add_argument("--cache", default=None, help="cache folder (default $TDFLOW_CACHE or runs/cache)")
    parser.add_argument("--device", default="cpu", help="torch device of the GHMs (default cpu)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per task for the success rates (default 10)")
    parser.add_argument("--report", default=None, metavar="DIR", help="also write the markdown and csv report into DIR")
    parser.add_argument("--report-only", action="store_true", help="only print (and write) the report of the rows there")
    add_set_argument(parser)


def preset_from(args: argparse.Namespace) -> ExperimentPreset:
    """The preset this run uses: ``--maze`` at ``--preset`` with the ``--set`` overrides (checked as ``tdflow run``
    and ``bench quality`` check them: one line for an unknown field or a value out of range, before any work)."""
    return settings_from(args, bench_preset(args.maze, args.preset))


def domain_of_preset(preset: ExperimentPreset) -> str:
    return OGBENCH_MAZES[preset.experiment]


def preset_record(out: Path, preset: ExperimentPreset) -> Path:
    """``out/preset-<maze>.json``: the record of the preset that the maze's rows in ``out`` belong to."""
    return out / f"preset-{domain_of_preset(preset).removeprefix('ogbench-pointmaze-')}.json"


def record_preset(out: Path, preset: ExperimentPreset) -> None:
    """Record ``preset`` for its maze in ``out`` (:func:`preset_record`), or refuse in one line a folder whose
    rows of that maze belong to another preset, or to the same preset with other ``--set`` overrides
    (:func:`tdflow.runs.store.check_out_dir`).

    One run folder may hold both mazes' rows, so each maze keeps its own record. A folder of an older tdflow has
    one ``preset.json``, of the maze that ran there last: when it names this maze's experiment it is this maze's
    record (checked; left as it is), else it says nothing about this maze.
    """
    old, settings = read_json(out / "preset.json"), dict(preset.settings)
    if not preset_record(out, preset).is_file() and str(old.get("name", "")).partition("/")[0] == preset.experiment:
        check_out_dir(out, preset.name, preset.to_dict(), settings)  # the file exists: it checks, writes nothing
    check_out_dir(out, preset.name, preset.to_dict(), settings, marker_name=preset_record(out, preset).name)


def run_rows(preset: ExperimentPreset, out: Path, cache: Path, methods: list[str], seeds: int | Sequence[int] | None,
             device: str, threads: int, episodes: int) -> dict[str, dict[str, Any]]:
    """Prepare and run every unfinished row; returns the policy summaries of the maze's 5 tasks."""
    domain = domain_of_preset(preset)
    out.mkdir(parents=True, exist_ok=True)
    record_preset(out, preset)
    data, data_s = ensure_data(domain, preset.data, cache)
    print(f"[data] {data} ({data_s:.0f} s)", flush=True)
    policies = {t: ensure_policy(t, preset.policy, data, cache, episodes) for t in ogbench_tasks(preset.experiment)}
    summary = {t: {**info, "path": str(p), "policy_id": pid} for t, (p, pid, info) in policies.items()}
    # one run folder may hold both mazes' rows (--out): each maze's tasks replace only their own entries
    atomic_write_json(out / "tasks.json", {**read_json(out / "tasks.json"), **summary})
    for t, info in summary.items():
        print(f"[policy] {t}: {policy_summary(info)}", flush=True)
    for task in preset.tasks:
        for v in preset.variants:
            path, pid, info = policies[task]
            t0 = time.perf_counter()
            stem = ensure_ground_truth(task, load_policy(path, task=task), pid, v.gamma, preset.eval, cache)
            print(f"[ground truth] {task} gamma={v.gamma}: {stem.name} ({time.perf_counter() - t0:.0f} s)", flush=True)
            prep = Prepared(str(data), str(path), pid, str(stem))
            for seed in seed_range(preset.seeds, seeds):  # seed-major: a run stopped part-way has every method at its first seeds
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
    """The markdown report and the per-row csv records of the rows of ``preset``'s maze in ``out``."""
    domain = domain_of_preset(preset)
    mine = set(ogbench_tasks(preset.experiment))
    rows = sorted((r for r in load_rows(out) if r["task"] in mine), key=lambda r: (r["method"], r["seed"]))
    tasks = {t: i for t, i in read_json(out / "tasks.json").items() if t in mine}
    recs = [{"task": r["task"], "method": r["method"], "seed": r["seed"],
             **{k: r["metrics"].get(k) for k in ("emd_euclidean", "emd_sqeuclidean", "nll", "mse_v", "v_ghm_mean",
                                                 "v_mc_mean")},
             "train_s": round(r["timings"]["train_s"], 1), "eval_s": round(r["timings"]["eval_s"], 1),
             "git": r.get("versions", {}).get("git")} for r in rows]
    maze = domain.removeprefix("ogbench-pointmaze-")
    command = (f"tdflow bench ogbench --preset {preset.scale}" + ("" if maze == "medium" else f" --maze {maze}")
               + "".join(f" --set {k}={json.dumps(v, separators=(',', ':'))}" for k, v in preset.settings))
    lines = [f"# OGBench pointmaze-{maze}, preset {preset.scale}", "",
             f"Generated by `{command}` on {time.strftime('%Y-%m-%d')} at commit "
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


@flush_denormals()
def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    preset = preset_from(args)  # a bad --set: one line, before any work
    domain = domain_of_preset(preset)
    default_out = "ogbench" if args.maze == "medium" else f"ogbench-{args.maze}"  # medium: the folder it always had
    out = Path(args.out) if args.out else Path("runs") / f"{default_out}-{args.preset}"
    if not args.report_only:
        cache = Path(args.cache) if args.cache else default_cache()
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        for m in methods:  # before any collection: a typo is one line, not a FAILED row after the preparation
            if m not in METHODS_ALL:
                raise TdflowError(f"--methods: unknown method {m!r}; choose from {', '.join(METHODS_ALL)}")
        if not methods:
            raise TdflowError("--methods: give at least one method")
        resolve_device(args.device, "--device")
        require_ogbench()  # without the package: its one line, before any work
        run_rows(preset, out, cache, methods, args.seeds, args.device, args.threads, args.episodes)
    lines, recs = report_lines(out, preset)
    print("\n" + "\n".join(lines))
    if args.report:
        d = Path(args.report)
        d.mkdir(parents=True, exist_ok=True)
        stem = d / f"{domain}-{args.preset}"
        stem.with_suffix(".md").write_text("\n".join(lines) + "\n")
        with open(stem.with_suffix(".csv"), "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(recs[0]) if recs else ["task"])
            w.writeheader()
            w.writerows(recs)
        print(f"\nreport: {stem.with_suffix('.md')} and {stem.with_suffix('.csv')}")
    return 0
