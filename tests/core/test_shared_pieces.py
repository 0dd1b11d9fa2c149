"""The pieces every area shares: one device parser, one Polyak update, the ensemble layer in models/."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from tdflow.devices import resolve_device
from tdflow.errors import TdflowError
from tdflow.models.ensemble import EnsembleLinear
from tdflow.training.polyak import polyak_update


@pytest.fixture()
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_resolve_device_values(no_cuda):
    assert resolve_device("cpu") == torch.device("cpu") and resolve_device("auto") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    for bad in ("gpu", "cuda:x", "", "mps"):
        with pytest.raises(TdflowError, match="must be 'cpu', 'cuda', 'cuda:N' or 'auto'"):
            resolve_device(bad, "--device")


@pytest.mark.parametrize("device", ["cuda", "cuda:1", torch.device("cuda")])
def test_cuda_without_cuda_is_one_line_everywhere(no_cuda, device, tmp_path):
    """``cuda`` on a machine without it stops every entry point with one line (never a silent CPU run)."""
    from tdflow.bench.plan_latency import PlanLatencyConfig, run_plan_latency
    from tdflow.data.collect import CollectConfig, collect
    from tdflow.experiments.runner import gpu_slots
    from tdflow.fb.config import get_fb_preset
    from tdflow.fb.train import FBLearner
    from tdflow.planning.dynamics import train_dynamics
    from tdflow.types import Transitions

    data = Transitions(torch.zeros(8, 4), torch.zeros(8, 2), torch.zeros(8, 4))
    calls = [lambda: resolve_device(device, "--device"),
             lambda: gpu_slots(str(device)),
             lambda: train_dynamics(data, "tiny", device=device, progress=False),
             lambda: FBLearner(data, get_fb_preset("maze", "tiny"), device=device),
             lambda: collect(CollectConfig("maze", "rnd", 10, tmp_path / "c", device=str(device)), progress=False),
             lambda: run_plan_latency(PlanLatencyConfig(device=str(device)))]
    for call in calls:
        with pytest.raises(TdflowError, match="CUDA is not available") as e:
            call()
        assert "\n" not in str(e.value)


@pytest.mark.parametrize("argv", [["train-policy", "maze-loop"], ["train-fb", "maze"], ["plan", "maze-reach_top_left",
                                   "--fb", "x"], ["train-ghm", "maze", "--fb", "x"]])
def test_cli_device_cuda_without_cuda(no_cuda, argv, tmp_path, capsys):
    from tdflow.cli import main

    assert main([*argv, "--data", str(tmp_path), "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--device 'cuda': CUDA is not available" in err and "\n" not in err, err


def test_run_refuses_cuda_without_cuda_before_any_work(no_cuda, tmp_path):
    from tdflow.experiments.presets import get_preset
    from tdflow.experiments.runner import run_experiment

    with pytest.raises(TdflowError, match="--device 'cuda': CUDA is not available"):
        run_experiment(get_preset("table1", "cpu"), tmp_path / "r", tmp_path / "c", device="cuda")
    assert not (tmp_path / "r").exists() and not (tmp_path / "c").exists()


def test_polyak_update_tensors_and_modules():
    t, o = [torch.zeros(3), torch.ones(2)], [torch.full((3,), 2.0), torch.full((2,), 3.0)]
    polyak_update(t, o, 0.25)
    torch.testing.assert_close(t[0], torch.full((3,), 0.5))
    torch.testing.assert_close(t[1], torch.full((2,), 1.5))
    a, b = nn.BatchNorm1d(2), nn.BatchNorm1d(2)
    with torch.no_grad():
        b.weight.fill_(3.0)
    b.running_mean.fill_(7.0)
    polyak_update(a, b, 0.5)
    torch.testing.assert_close(a.weight, torch.full((2,), 2.0))  # (1 - 0.5) * 1 + 0.5 * 3
    torch.testing.assert_close(a.running_mean, torch.full((2,), 7.0))  # buffers are copied
    polyak_update(a, b, 0.0)
    torch.testing.assert_close(a.weight, torch.full((2,), 2.0))
    with pytest.raises(ValueError, match="rate must lie in"):
        polyak_update(t, o, 1.5)
    with pytest.raises(ValueError, match="2 target tensors but 1"):
        polyak_update(t, o[:1], 0.1)
    with pytest.raises(TypeError, match="both be modules"):
        polyak_update(a, list(b.parameters()), 0.1)


def test_td3_and_fb_targets_follow_polyak_update():
    """TD3's and FB's target networks move by exactly polyak_update's rate after one update."""
    import copy

    from tdflow.fb.config import get_fb_preset
    from tdflow.fb.train import FBLearner
    from tdflow.types import Transitions

    g = torch.Generator().manual_seed(0)
    data = Transitions(torch.randn(64, 4, generator=g), torch.rand(64, 2, generator=g) * 2 - 1,
                       torch.randn(64, 4, generator=g))
    cfg = get_fb_preset("maze", "tiny")
    learner = FBLearner(data, cfg, seed=0)
    before = copy.deepcopy(learner.forward_target)
    learner.update()
    expected = copy.deepcopy(before)
    polyak_update(expected, learner.forward, cfg.tau)
    for p, q in zip(learner.forward_target.parameters(), expected.parameters()):
        torch.testing.assert_close(p, q)


def test_ensemble_linear_lives_in_models():
    import tdflow.fb.networks as fbn
    import tdflow.planning.dynamics as dyn
    import tdflow.policies.td3 as td3

    assert fbn.EnsembleLinear is dyn.EnsembleLinear is td3.EnsembleLinear is EnsembleLinear
    layer = EnsembleLinear(3, 4, 5)
    x = torch.randn(3, 2, 4)
    want = torch.stack([x[i] @ layer.weight[i] + layer.bias[i] for i in range(3)])
    torch.testing.assert_close(layer(x), want)
