"""tdflow bench sampler: runs, and tells the paper's 20 uniform first-order DDIM steps from the default."""

import json

from tdflow.bench.sampler import format_likelihood, format_table, likelihood_bias, run_sampler_bench, settings
from tdflow.cli import main
from tdflow.paths.schedules import VPSchedule


def test_sampler_bench_separates_the_samplers():
    out = run_sampler_bench(VPSchedule(), settings(["uniform", "log-snr"], [1, 2], [20]), samples=8000,
                            conditions=1, gamma=0.5, seed=0, progress=False)
    rows = {(r["spacing"], r["order"]): r for r in out["rows"]}
    assert rows[("uniform", 1)]["gaussian"]["0.1"] < 0.5  # the last uniform step collapses narrow laws
    assert abs(rows[("log-snr", 2)]["gaussian"]["0.3"] - 1) < 0.1
    assert abs(rows[("log-snr", 2)]["world_mean"] - 1) < 0.1
    assert "world mean" in format_table(out)


def test_sampler_cli_writes_json(tmp_path, capsys):
    out = tmp_path / "s.json"
    assert main(["bench", "sampler", "--samples", "500", "--conditions", "1", "--gamma", "0.5", "--spacings",
                 "log-snr", "--orders", "2", "--steps", "5", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["rows"][0]["steps"] == 5
    text = capsys.readouterr().out
    assert "log-snr" in text and "likelihood path" in text
    assert {r["steps"] for r in json.loads(out.read_text())["likelihood"]} == {20, 40}


def test_likelihood_check_finds_the_uniform_grid_bias():
    """With the exact noise predictor, 20 uniform likelihood steps over-state the world's density; log-SNR
    steps are closer, and 40 log-SNR steps are within 0.01 nats/dim."""
    rows = likelihood_bias(VPSchedule(), ["uniform", "log-snr"], [20, 40], samples=500, conditions=1, gamma=0.95,
                           seed=0, progress=False)
    bias = {(r["spacing"], r["steps"]): r["bias_per_dim"] for r in rows}
    assert bias[("uniform", 20)] > 0.01
    assert abs(bias[("log-snr", 20)]) < bias[("uniform", 20)] / 2
    assert abs(bias[("log-snr", 40)]) < 0.01
    assert "bias/dim" in format_likelihood(rows)


def test_bootstrap_chain_to_a_level_is_exact_in_the_limit():
    """TD²-DD's chain from tau = 1 to a level, with the exact noise: 40 steps imply the true data variance within
    1.5 % at every level and width; 5 steps under-disperse by more than 15 % (cosine schedule, quantile noise, so
    the numbers are deterministic)."""
    from tdflow.bench.sampler import chain_variance, format_chain

    rows = chain_variance(VPSchedule(kind="cosine"), [5, 40], [0.05, 0.2], samples=20_000)
    k = {(r["steps"], r["level"]): r["k"] for r in rows}
    assert all(abs(v - 1) < 0.015 for lvl in (0.05, 0.2) for v in k[(40, lvl)].values())
    assert all(v < 0.85 for lvl in (0.05, 0.2) for s, v in k[(5, lvl)].items() if s in ("0.1", "0.3"))
    assert "under-dispersed" in format_chain(rows, "cosine")


def test_sampler_cli_chain_levels(tmp_path, capsys):
    out = tmp_path / "s.json"
    args = ["bench", "sampler", "--samples", "500", "--conditions", "1", "--spacings", "log-snr", "--orders", "2",
            "--steps", "5", "--likelihood-steps", "5", "--likelihood-samples", "50", "--chain-steps", "5"]
    assert main([*args, "--chain-levels", "0.1,0.3", "--out", str(out)]) == 0
    assert [r["level"] for r in json.loads(out.read_text())["chain"]] == [0.1, 0.3]
    assert "bootstrap chain to a level" in capsys.readouterr().out
    assert main([*args, "--chain-levels", "1.5"]) == 2
    assert "--chain-levels must lie in (0, 1)" in capsys.readouterr().err
