"""The learning-rate schedule, the sampling average of the weights and the per-step callback."""

import math

import numpy as np
import pytest
import torch

import tdflow
from tdflow.config import lr_factor
from tdflow.errors import TdflowError

from .toy import toy_data, toy_policy

_data, policy = toy_data, toy_policy


KW = dict(method="td2-cfm", gamma=0.9, preset="tiny", progress=False, device="cpu", seed=0)


def test_lr_factor_closed_form():
    # constant: 1 after warm-up; warm-up is linear from 1/n to 1 over n = 0.1 * 100 steps
    assert [lr_factor("constant", s, 100, 0.1, 0.0) for s in (0, 4, 9, 10, 99)] == [0.1, 0.5, 1.0, 1.0, 1.0]
    # cosine: 1 at the end of warm-up, the mean of 1 and final half-way, final at the last step
    assert lr_factor("cosine", 10, 100, 0.1, 0.2) == pytest.approx(1.0)
    assert lr_factor("cosine", 10 + 89 / 2, 100, 0.1, 0.2) == pytest.approx(0.6)
    assert lr_factor("cosine", 99, 100, 0.1, 0.2) == pytest.approx(0.2)
    assert lr_factor("cosine", 25, 101, 0.0, 0.0) == pytest.approx(0.5 * (1 + math.cos(math.pi / 4)))


def test_the_optimiser_sees_the_scheduled_rate():
    seen = []

    def record(trainer):
        seen.append(trainer.optims["model"].param_groups[0]["lr"])

    tdflow.train(_data(), policy, steps=10, lr=1e-3, lr_schedule="cosine", lr_warmup=0.2, lr_final=0.1,
                 callback=record, **KW)
    want = [1e-3 * lr_factor("cosine", s, 10, 0.2, 0.1) for s in range(10)]
    np.testing.assert_allclose(seen, want, rtol=1e-12)
    assert seen[0] == pytest.approx(5e-4) and seen[-1] == pytest.approx(1e-4)


def test_sample_ema_is_the_polyak_average_and_is_what_the_ghm_samples_with(tmp_path):
    ck = tmp_path / "run.ckpt"
    online = []
    ghm = tdflow.train(_data(), policy, steps=6, sample_ema=0.5, checkpoint=ck,
                       callback=lambda tr: online.append([p.detach().clone() for p in tr.nets.parameters()]), **KW)
    plain = tdflow.train(_data(), policy, steps=6, **KW)
    # same training trajectory (the average never feeds back) ...
    for p, q in zip(plain.nets.parameters(), online[-1]):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    # ... but the GHM samples with the average, which differs from the last online weights
    assert not all(torch.equal(p, q) for p, q in zip(ghm.nets.parameters(), online[-1]))
    # recompute the average from the recorded online iterates and the initial weights
    start = [p.detach().clone() for p in tdflow.train(_data(), policy, steps=1, lr=0.0, weight_decay=0.0,
                                                      **KW).nets.parameters()]
    avg = start
    for it in online:
        avg = [a + 0.5 * (o - a) for a, o in zip(avg, it)]
    for p, a in zip(ghm.nets.parameters(), avg):
        torch.testing.assert_close(p, a)
    # a training checkpoint loads as the GHM that training returned
    s, a_ = _data().obs[:3], _data().action[:3]
    assert torch.equal(tdflow.load(ck).sample(s, a_, 4, seed=1), ghm.sample(s, a_, 4, seed=1))


def test_resume_with_sample_ema_is_bitwise(tmp_path):
    ck = tmp_path / "run.ckpt"
    full = tdflow.train(_data(), policy, steps=12, sample_ema=0.2, **KW)
    tdflow.train(_data(), policy, steps=6, sample_ema=0.2, checkpoint=ck, **KW)
    again = tdflow.train(_data(), policy, steps=12, sample_ema=0.2, checkpoint=ck, resume=True, **KW)
    assert again.meta["step"] == 12
    for p, q in zip(full.nets.parameters(), again.nets.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)


@pytest.mark.parametrize("kw, match", [
    (dict(lr_schedule="linear"), "lr_schedule must be one of constant, cosine"),
    (dict(lr_warmup=1.0), "lr_warmup must lie in"),
    (dict(lr_final=-0.1), "lr_final"),
    (dict(sample_ema=0.0), "sample_ema must lie in"),
    (dict(sample_ema=1.5), "sample_ema must lie in"),
])
def test_bad_schedule_arguments(kw, match):
    with pytest.raises(TdflowError, match=match) as e:
        tdflow.train(_data(), policy, steps=2, **{**KW, **kw})
    assert "\n" not in str(e.value)
