"""``tdflow bench quality --preset cpu``: maze loop, γ = 0.99, the 7 methods of Table 1, 3 seeds.

Runs the ``quality`` experiment through the runner (restartable: finished rows are skipped), then
prints each method's EMD (both costs), NLL and MSE(V) as mean and 95 % BCa bootstrap interval over seeds, the
ratio of each method's mean to TD²-CFM's (NLL: the difference, since NLLs can be negative), and the
issue's goal checks (TD²-CFM's MSE(V) ≥ 10× lower than TD-CFM's, the GAN's and the VAE's; TD²-CFM
has the lowest EMD).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdflow.cliargs import seed_list
from tdflow.eval.metrics import spread_ratio
from tdflow.experiments.cli import (
    _csv,
    add_executor_arguments,
    add_reuse_argument,
    add_set_argument,
    executor_from,
    parse_data,
    settings_from,
)
from tdflow.experiments.presets import get_preset
from tdflow.experiments.report import (
    COMPARED_METRICS,
    LABELS,
    METHOD_NAMES,
    METRICS,
    _method_key,
    cells,
    load_rows,
    n_cell,
)
from tdflow.experiments.runner import run_experiment
from tdflow.experiments.stats import MIN_N
from tdflow.runs.cache import default_cache

REF = "td2-cfm"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="cpu", help="cpu (default), paper, or tiny (tests)")
    parser.add_argument("--seeds", type=seed_list, default=None, metavar="N|a,b|a-b",
                        help="N: seeds 0..N-1; or the seeds themselves, e.g. 3,4 or 0-2 or 0-2,7 (default: the preset's, 3)")
    parser.add_argument("--methods", default="all", help="comma list or 'all' (the 7 of Table 1)")
    parser.add_argument("--out", default=None, help="run folder (default runs/quality-<preset>)")
    parser.add_argument("--cache", default=None, help="cache folder (default $TDFLOW_CACHE or runs/cache)")
    parser.add_argument("--jobs", type=int, default=None, help="parallel rows (default: available cores)")
    parser.add_argument("--device", default="cpu", help="torch device of training and evaluation (default cpu)")
    parser.add_argument("--data", action="append", default=[], metavar="DOMAIN=DIR",
                        help="use an existing dataset (e.g. maze=DIR), as `tdflow run --data`")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process (default 1)")
    parser.add_argument("--report-only", action="store_true", help="print the table of the rows already there")
    add_set_argument(parser)
    add_executor_arguments(parser)
    add_reuse_argument(parser)


def quality_table(recs: list[dict[str, Any]]) -> list[str]:
    """The bench's table: per method, each metric's CI and its ratio to TD²-CFM."""
    sel = {(r["method"], r["metric"]): r for r in recs if r["task"] == "maze-loop"}
    methods = sorted({m for m, _ in sel}, key=_method_key)
    short = {"emd_euclidean": "W1", "emd_sqeuclidean": "EMD sq.", "nll": "NLL", "mse_v": "MSE(V)"}
    head = ["method", "n", *[LABELS[m] for m in METRICS], *[f"{short[m]} / TD²-CFM" for m in COMPARED_METRICS]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in methods:
        cis = [sel[(m, x)]["ci"] for x in METRICS]
        ratios = [_ratio(sel.get((m, x)), sel.get((REF, x)), x) for x in COMPARED_METRICS]
        lines.append(f"| {METHOD_NAMES.get(m, m)} | {n_cell(cis)} | "
                     + " | ".join([c.format(with_n=False) for c in cis] + ratios) + " |")
    return lines


def _ratio(a: dict[str, Any] | None, b: dict[str, Any] | None, metric: str) -> str:
    if a is None or b is None or not (np.isfinite(a["mean"]) and np.isfinite(b["mean"])):
        return "—"
    if metric == "nll":
        return f"{a['mean'] - b['mean']:+.3f} (diff)"
    return f"{a['mean'] / b['mean']:.3g}×" if b["mean"] != 0 else "—"


def goal_lines(recs: list[dict[str, Any]]) -> list[str]:
    """The issue's acceptance goals, measured: MSE(V) ratios ≥ 10 and the lowest EMD."""
    sel = {(r["method"], r["metric"]): r["mean"] for r in recs if r["task"] == "maze-loop" and r["n"] > 0}
    ref = sel.get((REF, "mse_v"))
    out = []
    if ref is None:
        return ["goal: no TD²-CFM rows yet"]
    for m in ("td-cfm", "gan", "vae"):
        if (m, "mse_v") in sel:
            a = sel[(m, "mse_v")]
            if ref == 0:
                out.append(f"goal MSE(V) {METHOD_NAMES[m]} / TD²-CFM: undefined (TD²-CFM's MSE(V) is 0)")
                continue
            r = a / ref
            out.append(f"goal MSE(V) {METHOD_NAMES[m]} / TD²-CFM = {r:.3g} (≥ 10: {'met' if r >= 10 else 'NOT met'})")
    emds = {m: v for (m, x), v in sel.items() if x == "emd_euclidean" and np.isfinite(v)}
    if emds:
        best = min(emds, key=emds.get)  # type: ignore[arg-type]
        verdict = "met" if best == REF else f"NOT met: TD²-CFM has {emds.get(REF, float('nan')):.4f}"
        out.append(f"goal lowest EMD (W1): {METHOD_NAMES.get(best, best)} {emds[best]:.4f} ({verdict})")
    return out


# The diffusion goals: (method, metric, reference method, largest allowed ratio of the means).
DIFFUSION_GOALS = (("td2-dd", "emd_euclidean", REF, 1.5), ("td-dd", "emd_euclidean", REF, 2.5),
                   ("td2-dd", "mse_v", "td-dd", 0.2))


def diffusion_goal_lines(recs: list[dict[str, Any]]) -> list[str]:
    """The diffusion methods' goals against TD²-CFM and each other, where both rows are there."""
    sel = {(r["method"], r["metric"]): r["mean"] for r in recs if r["task"] == "maze-loop" and r["n"] > 0}
    out = []
    for m, metric, ref, limit in DIFFUSION_GOALS:
        a, b = sel.get((m, metric)), sel.get((ref, metric))
        if a is None or b is None or not (np.isfinite(a) and np.isfinite(b)) or b == 0:
            continue
        r = a / b
        out.append(f"goal {LABELS[metric]} {METHOD_NAMES[m]} / {METHOD_NAMES[ref]} = {r:.3g} "
                   f"(≤ {limit:g}: {'met' if r <= limit else 'NOT met'})")
    return out


def spread_lines(rows: list[dict[str, Any]]) -> list[str]:
    """Per method, the (x, y) spread of the stored model samples against the truth's
    (:func:`tdflow.eval.metrics.spread_ratio`, mean over the stored starts and seeds): < 1 concentrated."""
    per: dict[str, list[float]] = {}
    for r in rows:
        f = r.get("samples_file")
        if r.get("task") != "maze-loop" or not f or not Path(f).is_file():
            continue
        with np.load(f) as d:  # model (S, N, d), truth (S, M, d)
            per.setdefault(r["method"], []).extend(spread_ratio(d["model"], d["truth"], dims=(0, 1)).tolist())
    if not per:
        return []
    return ["(x, y) spread of the samples / the truth's (mean over the stored starts and seeds; < 1: concentrated): "
            + ", ".join(f"{METHOD_NAMES.get(m, m)} {np.mean(v):.3g} (n = {len(v)})"
                        for m, v in sorted(per.items(), key=lambda kv: _method_key(kv[0])))]


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    preset = settings_from(args, get_preset("quality", args.preset))
    out = Path(args.out) if args.out else Path("runs") / f"quality-{args.preset}"
    if not args.report_only:
        cache = Path(args.cache) if args.cache else default_cache()
        run_experiment(preset, out, cache, args.jobs, None, _csv(args.methods), args.seeds, None, args.device,
                       parse_data(args.data), 10, args.threads, args.reuse_models,
                       executor=executor_from(args, args.jobs))
    rows = load_rows(out)
    recs = cells(rows)
    ev = rows[0]["eval"]
    print(f"\nquality bench ({preset.name}): maze-loop, gamma 0.99, {len({r['seed'] for r in rows})} seeds, "
          f"{ev['num_starts']} starts x {ev['num_samples']} samples"
          + ("" if ev["paper_protocol"] else " (fewer than the paper's 64 x 2048)"))
    print(f"mean [95 % BCa bootstrap interval over the n seeds; with fewer than {MIN_N} seeds the values and no "
          f"interval]\n")
    print("\n".join(quality_table(recs)))
    print()
    print("\n".join(goal_lines(recs) + diffusion_goal_lines(recs) + spread_lines(rows)))
    return 0
