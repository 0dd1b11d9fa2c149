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
import torch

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
    Case("train-callback-not-callable", _t(callback=5), ("callback", "int")),
    Case("train-z-sampler-not-callable", _t(z_sampler="fb"), ("z_sampler", "str")),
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
    Case("train-checkpoint-not-a-path", lambda c, _: train(c, checkpoint=3), ("checkpoint", "3")),
    Case("train-log-dir-is-file", lambda c, _: train(c, log_dir=c.ckpt), ("log_dir", "good.ckpt", "is a file")),
    Case("train-log-dir-under-file", lambda c, _: train(c, log_dir=c.ckpt / "logs"),
         ("log_dir", "good.ckpt", "not a folder")),
    # resume refuses what it cannot continue
    Case("train-resume-other-lr", lambda c, _: train(c, checkpoint=c.ckpt, resume=True, steps=6, lr=5e-4),
         ("good.ckpt", "lr")),
    Case("train-resume-other-method", lambda c, _: train(c, method="td-cfm", checkpoint=c.ckpt, resume=True),
         ("good.ckpt", "method")),
    Case("train-resume-other-gamma", lambda c, _: train(c, gamma=0.9, checkpoint=c.ckpt, resume=True),
         ("good.ckpt", "gamma")),
]


def _edited(edit: Callable[[dict[str, Any]], Any], source: str = "ckpt") -> Callable[[Ctx], Path]:
    """A setup writing ``bad.ckpt``: the good checkpoint (or GHM file) read, changed by ``edit``, saved."""
    def setup(c: Ctx) -> Path:
        if source == "ckpt":
            payload = torch.load(c.ckpt, weights_only=True)
            edit(payload)
            torch.save(payload, c.root / "bad.ckpt")
            return c.root / "bad.ckpt"
        # A GHM file is a safetensors artefact: edit its tensors in place through a payload-shaped view of them
        # and write them back under the same header.
        from safetensors import safe_open
        from safetensors.torch import save_file

        with safe_open(str(c.ghm_file), framework="pt") as f:
            header, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (not a dict)
        edit({"nets": {k.removeprefix("nets."): v for k, v in tensors.items() if k.startswith("nets.")},
              "norm": {"mean": tensors["norm.mean"], "std": tensors["norm.std"]}})
        save_file(tensors, str(c.root / "bad.ckpt"), metadata=header)
        return c.root / "bad.ckpt"
    return setup


def _bytes(make: Callable[[bytes], bytes]) -> Callable[[Ctx], Path]:
    def setup(c: Ctx) -> Path:
        (c.root / "bad.ckpt").write_bytes(make(c.ckpt.read_bytes()))
        return c.root / "bad.ckpt"
    return setup


def _first_weight(payload: dict[str, Any], key: str = "nets") -> torch.Tensor:
    return next(v for v in payload[key].values() if v.is_floating_point())


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def edit(payload: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        d = payload
        for k in parents:
            d = d[k]
        d[last] = value
    return edit


class _Evil:
    """Unpickling it would run a shell command that creates ``path`` (inside the case's folder, which the
    snapshot watches)."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        import os
        import shlex
        return (os.system, (f"touch {shlex.quote(str(self.path))}",))


def _malicious(c: Ctx) -> Path:
    torch.save({"format_version": 1, "meta": _Evil(c.root / "pwned")}, c.root / "bad.ckpt")
    return c.root / "bad.ckpt"


def _load(c: Ctx, p: Path) -> Any:
    return tdflow.load(p)


LOAD_CASES = [
    Case("load-missing", lambda c, _: tdflow.load(c.root / "nope.ckpt"), ("nope.ckpt", "no such file")),
    Case("load-folder", lambda c, _: tdflow.load(c.root), ("folder",)),
    Case("load-not-a-path", lambda c, _: tdflow.load(3), ("checkpoint", "file path", "3")),
    Case("save-to-folder", lambda c, _: c.ghm.save(c.root), ("<root>", "is a folder")),
    Case("save-under-file", lambda c, _: c.ghm.save(c.ghm_file / "x.pt"), ("good.ghm", "not a folder")),
    Case("load-zero-bytes", _load, ("bad.ckpt", "empty"), _bytes(lambda b: b"")),
    Case("load-truncated-half", _load, ("bad.ckpt", "truncated"), _bytes(lambda b: b[: len(b) // 2])),
    Case("load-truncated-10-bytes", _load, ("bad.ckpt", "truncated"), _bytes(lambda b: b[:10])),
    Case("load-garbage", _load, ("bad.ckpt", "unreadable"), _bytes(lambda b: b"not a checkpoint\n" * 50)),
    Case("load-malicious-pickle", _load, ("bad.ckpt", "unreadable"), _malicious),
    Case("resume-from-malicious-pickle", lambda c, p: train(c, checkpoint=p, resume=True, steps=6),
         ("bad.ckpt", "unreadable"), _malicious),
    Case("load-not-a-dict", _load, ("bad.ckpt", "not a tdflow checkpoint"),
         lambda c: (torch.save([1, 2, 3], c.root / "bad.ckpt"), c.root / "bad.ckpt")[1]),
    Case("load-no-format", _load, ("bad.ckpt", "not a tdflow checkpoint"), _edited(lambda p: p.pop("format_version"))),
    Case("load-no-meta", _load, ("bad.ckpt", "meta"), _edited(lambda p: p.pop("meta"))),
    Case("load-no-nets", _load, ("bad.ckpt", "nets"), _edited(lambda p: p.pop("nets"))),
    Case("load-nan-weight", _load, ("bad.ckpt", "NaN or inf", "nets/"),
         _edited(lambda p: _first_weight(p).view(-1).__setitem__(0, float("nan")))),
    Case("load-inf-weight-ghm-file", _load, ("bad.ckpt", "NaN or inf"),
         _edited(lambda p: _first_weight(p).view(-1).__setitem__(0, float("inf")), source="ghm")),
    Case("load-std-0", _load, ("bad.ckpt", "std"), _edited(lambda p: p["meta"]["norm"]["std"].zero_())),
    Case("load-std-neg", _load, ("bad.ckpt", "std"), _edited(lambda p: p["meta"]["norm"]["std"].mul_(-1))),
    Case("load-std-nan", _load, ("bad.ckpt", "std", "NaN"),
         _edited(lambda p: p["meta"]["norm"]["std"].fill_(float("nan")))),
    Case("load-mean-inf", _load, ("bad.ckpt", "mean", "inf"),
         _edited(lambda p: p["meta"]["norm"]["mean"].fill_(float("inf")))),
    Case("load-std-ghm-file", _load, ("bad.ckpt", "std"), _edited(lambda p: p["norm"]["std"].zero_(), "ghm")),
    Case("load-norm-shape", _load, ("bad.ckpt", "norm mean", "shape"),
         _edited(_set("meta.norm.mean", torch.zeros(5)))),
    Case("load-gamma-1.5", _load, ("bad.ckpt", "gamma", "1.5"), _edited(_set("meta.gamma", 1.5))),
    Case("load-gamma-0", _load, ("bad.ckpt", "gamma", "0.0"), _edited(_set("meta.gamma", 0.0))),
    Case("load-gamma-str", _load, ("bad.ckpt", "gamma", "'0.9'"), _edited(_set("meta.gamma", "0.9"))),
    Case("load-state-dim-0", _load, ("bad.ckpt", "state_dim", "0"), _edited(_set("meta.state_dim", 0))),
    Case("load-action-dim-0", _load, ("bad.ckpt", "action_dim", "0"), _edited(_set("meta.action_dim", 0))),
    Case("load-action-dim-wrong", _load, ("bad.ckpt", "do not match"), _edited(_set("meta.action_dim", 7))),
    Case("load-unknown-method", _load, ("bad.ckpt", "td9"), _edited(_set("meta.method", "td9"))),
    Case("load-method-config", _load, ("bad.ckpt", "do not match"),
         _edited(_set("meta.method_config", {"bogus": 1}))),
    Case("load-widths-changed", _load, ("bad.ckpt", "do not match"),
         _edited(_set("meta.train_config.net.widths", [8, 8]))),
    Case("resume-from-nan-checkpoint", lambda c, p: train(c, checkpoint=p, resume=True, steps=6),
         ("bad.ckpt", "target/", "NaN or inf"),
         _edited(lambda p: _first_weight(p, "target").view(-1).__setitem__(0, float("nan")))),
    Case("resume-from-truncated", lambda c, p: train(c, checkpoint=p, resume=True, steps=6),
         ("bad.ckpt", "truncated"), _bytes(lambda b: b[: len(b) // 3])),
]


def _nan(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a.flat[0] = np.nan
    return a


def _sample(**kw: Any) -> Callable[[Ctx, Any], Any]:
    def call(c: Ctx, _: Any) -> Any:
        args: dict[str, Any] = dict(obs=c.obs, action=c.act, num_samples=2)
        args.update({k: (v(c) if callable(v) else v) for k, v in kw.items()})
        return c.ghm.sample(**args)
    return call


def _log_prob(**kw: Any) -> Callable[[Ctx, Any], Any]:
    def call(c: Ctx, _: Any) -> Any:
        args: dict[str, Any] = dict(x=np.zeros((2, 3, c.data.state_dim), np.float32), obs=c.obs, action=c.act,
                                    num_steps=2)
        args.update({k: (v(c) if callable(v) else v) for k, v in kw.items()})
        return c.ghm.log_prob(**args)
    return call


def _q(reward: Callable[[Any], Any], **kw: Any) -> Callable[[Ctx, Any], Any]:
    return lambda c, _: c.ghm.q_value(reward, c.obs, c.act, kw.pop("num_samples", 2), num_steps=2, **kw)


def _transitions(**kw: Any) -> Callable[[Ctx, Any], Any]:
    def call(c: Ctx, _: Any) -> Any:
        args: dict[str, Any] = dict(obs=np.zeros((4, 2)), action=np.zeros((4, 1)), next_obs=np.zeros((4, 2)))
        args.update(kw)
        return Transitions(**args)
    return call


GHM_CASES = [
    Case("sample-n-neg", _sample(num_samples=-1), ("num_samples", "-1")),
    Case("sample-n-0", _sample(num_samples=0), ("num_samples", "0")),
    Case("sample-n-float", _sample(num_samples=2.5), ("num_samples", "2.5")),
    Case("sample-chunk-0", _sample(chunk=0), ("chunk", "0")),
    Case("sample-num-steps-0", _sample(num_steps=0), ("num_steps", "0")),
    Case("sample-seed-str", _sample(seed="x"), ("seed", "'x'")),
    Case("sample-obs-nan", _sample(obs=lambda c: _nan(c.obs)), ("obs", "NaN")),
    Case("sample-obs-inf", _sample(obs=lambda c: c.obs + np.inf), ("obs", "inf")),
    Case("sample-action-nan", _sample(action=lambda c: _nan(c.act)), ("action", "NaN")),
    Case("sample-action-torch-inf", _sample(action=lambda c: torch.full(c.act.shape, float("inf"))),
         ("action", "inf")),
    Case("sample-obs-shape", _sample(obs=lambda c: np.zeros((3, c.data.state_dim + 1))), ("obs", "shape")),
    Case("sample-obs-1d", _sample(obs=lambda c: np.zeros(c.data.state_dim)), ("obs", "shape")),
    Case("sample-action-rows", _sample(action=lambda c: np.zeros((2, c.data.action_dim))), ("action", "shape")),
    Case("sample-obs-complex", _sample(obs=lambda c: c.obs.astype(np.complex64)), ("obs", "complex")),
    Case("sample-obs-torch-complex", _sample(obs=lambda c: torch.zeros(c.obs.shape, dtype=torch.complex64)),
         ("obs", "complex")),
    Case("sample-obs-str", _sample(obs=lambda c: [["a", "b"]] * 3), ("obs", "dtype")),
    Case("sample-obs-ragged", _sample(obs=[[0.0, 1.0], [2.0]]), ("obs",)),
    Case("sample-z-not-conditioned", _sample(z=lambda c: np.zeros((3, 2))), ("z",)),
    Case("sample-noise-shape", _sample(noise=torch.zeros(2, 3, 99)), ("noise", "shape")),
    Case("sample-noise-nan", _sample(noise=lambda c: torch.full((2, 3, c.data.state_dim), float("nan"))),
         ("noise", "NaN")),
    Case("log-prob-x-nan", _log_prob(x=lambda c: np.full((2, 3, c.data.state_dim), np.nan)), ("x", "NaN")),
    Case("log-prob-x-shape", _log_prob(x=lambda c: np.zeros((3, c.data.state_dim))), ("x", "shape")),
    Case("log-prob-obs-nan", _log_prob(obs=lambda c: _nan(c.obs)), ("obs", "NaN")),
    Case("log-prob-chunk-0", _log_prob(chunk=0), ("chunk", "0")),
    Case("log-prob-probes-0", _log_prob(divergence="hutchinson", num_probes=0), ("num_probes", "0")),
    Case("log-prob-divergence", _log_prob(divergence="trace"), ("divergence", "'trace'")),
    Case("log-prob-x-complex", _log_prob(x=lambda c: np.zeros((2, 3, c.data.state_dim), np.complex128)),
         ("x", "complex")),
    Case("q-reward-wrong-shape", _q(lambda x: np.zeros((len(x), 2))), ("reward_fn", "shape")),
    Case("q-reward-scalar", _q(lambda x: 1.0), ("reward_fn", "shape")),
    Case("q-reward-per-condition", _q(lambda x: torch.zeros(3)), ("reward_fn", "shape")),
    Case("q-reward-nan", _q(lambda x: np.full(len(x), np.nan)), ("reward_fn", "NaN")),
    Case("q-reward-not-callable", lambda c, _: c.ghm.q_value(3.0, c.obs, c.act, 2), ("reward_fn",)),
    Case("q-n-0", _q(lambda x: np.zeros(len(x)), num_samples=0), ("num_samples", "0")),
    Case("transitions-action-dim-0", _transitions(action=np.zeros((4, 0))), ("Transitions.action", "0 columns")),
    Case("transitions-obs-dim-0", _transitions(obs=np.zeros((4, 0)), next_obs=np.zeros((4, 0))),
         ("Transitions.obs", "0 columns")),
    Case("transitions-complex", _transitions(obs=np.zeros((4, 2), np.complex64)), ("Transitions.obs", "complex")),
    Case("transitions-torch-complex", _transitions(next_obs=torch.zeros(4, 2, dtype=torch.complex64)),
         ("Transitions.next_obs", "complex")),
    Case("transitions-nan", _transitions(action=np.full((4, 1), np.nan)), ("Transitions.action", "NaN")),
    Case("transitions-rows", _transitions(action=np.zeros((3, 1))), ("Transitions.action", "3 rows")),
    Case("transitions-1d", _transitions(obs=np.zeros(4)), ("Transitions.obs", "2-D")),
    Case("transitions-dims", _transitions(next_obs=np.zeros((4, 3))), ("Transitions.next_obs", "dim 3")),
    Case("transitions-empty", _transitions(obs=np.zeros((0, 2)), action=np.zeros((0, 1)), next_obs=np.zeros((0, 2))),
         ("no rows",)),
    Case("transitions-str", _transitions(obs=np.array([["a", "b"]] * 4)), ("Transitions.obs", "dtype")),
]

CASES = TRAIN_CASES + LOAD_CASES + GHM_CASES


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, ctx: Ctx):
    arg = case.setup(ctx) if case.setup is not None else None
    before = snapshot(ctx.root)
    with pytest.raises(tdflow.TdflowError) as e:
        case.call(ctx, arg)
    msg = str(e.value)
    assert msg and "\n" not in msg, msg
    # The folder's path holds the case's id (pytest's tmp_path): take it out before looking for the names.
    bare = msg.replace(str(ctx.root), "<root>")
    for name in case.names:
        assert name in bare, f"{name!r} not in {bare!r}"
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


# ---------------------------------------------------------------------------------------------- files
def test_leftover_tmp_files_are_removed_on_the_next_save(ctx: Ctx):
    """Killed saves leave ``<name>.pid<PID>.<random>.tmp`` (or an older tdflow's ``<name>.<random>.tmp``);
    the next save to that path removes those of dead processes and keeps everything else."""
    import os
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    pid = int(dead.stdout)
    stale = ctx.root / f"good.ckpt.pid{pid}.abcd_123.tmp"
    stale.write_bytes(b"x" * 1000)
    old = ctx.root / "good.ckpt.q1w2e3r4.tmp"
    old.write_bytes(b"x")
    os.utime(old, (0, 0))
    alive = ctx.root / f"good.ckpt.pid{os.getppid()}.zzzzzzzz.tmp"  # a live process's save in flight
    alive.write_bytes(b"x")
    other = ctx.root / "good.ckpt.backup.tmp"  # not a name tdflow makes
    other.write_bytes(b"x")
    os.utime(other, (0, 0))
    ctx.ghm.save(ctx.ckpt)
    assert not stale.exists() and not old.exists()
    assert alive.exists() and other.exists()
    assert tdflow.load(ctx.ckpt).state_dim == ctx.data.state_dim


def test_good_checkpoint_and_ghm_file_load(ctx: Ctx):
    for path in (ctx.ckpt, ctx.ghm_file):
        ghm = tdflow.load(path)
        assert (ghm.state_dim, ghm.action_dim) == (ctx.data.state_dim, ctx.data.action_dim)
        assert bool(torch.isfinite(ghm.sample(ctx.obs, ctx.act, 4, seed=0)).all())


def test_valid_door_inputs_still_work(ctx: Ctx):
    """Lists, numpy and torch inputs of any real dtype, rewards of shape (N,) or (N, 1), seeds as numpy ints."""
    g, n = ctx.ghm, ctx.obs.shape[0]
    out = g.sample(ctx.obs.tolist(), torch.zeros(n, ctx.data.action_dim, dtype=torch.float64), 2, seed=np.int64(1),
                   chunk=4)
    assert out.shape == (2, n, ctx.data.state_dim)
    assert g.sample(ctx.obs.astype(np.int32), ctx.act, 1, num_steps=2).shape == (1, n, ctx.data.state_dim)
    for reward in (lambda x: x[:, 0], lambda x: x[:, :1].numpy()):
        q = g.q_value(reward, ctx.obs, ctx.act, 3, seed=0, num_steps=2)
        assert q.shape == (n,) and bool(torch.isfinite(q).all())
    lp = g.log_prob(out, ctx.obs, ctx.act, num_steps=2, chunk=1)
    assert lp.shape == (2, n) and bool(torch.isfinite(lp).all())
    t = Transitions(np.zeros((4, 2), np.float64), np.zeros((4, 1), bool), torch.zeros(4, 2))
    assert (t.state_dim, t.action_dim) == (2, 1)


def test_a_save_that_fails_midway_leaves_the_old_checkpoint_intact(ctx: Ctx, monkeypatch):
    """Atomic writes: a save that dies after writing part of the file (disk full) leaves the previous
    file byte-identical and no temporary file behind, for a training checkpoint (``save_checkpoint``) and
    for a GHM file (``GHM.save``, through the artefact writer)."""
    import tdflow.runs.artifact as artifact
    import tdflow.training.checkpoint as ck

    def half_then_fail(obj: Any, f: Any, *args: Any, **kwargs: Any) -> None:
        Path(f).write_bytes(b"partial")
        raise OSError("No space left on device")

    before = snapshot(ctx.root)
    monkeypatch.setattr(ck.torch, "save", half_then_fail)
    with pytest.raises(OSError):
        ck.save_checkpoint(ctx.ckpt, {"meta": {}})
    assert snapshot(ctx.root) == before
    monkeypatch.undo()
    monkeypatch.setattr(artifact, "save_file", half_then_fail)
    with pytest.raises(OSError):
        ctx.ghm.save(ctx.ckpt)
    assert snapshot(ctx.root) == before
    monkeypatch.undo()
    assert tdflow.load(ctx.ckpt).state_dim == ctx.data.state_dim
