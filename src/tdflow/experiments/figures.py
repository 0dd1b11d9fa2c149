"""Report figures (matplotlib, Agg): maze samples vs ground truth per method; the horizon sweep."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tdflow.experiments.cells import METHOD_NAMES, _method_key


def _plt() -> Any:
    import matplotlib  # start-up cost: matplotlib only where a figure is drawn

    matplotlib.use("Agg")  # no display; figures go to files
    import matplotlib.pyplot as plt  # start-up cost (after the backend is chosen)

    return plt


def make_figures(rows: list[dict[str, Any]], recs: list[dict[str, Any]], out: Path) -> dict[str, Path]:
    figs: dict[str, Path] = {}
    p = samples_figure(rows, out / "samples.png")
    if p is not None:
        figs["samples"] = p
    p = horizon_figure(recs, out / "horizon.png")
    if p is not None:
        figs["horizon"] = p
    return figs


def samples_figure(rows: list[dict[str, Any]], path: Path, start: int = 0) -> Path | None:
    """One panel per method: ground-truth (grey) and model (colour) (x, y) samples for one start state.

    Uses the lowest seed of each method at γ = 0.99 (else the first variant) on the first maze task.
    """
    cand = [r for r in rows if r.get("samples_file") and Path(r["samples_file"]).is_file()]
    if not cand:
        return None
    task = sorted({r["task"] for r in cand})[0]
    var = "g0.99" if any(r["variant"] == "g0.99" for r in cand) else sorted({r["variant"] for r in cand})[0]
    chosen: dict[str, dict[str, Any]] = {}
    for r in sorted(cand, key=lambda r: r["seed"]):
        if r["task"] == task and r["variant"] == var:
            chosen.setdefault(r["method"], r)
    methods = sorted(chosen, key=_method_key)
    plt = _plt()
    n = len(methods) + 1
    fig, axes = plt.subplots(1, n, figsize=(2.6 * n, 2.9), squeeze=False)
    truth = None
    for ax, m in zip(axes[0, 1:], methods):
        with np.load(chosen[m]["samples_file"]) as d:
            truth, model, s0 = d["truth"][start], d["model"][start], d["start"][start]
        ax.scatter(truth[:, 0], truth[:, 1], s=1, c="0.75", label="ground truth")
        ax.scatter(model[:, 0], model[:, 1], s=1, c="C0", alpha=0.6, label="model")
        ax.plot(s0[0], s0[1], "r*", ms=8)
        emd = chosen[m]["metrics"].get("emd_euclidean")
        ax.set_title(f"{METHOD_NAMES.get(m, m)}" + ("" if emd is None else f"\nEMD {emd:.3f}"), fontsize=9)
    if truth is not None:
        ax = axes[0, 0]
        ax.scatter(truth[:, 0], truth[:, 1], s=1, c="k")
        ax.plot(s0[0], s0[1], "r*", ms=8)
        ax.set_title(f"ground truth\n{task}", fontsize=9)
    for ax in axes[0]:
        ax.set_xlim(-0.32, 0.32)
        ax.set_ylim(-0.32, 0.32)
        ax.set_aspect("equal")
        ax.axhline(0, c="0.9", lw=0.5)
        ax.axvline(0, c="0.9", lw=0.5)
        ax.tick_params(labelsize=6)
    fig.suptitle(f"samples of m(·|s0, π(s0)), γ={chosen[methods[0]]['gamma']} (red star: s0)", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def horizon_figure(recs: list[dict[str, Any]], path: Path) -> Path | None:
    """MSE(V) against the effective horizon 1/(1−γ), log–log, mean and 95 % CI per method (Fig. 2)."""
    sel = [r for r in recs if r["experiment"] == "horizon" and r["task"] == "" and r["metric"] == "mse_v"
           and r["n"] > 0]
    if not sel:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 3.6))
    for m in sorted({r["method"] for r in sel}, key=_method_key):
        pts = sorted(((1.0 / (1.0 - float(r["variant"][1:])), r) for r in sel if r["method"] == m), key=lambda x: x[0])
        h = np.array([p[0] for p in pts])
        mean = np.array([p[1]["mean"] for p in pts])
        lo = np.array([p[1]["ci_lo"] for p in pts], np.float64)
        hi = np.array([p[1]["ci_hi"] for p in pts], np.float64)
        # no interval (fewer than 3 seeds): the point without an error bar
        lo, hi = np.where(np.isnan(lo), mean, lo), np.where(np.isnan(hi), mean, hi)
        ax.errorbar(h, mean, yerr=[np.maximum(mean - lo, 0), np.maximum(hi - mean, 0)], marker="o", ms=3,
                    capsize=2, label=METHOD_NAMES.get(m, m))
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks([5, 10, 20, 50, 100], labels=["5", "10", "20", "50", "100"])
    ax.set_xlabel("effective horizon 1/(1−γ)")
    ax.set_ylabel("MSE(V)")
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
