"""A diverging run keeps a checkpoint with finite weights and samples, and its error names that checkpoint's step.

The Trainer checks the losses of a logged step, which were computed *before* that step's update; the weights
a checkpoint saves are the ones *after* it, so they are checked as well (online, target and the sampling
average), and so is a small sample of the sampling networks: finite weights can still define a sampler whose
ODE blows up.

The reported reproductions (td-cfm and td2-cfm at lr = 0.1, whose weights and samples diverge) are rows of the
audit table, tests/reliability/test_audit_cases.py (``divergence-*``).
"""

from __future__ import annotations

import pytest
import torch

import tdflow
from tdflow.envs.toy import LinearGaussianWorld
from tdflow.training.checkpoint import load_checkpoint


def _nonfinite(state: dict[str, torch.Tensor]) -> int:
    return sum(int((~torch.isfinite(v)).sum()) for v in state.values() if v.is_floating_point())


def _assert_finite_checkpoint(path, step: int) -> None:
    payload = load_checkpoint(path)
    assert int(payload["meta"]["step"]) == step
    for key in ("nets", "target", "averaged"):
        if key in payload:
            assert _nonfinite(payload[key]) == 0, key
    ghm = tdflow.load(path)
    assert all(bool(torch.isfinite(p).all()) for p in ghm.nets.parameters())


@pytest.fixture(scope="module")
def world():
    w = LinearGaussianWorld()
    return w, w.dataset(2000, seed=0)


@pytest.mark.parametrize("which", ["online", "target", "averaged"])
def test_weights_poisoned_after_a_finite_loss_are_not_saved(tmp_path, world, which):
    """NaN written into the weights right after the update of a logged step (whose loss was finite): that
    step's checkpoint must not be written, the one before it is kept and named."""
    w, d = world
    ckpt = tmp_path / "m.ckpt"

    def poison(trainer):
        if trainer.step == 6:
            nets = {"online": trainer.nets, "target": trainer.target, "averaged": trainer.averaged}[which]
            with torch.no_grad():
                next(iter(nets.parameters())).view(-1)[0] = float("nan")

    with pytest.raises(tdflow.TdflowError) as e:
        tdflow.train(d, w.policy, method="td2-cfm", preset="tiny", steps=10, checkpoint=ckpt, checkpoint_every=2,
                     log_every=2, progress=False, device="cpu", sample_ema=0.1, callback=poison)
    msg = str(e.value)
    assert "\n" not in msg
    assert f"non-finite {which} weights after step 6" in msg
    assert "(step 4)" in msg and str(ckpt) in msg
    _assert_finite_checkpoint(ckpt, 4)


def _samples_finite(path) -> bool:
    ghm = tdflow.load(path)
    obs, act = torch.zeros(8, ghm.state_dim), torch.zeros(8, ghm.action_dim)
    return bool(torch.isfinite(ghm.sample(obs, act, 4, seed=0)).all())


def test_nan_samples_keep_the_last_checkpoint_that_samples_finitely(tmp_path, world):
    """td2-cfm at lr = 0.1, checked every 5 steps: samples turn NaN at step 10 while the weights are still
    finite; the checkpoint of step 5 is kept, named, and samples finitely."""
    w, d = world
    ckpt = tmp_path / "div.ckpt"
    with pytest.raises(tdflow.TdflowError) as e:
        tdflow.train(d, w.policy, method="td2-cfm", preset="tiny", steps=300, lr=0.1, checkpoint=ckpt,
                     checkpoint_every=5, log_every=5, progress=False, device="cpu")
    msg = str(e.value)
    assert "\n" not in msg and "non-finite samples after step 10" in msg and "(step 5)" in msg, msg
    assert "the weights are finite" in msg
    _assert_finite_checkpoint(ckpt, 5)
    assert _samples_finite(ckpt)


def test_the_sample_check_leaves_training_unchanged(world):
    """The check draws from a generator of its own: a run logged (and so checked) every step ends with the same
    weights, bit for bit, as one logged only at its end."""
    w, d = world
    kw = dict(method="td2-cfm", preset="tiny", steps=6, progress=False, device="cpu")
    a = tdflow.train(d, w.policy, log_every=1, **kw)
    b = tdflow.train(d, w.policy, log_every=6, **kw)
    for pa, pb in zip(a.nets.parameters(), b.nets.parameters()):
        assert torch.equal(pa, pb)
