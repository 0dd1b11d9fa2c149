"""The target-rate decay (``ema_final``) and the flow-time density (``time_power``)."""

import pytest
import torch

import tdflow
from tdflow.config import ema_at
from tdflow.errors import TdflowError
from tdflow.methods.flow import sample_times

from .toy import toy_data, toy_policy

KW = dict(method="td2-cfm", gamma=0.9, preset="tiny", progress=False, device="cpu", seed=0)


def test_ema_at_closed_form():
    assert ema_at(0.1, None, 7, 100) == 0.1
    assert ema_at(0.2, 0.02, 0, 101) == pytest.approx(0.2)
    assert ema_at(0.2, 0.02, 50, 101) == pytest.approx(0.2 * 0.1 ** 0.5)  # geometric mid-point
    assert ema_at(0.2, 0.02, 100, 101) == pytest.approx(0.02)
    assert ema_at(0.2, 0.02, 0, 1) == 0.2


def test_the_target_follows_the_decayed_rate():
    """Replay the target update from the recorded online iterates: theta_bar <- lerp(theta_bar, theta, rate_i)."""
    online, targets = [], []

    def record(tr):
        online.append([p.detach().clone() for p in tr.nets.parameters()])
        targets.append([p.detach().clone() for p in tr.target.parameters()])

    start = [p.detach().clone() for p in tdflow.train(toy_data(), toy_policy, steps=1, lr=0.0, weight_decay=0.0,
                                                      **KW).nets.parameters()]
    tdflow.train(toy_data(), toy_policy, steps=8, ema=0.5, ema_final=0.05, callback=record, **KW)
    tgt = start
    for i, it in enumerate(online):
        rate = ema_at(0.5, 0.05, i, 8)
        tgt = [a + rate * (o - a) for a, o in zip(tgt, it)]
    for a, b in zip(tgt, targets[-1]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # and a constant rate gives another target: the option is not ignored
    const = []
    tdflow.train(toy_data(), toy_policy, steps=8, ema=0.5,
                 callback=lambda tr: const.append([p.detach().clone() for p in tr.target.parameters()]), **KW)
    assert not all(torch.equal(a, b) for a, b in zip(const[-1], targets[-1]))


def test_sample_times_power_has_density_p_t_to_the_p_minus_1():
    g = torch.Generator().manual_seed(0)
    t = sample_times(200_000, g, torch.device("cpu"), power=3.0).numpy()
    assert t.min() >= 0.0 and t.max() < 1.0
    # E[t] = p / (p + 1), P(t < 1/2) = 2^-p
    assert t.mean() == pytest.approx(0.75, abs=3e-3)
    assert (t < 0.5).mean() == pytest.approx(0.125, abs=3e-3)
    u = sample_times(1000, torch.Generator().manual_seed(1), torch.device("cpu"))
    v = sample_times(1000, torch.Generator().manual_seed(1), torch.device("cpu"), power=1.0)
    assert torch.equal(u, v)


def test_time_power_changes_training_and_is_validated():
    a = tdflow.train(toy_data(), toy_policy, steps=3, **KW)
    b = tdflow.train(toy_data(), toy_policy, steps=3, time_power=2.0, **KW)
    assert not all(torch.equal(p, q) for p, q in zip(a.nets.parameters(), b.nets.parameters()))
    with pytest.raises(TdflowError, match="time_power"):
        tdflow.train(toy_data(), toy_policy, steps=1, time_power=0.0, **KW)
    with pytest.raises(TdflowError, match="ema_final"):
        tdflow.train(toy_data(), toy_policy, steps=1, ema=0.1, ema_final=0.0, **KW)


def test_fourier_input_features(tmp_path):
    from tdflow.models.vector_field import NetConfig, VectorField

    plain = VectorField(3, 5, NetConfig(widths=(16,), cond_widths=(8,), time_freq_dim=8, time_widths=(8,)))
    assert "x_freqs" not in plain.state_dict()  # off by default: checkpoints unchanged
    cfg = NetConfig(widths=(16,), cond_widths=(8,), time_freq_dim=8, time_widths=(8,), x_fourier=4,
                    x_fourier_scale=2.0)
    torch.manual_seed(0)
    net = VectorField(3, 5, cfg)
    x = torch.randn(6, 3)
    feats = net.input_features(x)
    assert feats.shape == (6, 3 + 8)
    proj = 2 * torch.pi * x @ net.x_freqs
    torch.testing.assert_close(feats, torch.cat([x, proj.sin(), proj.cos()], -1))
    assert net.x_freqs.shape == (3, 4) and net.x_freqs.std() > 1.0  # drawn at scale 2 (seeded)
    assert net(x, torch.rand(6), torch.randn(6, 5)).shape == (6, 3)
    torch.manual_seed(0)
    assert torch.equal(VectorField(3, 5, cfg).x_freqs, net.x_freqs)  # fixed by the seed
    ghm = tdflow.train(toy_data(), toy_policy, steps=3, x_fourier=4, **KW)
    assert "x_freqs" in ghm.nets["field"].state_dict()
    ghm.save(tmp_path / "f.ghm")
    back = tdflow.load(tmp_path / "f.ghm")
    torch.testing.assert_close(back.nets["field"].x_freqs, ghm.nets["field"].x_freqs)
    with pytest.raises(TdflowError, match="x_fourier"):
        tdflow.train(toy_data(), toy_policy, steps=1, x_fourier=-1, **KW)
