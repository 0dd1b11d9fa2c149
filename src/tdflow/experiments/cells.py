"""The cells of ``tdflow report``: finished rows read back, grouped, and each (task, method, metric) as its mean
and 95 % BCa bootstrap interval over seeds with n, next to the paper's number; the Markdown of the per-task and
per-domain tables. :mod:`tdflow.experiments.report` (the command), ``tables`` and ``figures`` build on it.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from tdflow.api import read_ghm_file, saved_norm
from tdflow.errors import TdflowError
from tdflow.eval.nll import standardized_nll, state_log_scale
from tdflow.experiments.paper_numbers import lookup
from tdflow.experiments.presets import SINGLE_POLICY_TASKS
from tdflow.experiments.stats import CI, MIN_N, bootstrap_ci, stratified_bootstrap_ci
from tdflow.runs.store import check_row_shape, saved_model_file

METRICS: tuple[str, ...] = ("emd_euclidean", "emd_sqeuclidean", "nll", "nll_standardized", "mse_v")
# What comparisons between models (ratios, paired deltas) show: the two NLLs of one dataset differ by the
# same constant for every model, so their differences are equal and only the raw one is shown.
COMPARED_METRICS = tuple(m for m in METRICS if m != "nll_standardized")
PAPER_METRIC = {"emd_euclidean": "emd", "nll": "nll", "mse_v": "mse_v"}
LABELS = {"emd_euclidean": "EMD (W1) ↓", "emd_sqeuclidean": "EMD (sq.) ↓", "nll": "Norm NLL (raw) ↓",
          "nll_standardized": "Norm NLL (std.) ↓", "mse_v": "MSE(V) ↓"}
METHOD_NAMES = {"td-dd": "TD-DD", "td2-dd": "TD²-DD", "td-cfm": "TD-CFM", "td-cfm-c": "TD-CFM(C)",
                "td2-cfm": "TD²-CFM", "gan": "GAN", "vae": "VAE", "mc-cfm": "MC-CFM"}
METHOD_ORDER = list(METHOD_NAMES)
CSV_FIELDS = ("experiment", "variant", "domain", "task", "method", "metric", "n", "mean", "ci_lo", "ci_hi",
              "ci_method", "paper_table", "paper_mean", "paper_std")


def load_rows(run_dir: str | Path) -> list[dict[str, Any]]:
    """Every finished row JSON under ``run_dir/rows`` (temporary files are ignored)."""
    folder = Path(run_dir) / "rows"
    if not folder.is_dir():
        raise TdflowError(f"{run_dir}: no rows/ folder; run `tdflow run ...` with --out {run_dir} first")
    rows = []
    for p in sorted(folder.glob("*.json")):
        try:
            row = json.loads(p.read_text())
        except ValueError as e:
            raise TdflowError(f"{p}: corrupt row file ({e}); delete it and rerun the experiment") from None
        check_row_shape(row, p)
        backfill_standardized_nll(row, saved_model_file(Path(run_dir) / "models", p.stem))
        rows.append(row)
    if not rows:
        raise TdflowError(f"{folder}: holds no rows yet")
    return rows


def backfill_standardized_nll(row: dict[str, Any], model_path: Path | None) -> None:
    """Add ``nll_standardized`` to a row evaluated before it existed, from the normaliser saved in the
    row's model file (in place; a row without an NLL, or without its model file, is left as it is)."""
    m = row.get("metrics", {})
    if m.get("nll") is None or m.get("nll_standardized") is not None or model_path is None or not model_path.is_file():
        return
    scale = state_log_scale(saved_norm(read_ghm_file(model_path, map_location="cpu"))["std"])
    m["state_log_scale"] = scale
    m["nll_standardized"] = standardized_nll(m["nll"], scale)


def _value(row: dict[str, Any], metric: str) -> float:
    v = row["metrics"].get(metric)
    return float("nan") if v is None else float(v)


def _method_key(m: str) -> int:
    return METHOD_ORDER.index(m) if m in METHOD_ORDER else len(METHOD_ORDER)


def group(rows: Iterable[dict[str, Any]]) -> dict[tuple[str, str, str, str, str], list[dict[str, Any]]]:
    """Rows by ``(experiment, variant, domain, task, method)``."""
    out: dict[tuple[str, str, str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        out[(r["experiment"], r["variant"], r["domain"], r["task"], r["method"])].append(r)
    return out


def _paper(task: str, domain: str, method: str, metric: str) -> tuple[str, tuple[float, float | None] | None]:
    pm = PAPER_METRIC.get(metric)
    if pm is None:
        return "", None
    if task:
        return "table11", lookup("table11", domain, task.split("-", 1)[1], method, pm)
    return "table1", lookup("table1", domain, "", method, pm)


def cells(rows: list[dict[str, Any]], reps: int = 2000) -> list[dict[str, Any]]:
    """Long-format records: one per (experiment, variant, domain, task or domain mean, method, metric)."""
    recs: list[dict[str, Any]] = []
    grouped = group(rows)
    by_domain: dict[tuple[str, str, str, str], dict[str, list[dict[str, Any]]]] = defaultdict(dict)
    for (exp, var, dom, task, meth), rs in grouped.items():
        by_domain[(exp, var, dom, meth)][task] = rs
        for metric in METRICS:
            ci = bootstrap_ci([_value(r, metric) for r in rs], reps=reps)
            recs.append(_record(exp, var, dom, task, meth, metric, ci))
    for (exp, var, dom, meth), tasks in by_domain.items():
        for metric in METRICS:
            ci = stratified_bootstrap_ci([[_value(r, metric) for r in rs] for rs in tasks.values()], reps=reps)
            recs.append(_record(exp, var, dom, "", meth, metric, ci))
    recs.sort(key=lambda r: (r["experiment"], r["variant"], r["domain"], r["task"], _method_key(r["method"]),
                             METRICS.index(r["metric"])))
    return recs


def _record(exp: str, var: str, dom: str, task: str, meth: str, metric: str, ci: CI) -> dict[str, Any]:
    table, paper = _paper(task, dom, meth, metric) if var == "g0.99" or var == "linear" else ("", None)
    return {"experiment": exp, "variant": var, "domain": dom, "task": task, "method": meth, "metric": metric,
            "n": ci.n, "mean": ci.point, "ci_lo": ci.lo, "ci_hi": ci.hi, "ci_method": ci.method, "ci": ci,
            "paper_table": table if paper else "", "paper_mean": paper[0] if paper else None,
            "paper_std": paper[1] if paper else None}


def write_csv(recs: list[dict[str, Any]], path: Path) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(recs)


def _paper_str(rec: dict[str, Any]) -> str:
    if rec.get("paper_mean") is None:
        return "—"
    std = rec.get("paper_std")
    return f"{rec['paper_mean']:g}" + ("" if std is None else f" ({std:g})")


def n_cell(cis: list[CI]) -> str:
    """A table's ``n`` cell: the scores behind the row (the most any of its metrics has; ``x tasks`` per domain)."""
    best = max(cis, key=lambda c: c.n)
    return f"{best.n} ({best.strata} tasks)" if best.strata > 1 else str(best.n)


def results_table(recs: list[dict[str, Any]], exp: str, var: str, per_task: bool) -> list[str]:
    """Table 1 layout: Domain (or task) | Method | our metrics with CIs | the paper's numbers."""
    sel = [r for r in recs if r["experiment"] == exp and r["variant"] == var and bool(r["task"]) == per_task]
    if not sel:
        return []
    idx = {(r["domain"], r["task"], r["method"], r["metric"]): r for r in sel}
    head = ["Task" if per_task else "Domain", "Method", "n", *[LABELS[m] for m in METRICS],
            "paper EMD", "paper NLL", "paper MSE(V)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    keys = sorted({(r["domain"], r["task"], r["method"]) for r in sel}, key=lambda k: (k[0], k[1], _method_key(k[2])))
    last = None
    for dom, task, meth in keys:
        where = task if per_task else dom
        cis = [idx[(dom, task, meth, m)]["ci"] for m in METRICS]
        ours = [c.format(with_n=False) for c in cis]
        paper = [_paper_str(idx[(dom, task, meth, m)]) for m in PAPER_METRIC]
        lines.append("| " + " | ".join([where if where != last else "", METHOD_NAMES.get(meth, meth), n_cell(cis),
                                         *ours, *paper]) + " |")
        last = where
    return lines


def domain_coverage(rows: list[dict[str, Any]]) -> list[str]:
    """How many of the paper's tasks of each domain the run contains (Table 1 averages over all)."""
    lines = []
    for dom in sorted({r["domain"] for r in rows}):
        have = sorted({r["task"] for r in rows if r["domain"] == dom})
        paper = [t for t in SINGLE_POLICY_TASKS if t.startswith(dom + "-")]
        if not paper:  # a world the paper does not evaluate (OGBench's point mazes)
            lines.append(f"* {dom}: {len(have)} task{'s' * (len(have) != 1)} ({', '.join(have)}), not in the paper's "
                         "tables")
            continue
        lines.append(f"* {dom}: {len(have)} of the paper's {len(paper)} tasks ({', '.join(have)})")
    return lines


def protocol_lines(rows: list[dict[str, Any]]) -> list[str]:
    protos = sorted({(r["preset"], r["eval"]["num_starts"], r["eval"]["num_samples"], r["eval"]["horizon"],
                      r["eval"]["paper_protocol"], r.get("preset_note", "")) for r in rows})
    out = []
    for name, s, n, h, paper, note in protos:
        flag = "the paper's protocol" if paper else "**fewer than the paper's 64 starts x 2,048 samples**"
        out.append(f"* preset `{name}`: {s} start states x {n} samples, rollouts of {h} steps ({flag}). {note}")
    seeds = sorted({r["seed"] for r in rows})
    out.append(f"* seeds: {', '.join(map(str, seeds))}; intervals: 95 % BCa bootstrap over seeds (scipy.stats.bootstrap; "
               "per domain: stratified over tasks, rliable's resampling), 2,000 replicates; n = the scores of a cell "
               f"(seeds, or seeds x tasks); with fewer than {MIN_N} seeds (per task) a cell gives the values and no "
               "interval, and \"all equal\" where every score is one value")
    return out


def policy_lines(run_dir: Path) -> list[str]:
    """The evaluation policies of ``run_dir/tasks.json``: a TD3 policy's return against a random policy's, and an
    OGBench task's distilled waypoint oracle by its success rate against the undistilled oracle's."""
    info = json.loads((run_dir / "tasks.json").read_text()) if (run_dir / "tasks.json").is_file() else {}
    if not info:
        return []
    # `tdflow run` nests a task's summary under "policy"; `tdflow bench ogbench` writes the summary itself
    summaries = {task: ti["policy"] if isinstance(ti.get("policy"), dict) else ti for task, ti in sorted(info.items())}
    oracle = {t: p for t, p in summaries.items() if p.get("policy") == "waypoint-bc"}
    td3 = {t: p for t, p in summaries.items() if t not in oracle}
    lines = []
    if td3:
        lines += ["| task | TD3 return | random return | episodes |", "|---|---|---|---|"]
        for task, p in td3.items():
            lines.append(f"| {task} | {p['return_mean']:.1f} ± {p['return_std']:.1f} | {p['random_return_mean']:.1f} ± "
                         f"{p['random_return_std']:.1f} | {p['episodes']} |")
    if oracle:
        lines += [""] if lines else []
        lines += ["| task | distilled waypoint oracle: success | mean first-hit step | the oracle itself | episodes |",
                  "|---|---|---|---|---|"]
        for task, p in oracle.items():
            lines.append(f"| {task} | {p['success']:.2f} | {p['first_hit_mean']:.0f} | {p['oracle_success']:.2f} | "
                         f"{p['episodes']} |")
    return lines
