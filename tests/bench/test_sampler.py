"""tdflow bench sampler: runs, and tells the paper's 20 uniform first-order DDIM steps from the default."""

import json

from tdflow.bench.sampler import format_table, run_sampler_bench, settings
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
    assert "log-snr" in capsys.readouterr().out
