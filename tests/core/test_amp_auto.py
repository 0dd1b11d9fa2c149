"""``amp="auto"``: the precision is chosen by the hardware (training.precision.resolve_amp), never hard-coded.

Decisions these tests pin down:

* ``"auto"`` is TrainConfig's default (and FBConfig.bf16's), so every preset inherits it;
* ``tdflow.train`` resolves it before building the Trainer (which refuses an unresolved value); the saved
  ``meta["train_config"]["amp"]`` (model *and* training checkpoint) keeps the requested ``"auto"`` and
  ``meta["amp_resolved"]`` records what ran;
* precision is a how-setting for resuming and for cached models (``api.HOW_FIELDS``), but the training
  fingerprint sees the precision a model ran in, so an fp32 model of an old run still matches an
  ``"auto"`` job that resolves to fp32, and never one that resolves to bf16.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import pytest
import torch

import tdflow
from tdflow.config import PRESETS, TrainConfig, get_preset
from tdflow.errors import TdflowError
from tdflow.training import precision
from tdflow.training.precision import resolve_amp

from .toy import toy_data, toy_policy

CPU = torch.device("cpu")


@pytest.fixture
def probe(monkeypatch: pytest.MonkeyPatch):
    """Unforce the suite-wide TDFLOW_AMP_PROBE, empty the per-process cache and make the CPU probe return
    ``probe.ratio`` (counting its calls)."""
    monkeypatch.delenv(precision.PROBE_ENV, raising=False)
    monkeypatch.setattr(precision, "_AUTO", {})

    class Probe:
        ratio = 1.0
        calls = 0

        def __call__(self, device: torch.device) -> float:
            Probe.calls += 1
            return self.ratio

    p = Probe()
    monkeypatch.setattr(precision, "probe_bf16_speedup", p)
    return p


def _auto_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("tdflow: amp=auto")]


def _data(n: int = 256, seed: int = 0) -> tdflow.Transitions:
    return toy_data(n, seed)


_policy = toy_policy


TRAIN = {"method": "td2-cfm", "gamma": 0.9, "steps": 3, "preset": "tiny", "progress": False, "device": "cpu",
         "seed": 0}


# ------------------------------------------------------------------------------------------ the default
def test_auto_is_the_default_of_every_preset_and_of_fb() -> None:
    from tdflow.fb.config import PRESETS as FB_PRESETS
    from tdflow.fb.config import FBConfig

    assert TrainConfig().amp == "auto"
    assert {name: cfg.amp for name, cfg in PRESETS.items()} == dict.fromkeys(PRESETS, "auto")
    assert FBConfig().bf16 == "auto"
    assert all(c.bf16 == "auto" for per in FB_PRESETS.values() for c in per.values())


def test_cpu_long_and_the_planning_study_no_longer_hard_code_bf16() -> None:
    from tdflow.api import expected_configs
    from tdflow.experiments.planning_study import PRESETS as STUDIES
    from tdflow.experiments.presets import PRESETS as EXPERIMENTS

    long = EXPERIMENTS[("table1", "cpu-long")]
    assert "amp" not in dict(long.ghm_overrides) and dict(long.ghm_overrides)["compile"] is True
    assert expected_configs(long.ghm_preset, "td2-cfm", dict(long.ghm_overrides))[0]["amp"] == "auto"
    for key, study in STUDIES.items():
        for over in (study.ghm_overrides, study.switch_overrides):
            assert dict(over).get("amp", "auto") == "auto", key
    # the only experiment that names a precision is the precision ablation, and it names both
    named = {(key, v.name): dict(v.overrides)["amp"] for key, p in EXPERIMENTS.items()
             for v in p.variants if "amp" in dict(v.overrides)}
    assert named and {k[0][0] for k in named} == {"precision"}
    assert {k[1]: amp for k, amp in named.items()} == {"fp32": "none", "bf16": "bf16"}
    assert all("amp" not in dict(p.ghm_overrides) for p in EXPERIMENTS.values())


# --------------------------------------------------------------------------------------- the resolver
@pytest.mark.parametrize("ratio, want", [(8.3, "bf16"), (1.2, "bf16"), (1.19, "none"), (0.02, "none")])
def test_auto_on_cpu_follows_the_probe(probe, capsys, ratio: float, want: str) -> None:
    probe.ratio = ratio
    assert resolve_amp("auto", CPU) == want
    lines = _auto_lines(capsys.readouterr().err)
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"tdflow: amp=auto -> {'bf16' if want == 'bf16' else 'fp32'} (")
    assert f"{ratio:.3g}x" in lines[0] and torch.backends.cpu.get_cpu_capability() in lines[0]


def test_explicit_values_pass_through_without_probe_or_print(probe, capsys) -> None:
    probe.ratio = 100.0
    assert resolve_amp("none", CPU) == "none" and resolve_amp("bf16", CPU) == "bf16"
    assert probe.calls == 0 and capsys.readouterr().err == ""


def test_the_answer_is_probed_once_per_device_and_printed_once_per_resolution(probe, capsys) -> None:
    probe.ratio = 0.02
    assert [resolve_amp("auto", CPU) for _ in range(3)] == ["none"] * 3
    assert probe.calls == 1
    assert len(_auto_lines(capsys.readouterr().err)) == 3
    assert resolve_amp("auto", CPU, announce=False) == "none" and capsys.readouterr().err == ""


def test_env_var_forces_the_answer_without_probing(probe, monkeypatch, capsys) -> None:
    probe.ratio = 0.02
    monkeypatch.setenv(precision.PROBE_ENV, "bf16")
    assert resolve_amp("auto", CPU) == "bf16"
    assert probe.calls == 0 and "forced by TDFLOW_AMP_PROBE=bf16" in capsys.readouterr().err
    monkeypatch.setenv(precision.PROBE_ENV, "fast")
    with pytest.raises(TdflowError, match="TDFLOW_AMP_PROBE must be 'bf16' or 'none'"):
        resolve_amp("auto", CPU)


@pytest.mark.parametrize("supported, want", [(True, "bf16"), (False, "none")])
def test_auto_on_cuda_asks_torch(probe, monkeypatch, capsys, supported: bool, want: str) -> None:
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: supported)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda *a, **k: "Some GPU")
    assert resolve_amp("auto", torch.device("cuda:0")) == want
    assert probe.calls == 0 and "Some GPU" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["fp16", "bf16 ", "", None, True])
def test_an_invalid_value_is_a_one_line_error(bad) -> None:
    with pytest.raises(TdflowError, match="amp must be 'none', 'bf16' or 'auto'") as e:
        resolve_amp(bad, CPU)
    assert "\n" not in str(e.value)


def test_train_rejects_an_invalid_amp_in_one_line() -> None:
    with pytest.raises(TdflowError, match="amp must be 'none', 'bf16' or 'auto', got 'fp16'") as e:
        tdflow.train(_data(), _policy, amp="fp16", **TRAIN)
    assert "\n" not in str(e.value)


def test_the_trainer_refuses_an_unresolved_precision() -> None:
    from tdflow.methods import get_method
    from tdflow.training.trainer import DeviceData, Trainer

    cfg = get_preset("tiny")
    cls = get_method("td2-cfm")
    method = cls(cls.config_cls(), cfg.net)
    d = _data()
    with pytest.raises(TdflowError, match="resolve 'auto' first"):
        Trainer(method, method.build(2, 3), DeviceData(d.obs, d.action, d.next_obs, d.action), cfg, 0.9, 0.1,
                torch.Generator().manual_seed(0), CPU, progress=False)


def test_the_real_probe_is_quick_and_finite_and_leaves_the_thread_count() -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        t0 = time.perf_counter()
        ratio = precision.probe_bf16_speedup(CPU)  # timed on one thread
        assert time.perf_counter() - t0 < 3.0  # ~0.17 s on an AVX2 CPU (slow bf16), less where bf16 is native
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    assert math.isfinite(ratio) and ratio > 0


# ------------------------------------------------------------------------------------- through train
@pytest.mark.parametrize("ratio, want", [(3.0, "bf16"), (0.02, "none")])
def test_train_with_auto_records_the_resolved_precision(probe, capsys, tmp_path, ratio: float,
                                                        want: str) -> None:
    probe.ratio = ratio
    ck = tmp_path / "run.ckpt"
    ghm = tdflow.train(_data(), _policy, amp="auto", checkpoint=ck, **TRAIN)
    assert len(_auto_lines(capsys.readouterr().err)) == 1
    assert ghm.meta["train_config"]["amp"] == "auto" and ghm.meta["amp_resolved"] == want
    ghm.save(tmp_path / "ghm.pt")
    for saved in (tdflow.load(tmp_path / "ghm.pt"), tdflow.load(ck)):  # the model and its training checkpoint
        assert saved.meta["train_config"] == ghm.meta["train_config"] and saved.meta["amp_resolved"] == want
    # the resolved precision is what the Trainer ran: auto -> none is fp32 bit for bit, auto -> bf16 is not
    explicit = tdflow.train(_data(), _policy, amp="none", **TRAIN)
    assert explicit.meta["amp_resolved"] == "none"
    same = [torch.equal(a, b) for a, b in zip(ghm.nets.parameters(), explicit.nets.parameters(), strict=True)]
    assert all(same) if want == "none" else not all(same)


def test_a_bf16_checkpoint_resumes_under_auto_with_a_note(probe, capsys, tmp_path) -> None:
    from tdflow.api import HOW_FIELDS

    assert "amp" in HOW_FIELDS
    probe.ratio = 0.02
    ck = tmp_path / "run.ckpt"
    kw = {**TRAIN, "checkpoint": ck}
    tdflow.train(_data(), _policy, **{**kw, "steps": 2}, amp="bf16")
    capsys.readouterr()
    resumed = tdflow.train(_data(), _policy, **{**kw, "steps": 4}, resume=True)  # amp="auto" -> fp32 here
    err = capsys.readouterr().err
    assert resumed.meta["step"] == 4 and resumed.meta["amp_resolved"] == "none"
    assert "trained so far with amp='bf16') with amp='none'" in err
    with pytest.raises(TdflowError, match="lr is"):  # what is trained still may not change
        tdflow.train(_data(), _policy, **{**kw, "steps": 6}, resume=True, lr=1e-2)


def test_a_cached_model_trained_in_explicit_bf16_still_serves_an_auto_preset() -> None:
    # the planning study's check of a GHM found in models/ (config_difference with api.HOW_FIELDS)
    from tdflow.api import config_difference, expected_configs

    train, method = expected_configs("cpu", "td2-cfm", {"steps": 10})
    assert train["amp"] == "auto"
    old = {"train_config": {**train, "amp": "bf16"}, "method_config": method}
    assert config_difference(old, train, method) is None
    changed = {**old, "train_config": {**train, "lr": 1.0}}
    assert config_difference(changed, train, method) == ("lr", 1.0, train["lr"])


# ------------------------------------------------------------------------------------ the fingerprint
def test_the_fingerprint_sees_the_precision_that_ran_not_the_request() -> None:
    from tdflow.api import expected_configs
    from tdflow.runs.store import training_fingerprint
    from tdflow.training.precision import trained_config

    train, method = expected_configs("cpu", "td2-cfm", {"steps": 10})
    fp = {}
    for name, meta in {"old fp32": {"train_config": {**train, "amp": "none"}},
                       "auto->fp32": {"train_config": train, "amp_resolved": "none"},
                       "auto->bf16": {"train_config": train, "amp_resolved": "bf16"},
                       "old bf16": {"train_config": {**train, "amp": "bf16"}}}.items():
        fp[name] = training_fingerprint("maze-loop", "td2-cfm", 0, 0.99, trained_config(meta), method,
                                        "/d", "p")
    assert fp["old fp32"] == fp["auto->fp32"] != fp["auto->bf16"] == fp["old bf16"]


def test_job_fingerprint_resolves_auto_for_its_device(probe, capsys) -> None:
    from tdflow.experiments.presets import PRESETS as EXPERIMENTS
    from tdflow.experiments.rows import RowJob, job_fingerprint
    from tdflow.experiments.runner import Prepared, RowKey

    preset = EXPERIMENTS[("table1", "cpu")]
    variant = preset.variants[0]
    prep = Prepared("/nonexistent/data", "/nonexistent/policy", "pid", "/nonexistent/gt")
    key = RowKey("table1", "cpu", "maze-loop", "td2-cfm", 0, variant.name)
    fps = {}
    for ratio in (0.02, 3.0):
        probe.ratio = ratio
        precision._AUTO.clear()
        auto = RowJob(key, variant, preset, prep, "/nonexistent/out")
        fps[ratio] = job_fingerprint(auto)
        for amp in ("none", "bf16"):
            pinned = dataclasses.replace(variant, overrides=(*variant.overrides, ("amp", amp)))
            fps[ratio, amp] = job_fingerprint(dataclasses.replace(auto, variant=pinned))
    assert fps[0.02] == fps[0.02, "none"] == fps[3.0, "none"] != fps[3.0] == fps[3.0, "bf16"]
    assert capsys.readouterr().err == ""  # resolving for a fingerprint says nothing


# ------------------------------------------------------------------------------------------------ FB
@pytest.mark.parametrize("ratio, want", [(3.0, "bf16"), (0.02, "none")])
def test_fb_resolves_auto_too(probe, capsys, ratio: float, want: str) -> None:
    from tdflow.fb.config import get_fb_preset
    from tdflow.fb.train import FBLearner

    probe.ratio = ratio
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(64, 4, generator=g)
    data = tdflow.Transitions(obs, torch.rand(64, 2, generator=g) * 2 - 1, obs + 0.1)
    cfg = get_fb_preset("maze", "tiny", batch_size=16)
    learner = FBLearner(data, cfg, seed=0)
    assert learner.amp == want and len(_auto_lines(capsys.readouterr().err)) == 1
    assert all(torch.isfinite(v).all() for v in learner.update().values())
    assert FBLearner(data, cfg.replace(bf16=False), seed=0).amp == "none"
    assert FBLearner(data, cfg.replace(bf16=True), seed=0).amp == "bf16"


def test_fb_bf16_field_and_cli() -> None:
    from tdflow.fb.cli import _overrides
    from tdflow.fb.config import FBConfig

    with pytest.raises(TdflowError, match=r"FBConfig\.bf16 must be true, false or 'auto'"):
        FBConfig(bf16="fast")
    assert FBConfig.from_dict(FBConfig(bf16=False).to_dict()).bf16 is False  # old saved configs load
    for value, want in (("auto", "auto"), ("true", True), ("0", False)):
        assert _overrides(argparse.Namespace(batch_size=None, set=[f"bf16={value}"])) == {"bf16": want}
