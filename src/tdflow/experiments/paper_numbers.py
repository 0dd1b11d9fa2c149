"""The paper's own published numbers, typed in as data (facts from the paper, not results of ours).

Source: Farebrother et al., "Temporal Difference Flows", ICML 2025 (arXiv 2503.09817): Table 1 (§5.4,
per-domain means), Table 11 (per task), Table 10 (ODE steps, maze loop), Table 2 (curved minus straight),
Table 12 (curved path, per domain) and Table 13 (curved path per task, maze block only, no stds printed);
FB's zero-shot returns, per domain (Table 15, metric ``return``, task '') and per task (Table 17, whose
Walker task names are uncertain in the paper: its tasks 1-4 are typed as run, spin, stand, walk; its Maze
FB entries average 467.0, not Table 15's 472.45, and both are kept as printed).
``std`` is the paper's parenthetical spread over 3 seeds (the statistic is not stated in the paper); empty
where none is printed. Table 12's Pointmass TD-CFM / TD-CFM(C) EMDs are corrected to ≈0.092 / ≈0.089 (a
text extraction of the PDF reads 0.901 / 0.808, which the table's own per-task means contradict). Rows were
typed in from the tables with a one-off script and checked by eye against them.

The table is package data, ``paper_numbers.csv`` beside this module. Columns: table, domain
(maze|walker|cheetah|quadruped|all), task ('' = domain mean), method (our registry names), metric
(emd|nll|mse_v|return, ``delta_*`` for Table 2, ``<metric>@ode<k>`` for Table 10), mean, std.
"""

from __future__ import annotations

import csv
import io
from functools import lru_cache
from importlib import resources

# what the experiment reports cite; the FB report (tdflow.fb.report) cites Tables 15 and 17 itself
SOURCE = "Farebrother et al., Temporal Difference Flows, ICML 2025, Tables 1, 2, 10, 11, 12, 13"


@lru_cache(maxsize=1)
def rows() -> tuple[dict[str, str], ...]:
    """All typed rows as dicts with the columns above (strings; ``mean``/``std`` parse as floats)."""
    text = resources.files("tdflow.experiments").joinpath("paper_numbers.csv").read_text(encoding="utf-8")
    return tuple(csv.DictReader(io.StringIO(text)))


def lookup(table: str, domain: str, task: str, method: str, metric: str) -> tuple[float, float | None] | None:
    """``(mean, std)`` of one published number, or None when the paper has none for that cell."""
    for r in rows():
        if (r["table"], r["domain"], r["task"], r["method"], r["metric"]) == (table, domain, task, method, metric):
            return float(r["mean"]), (float(r["std"]) if r["std"] else None)
    return None


def paper_cell(domain: str, task: str, method: str, metric: str) -> tuple[float, float | None] | None:
    """The paper's single-policy number for a task (Table 11) or a domain mean (Table 1, ``task=''``)."""
    return lookup("table1" if not task else "table11", domain, task, method, metric)
