"""Report tables from synthetic rows: layout, paper columns, CSV, and the ablation sections."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import pytest

from tdflow.errors import TdflowError
from tdflow.experiments.paper_numbers import lookup, paper_cell
from tdflow.experiments.report import cells, write_report


def _row(exp: str, task: str, method: str, seed: int, variant: str = "g0.99", gamma: float = 0.99,
         **metrics: Any) -> dict[str, Any]:
    m = {"emd_euclidean": 0.03, "emd_sqeuclidean": 0.001, "nll": -0.5, "mse_v": 10.0, **metrics}
    return {"format": 1, "experiment": exp, "scale": "tiny", "task": task, "method": method, "seed": seed,
            "variant": variant, "domain": task.split("-")[0], "gamma": gamma, "preset": f"{exp}/tiny",
            "preset_note": "synthetic", "metrics": m, "samples_file": None, "ghm_meta": {"step": 10},
            "eval": {"num_starts": 2, "num_samples": 32, "horizon": 20, "paper_protocol": False},
            "timings": {"train_s": 1.0, "eval_s": 1.0}}


def _write(run: Path, rows: list[dict[str, Any]]) -> None:
    (run / "rows").mkdir(parents=True)
    for i, r in enumerate(rows):
        (run / "rows" / f"r{i}.json").write_text(json.dumps(r))


def test_paper_numbers_are_typed_in() -> None:
    assert paper_cell("maze", "loop", "td2-cfm", "mse_v") == (1.75, 0.13)  # Table 11
    assert paper_cell("walker", "", "td-cfm", "emd") == (13.53, 0.11)  # Table 1
    assert paper_cell("maze", "", "gan", "nll") is None  # the GAN has no density
    assert lookup("table10", "maze", "loop", "td2-cfm", "mse_v@ode5") == (23.82, 2.05)
    assert lookup("table2", "all", "", "td-cfm-c", "delta_emd") == (14.08, 12.42)


def test_table1_layout_csv_and_ratios(tmp_path: Path) -> None:
    run = tmp_path / "run"
    rows = [_row("table1", "maze-loop", "td2-cfm", s, mse_v=v, nll_standardized=1.8)
            for s, v in enumerate([1.0, 2.0, 3.0])]
    rows += [_row("table1", "maze-loop", "td-cfm", s, mse_v=20.0, nll_standardized=1.8) for s in range(3)]
    rows += [_row("table1", "maze-loop", "gan", s, nll=None) for s in range(3)]
    _write(run, rows)
    paths = write_report(run, reps=4000)  # BCa of (1, 2, 3): the bounds are the extremes 1 and 3
    md = paths["markdown"].read_text()
    # Table 1 layout: the domain is printed once, methods in the paper's order, n, the paper next to ours;
    # equal scores say so instead of a zero-width interval
    assert ("| maze | TD-CFM | 3 | 0.03 (all equal) | 0.001 (all equal) | -0.5 (all equal) | 1.8 (all equal) | "
            "20 (all equal) |") in md
    assert ("|  | TD²-CFM | 3 | 0.03 (all equal) | 0.001 (all equal) | -0.5 (all equal) | 1.8 (all equal) | "
            "2 [1, 3] | 0.021 (0) | -0.843 (0.027) | 8.74 (2.09) |") in md
    assert "| Domain | Method | n |" in md and "95 % BCa bootstrap" in md and "[0.03, 0.03]" not in md
    assert "|  | TD²-CFM |" in md and "| 2 [1, 3] | 0.02 (0.001) | -0.674 (0.072) | 1.75 (0.13) |" in md
    assert "| maze-loop | TD-CFM | 1× | 1× | +0.000 | 10× |" in md  # ratio to TD²-CFM
    assert "| GAN |" in md and "1 of the paper's 5 tasks" in md and "fewer than the paper's" in md
    with open(paths["csv"]) as f:
        recs = list(csv.DictReader(f))
    got = [r for r in recs if r["task"] == "maze-loop" and r["method"] == "td2-cfm" and r["metric"] == "mse_v"]
    assert len(got) == 1 and float(got[0]["mean"]) == 2.0 and got[0]["paper_table"] == "table11"
    assert got[0]["ci_method"] == "BCa" and got[0]["n"] == "3"
    gan_nll = [r for r in recs if r["method"] == "gan" and r["metric"] == "nll" and r["task"]]
    assert gan_nll[0]["n"] == "0"


def test_horizon_ode_and_curved_sections(tmp_path: Path) -> None:
    run = tmp_path / "run"
    rows = []
    for g, v, vmc in [(0.8, 1.0, 2.0), (0.99, 2.5, 50.0)]:
        rows += [_row("horizon", "maze-loop", "td2-cfm", s, f"g{g}", g, mse_v=v, v_mc_mean=vmc) for s in range(2)]
    rows += [_row("ode-steps", "maze-loop", "td2-cfm", 0, f"ode{k}", emd_euclidean=0.1 / k) for k in (2, 5)]
    for var, d in [("linear", 0.0), ("cosine", 1.0)]:
        rows += [_row("curved", "maze-loop", "td-cfm-c", s, var, mse_v=10.0 + d * (s + 1)) for s in range(2)]
    _write(run, rows)
    paths = write_report(run, reps=200)
    md = paths["markdown"].read_text()
    # 2 seeds: the values, no interval, and the caption says n
    assert "| TD²-CFM | 1, 1 (mean 1; no interval) | 2.5, 2.5 (mean 2.5; no interval) |" in md
    assert "n = 2 seeds per cell; 95 % BCa bootstrap intervals, none with fewer than 3" in md
    assert "grows 2.5× from H=5 to H=100" in md and "n = 1 seed per cell" in md  # the ODE table: one seed
    assert "MSE(V)·(1−γ)²" in md and "it changes 0.00625×" in md  # 2.5·0.01² / (1·0.2²)
    assert "relative value error" in md and "| TD²-CFM | 0.5 | 0.0316 |" in md  # √1/2, √2.5/50
    assert paths["horizon"].stat().st_size > 1000
    assert "| maze-loop | TD²-CFM | 2 |" in md and "| -0.48 (0.21) | 0.076 (0.003) | 379.52 (81.75) |" in md
    assert ("| maze-loop | TD-CFM(C) | MSE(V) ↓ | 10, 10 (mean 10; no interval) | 11, 12 (mean 11.5; no interval) "
            "| 1, 2 (mean 1.5; no interval) | +1.34e+03 |") in md
    assert "| TD-CFM(C) | EMD (W1) ↓ | 0, 0 (mean 0; no interval) | 14.08 (12.42) |" in md
    assert "n = 2 paired seeds (over all tasks) per cell" in md


def test_precision_section_pairs_bf16_with_fp32_by_seed(tmp_path: Path) -> None:
    run = tmp_path / "run"
    rows = [_row("precision", "maze-loop", "td2-cfm", s, "fp32", emd_euclidean=0.10 + 0.01 * s) for s in range(3)]
    rows += [_row("precision", "maze-loop", "td2-cfm", s, "bf16", emd_euclidean=0.11 + 0.01 * s) for s in range(3)]
    _write(run, rows)
    md = write_report(run, reps=200, figures=False)["markdown"].read_text()
    assert "## Precision: fp32 against bf16 autocast" in md
    assert "| maze-loop | TD²-CFM | EMD (W1) ↓ | 0.11 [0.1, 0.12] | 0.12 [0.11, 0.13] | 0.01 (all equal) |" in md
    assert "n = 3 seeds per cell" in md
    assert "single-policy results" not in md  # not shown as a Table-1 layout of one variant


def test_older_rows_get_the_standardized_nll_from_their_model_file(tmp_path: Path) -> None:
    import math

    import torch

    from tdflow.experiments.report import load_rows
    from tdflow.training.checkpoint import save_checkpoint

    run = tmp_path / "run"
    _write(run, [_row("table1", "maze-loop", "td2-cfm", 0), _row("table1", "maze-loop", "td2-cfm", 1),
                 _row("table1", "maze-loop", "gan", 0, nll=None)])
    (run / "models").mkdir()
    std = torch.tensor([0.1, 0.1, 0.5, 0.5])
    for i in (0, 2):  # r1 has no model file: it stays as it was
        save_checkpoint(run / "models" / f"r{i}.pt", {"norm": {"mean": torch.zeros(4), "std": std}})
    rows = load_rows(run)
    scale = (2 * math.log(0.1) + 2 * math.log(0.5)) / 4
    assert rows[0]["metrics"]["state_log_scale"] == pytest.approx(scale)
    assert rows[0]["metrics"]["nll_standardized"] == pytest.approx(-0.5 - scale)  # −0.5 + 1.50
    assert "nll_standardized" not in rows[1]["metrics"]
    assert "nll_standardized" not in rows[2]["metrics"]  # no NLL (a GAN), nothing to convert
    assert json.loads((run / "rows" / "r0.json").read_text())["metrics"].get("nll_standardized") is None


def test_report_bad_input(tmp_path: Path) -> None:
    with pytest.raises(TdflowError, match="no rows/ folder"):
        cells(__import__("tdflow.experiments.report", fromlist=["load_rows"]).load_rows(tmp_path))
    (tmp_path / "rows").mkdir()
    (tmp_path / "rows" / "x.json").write_text("{half")
    with pytest.raises(TdflowError, match="corrupt row file"):
        write_report(tmp_path)


def test_quality_bench_table_ratios_and_goals(tmp_path: Path) -> None:
    from tdflow.bench.quality import goal_lines, quality_table

    rows = [_row("quality", "maze-loop", "td2-cfm", s, mse_v=2.0, emd_euclidean=0.02) for s in range(3)]
    rows += [_row("quality", "maze-loop", "td-cfm", s, mse_v=30.0, emd_euclidean=0.05) for s in range(3)]
    rows += [_row("quality", "maze-loop", "vae", s, mse_v=10.0, emd_euclidean=0.4, nll=None) for s in range(3)]
    recs = cells(rows, reps=200)
    table = "\n".join(quality_table(recs))
    assert "| method | n |" in table and "| TD-CFM | 3 | 0.05 (all equal) |" in table
    assert "| 2.5× | 1× | +0.000 (diff) | 15× |" in table
    goals = goal_lines(recs)
    assert "goal MSE(V) TD-CFM / TD²-CFM = 15 (≥ 10: met)" in goals
    assert "goal MSE(V) VAE / TD²-CFM = 5 (≥ 10: NOT met)" in goals
    assert "goal lowest EMD (W1): TD²-CFM 0.0200 (met)" in goals


def test_quality_bench_diffusion_goals_and_spread(tmp_path: Path) -> None:
    import numpy as np

    from tdflow.bench.quality import diffusion_goal_lines, spread_lines

    rows = [_row("quality", "maze-loop", "td2-cfm", s, mse_v=2.0, emd_euclidean=0.02) for s in range(3)]
    rows += [_row("quality", "maze-loop", "td2-dd", s, mse_v=10.0, emd_euclidean=0.031) for s in range(3)]
    rows += [_row("quality", "maze-loop", "td-dd", s, mse_v=40.0, emd_euclidean=0.04) for s in range(3)]
    goals = diffusion_goal_lines(cells(rows, reps=200))
    assert any("TD²-DD / TD²-CFM = 1.55 (≤ 1.5: NOT met)" in g for g in goals)
    assert any("TD-DD / TD²-CFM = 2 (≤ 2.5: met)" in g for g in goals)
    assert any("TD²-DD / TD-DD = 0.25 (≤ 0.2: NOT met)" in g for g in goals)
    assert diffusion_goal_lines(cells(rows[:3], reps=200)) == []  # no diffusion rows: no goal line
    # spread: a model at half the truth's (x, y) spread reads 0.5; rows without a samples file are skipped
    rng = np.random.default_rng(0)
    truth = rng.normal(size=(2, 500, 4))
    mean = truth.mean(axis=1, keepdims=True)
    np.savez(tmp_path / "s.npz", model=mean + 0.5 * (truth - mean), truth=truth, start=truth[:, 0])
    rows[3]["samples_file"] = str(tmp_path / "s.npz")
    (line,) = spread_lines(rows)
    assert "TD²-DD 0.5 (n = 2)" in line and "TD-DD" not in line
    assert spread_lines(rows[:3]) == []


def test_value_bias_table_renders_rows_with_and_without_the_effective_discount(tmp_path: Path) -> None:
    run = tmp_path / "run"
    eff = dict(effective_gamma=0.98, effective_horizon=50.0, effective_horizon_ratio=0.5,
               effective_gamma_at_edge=False)
    rows = [_row("table1", "maze-loop", "td2-cfm", s, v_ghm_mean=30.0, v_mc_mean=40.0, **eff) for s in range(2)]
    # rows written before the diagnostic existed: no such fields at all
    rows += [_row("table1", "maze-loop", "td-cfm", s, v_ghm_mean=20.0, v_mc_mean=40.0) for s in range(2)]
    # a ground truth without trajectories: the fields are there but None
    rows += [_row("table1", "maze-loop", "gan", 0, nll=None, v_ghm_mean=10.0, v_mc_mean=40.0,
                  **dict.fromkeys(eff))]
    rows += [_row("table1", "maze-loop", "vae", 0, nll=None, v_ghm_mean=36.0, v_mc_mean=40.0,
                  **{**eff, "effective_gamma": 0.9975, "effective_horizon_ratio": 4.0, "effective_gamma_at_edge": True})]
    _write(run, rows)
    md = write_report(run, reps=200, figures=False)["markdown"].read_text()
    assert "### table1: value bias and effective discount" in md
    assert "| maze-loop | g0.99 | 0.99 | TD²-CFM | 2 | 30 | 40 | 0.75 | 0.98 | 0.5 |" in md
    assert "| maze-loop | g0.99 | 0.99 | TD-CFM | 2 | 20 | 40 | 0.5 | — | — |" in md
    assert "| maze-loop | g0.99 | 0.99 | GAN | 1 | 10 | 40 | 0.25 | — | — |" in md
    assert "| maze-loop | g0.99 | 0.99 | VAE | 1 | 36 | 40 | 0.9 | 0.9975 | 4 (edge) |" in md
    # the oldest rows, without V̂ either, render with dashes (and the Table 1 layout is unchanged)
    old = tmp_path / "old"
    _write(old, [_row("table1", "maze-loop", "td2-cfm", 0)])
    md_old = write_report(old, reps=200, figures=False)["markdown"].read_text()
    assert "value bias" not in md_old and "| maze | TD²-CFM |" in md_old
