"""Bad inputs at every public door: one ``TdflowError`` line that names the problem, and nothing on disk lost.

Table-driven: each :class:`Case` is a call that must raise :class:`tdflow.TdflowError`, the substrings its
message must contain (the offending field, file or value), and optionally a ``setup`` that makes a bad file
first. Every case runs in a folder holding a good checkpoint and a good GHM file; the folder's contents
(names, sizes and bytes) must be the same after the call as before it (a refused call loses or changes
nothing). The ``good`` table lists well-formed uses of the same doors that must keep working.
"""

from __future__ import annotations

import hashlib
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import tdflow
from tdflow.envs.toy import LinearGaussianWorld
from tdflow.types import Transitions


@dataclass
class Ctx:
    root: Path
    data: Transitions
    policy: Callable[[Any], Any]
    ghm: tdflow.GHM
    ckpt: Path
    """A training checkpoint (td2-cfm, tiny, a few steps)."""
    ghm_file: Path
    """The same GHM written by ``GHM.save``."""
    obs: np.ndarray = field(default_factory=lambda: np.zeros((3, 2), np.float32))
    act: np.ndarray = field(default_factory=lambda: np.zeros((3, 1), np.float32))


@dataclass
class Case:
    id: str
    call: Callable[[Ctx, Any], Any]
    names: tuple[str, ...]
    setup: Callable[[Ctx], Any] | None = None


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def base(tmp_path_factory):
    root = tmp_path_factory.mktemp("reliability")
    w = LinearGaussianWorld()
    data = w.dataset(300, seed=0)
    ckpt = root / "good.ckpt"
    ghm = tdflow.train(data, w.policy, method="td2-cfm", preset="tiny", steps=4, checkpoint=ckpt, log_every=2,
                       progress=False, device="cpu")
    ghm.save(root / "good.ghm")
    return root, data, w.policy, ghm, ckpt


@pytest.fixture
def ctx(base, tmp_path):
    """A fresh copy of the module's folder per case, so a case that did change a file cannot hide another's."""
    root, data, policy, ghm, ckpt = base
    case_root = tmp_path / "root"
    shutil.copytree(root, case_root)
    return Ctx(case_root, data, policy, ghm, case_root / ckpt.name, case_root / "good.ghm",
               obs=np.zeros((3, data.state_dim), np.float32), act=np.zeros((3, data.action_dim), np.float32))


def snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


# ---------------------------------------------------------------------------------------------- helpers
def train(c: Ctx, **kw: Any) -> tdflow.GHM:
    args: dict[str, Any] = dict(method="td2-cfm", preset="tiny", steps=2, progress=False, device="cpu")
    args.update(kw)
    return tdflow.train(c.data, c.policy, **args)


def _t(**kw: Any) -> Callable[[Ctx, Any], Any]:
    return lambda c, _: train(c, **kw)


TRAIN_CASES = [
    # out-of-range and mistyped settings (each named with its value)
    Case("train-ema-2", _t(ema=2.0), ("ema", "2.0")),
    Case("train-ema-0", _t(ema=0.0), ("ema", "0.0")),
    Case("train-ema-neg", _t(ema=-0.1), ("ema", "-0.1")),
    Case("train-sample-ema-2", _t(sample_ema=2.0), ("sample_ema", "2.0")),
    Case("train-lr-neg", _t(lr=-1e-3), ("lr", "-0.001")),
    Case("train-lr-nan", _t(lr=float("nan")), ("lr", "nan")),
    Case("train-lr-str", _t(lr="fast"), ("lr", "'fast'")),
    Case("train-weight-decay-neg", _t(weight_decay=-1.0), ("weight_decay", "-1.0")),
    Case("train-steps-float", _t(steps=2.5), ("steps", "2.5")),
    Case("train-steps-str", _t(steps="10"), ("steps", "'10'")),
    Case("train-steps-bool", _t(steps=True), ("steps", "True")),
    Case("train-steps-0", _t(steps=0), ("steps", "0")),
    Case("train-batch-size-0", _t(batch_size=0), ("batch_size", "0")),
    Case("train-batch-size-float", _t(batch_size=8.0), ("batch_size", "8.0")),
    Case("train-widths-0", _t(widths=(0,)), ("widths", "(0,)")),
    Case("train-widths-empty", _t(widths=()), ("widths", "()")),
    Case("train-cond-widths-neg", _t(cond_widths=(64, -1)), ("cond_widths", "-1")),
    Case("train-time-widths-str", _t(time_widths="64"), ("time_widths", "'64'")),
    Case("train-time-freq-odd", _t(time_freq_dim=7), ("time_freq_dim", "7")),
    Case("train-time-freq-0", _t(time_freq_dim=0), ("time_freq_dim", "0")),
    Case("train-log-every-0", _t(log_every=0), ("log_every", "0")),
    Case("train-checkpoint-every-neg", _t(checkpoint_every=-1), ("checkpoint_every", "-1")),
    Case("train-adam-eps-0", _t(adam_eps=0.0), ("adam_eps", "0.0")),
    Case("train-betas-1", _t(adam_betas=(0.9, 1.0)), ("adam_betas[1]", "1.0")),
    Case("train-betas-len", _t(adam_betas=(0.9,)), ("adam_betas", "(0.9,)")),
    Case("train-seed-str", _t(seed="a"), ("seed", "'a'")),
    Case("train-seed-float", _t(seed=1.5), ("seed", "1.5")),
    Case("train-gamma-start-1", _t(gamma_start=1.0), ("gamma_start", "1.0")),
    Case("train-gamma-1", _t(gamma=1.0), ("gamma", "1.0")),
    Case("train-gamma-str", _t(gamma="high"), ("gamma", "'high'")),
    Case("train-horizon-warmup", _t(horizon_warmup=1.5), ("horizon_warmup", "1.5")),
    Case("train-lr-schedule", _t(lr_schedule="linear"), ("lr_schedule", "'linear'")),
    Case("train-amp", _t(amp="fp8"), ("amp", "'fp8'")),
    Case("train-normalize-str", _t(normalize="yes"), ("normalize", "'yes'")),
    # method configs (generic int/float checks)
    Case("train-ode-steps-0", _t(train_ode_steps=0), ("train_ode_steps", "0")),
    Case("train-eval-ode-steps-float", _t(eval_ode_steps=2.5), ("eval_ode_steps", "2.5")),
    Case("train-path", _t(path="spiral"), ("path", "'spiral'")),
    Case("train-ddim-steps-0", _t(method="td-dd", ddim_steps=0), ("ddim_steps", "0")),
    Case("train-beta-min-nan", _t(method="td-dd", beta_min=float("nan")), ("beta_min", "nan")),
    Case("train-beta-order", _t(method="td-dd", beta_min=20.0, beta_max=0.1), ("beta_min", "beta_max")),
    Case("train-vae-beta-inf", _t(method="vae", beta=float("inf")), ("beta", "inf")),
    Case("train-gan-beta2", _t(method="gan", beta2_end=1.0), ("beta2_end", "1.0")),
    # names, types of the other arguments
    Case("train-unknown-override", _t(widht=(64,)), ("widht",)),
    Case("train-unknown-method", _t(method="td3-cfm"), ("td3-cfm",)),
    Case("train-unknown-preset", _t(preset="huge"), ("huge",)),
    Case("train-device", _t(device="tpu"), ("device", "'tpu'")),
    Case("train-data-type", lambda c, _: tdflow.train(np.zeros((3, 2)), c.policy, preset="tiny", steps=2),
         ("data", "ndarray")),
    Case("train-policy-not-callable", lambda c, _: tdflow.train(c.data, 3, preset="tiny", steps=2), ("policy",)),
    Case("train-policy-bad-shape",
         lambda c, _: tdflow.train(c.data, lambda o: np.zeros((len(o), 5)), preset="tiny", steps=2, progress=False),
         ("policy", "shape")),
    Case("train-policy-nan",
         lambda c, _: tdflow.train(c.data, lambda o: np.full((len(o), c.data.action_dim), np.nan), preset="tiny", steps=2,
                                   progress=False),
         ("policy", "NaN")),
    # checkpoint settings that used to fail only after training
    Case("train-checkpoint-every-without-path", _t(checkpoint_every=1), ("checkpoint_every", "checkpoint")),
    Case("train-checkpoint-is-dir", lambda c, _: train(c, checkpoint=c.root), ("checkpoint", "folder")),
    Case("train-checkpoint-under-file", lambda c, _: train(c, checkpoint=c.ckpt / "x.ckpt"),
         ("good.ckpt", "not a folder")),
    # resume refuses what it cannot continue
    Case("train-resume-other-lr", lambda c, _: train(c, checkpoint=c.ckpt, resume=True, steps=6, lr=5e-4),
         ("good.ckpt", "lr")),
    Case("train-resume-other-method", lambda c, _: train(c, method="td-cfm", checkpoint=c.ckpt, resume=True),
         ("good.ckpt", "method")),
    Case("train-resume-other-gamma", lambda c, _: train(c, gamma=0.9, checkpoint=c.ckpt, resume=True),
         ("good.ckpt", "gamma")),
]

CASES = TRAIN_CASES


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, ctx: Ctx):
    arg = case.setup(ctx) if case.setup is not None else None
    before = snapshot(ctx.root)
    with pytest.raises(tdflow.TdflowError) as e:
        case.call(ctx, arg)
    msg = str(e.value)
    assert msg and "\n" not in msg, msg
    for name in case.names:
        assert name in msg, f"{name!r} not in {msg!r}"
    assert snapshot(ctx.root) == before, "a refused call changed the files on disk"


def test_case_ids_are_unique():
    ids = [c.id for c in CASES]
    assert len(ids) == len(set(ids))


# ---------------------------------------------------------------------------------------------- good uses
def test_every_preset_and_method_default_validates():
    """The named presets (and each method's default config) pass the door checks."""
    from tdflow.config import PRESETS
    from tdflow.methods import METHODS
    from tdflow.validation import validate_method_config, validate_train_config

    for cfg in PRESETS.values():
        validate_train_config(cfg)
    for cls in METHODS.values():
        validate_method_config(cls.config_cls())


@pytest.mark.parametrize("kw", [
    dict(ema=None, sample_ema=None), dict(ema=1.0), dict(sample_ema=0.5), dict(steps=np.int64(2)),
    dict(lr=np.float32(1e-3)), dict(widths=[32, 32]), dict(checkpoint_every=0), dict(seed=np.int64(3)),
    dict(method="td-dd", clip_x0=None),
], ids=lambda kw: ",".join(f"{k}={v!r}" for k, v in kw.items()))
def test_valid_settings_still_train(ctx: Ctx, kw):
    ghm = train(ctx, steps=kw.pop("steps", 2), **kw)
    assert ghm.meta["step"] == 2
