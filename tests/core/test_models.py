"""The vector field's building blocks: the fast mish, the folded FiLM parameters, the bf16 copy used for
target evaluations, and the compiled training path (docs/performance.md)."""

from __future__ import annotations

import copy
import shutil

import pytest
import torch
import torch.nn.functional as F

from tdflow.config import get_preset
from tdflow.methods import get_method
from tdflow.models.activations import mish
from tdflow.models.vector_field import NetConfig, VectorField
from tdflow.training.trainer import DeviceData, Trainer

NET = NetConfig(widths=(32, 48), cond_widths=(16,), time_freq_dim=16, time_widths=(16,))


def _randomised(net: VectorField, seed: int = 0) -> VectorField:
    # film_t/film_c start at zero (an un-modulated LayerNorm); random weights exercise every path.
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=g))
    return net


def test_mish_matches_torch_in_both_paths_and_leaves_input_alone():
    x = torch.cat([torch.linspace(-30, 30, 2001), torch.tensor([0.0, 19.9, 20.0, 20.1, 80.0])])
    want = F.mish(x.double()).float()
    with torch.no_grad():
        x_in = x.clone()
        got_inplace = mish(x_in)
        assert torch.equal(x_in, x)  # the in-place variant only reuses its own temporaries
    xg = x.clone().requires_grad_(True)
    got_grad = mish(xg)
    torch.testing.assert_close(got_inplace, want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got_grad, got_inplace, rtol=0, atol=0)
    got_grad.sum().backward()
    xr = x.double().requires_grad_(True)
    F.mish(xr).sum().backward()
    torch.testing.assert_close(xg.grad, xr.grad.float(), rtol=1e-4, atol=1e-5)


def test_forward_equals_the_film_formula_by_hand():
    torch.manual_seed(0)
    net = _randomised(VectorField(3, 5, NET))
    x, t, c = torch.randn(7, 3), torch.rand(7), torch.randn(7, 5)
    film = net.film_t(net.time(t)) + net.film_c(net.cond(c))  # (scale, shift) per block, no folding
    film = film.split(net._film_sizes, dim=-1)

    def block(blk, h, f):
        scale, shift = f.chunk(2, dim=-1)
        y = F.layer_norm(blk.lin1(h), (blk.out_dim,)) * (1.0 + scale) + shift
        y = y * torch.tanh(F.softplus(y))
        return blk.lin2(y) + blk.skip(h)

    h, skips = net.inp(x), []
    for i, blk in enumerate(net.down):
        h = block(blk, h, film[i])
        skips.append(h)
    for j, blk in enumerate(net.up):
        h = block(blk, torch.cat([h, skips.pop()], -1), film[len(net.down) + j])
    want = net.out(h)
    torch.testing.assert_close(net(x, t, c), want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(net(x, t, encoded=net.encode(c)), want, rtol=1e-5, atol=1e-5)
    assert "film_offset" not in net.state_dict()  # checkpoints keep their keys


def test_bf16_copy_runs_without_autocast_and_matches_autocast():
    net = _randomised(VectorField(3, 5, NET)).requires_grad_(False)
    low = copy.deepcopy(net).to(torch.bfloat16)
    x, t, c = torch.randn(64, 3), torch.rand(64), torch.randn(64, 5)
    with torch.no_grad():
        pure = low(x.bfloat16(), t, encoded=low.encode(c.bfloat16())).float()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            auto = low(x, t, c).float()
        full = net(x, t, c)
    # bf16 has 8 bits of mantissa: both agree with fp32 to a few % of the output's scale.
    scale = full.abs().max()
    assert (pure - full).abs().max() < 0.05 * scale
    assert (auto - full).abs().max() < 0.05 * scale


def _trainer(compile: bool, name: str = "td2-cfm") -> Trainer:
    cfg = get_preset("tiny")
    cfg = type(cfg)(**{**cfg.__dict__, "steps": 3, "batch_size": 32, "compile": compile,
                       "net": NET, "amp": "none"})
    cls = get_method(name)
    method = cls(cls.config_cls(), cfg.net)
    torch.manual_seed(0)
    nets = method.build(3, 5)
    g = torch.Generator().manual_seed(1)
    data = DeviceData(torch.randn(256, 3, generator=g), torch.randn(256, 2, generator=g),
                      torch.randn(256, 3, generator=g), torch.randn(256, 2, generator=g))
    return Trainer(method, nets, data, cfg, 0.9, 0.1, torch.Generator().manual_seed(2), torch.device("cpu"),
                   progress=False)


@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                    reason="torch.compile on CPU needs a C++ compiler")
def test_compiled_training_matches_eager():
    eager, compiled = _trainer(False), _trainer(True)
    from torch._dynamo.eval_frame import OptimizedModule
    assert isinstance(compiled._loss_nets["field"], OptimizedModule)
    assert isinstance(compiled._loss_target["field"], OptimizedModule)
    assert not isinstance(compiled.nets["field"], OptimizedModule)  # what the GHM gets stays plain
    for _ in range(3):
        m_e, m_c = eager.train_step(), compiled.train_step()
        torch.testing.assert_close(m_c["loss_model"], m_e["loss_model"], rtol=1e-4, atol=1e-5)
    for (name, p_e), p_c in zip(eager.nets.named_parameters(), compiled.nets.parameters()):
        torch.testing.assert_close(p_c, p_e, rtol=1e-4, atol=1e-5, msg=name)
    for p_e, p_c in zip(eager.target.parameters(), compiled.target.parameters()):
        torch.testing.assert_close(p_c, p_e, rtol=1e-4, atol=1e-5)


@pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                    reason="torch.compile on CPU needs a C++ compiler")
def test_gan_compiles_only_its_targets():
    # Its R1/R2 penalties need a double backward, which compiled graphs do not support.
    tr = _trainer(True, "gan")
    from torch._dynamo.eval_frame import OptimizedModule
    assert not isinstance(tr._loss_nets["gen"], OptimizedModule)
    assert isinstance(tr._loss_target["gen"], OptimizedModule)
    m = tr.train_step()
    assert torch.isfinite(m["loss_generator"])


def test_compile_without_a_cpu_compiler_falls_back_to_eager(monkeypatch):
    import tdflow.training.trainer as trainer_mod

    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler"):
        tr = _trainer(True)
    assert not tr.compiled and tr._loss_nets is tr.nets
    with pytest.warns(RuntimeWarning):
        assert trainer_mod.can_compile(torch.device("cpu")) is False
    tr.train_step()
