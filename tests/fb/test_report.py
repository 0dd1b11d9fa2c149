"""`tdflow report --fb`: FB zero-shot returns over seeds, from `tdflow train-fb --json` files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tdflow.cli import main
from tdflow.errors import TdflowError
from tdflow.fb.report import fb_report, load_fb_results, write_fb_report

TASKS = ("maze-loop", "maze-square")


def _result(path, seed, fb_means, eval_seed=1000, episodes=2, domain="maze", tasks=TASKS):
    rows = []
    for t, m in zip(tasks, fb_means):
        rows.append({"task": t, "fb_returns": [m - 1.0, m + 1.0][:episodes], "fb_mean": m,
                     "random_returns": [0.0] * episodes, "random_mean": 10.0 * seed})
    res = {"domain": domain, "trained_seed": seed, "seed": seed, "eval_seed": eval_seed, "episodes": episodes,
           "tasks": rows}
    path.write_text(json.dumps(res))
    return path


def test_fb_report_values_and_intervals(tmp_path) -> None:
    """Per task: the seeds' values, their mean with a BCa interval (3 seeds) around it, random's mean and the
    paper's Table 17 entry; the tasks' mean per seed and over seeds next to Table 15."""
    means = {0: (100.0, 300.0), 1: (200.0, 330.0), 2: (150.0, 360.0)}
    files = [_result(tmp_path / f"s{s}.json", s, m) for s, m in means.items()]
    lines, records = fb_report(load_fb_results(files), reps=500)
    text = "\n".join(lines)
    loop = next(ln for ln in lines if ln.startswith("| loop |"))
    cells = [c.strip() for c in loop.strip("|").split("|")]
    assert cells[1:4] == ["100.0", "200.0", "150.0"]
    point, lo, hi = (float(x) for x in cells[4].replace("[", " ").replace(",", " ").replace("]", " ").split()[:3])
    assert point == 150.0 and lo <= point <= hi and lo < hi and "(n = 3)" in cells[4]
    assert cells[5] == "10.0"  # random: mean over the seeds of 0, 10, 20
    assert cells[6] == "317.59 (8.55)"  # Table 17, FB, maze loop
    total = next(ln for ln in lines if "mean of the tasks" in ln)
    tcells = [c.strip() for c in total.strip("|").split("|")]
    assert tcells[1:4] == ["200.0", "265.0", "255.0"] and tcells[4].startswith("240.0 [")
    assert "472.45 (14.40), Table 15" in tcells[6]
    assert ["maze-square", "seed 2", 360.0, ""] in records
    assert "seed 0 | seed 1 | seed 2" in text


def test_fb_report_two_seeds_have_no_interval(tmp_path) -> None:
    files = [_result(tmp_path / f"s{s}.json", s, (100.0 + s, 200.0)) for s in (0, 1)]
    lines, _ = fb_report(load_fb_results(files), reps=200)
    assert "100.5 (n = 2; no interval)" in "\n".join(lines)
    assert "[" not in next(ln for ln in lines if ln.startswith("| loop |")).split("|")[4]


def test_fb_report_writes_files_and_cli(tmp_path, capsys) -> None:
    files = [_result(tmp_path / f"s{s}.json", s, (100.0 * (s + 1), 50.0)) for s in (0, 1, 2)]
    paths = write_fb_report(files, tmp_path / "rep", reps=200)
    assert paths["markdown"].read_text().startswith("# FB zero-shot returns: maze")
    assert paths["csv"].read_text().splitlines()[0] == "task,seed,fb_mean,random_mean"
    assert main(["report", "--fb", *map(str, files), "--reps", "200"]) == 0
    assert (tmp_path / "fb_report.md").is_file()  # default: the first file's folder
    assert "| loop | 100.0 | 200.0 | 300.0 |" in capsys.readouterr().out


def test_fb_report_refusals(tmp_path, capsys) -> None:
    a = _result(tmp_path / "a.json", 0, (1.0, 2.0))
    cases = {
        "several domains": [a, _result(tmp_path / "b.json", 1, (1.0, 2.0), domain="walker")],
        "different start states": [a, _result(tmp_path / "c.json", 1, (1.0, 2.0), eval_seed=5000)],
        "named twice": [a, _result(tmp_path / "d.json", 0, (3.0, 4.0))],
        "no such file": [tmp_path / "nope.json"],
        "--episodes 0": [_result(tmp_path / "e.json", 0, (1.0, 2.0), episodes=0)],
    }
    for why, files in cases.items():
        with pytest.raises(TdflowError, match=why):
            load_fb_results(files)
    (tmp_path / "x.json").write_text("{not json")
    (tmp_path / "y.json").write_text(json.dumps({"rows": []}))
    for bad, why in (("x.json", "not a JSON file"), ("y.json", "not a `tdflow train-fb --json` file")):
        with pytest.raises(TdflowError, match=why):
            load_fb_results([tmp_path / bad])
    assert main(["report"]) == 2
    assert main(["report", str(tmp_path), "--fb", str(a)]) == 2
    assert main(["report", "--fb", str(tmp_path / "nope.json")]) == 2
    err = capsys.readouterr().err
    assert err.count("tdflow: error:") == 3 and "not both" in err


def test_fb_report_old_files_are_labelled_by_name(tmp_path) -> None:
    """Files written before the seed and episode count were recorded: labelled by their name, episodes counted."""
    p = _result(tmp_path / "old_run.json", 0, (5.0, 6.0))
    res = json.loads(p.read_text())
    for k in ("trained_seed", "seed", "episodes"):
        res.pop(k)
    p.write_text(json.dumps(res))
    (r,) = load_fb_results([p])
    assert r["label"] == "old_run"
    lines, _ = fb_report([r], reps=100)
    assert np.isclose(float(next(ln for ln in lines if ln.startswith("| loop |")).split("|")[2]), 5.0)
