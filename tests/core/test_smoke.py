"""Every registered method trains a few steps; EMA, determinism, save/load, resume and bad input."""

import dataclasses

import numpy as np
import pytest
import torch

import tdflow
from tdflow.config import PRESETS, get_preset
from tdflow.errors import TdflowError
from tdflow.methods import METHODS, get_method
from tdflow.seeding import seed_everything
from tdflow.training.trainer import DeviceData, Trainer

from .toy import toy_data, toy_policy

_data, policy = toy_data, toy_policy


def _trainer(name, steps=4):
    data = _data()
    cls = get_method(name)
    cfg = dataclasses.replace(get_preset("tiny"), amp="none")  # a Trainer takes a resolved precision
    method = cls(cls.config_cls(), cfg.net)
    seed_everything(0)
    nets = method.build(2, 3)
    na = torch.as_tensor(policy(data.next_obs.numpy()), dtype=torch.float32)
    dd = DeviceData(data.obs, data.action, data.next_obs, na)
    return Trainer(method, nets, dd, cfg, 0.9, 0.25, torch.Generator().manual_seed(0), torch.device("cpu"),
                   progress=False)


@pytest.mark.parametrize("name", sorted(METHODS))
def test_every_method_trains_and_target_follows_ema(name):
    tr = _trainer(name)
    before = [p.detach().clone() for p in tr.nets.parameters()]
    target_before = [p.detach().clone() for p in tr.target.parameters()]
    metrics = tr.train_step()
    assert all(torch.isfinite(v).all() for v in metrics.values()), metrics
    after = [p.detach() for p in tr.nets.parameters()]
    changed = sum(not torch.equal(a, b) for a, b in zip(before, after))
    assert changed > 0.5 * len(before), f"{changed}/{len(before)} parameter tensors changed"
    # theta_bar <- (1 - ema) theta_bar + ema theta, with ema = 0.25 here
    for tb, ta, on in zip(target_before, tr.target.parameters(), after):
        torch.testing.assert_close(ta, 0.75 * tb + 0.25 * on)
    for _ in range(3):
        metrics = tr.train_step()
    assert all(torch.isfinite(v).all() for v in metrics.values())


@pytest.mark.parametrize("name", ["td2-cfm", "td2-dd", "gan", "vae"])
def test_api_sample_shapes_and_density_capability(name):
    data = _data()
    ghm = tdflow.train(data, policy, method=name, gamma=0.9, steps=3, preset="tiny", progress=False, device="cpu")
    x = ghm.sample(data.obs[:4], data.action[:4], 5, seed=0)
    assert x.shape == (5, 4, 2) and torch.isfinite(x).all()
    if ghm.has_density:
        lp = ghm.log_prob(x, data.obs[:4], data.action[:4])
        assert lp.shape == (5, 4) and torch.isfinite(lp).all()
    else:
        with pytest.raises(TdflowError, match="no tractable density"):
            ghm.log_prob(x, data.obs[:4], data.action[:4])
    q = ghm.q_value(lambda s: -(s**2).sum(-1), data.obs[:4], data.action[:4], 8, seed=0)
    assert q.shape == (4,)


def test_same_seed_same_parameters_and_save_load_same_samples(tmp_path):
    data = _data()
    kw = dict(method="td2-cfm", gamma=0.9, steps=20, preset="tiny", progress=False, device="cpu")
    a, b = tdflow.train(data, policy, seed=3, **kw), tdflow.train(data, policy, seed=3, **kw)
    for pa, pb in zip(a.nets.parameters(), b.nets.parameters()):
        assert torch.equal(pa, pb)
    c = tdflow.train(data, policy, seed=4, **kw)
    assert not all(torch.equal(pa, pc) for pa, pc in zip(a.nets.parameters(), c.nets.parameters()))
    a.save(tmp_path / "ghm.pt")
    loaded = tdflow.load(tmp_path / "ghm.pt")
    s, act = data.obs[:3], data.action[:3]
    assert torch.equal(a.sample(s, act, 4, seed=7), loaded.sample(s, act, 4, seed=7))
    assert loaded.gamma == 0.9 and loaded.state_dim == 2


def test_td2_dd_level_bootstrap_trains_the_same_model_whatever_the_sampling_steps():
    """TD²-DD's "level" bootstrap never reads the ddim_steps grid, so the sampling step count changes only how
    samples are drawn, not what is trained; the paper's "grid" bootstrap stops on that grid, so there it does."""
    data = _data()
    kw = dict(method="td2-dd", gamma=0.9, steps=12, preset="tiny", progress=False, device="cpu", seed=2)

    def params(**over):
        return [p.detach().clone() for p in tdflow.train(data, policy, **kw, **over).nets.parameters()]

    assert all(torch.equal(a, b) for a, b in zip(params(ddim_steps=20), params(ddim_steps=40)))
    grid20, grid40 = params(ddim_steps=20, bootstrap="grid"), params(ddim_steps=40, bootstrap="grid")
    assert not all(torch.equal(a, b) for a, b in zip(grid20, grid40))


def test_resume_continues_from_checkpoint(tmp_path):
    data = _data()
    ck = tmp_path / "run.ckpt"
    kw = dict(method="td-cfm", gamma=0.9, preset="tiny", progress=False, device="cpu", checkpoint=ck, seed=1)
    straight = tdflow.train(data, policy, steps=20, **{**kw, "checkpoint": tmp_path / "other.ckpt"})
    tdflow.train(data, policy, steps=10, **kw)
    resumed = tdflow.train(data, policy, steps=20, resume=True, **kw)
    assert resumed.meta["step"] == 20
    for pa, pb in zip(straight.nets.parameters(), resumed.nets.parameters()):
        torch.testing.assert_close(pa, pb)



def test_resume_refuses_a_checkpoint_trained_with_other_settings(tmp_path):
    data = _data()
    ck = tmp_path / "run.ckpt"
    kw = dict(method="td-cfm", gamma=0.9, preset="tiny", progress=False, device="cpu", checkpoint=ck, seed=1)
    tdflow.train(data, policy, steps=10, **kw)
    with pytest.raises(TdflowError, match=r"lr is 0.001, this run has 0.0003; cannot resume"):
        tdflow.train(data, policy, steps=20, resume=True, lr=3e-4, **kw)
    tdflow.train(data, policy, steps=20, resume=True, log_every=5, **kw)  # how long and how it logs may change


def test_logger_drops_rows_after_the_resume_step_and_starts_fresh_at_zero(tmp_path):
    from tdflow.training.logging import Logger

    log = Logger(tmp_path, tensorboard=False)
    for step in (10, 20, 30):
        log.log(step, {"loss": float(step)})
    log.close()
    resumed = Logger(tmp_path, tensorboard=False)
    resumed.start(20)
    resumed.log(30, {"loss": -1.0})
    resumed.close()
    assert (tmp_path / "metrics.csv").read_text().splitlines() == [
        "step,train/loss", "10,10.0", "20,20.0", "30,-1.0"]
    fresh = Logger(tmp_path, tensorboard=False)
    fresh.log(10, {"loss": 5.0})
    fresh.close()
    assert (tmp_path / "metrics.csv").read_text().splitlines() == ["step,train/loss", "10,5.0"]



@pytest.mark.parametrize("name", sorted(METHODS))
def test_sample_noise_argument_reproduces_the_drawn_noise(name):
    # GHM.sample(noise=...) is the same map from source noise to samples as the seeded draw, so common
    # random numbers (GPIConfig.common_noise) change which noise rows are shared, not the sampler.
    ghm = tdflow.train(_data(), policy, method=name, gamma=0.9, steps=3, preset="tiny", progress=False, device="cpu")
    obs, act, n = torch.randn(3, 2), torch.rand(3, 1), 4
    d = ghm.method.noise_dim(2)
    assert d == (4 if name == "vae" else 2)
    g = torch.Generator().manual_seed(5)
    if name == "vae":  # drawn as the latent z for all rows, then the decoder noise
        noise = torch.cat([torch.randn(n * 3, 2, generator=g), torch.randn(n * 3, 2, generator=g)], -1)
    else:
        noise = torch.randn(n * 3, d, generator=g)
    torch.testing.assert_close(ghm.sample(obs, act, n, seed=5), ghm.sample(obs, act, n, noise=noise.view(n, 3, d)))
    shared = torch.randn(n, 1, d).expand(n, 3, d)
    same = ghm.sample(obs[:1].expand(3, 2), act[:1].expand(3, 1), n, noise=shared)
    torch.testing.assert_close(same[:, 0], same[:, 2])  # one condition, one noise row: one sample
    with pytest.raises(TdflowError, match=rf"noise must have shape \({n}, 3, {d}\)"):
        ghm.sample(obs, act, n, noise=torch.randn(n, 3, d + 1))


def test_every_preset_instantiates():
    for cfg in PRESETS.values():
        for m in METHODS.values():
            m(m.config_cls(), cfg.net)
    assert get_preset("paper").ema == 1e-3 and get_preset("paper").batch_size == 1024


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: tdflow.Transitions(np.zeros((3, 2)), np.zeros((4, 1)), np.zeros((3, 2))), "action: has 4 rows"),
        (lambda: tdflow.Transitions(np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((3, 5))), "dim 5 differs"),
        (lambda: tdflow.Transitions(np.full((3, 2), np.nan), np.zeros((3, 1)), np.zeros((3, 2))), "NaN or inf"),
        (lambda: tdflow.Transitions(np.zeros(3), np.zeros((3, 1)), np.zeros((3, 2))), "2-D array"),
    ],
)
def test_bad_transitions(make, match):
    with pytest.raises(TdflowError, match=match):
        make()


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(method="td3-cfm"), "unknown method 'td3-cfm'"),
        (dict(gamma=1.0), "gamma must lie in the open interval"),
        (dict(gamma=-0.1), "gamma"),
        (dict(learning_rate=1e-3), "unknown override 'learning_rate'"),
        (dict(policy=lambda o: np.zeros((len(o), 3))), r"policy returned shape \(\d+, 3\)"),
        (dict(policy=lambda o: np.full((len(o), 1), np.nan)), "NaN or inf actions"),
        (dict(preset="huge"), "unknown preset"),
    ],
)
def test_bad_train_arguments(kw, match):
    args = dict(method="td2-cfm", gamma=0.9, steps=2, preset="tiny", progress=False, device="cpu")
    pol = kw.pop("policy", policy)
    args.update(kw)
    with pytest.raises(TdflowError, match=match) as e:
        tdflow.train(_data(), pol, **args)
    assert "\n" not in str(e.value)


def test_nan_loss_stops_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    cls = get_method("td2-cfm")
    original = cls.loss

    def poisoned(self, group, nets, target, batch, ctx):
        loss, m = original(self, group, nets, target, batch, ctx)
        return (loss * float("nan") if ctx.step >= 7 else loss), m

    monkeypatch.setattr(cls, "loss", poisoned)
    ck = tmp_path / "run.ckpt"
    with pytest.raises(TdflowError, match=r"non-finite .* at step 8.*last good checkpoint \(step 6\)"):
        tdflow.train(_data(), policy, method="td2-cfm", gamma=0.9, steps=12, preset="tiny", progress=False,
                     device="cpu", checkpoint=ck, log_every=2, checkpoint_every=2)
    good = tdflow.load(ck)
    assert good.meta["step"] == 6
    assert all(torch.isfinite(p).all() for p in good.nets.parameters())


@pytest.mark.parametrize("name", sorted(METHODS))
def test_every_method_trains_under_bf16_autocast(name):
    tr = _trainer(name)
    tr.cfg = dataclasses.replace(tr.cfg, amp="bf16")
    tr2 = Trainer(tr.method, tr.nets, tr.data, tr.cfg, 0.9, 0.25, torch.Generator().manual_seed(0),
                  torch.device("cpu"), progress=False)
    for _ in range(2):
        metrics = tr2.train_step()
    assert all(torch.isfinite(v).all() for v in metrics.values()), metrics
    # the bf16 evaluation copy of the target tracks the fp32 EMA target
    for p16, p32 in zip(tr2._target_eval.parameters(), tr2.target.parameters()):
        assert p16.dtype == torch.bfloat16
        torch.testing.assert_close(p16.float(), p32, atol=1e-2, rtol=1e-2)


def test_horizon_curriculum_schedule():
    from tdflow.training.trainer import horizon_schedule

    g = [horizon_schedule(0.99, k, 1000, 0.5, 0.9) for k in range(0, 1001, 50)]
    assert g[0] == pytest.approx(0.9) and g[-1] == 0.99
    assert all(a <= b for a, b in zip(g, g[1:]))  # monotone
    assert horizon_schedule(0.99, 250, 1000, 0.5, 0.9) == pytest.approx(1 - 1 / 55.0)  # horizon 10 -> 100, halfway 55
    assert horizon_schedule(0.99, 500, 1000, 0.5, 0.9) == pytest.approx(0.99)
    assert horizon_schedule(0.99, 10, 1000, 0.0, 0.9) == 0.99  # off


def test_horizon_curriculum_reaches_the_loss():
    # the loss sees the scheduled gamma: record what the method is given
    import tdflow
    from tdflow.methods.td2_cfm import TD2CFM

    seen = []
    orig = TD2CFM.loss

    def spy(self, group, nets, target, batch, ctx):
        seen.append(ctx.gamma)
        return orig(self, group, nets, target, batch, ctx)

    TD2CFM.loss = spy
    try:
        s = torch.randn(64, 2)
        data = tdflow.Transitions(obs=s, action=torch.zeros(64, 1), next_obs=s)
        tdflow.train(data, lambda o: torch.zeros(o.shape[0], 1), method="td2-cfm", gamma=0.99, steps=10,
                     preset="tiny", progress=False, horizon_warmup=0.5, gamma_start=0.9)
    finally:
        TD2CFM.loss = orig
    assert seen[0] == pytest.approx(0.9) and seen[-1] == pytest.approx(0.99) and len(seen) == 10
    with pytest.raises(TdflowError, match="horizon_warmup"):
        tdflow.train(data, lambda o: torch.zeros(o.shape[0], 1), steps=1, preset="tiny", progress=False,
                     horizon_warmup=2.0)
