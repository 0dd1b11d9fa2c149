"""Report figures (matplotlib, Agg): samples vs ground truth per method (a maze's walls drawn); the horizon sweep."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tdflow.envs import domain_of, walls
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


# colours of the samples figure, shared by every panel and its legend
TRUTH_COLOUR, MODEL_COLOUR, WALL_COLOUR = "0.65", "C0", "0.25"
WALL_GID = "wall"  # the gid of every wall patch (what the tests count)


def samples_figure(rows: list[dict[str, Any]], path: Path, start: int = 0) -> Path | None:
    """Write :func:`build_samples_figure` to ``path`` (PNG); None when no row has stored samples."""
    fig = build_samples_figure(rows, start)
    if fig is None:
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def _axis_labels(domain: str, is_maze: bool) -> tuple[str, str]:
    if domain == "maze":
        return "x position (m)", "y position (m)"
    if is_maze:  # an OGBench point maze: positions in the package's units
        return "x position", "y position"
    return "state[0]", "state[1]"  # the DMC bodies: the first two GHM state coordinates


def draw_walls(ax: Any, boxes: np.ndarray) -> None:
    """One patch per wall box ``(x_min, x_max, y_min, y_max)``, gid :data:`WALL_GID`; a box of zero width (an
    outer wall plane of the point-mass maze) draws as its edge, a segment."""
    from matplotlib.patches import Rectangle  # start-up cost: matplotlib only where a figure is drawn

    for x0, x1, y0, y1 in boxes:
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=WALL_COLOUR, edgecolor=WALL_COLOUR, lw=1.2,
                               zorder=3, gid=WALL_GID))


def build_samples_figure(rows: list[dict[str, Any]], start: int = 0) -> Any:
    """One panel per method: ground-truth (grey) and model (colour) samples of one start state (red star), the
    first two state coordinates; the left panel is the ground truth alone. A maze domain (the point-mass maze, an
    OGBench point maze) draws its walls (:func:`tdflow.envs.walls`) and the panels span the maze. Axis labels,
    a legend and ``n`` (samples per panel) in the title.

    Uses the first task (sorted) with stored samples, and there the lowest seed of each method at γ = 0.99 (else
    the task's first variant). Returns the matplotlib ``Figure``, or None when no row has stored samples.
    """
    cand = [r for r in rows if r.get("samples_file") and Path(r["samples_file"]).is_file()]
    if not cand:
        return None
    task = sorted({r["task"] for r in cand})[0]
    cand = [r for r in cand if r["task"] == task]  # the variant too is one of this task's
    var = "g0.99" if any(r["variant"] == "g0.99" for r in cand) else sorted({r["variant"] for r in cand})[0]
    chosen: dict[str, dict[str, Any]] = {}
    for r in sorted(cand, key=lambda r: r["seed"]):
        if r["variant"] == var:
            chosen.setdefault(r["method"], r)
    methods = sorted(chosen, key=_method_key)
    domain = chosen[methods[0]].get("domain") or domain_of(task)
    boxes = walls(domain)
    plt = _plt()
    from matplotlib.lines import Line2D  # start-up cost: matplotlib only where a figure is drawn
    from matplotlib.patches import Patch  # start-up cost: matplotlib only where a figure is drawn

    n = len(methods) + 1
    fig, axes = plt.subplots(1, n, figsize=(2.6 * n, 3.6), squeeze=False, sharex=True, sharey=True)
    truth = s0 = None
    n_model: set[int] = set()
    for ax, m in zip(axes[0, 1:], methods):
        with np.load(chosen[m]["samples_file"]) as d:
            truth, model, s0 = d["truth"][start], d["model"][start], d["start"][start]
        n_model.add(len(model))
        ax.scatter(truth[:, 0], truth[:, 1], s=1, c=TRUTH_COLOUR, zorder=1)
        ax.scatter(model[:, 0], model[:, 1], s=1, c=MODEL_COLOUR, alpha=0.6, zorder=2)
        ax.plot(s0[0], s0[1], "r*", ms=8, zorder=4)
        emd = chosen[m]["metrics"].get("emd_euclidean")
        ax.set_title(f"{METHOD_NAMES.get(m, m)}" + ("" if emd is None else f"\nEMD {emd:.3f}"), fontsize=9)
    assert truth is not None and s0 is not None
    ax = axes[0, 0]
    ax.scatter(truth[:, 0], truth[:, 1], s=1, c=TRUTH_COLOUR, zorder=1)
    ax.plot(s0[0], s0[1], "r*", ms=8, zorder=4)
    ax.set_title(f"ground truth\n{task}", fontsize=9)
    xlabel, ylabel = _axis_labels(domain, boxes is not None)
    for ax in axes[0]:
        if boxes is not None:
            draw_walls(ax, boxes)
            pad = 0.03 * max(boxes[:, 1].max() - boxes[:, 0].min(), boxes[:, 3].max() - boxes[:, 2].min())
            ax.set_xlim(boxes[:, 0].min() - pad, boxes[:, 1].max() + pad)
            ax.set_ylim(boxes[:, 2].min() - pad, boxes[:, 3].max() + pad)
            ax.set_aspect("equal")
        ax.set_xlabel(xlabel, fontsize=7)
        ax.tick_params(labelsize=6)
    axes[0, 0].set_ylabel(ylabel, fontsize=7)
    n_truth = len(truth)
    per_panel = (f"n = {n_truth} samples per panel" if n_model == {n_truth} else
                 f"n = {'/'.join(str(k) for k in sorted(n_model))} model and {n_truth} ground-truth samples per panel")
    handles: list[Any] = [Line2D([], [], ls="", marker="o", ms=4, color=MODEL_COLOUR, label="model samples"),
                         Line2D([], [], ls="", marker="o", ms=4, color=TRUTH_COLOUR, label="ground-truth samples"),
                         Line2D([], [], ls="", marker="*", ms=8, color="r", label="start state s0")]
    if boxes is not None:
        handles.append(Patch(facecolor=WALL_COLOUR, label="walls"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    fig.suptitle(f"samples of m(·|s0, π(s0)), γ={chosen[methods[0]]['gamma']}; {per_panel}", fontsize=9)
    fig.tight_layout(rect=(0.0, 0.07, 1.0, 1.0))
    return fig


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
