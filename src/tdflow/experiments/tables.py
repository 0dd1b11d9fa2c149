"""The report's per-experiment sections: Table 1 layout, horizon sweep, ODE steps, curved path, precision,
and under each the value bias V̂ / V next to the effective discount."""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np

from tdflow.experiments.cells import (
    COMPARED_METRICS,
    LABELS,
    METHOD_NAMES,
    _method_key,
    _value,
    domain_coverage,
    results_table,
)
from tdflow.experiments.paper_numbers import lookup
from tdflow.experiments.stats import CI, MIN_N, bootstrap_ci, describe_n, stratified_bootstrap_ci


def _n_line(cis: list[CI | None], unit: str = "seeds") -> list[str]:
    """The caption under a table of intervals: its n, and what a cell without an interval means."""
    n = describe_n(cis, unit)
    if not n:
        return []
    return ["", f"{n}; 95 % BCa bootstrap intervals, none with fewer than {MIN_N} (the values are shown instead)."]


def experiment_sections(rows: list[dict[str, Any]], recs: list[dict[str, Any]], figures: dict[str, str]) -> list[str]:
    lines: list[str] = []
    for exp in sorted({r["experiment"] for r in rows}):
        sub = [r for r in rows if r["experiment"] == exp]
        if exp == "horizon":
            lines += horizon_section(sub, recs, figures)
        elif exp == "ode-steps":
            lines += ode_section(sub, recs)
        elif exp == "curved":
            lines += curved_section(sub)
        elif exp == "precision":
            lines += precision_section(sub)
        else:
            lines += table1_section(exp, sub, recs, figures)
        lines += value_bias_section(exp, sub)
    return lines


def _mean_of(rows: list[dict[str, Any]], metric: str) -> float | None:
    """Mean over the rows that hold ``metric`` (None when none does: rows written before it existed)."""
    vals = [float(r["metrics"][metric]) for r in rows if r.get("metrics", {}).get(metric) is not None]
    return float(np.mean(vals)) if vals else None


def _fmt(x: float | None) -> str:
    return "—" if x is None or not np.isfinite(x) else f"{x:.3g}"


def value_bias_section(exp: str, rows: list[dict[str, Any]]) -> list[str]:
    """V̂ against V and the effective discount (tdflow.eval.effective_discount) per task, γ and method.

    Means over seeds of ``v_ghm_mean`` (V̂), ``v_mc_mean`` (V), ``effective_gamma`` and
    ``effective_horizon_ratio``; "—" where no row of the cell holds the field (rows evaluated before the
    diagnostic existed, or a ground truth stored without its trajectories). A ratio marked "(edge)" had its
    EMD minimum at an end of the grid in at least one seed, so the effective discount may lie beyond it.
    """
    if not any(r.get("metrics", {}).get(k) is not None for r in rows for k in ("v_ghm_mean", "effective_gamma")):
        return []
    lines = [f"### {exp}: value bias and effective discount", "",
             "V̂ / V: the model's value estimate against the Monte-Carlo value (means over starts and seeds); "
             "γ_eff: the discount whose Monte-Carlo ground truth, resampled from the same rollouts, is nearest "
             "to the model's samples in EMD (W1); h_eff / h = (1−γ) / (1−γ_eff): 1 for an unbiased model, "
             "< 1 for one that is too short-sighted (docs/evaluation.md §8).", "",
             "| Task | Variant | γ | Method | seeds | V̂ | V | V̂ / V | γ_eff | h_eff / h |", "|" + "---|" * 10]
    cells: dict[tuple[str, float, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        cells[(r["task"], float(r["gamma"]), r["variant"], r["method"])].append(r)
    for (task, gamma, var, meth), rs in sorted(cells.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2],
                                                                           _method_key(kv[0][3]))):
        v_hat, v = _mean_of(rs, "v_ghm_mean"), _mean_of(rs, "v_mc_mean")
        ratio = v_hat / v if v_hat is not None and v is not None and v != 0 else None
        h_ratio = _fmt(_mean_of(rs, "effective_horizon_ratio"))
        if h_ratio != "—" and any(r["metrics"].get("effective_gamma_at_edge") for r in rs):
            h_ratio += " (edge)"
        g_eff = _mean_of(rs, "effective_gamma")
        lines.append(f"| {task} | {var} | {gamma:g} | {METHOD_NAMES.get(meth, meth)} | {len(rs)} | {_fmt(v_hat)} | "
                     f"{_fmt(v)} | {_fmt(ratio)} | {'—' if g_eff is None else f'{g_eff:.4g}'} | {h_ratio} |")
    return lines + [""]


def table1_section(exp: str, rows: list[dict[str, Any]], recs: list[dict[str, Any]],
                   figures: dict[str, str]) -> list[str]:
    var = sorted({r["variant"] for r in rows})[0]
    lines = [f"## {exp}: single-policy results (γ = 0.99), layout of the paper's Table 1", "",
             "Per domain (mean over the run's tasks; compare with Table 1 only where all the paper's tasks are in):",
             "", *domain_coverage(rows), "", *results_table(recs, exp, var, per_task=False), "",
             "Per task (paper: Table 11):", "", *results_table(recs, exp, var, per_task=True), "",
             f"n: the scores behind a row (seeds; per domain, seeds over its tasks). Cells: mean and 95 % BCa "
             f"bootstrap interval; with fewer than {MIN_N} seeds (per task) the values and no interval.", ""]
    lines += ratio_lines(recs, exp, var)
    if "samples" in figures:
        lines += ["", "Model samples (x, y) against ground-truth samples for one start state, per method:", "",
                  f"![samples]({figures['samples']})", ""]
    return lines


def ratio_lines(recs: list[dict[str, Any]], exp: str, var: str, ref: str = "td2-cfm") -> list[str]:
    """Each method's mean divided by TD²-CFM's, per task, for every metric (>1: worse than TD²-CFM)."""
    sel = [r for r in recs if r["experiment"] == exp and r["variant"] == var and r["task"]]
    idx = {(r["task"], r["method"], r["metric"]): r["mean"] for r in sel}
    tasks = sorted({r["task"] for r in sel})
    if not any((t, ref, "mse_v") in idx for t in tasks):
        return []
    lines = ["", f"Ratio of each method's mean to {METHOD_NAMES[ref]}'s (NLL: difference instead, it can be negative):",
             "", "| Task | Method | " + " | ".join(LABELS[m] for m in COMPARED_METRICS) + " |",
             "|" + "---|" * (2 + len(COMPARED_METRICS))]
    for t in tasks:
        for m in sorted({r["method"] for r in sel if r["task"] == t}, key=_method_key):
            cells = []
            for metric in COMPARED_METRICS:
                a, b = idx.get((t, m, metric)), idx.get((t, ref, metric))
                if a is None or b is None or not (np.isfinite(a) and np.isfinite(b)):
                    cells.append("—")
                elif metric == "nll":
                    cells.append(f"{a - b:+.3f}")
                else:
                    cells.append(f"{a / b:.3g}×" if b != 0 else "—")
            lines.append(f"| {t} | {METHOD_NAMES.get(m, m)} | " + " | ".join(cells) + " |")
    return lines


def horizon_section(rows: list[dict[str, Any]], recs: list[dict[str, Any]], figures: dict[str, str]) -> list[str]:
    """MSE(V) and EMD against the effective horizon 1/(1-γ) (Fig. 2)."""
    lines = ["## Horizon sweep (Fig. 2): metrics against the effective horizon 1/(1−γ)", ""]
    by = {(r["task"], r["variant"], r["method"], r["metric"]): r["ci"] for r in recs
          if r["experiment"] == "horizon" and r["task"]}
    gammas = sorted({(r["variant"], r["gamma"]) for r in rows}, key=lambda x: x[1])
    for task in sorted({r["task"] for r in rows}):
        for metric in ("mse_v", "emd_euclidean", "nll"):
            head = ["Method", *[f"H={1 / (1 - g):.0f}" for _, g in gammas]]
            lines += [f"{task}, {LABELS[metric]}:", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
            shown: list[CI | None] = []
            for m in sorted({r["method"] for r in rows}, key=_method_key):
                cis = [by.get((task, v, m, metric)) for v, _ in gammas]
                shown += cis
                cells = ["—" if c is None else c.format(with_n=False) for c in cis]
                lines.append(f"| {METHOD_NAMES.get(m, m)} | " + " | ".join(cells) + " |")
            lines += [*_n_line(shown), ""]
        growth = _growth(by, task, gammas)
        if growth:
            lines += [growth, ""]
        lines += _relative_error(rows, task, gammas)
    if "horizon" in figures:
        lines += [f"![horizon sweep]({figures['horizon']})", ""]
    return lines


def _growth(by: dict[Any, Any], task: str, gammas: list[tuple[str, float]]) -> str:
    lo, hi = gammas[0][0], gammas[-1][0]
    a, b = by.get((task, lo, "td2-cfm", "mse_v")), by.get((task, hi, "td2-cfm", "mse_v"))
    if a is None or b is None or a.n == 0 or b.n == 0 or a.point == 0:
        return ""
    g_lo, g_hi = gammas[0][1], gammas[-1][1]
    # V = (1-γ)^-1 × (mean discounted reward), so a model with the same *relative* accuracy at every γ has an
    # MSE(V) that grows as H²; MSE(V)·(1-γ)² is the squared error of the mean reward, free of that scale.
    scaled = (b.point * (1 - g_hi) ** 2) / (a.point * (1 - g_lo) ** 2)
    return (f"TD²-CFM MSE(V) grows {b.point / a.point:.3g}× from H={1 / (1 - g_lo):.0f} to "
            f"H={1 / (1 - g_hi):.0f} (issue goal: ≤ 3×); in reward units, MSE(V)·(1−γ)² (the squared error "
            f"of the predicted mean discounted reward, free of V's growth with H), it changes {scaled:.3g}×.")


def _relative_error(rows: list[dict[str, Any]], task: str, gammas: list[tuple[str, float]]) -> list[str]:
    """Relative value error sqrt(MSE(V)) / |V| per horizon and method (mean over seeds), where rows hold the
    Monte-Carlo mean ``v_mc_mean``: V itself grows with H (on maze loop 0.08 at H = 5, 42 at H = 100), so
    the absolute MSE(V) mostly measures V's scale; this says how good the value is for its size."""
    sel = [r for r in rows if r["task"] == task and r["metrics"].get("v_mc_mean")]
    if not sel:
        return []
    head = ["Method", *[f"H={1 / (1 - g):.0f}" for _, g in gammas]]
    out = [f"{task}, relative value error √MSE(V) / |V| (mean over seeds; V the Monte-Carlo mean):", "",
           "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m in sorted({r["method"] for r in sel}, key=_method_key):
        cells = []
        for v, _ in gammas:
            vals = [np.sqrt(r["metrics"]["mse_v"]) / abs(r["metrics"]["v_mc_mean"]) for r in sel
                    if r["method"] == m and r["variant"] == v and r["metrics"].get("mse_v") is not None]
            cells.append(f"{np.mean(vals):.3g}" if vals else "—")
        out.append(f"| {METHOD_NAMES.get(m, m)} | " + " | ".join(cells) + " |")
    return out + [""]


def ode_section(rows: list[dict[str, Any]], recs: list[dict[str, Any]]) -> list[str]:
    """Table 10: train = eval ODE steps k, TD²-CFM on maze loop, next to the paper's numbers."""
    by = {(r["task"], r["variant"], r["method"], r["metric"]): r["ci"] for r in recs
          if r["experiment"] == "ode-steps" and r["task"]}
    lines = ["## ODE-steps ablation (Table 10; train and eval midpoint steps = k)", "",
             "| Task | Method | k | Norm NLL (raw) ↓ | Norm NLL (std.) ↓ | EMD (W1) ↓ | EMD (sq.) ↓ | MSE(V) ↓ "
             "| paper NLL | paper EMD | paper MSE(V) |", "|" + "---|" * 11]
    variants = sorted({r["variant"] for r in rows}, key=lambda v: int(v.replace("ode", "")))
    shown: list[CI | None] = []
    for task in sorted({r["task"] for r in rows}):
        for m in sorted({r["method"] for r in rows}, key=_method_key):
            for v in variants:
                k = v.replace("ode", "")
                cis = [by.get((task, v, m, x))
                       for x in ("nll", "nll_standardized", "emd_euclidean", "emd_sqeuclidean", "mse_v")]
                shown += cis
                ours = ["—" if c is None else c.format(with_n=False) for c in cis]
                paper = []
                for x in ("nll", "emd", "mse_v"):
                    p = lookup("table10", "maze", "loop", "td2-cfm", f"{x}@ode{k}") if task == "maze-loop" else None
                    paper.append("—" if p is None else f"{p[0]:g} ({p[1]:g})")
                lines.append(f"| {task} | {METHOD_NAMES.get(m, m)} | {k} | " + " | ".join(ours + paper) + " |")
    return lines + _n_line(shown) + [""]


def paired_deltas(rows: list[dict[str, Any]], base: str, alt: str, paper: Any = None
                  ) -> tuple[list[str], dict[tuple[str, str], list[list[float]]], list[CI]]:
    """Per (task, method, metric) table rows of variant ``base``, variant ``alt`` and Δ = alt − base paired
    by seed (95 % BCa bootstrap intervals), the per-task Δ lists for an overall stratified interval, and the
    intervals shown (for the table's n).
    ``paper(task, method, metric) -> str`` adds a last column (the curved ablation's paper Δ)."""
    lines: list[str] = []
    vals: dict[tuple[str, str, str, str], dict[int, float]] = defaultdict(dict)
    for r in rows:
        for metric in COMPARED_METRICS:
            vals[(r["task"], r["method"], r["variant"], metric)][r["seed"]] = _value(r, metric)
    deltas: dict[tuple[str, str], list[list[float]]] = defaultdict(list)
    shown: list[CI] = []
    for task in sorted({r["task"] for r in rows}):
        for m in sorted({r["method"] for r in rows}, key=_method_key):
            for metric in COMPARED_METRICS:
                s, c = vals.get((task, m, base, metric), {}), vals.get((task, m, alt, metric), {})
                d = [c[k] - s[k] for k in sorted(set(s) & set(c))]
                deltas[(m, metric)].append(d)
                extra = f" {paper(task, m, metric)} |" if paper is not None else ""
                cis = [bootstrap_ci(list(s.values())), bootstrap_ci(list(c.values())), bootstrap_ci(d)]
                shown += cis
                lines.append(f"| {task} | {METHOD_NAMES.get(m, m)} | {LABELS[metric]} | "
                             + " | ".join(ci.format(with_n=False) for ci in cis) + f" |{extra}")
    return lines, deltas, shown


def curved_section(rows: list[dict[str, Any]]) -> list[str]:
    """Table 2/12/13: straight vs curved path and the difference curved − straight (paired by seed)."""
    body, deltas, shown = paired_deltas(rows, "linear", "cosine", _paper_delta)
    lines = ["## Curved-path ablation (Tables 2, 12, 13): Δ = curved − straight, paired by seed", "",
             "| Task | Method | metric | straight | curved | Δ | paper Δ (Table 13 − Table 11) |", "|" + "---|" * 7,
             *body, *_n_line(list(shown))]
    overall: list[CI | None] = []
    lines += ["", "Overall Δ (stratified over tasks; paper: Table 2, averaged over domains):", "",
              "| Method | metric | Δ | paper Δ |", "|---|---|---|---|"]
    for (m, metric), ds in sorted(deltas.items(),
                                  key=lambda x: (_method_key(x[0][0]), COMPARED_METRICS.index(x[0][1]))):
        pm = {"emd_euclidean": "emd", "nll": "nll", "mse_v": "mse_v"}.get(metric)
        p = lookup("table2", "all", "", m, f"delta_{pm}") if pm else None
        ci = stratified_bootstrap_ci(ds)
        overall.append(ci)
        lines.append(f"| {METHOD_NAMES.get(m, m)} | {LABELS[metric]} | {ci.format(with_n=False)} | "
                     f"{'—' if p is None else f'{p[0]:g} ({p[1]:g})'} |")
    return lines + _n_line(overall, "paired seeds (over all tasks)") + [""]


def precision_section(rows: list[dict[str, Any]]) -> list[str]:
    """fp32 against bf16 autocast on the same seeds (bf16 only where accuracy holds)."""
    body, _, shown = paired_deltas(rows, "fp32", "bf16")
    return ["## Precision: fp32 against bf16 autocast, Δ = bf16 − fp32 paired by seed", "",
            "| Task | Method | metric | fp32 | bf16 | Δ |", "|" + "---|" * 6, *body, *_n_line(list(shown)), ""]


def _paper_delta(task: str, method: str, metric: str) -> str:
    pm = {"emd_euclidean": "emd", "nll": "nll", "mse_v": "mse_v"}.get(metric)
    dom, name = task.split("-", 1)
    if pm is None:
        return "—"
    c, s = lookup("table13", dom, name, method, pm), lookup("table11", dom, name, method, pm)
    return "—" if c is None or s is None else f"{c[0] - s[0]:+.3g}"
