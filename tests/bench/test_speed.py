"""``tdflow bench speed``: the FLOP counter against analytic counts, and the whole bench at tiny sizes."""

from __future__ import annotations

import json

import pytest
import torch
from torch import nn

from tdflow.bench.speed import SpeedConfig, count_flops, linear_flops, matmul_rate, run_speed
from tdflow.cli import main


def test_flop_counter_gives_the_analytic_count_of_a_linear():
    lin = nn.Linear(48, 40)
    x = torch.randn(32, 48, requires_grad=True)
    assert count_flops(lambda: lin(x)) == linear_flops(32, 48, 40) == 2 * 32 * 48 * 40
    # Backward: one product for the input gradient and one for the weight gradient.
    assert count_flops(lambda: lin(x).sum().backward()) == linear_flops(32, 48, 40, backward=True)


def test_flop_counter_survives_double_backward():
    """The GAN's R1 penalty differentiates through a gradient; the counter must not break there."""
    lin = nn.Linear(8, 1, bias=False)
    x = torch.randn(16, 8, requires_grad=True)

    def penalty() -> None:
        (g,) = torch.autograd.grad(lin(x).sum(), x, create_graph=True)
        (g * g).sum().backward()

    assert count_flops(penalty) > linear_flops(16, 8, 1)


def test_matmul_rate_is_positive_and_finite():
    rate = matmul_rate(64, 32, 32, torch.float32, torch.device("cpu"), repeats=1, min_seconds=0.001)
    assert 0 < rate < 1e15


@pytest.fixture(scope="module")
def quick_result():
    cfg = SpeedConfig(presets=("tiny",), methods=("td2-cfm", "mc-cfm"), state_dim=4, action_dim=2, repeats=1,
                      matmul_shapes=((64, 32, 32),), matmul_repeats=1, sample_conditions=4, sample_per_condition=4,
                      nll_states=8, scaling=True, scaling_preset="tiny", scaling_dims=(2, 4), scaling_widths=(16,),
                      scaling_batches=(16,), scaling_gammas=(0.9, 0.999))
    return run_speed(cfg)


def test_quick_bench_rows(quick_result):
    r = quick_result
    assert {row["precision"] for row in r["matmul"]} == {"fp32", "bf16"}
    train = {(row["method"], row["precision"]): row for row in r["train"]}
    assert set(train) == {(m, p) for m in ("td2-cfm", "mc-cfm") for p in ("fp32", "bf16")}
    for row in train.values():
        assert row["steps_per_s"] > 0 and row["flops"] > 0 and row["fraction_of_peak"] > 0
    # TD²-CFM runs 21 target passes on top of MC-CFM's online pass: far more FLOPs per step.
    assert train[("td2-cfm", "fp32")]["flops"] > 5 * train[("mc-cfm", "fp32")]["flops"]
    assert train[("td2-cfm", "fp32")]["flops"] == train[("td2-cfm", "bf16")]["flops"]
    ref = r["reference"][0]
    assert ref["speedup_fp32"] > 0 and ref["speedup_bf16"] > 0
    # The reference recomputes the condition part of FiLM on each of its 21 target calls: more FLOPs.
    assert ref["flops"] > train[("td2-cfm", "fp32")]["flops"]
    assert {(s["what"], s["impl"]) for s in r["sampling"]} == {("sample", "real"), ("sample", "reference"),
                                                                ("nll-exact", "real")}
    assert all(s["states_per_s"] > 0 for s in r["sampling"])


def test_td2_cfm_step_cost_does_not_depend_on_gamma(quick_result):
    """Same FLOPs per step at gamma 0.9 and 0.999 (the horizon never enters the step)."""
    by_gamma = {row["gamma"]: row["gflop_per_step"] for row in quick_result["scaling"] if row["factor"] == "gamma"}
    assert set(by_gamma) == {0.9, 0.999} and by_gamma[0.9] == by_gamma[0.999]
    by_dim = {row["value"]: row["gflop_per_step"] for row in quick_result["scaling"] if row["factor"] == "state_dim"}
    assert by_dim[4] > by_dim[2]  # the input/output layers grow with the state dimension


def test_cli_quick_writes_json(tmp_path, capsys):
    out = tmp_path / "speed.json"
    rc = main(["bench", "speed", "--quick", "--presets", "tiny", "--methods", "td2-cfm", "--precisions", "fp32",
               "--state-dim", "3", "--action-dim", "2", "--json", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "(a) dense matmul" in text and "(d) reference" in text and "td2-cfm" in text
    data = json.loads(out.read_text())
    assert data["train"][0]["method"] == "td2-cfm" and data["reference"][0]["speedup_fp32"] > 0


def test_cli_rejects_bad_input(capsys):
    assert main(["bench", "speed", "--quick", "--presets", "nope"]) == 2
    assert "unknown preset 'nope'" in capsys.readouterr().err
    assert main(["bench", "speed", "--quick", "--precisions", "fp16"]) == 2
    assert main(["bench", "speed", "--quick", "--methods", "bogus"]) == 2
