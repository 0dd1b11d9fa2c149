"""``tdflow report RUN_DIR``: Markdown and CSV tables (mean and 95 % BCa bootstrap interval over seeds, and n)
next to the paper's own numbers, plus the figures.

* per task: BCa bootstrap over seeds (``scipy.stats.bootstrap``); with fewer than 3 seeds the values and no
  interval; compared with Table 11 (per task);
* per domain: stratified bootstrap over (task, seed) — seeds resampled within each task, the mean of
  per-task means — compared with Table 1 (only a like-for-like comparison when every paper task of
  the domain is in the run; the table says how many are);
* the paper's EMD column is compared with our ``emd_euclidean`` (docs/evaluation.md §3 argues it is
  the paper's cost); ``emd_sqeuclidean`` is reported next to it;
* ``nll`` is in raw units and ``nll_standardized`` in the GHM's standardised coordinates
  (docs/evaluation.md §5 compares both with the paper). Rows written before the second existed get it
  from their model file's normaliser, which is what evaluation uses.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from tdflow.cliargs import out_dir, positive_int
from tdflow.errors import TdflowError
from tdflow.experiments.cells import (
    COMPARED_METRICS,
    LABELS,
    METHOD_NAMES,
    METRICS,
    _method_key,
    cells,
    load_rows,
    n_cell,
    policy_lines,
    protocol_lines,
    results_table,
    write_csv,
)
from tdflow.experiments.figures import make_figures
from tdflow.experiments.paper_numbers import SOURCE
from tdflow.experiments.tables import experiment_sections
from tdflow.fb.report import write_fb_report

# The cells' names, at their old import path (the benches, the demo and tests read rows through this module).
__all__ = ["COMPARED_METRICS", "LABELS", "METHOD_NAMES", "METRICS", "_method_key", "add_arguments", "build_markdown",
           "cells", "load_rows", "n_cell", "protocol_lines", "results_table", "run", "write_report"]


def build_markdown(run_dir: Path, rows: list[dict[str, Any]], recs: list[dict[str, Any]],
                   figures: dict[str, str]) -> str:
    """The whole report: protocol, policies, the experiment's tables and figures."""
    lines = [f"# tdflow report: {run_dir}", "", "## Protocol", "", *protocol_lines(rows), "",
             f"Paper numbers: {SOURCE}. Paper EMD = our `emd_euclidean` (docs/evaluation.md §3); "
             "the paper's parentheses are its spread over 3 seeds; ours are 95 % BCa bootstrap intervals.", ""]
    pol = policy_lines(run_dir)
    if pol:
        # the OGBench tasks' policies are distilled oracles, measured by their success rate
        what = ("TD3, undiscounted return over simulator episodes" if not any("waypoint oracle" in x for x in pol)
                else "TD3: undiscounted return; OGBench: success rate; both over simulator episodes")
        lines += [f"## Evaluation policies ({what})", "", *pol, ""]
    lines += experiment_sections(rows, recs, figures)
    return "\n".join(lines) + "\n"


def write_report(run_dir: str | Path, out: str | Path | None = None, reps: int = 2000,
                 figures: bool = True) -> dict[str, Path]:
    """Write ``report.md``, ``results.csv`` and the figures into ``out`` (default ``RUN_DIR/report``)."""
    run_dir = Path(run_dir)
    rows = load_rows(run_dir)
    out = Path(out) if out is not None else run_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    recs = cells(rows, reps)
    figs: dict[str, str] = {}
    if figures:
        figs = {k: str(Path(v).relative_to(out)) for k, v in make_figures(rows, recs, out).items()}
    md = out / "report.md"
    md.write_text(build_markdown(run_dir, rows, recs, figs))
    csv_path = out / "results.csv"
    write_csv(recs, csv_path)
    return {"markdown": md, "csv": csv_path, **{k: out / v for k, v in figs.items()}}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run_dir", nargs="?", default=None, help="a folder written by `tdflow run` (holds rows/)")
    parser.add_argument("--fb", nargs="+", default=None, metavar="JSON",
                        help="instead of RUN_DIR: `tdflow train-fb --json` files, one per training seed: FB's "
                             "zero-shot returns per task with intervals over the seeds (fb_report.md / .csv)")
    parser.add_argument("--out", type=out_dir, default=None,
                        help="output folder (default RUN_DIR/report; with --fb the first file's folder)")
    parser.add_argument("--reps", type=positive_int, default=2000, help="bootstrap replicates (default 2000)")
    parser.add_argument("--no-figures", action="store_true", help="tables only")


def run(args: argparse.Namespace) -> int:
    if (args.run_dir is None) == (args.fb is None):
        raise TdflowError("tdflow report: give a RUN_DIR or --fb FILE..., not both" if args.run_dir
                          else "tdflow report: give a RUN_DIR (of `tdflow run`) or --fb FILE... (of `tdflow train-fb`)")
    if args.fb is not None:
        paths = write_fb_report(args.fb, args.out, args.reps)
    else:
        paths = write_report(args.run_dir, args.out, args.reps, not args.no_figures)
    for name, p in paths.items():
        print(f"[report] {name}: {p}")
    print(Path(paths["markdown"]).read_text())
    return 0
