"""``tdflow report --fb FILE...``: FB zero-shot returns per task over training seeds, with intervals.

Input: the ``--json`` files of ``tdflow train-fb`` (one per training seed, trained or evaluated with ``--model``),
all of one domain and evaluated on the same start states (the same first env seed and episode count; mixing
validation and reporting starts is refused). Output: a Markdown table (``fb_report.md``) and a CSV
(``fb_report.csv``):

* per task: each seed's mean return over its episodes, the mean over seeds with a 95 % BCa bootstrap interval over
  the seeds (``experiments.stats.bootstrap_ci``: with fewer than 3 seeds the values and no interval), the random
  policy's mean on the same starts, and the paper's FB (Table 17);
* the domain mean: per seed the mean over the tasks, then the mean of per-task means with the stratified bootstrap
  over (task, seed) of ``tdflow report`` (``stratified_bootstrap_ci``), next to the paper's FB (Table 15).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from tdflow.errors import TdflowError
from tdflow.experiments.paper_numbers import lookup
from tdflow.experiments.stats import CI, bootstrap_ci, stratified_bootstrap_ci


def _read(path: Path) -> dict[str, Any]:
    try:
        res = json.loads(path.read_text())
    except FileNotFoundError:
        raise TdflowError(f"--fb {path}: no such file") from None
    except (OSError, ValueError) as e:
        raise TdflowError(f"--fb {path}: not a JSON file ({str(e).splitlines()[0]})") from None
    if not isinstance(res, dict) or "domain" not in res or not isinstance(res.get("tasks"), list):
        raise TdflowError(f"--fb {path}: not a `tdflow train-fb --json` file (no domain / tasks)")
    return res


def _episodes(res: dict[str, Any]) -> int:
    """Episodes per task of one result (files written before ``episodes`` was recorded: from the returns)."""
    if "episodes" in res:
        return int(res["episodes"])
    return max((len(t.get("fb_returns", ())) for t in res["tasks"]), default=0)


def load_fb_results(paths: list[str | Path]) -> list[dict[str, Any]]:
    """Read and check the files: one domain, one set of start states, evaluated returns, distinct labels.

    Each result gets ``label``: ``seed N`` (its training seed) or, for files that do not record it, the file name.
    """
    if not paths:
        raise TdflowError("--fb: name at least one `tdflow train-fb --json` file")
    results = []
    for p in map(Path, paths):
        res = _read(p)
        seed = res.get("trained_seed", res.get("seed"))
        res["label"] = f"seed {seed}" if seed is not None else p.stem
        res["path"] = str(p)
        results.append(res)
    domains = sorted({r["domain"] for r in results})
    if len(domains) > 1:
        raise TdflowError(f"--fb: the files are of several domains ({', '.join(domains)}); report one at a time")
    starts = sorted({(int(r.get("eval_seed", -1)), _episodes(r)) for r in results})
    if len(starts) > 1:
        said = ", ".join(f"env seed {s} x {e} episodes" for s, e in starts)
        raise TdflowError(f"--fb: the files were evaluated on different start states ({said}); "
                          "compare like with like (re-evaluate with `tdflow train-fb --model`)")
    if starts[0][1] < 1:
        raise TdflowError(f"--fb {results[0]['path']}: no evaluated returns (it was run with --episodes 0)")
    labels = [r["label"] for r in results]
    if dup := sorted({x for x in labels if labels.count(x) > 1}):
        raise TdflowError(f"--fb: {', '.join(dup)} named twice; give each training seed once")
    return results


def _task_table(results: list[dict[str, Any]]) -> tuple[list[str], dict[str, dict[str, float]],
                                                        dict[str, list[float]]]:
    """Tasks (in the first file's order), ``{task: {label: fb_mean}}`` and ``{task: [random means]}``."""
    tasks: list[str] = []
    fb: dict[str, dict[str, float]] = {}
    rand: dict[str, list[float]] = {}
    for r in results:
        for t in r["tasks"]:
            if "fb_mean" not in t:  # no reward in the data for that task: nothing was evaluated
                continue
            if t["task"] not in fb:
                tasks.append(t["task"])
            fb.setdefault(t["task"], {})[r["label"]] = float(t["fb_mean"])
            rand.setdefault(t["task"], []).append(float(t["random_mean"]))
    return tasks, fb, rand


def _cell(ci: CI) -> str:
    if ci.has_interval:
        return f"{ci.point:.1f} [{ci.lo:.1f}, {ci.hi:.1f}] (n = {ci.n})"
    why = "all equal" if ci.method == "equal" else "no interval"
    return f"{ci.point:.1f} (n = {ci.n}; {why})"


def _paper(table: str, domain: str, task: str) -> str:
    got = lookup(table, domain, task, "fb", "return")
    if got is None:
        return "—"
    mean, std = got
    return f"{mean:.2f}" + (f" ({std:.2f})" if std is not None else "")


def fb_report(results: list[dict[str, Any]], reps: int = 2000) -> tuple[list[str], list[list[Any]]]:
    """Markdown lines and CSV records (task, label, fb_mean, random_mean) of checked results."""
    domain = results[0]["domain"]
    labels = [r["label"] for r in results]
    tasks, fb, rand = _task_table(results)
    head = ["Task", *labels, "mean over seeds [95 % BCa]", "random", "paper FB (Table 17)"]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    records: list[list[Any]] = [["task", "seed", "fb_mean", "random_mean"]]
    for t in tasks:
        vals = [fb[t].get(lab) for lab in labels]
        got = [v for v in vals if v is not None]
        ci = bootstrap_ci(got, reps=reps)
        short = t[len(domain) + 1:] if t.startswith(domain + "-") else t
        lines.append(f"| {short} | " + " | ".join("—" if v is None else f"{v:.1f}" for v in vals)
                     + f" | {_cell(ci)} | {np.mean(rand[t]):.1f} | {_paper('table17', domain, short)} |")
        records += [[t, lab, fb[t][lab], ""] for lab in labels if lab in fb[t]]
        records.append([t, "random (mean over seeds)", "", float(np.mean(rand[t]))])
    complete = [t for t in tasks if all(lab in fb[t] for lab in labels)]
    per_seed = [float(np.mean([fb[t][lab] for t in complete])) if complete else float("nan") for lab in labels]
    dom = stratified_bootstrap_ci([[fb[t][lab] for lab in labels] for t in complete], reps=reps)
    lines.append("| **mean of the tasks** | " + " | ".join(f"{v:.1f}" for v in per_seed)
                 + f" | {_cell(dom)} | {np.mean([np.mean(rand[t]) for t in complete]):.1f} | "
                 f"{_paper('table15', domain, '')}, Table 15 |")
    return lines, records


def write_fb_report(paths: list[str | Path], out: str | Path | None = None, reps: int = 2000) -> dict[str, Path]:
    """Write ``fb_report.md`` and ``fb_report.csv`` into ``out`` (default: the first file's folder)."""
    results = load_fb_results(paths)
    lines, records = fb_report(results, reps)
    r0 = results[0]
    folder = Path(out) if out is not None else Path(r0["path"]).parent
    folder.mkdir(parents=True, exist_ok=True)
    n_ep = _episodes(r0)
    md = [f"# FB zero-shot returns: {r0['domain']}", "",
          f"* {len(results)} model(s): " + ", ".join(f"{r['label']} ({r['path']})" for r in results),
          f"* each cell: `pi_{{w_r}}`'s mean undiscounted return over {n_ep} episodes (env seeds "
          f"{r0.get('eval_seed')}..{int(r0.get('eval_seed', 0)) + n_ep - 1}), `w_r` from the relabelled dataset; "
          "the interval is a 95 % BCa bootstrap over the seeds (fewer than 3 seeds: no interval); the tasks' mean "
          "uses the stratified bootstrap over (task, seed); random: a uniform policy on the same starts",
          "", *lines, ""]
    paths_out = {"markdown": folder / "fb_report.md", "csv": folder / "fb_report.csv"}
    paths_out["markdown"].write_text("\n".join(md))
    with open(paths_out["csv"], "w", newline="") as f:
        csv.writer(f).writerows(records)
    return paths_out
