"""``tdflow bench gradvar`` end to end on a few steps (a smoke test; the numbers are tested elsewhere)."""

from __future__ import annotations

import argparse

import pytest

from tdflow.bench import gradvar as bench
from tdflow.errors import TdflowError


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_bench_prints_table_and_writes_figure(tmp_path, capsys):
    out = tmp_path / "fig.png"
    args = _args("--steps", "5", "--gammas", "0.5", "0.99", "--num-batches", "2", "--batch-size", "8",
                 "--replicas", "2", "--out", str(out))
    assert bench.run(args) == 0
    text = capsys.readouterr().out
    assert "sigma2(TD-CFM) | sigma2(TD-CFM(C)) | sigma2(TD²-CFM)" in text
    assert "sigma2_algo(TD-CFM)" in text
    assert text.count("\n0.99 | ") == 2 and out.stat().st_size > 0


def test_bench_bad_input():
    with pytest.raises(TdflowError, match="gamma"):
        bench.run(_args("--steps", "5", "--gammas", "1.5"))
    with pytest.raises(TdflowError, match="steps"):
        bench.run(_args("--steps", "0"))
