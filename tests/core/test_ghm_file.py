"""The GHM file: ``GHM.save`` writes the one artefact format (safetensors with a format/version header), and
``tdflow.load`` reads it, the older ``.pt`` GHM files and training checkpoints, and refuses other kinds."""

import json

import pytest
import torch
from safetensors import safe_open

import tdflow
from tdflow.api import GHM_FORMAT, GHM_VERSION, read_ghm_file
from tdflow.errors import TdflowError
from tdflow.policies import io as policy_io
from tdflow.runs.artifact import artifact_format, save_artifact
from tdflow.training.checkpoint import save_checkpoint

from .toy import toy_data, toy_policy

KW = dict(method="td2-cfm", gamma=0.9, steps=6, preset="tiny", progress=False, device="cpu", seed=3)


@pytest.fixture(scope="module")
def ghm():
    return tdflow.train(toy_data(256), toy_policy, **KW)


def _legacy_save(ghm, path):
    """What ``GHM.save`` wrote before the artefact format: a torch file of the payload."""
    save_checkpoint(path, {"meta": ghm.meta, "nets": ghm.nets.state_dict(), "target": {},
                           "norm": {"mean": ghm.mean.cpu(), "std": ghm.std.cpu()}})


def _samples(g):
    data = toy_data(8, seed=1)
    return g.sample(data.obs, data.action, 5, seed=11)


def test_round_trip_gives_the_same_samples_and_meta(ghm, tmp_path):
    path = tmp_path / "ghm.safetensors"
    ghm.save(path)
    back = tdflow.load(path)
    assert torch.equal(_samples(ghm), _samples(back))
    # tuples (the configs' widths, adam_betas) and tensors (norm, the policy probe) come back as they were
    assert back.meta.keys() == ghm.meta.keys()
    assert back.meta["train_config"] == ghm.meta["train_config"]
    assert isinstance(back.meta["train_config"]["adam_betas"], tuple)
    assert back.meta["method_config"] == ghm.meta["method_config"]
    assert torch.equal(back.meta["provenance"]["policy"]["probe"], ghm.meta["provenance"]["policy"]["probe"])
    assert torch.equal(back.meta["norm"]["std"], ghm.meta["norm"]["std"])


def test_the_file_is_an_artefact_with_a_version_header(ghm, tmp_path):
    path = tmp_path / "ghm.safetensors"
    ghm.save(path)
    with safe_open(str(path), framework="pt") as f:
        header = f.metadata()
        names = set(f.keys())
    assert header["format"] == GHM_FORMAT == "tdflow-ghm" and header["version"] == GHM_VERSION
    meta = json.loads(header["meta"])
    assert meta["method"] == "td2-cfm" and meta["gamma"] == 0.9  # readable JSON
    assert {"norm.mean", "norm.std"} <= names and any(n.startswith("nets.") for n in names)
    assert artifact_format(path) == "tdflow-ghm"
    assert not list(tmp_path.glob("*.tmp"))  # written under a temporary name, then renamed


def test_a_legacy_pt_file_still_loads(ghm, tmp_path):
    old = tmp_path / "ghm.pt"
    _legacy_save(ghm, old)
    assert artifact_format(old) is None
    back = tdflow.load(old)
    assert torch.equal(_samples(ghm), _samples(back))
    assert back.meta["train_config"] == ghm.meta["train_config"]
    # saving it again writes the artefact format, which loads the same
    back.save(tmp_path / "new.safetensors")
    assert torch.equal(_samples(tdflow.load(tmp_path / "new.safetensors")), _samples(ghm))


def test_the_suffix_does_not_decide_the_format(ghm, tmp_path):
    path = tmp_path / "named.pt"  # e.g. a script that still names its GHM files .pt
    ghm.save(path)
    assert artifact_format(path) == "tdflow-ghm"
    assert torch.equal(_samples(tdflow.load(path)), _samples(ghm))


def test_a_training_checkpoint_still_loads(tmp_path):
    ckpt = tmp_path / "run.ckpt"
    ghm = tdflow.train(toy_data(256), toy_policy, **{**KW, "checkpoint": ckpt, "checkpoint_every": 2})
    assert artifact_format(ckpt) is None and tdflow.load(ckpt).meta["step"] == ghm.meta["step"]


def test_another_kind_of_artefact_is_refused_in_one_line(tmp_path):
    path = tmp_path / "policy.safetensors"
    save_artifact(path, policy_io.FORMAT, policy_io.VERSION, {"w": torch.zeros(2)}, {"obs_dim": 2})
    with pytest.raises(TdflowError) as e:
        tdflow.load(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and repr(policy_io.FORMAT) in msg and "not a GHM" in msg
    bare = tmp_path / "bare.safetensors"
    save_artifact(bare, "", "1", {"w": torch.zeros(2)}, {})
    with pytest.raises(TdflowError, match="names no tdflow format"):
        read_ghm_file(bare)


def test_another_version_and_a_broken_tag_are_refused(ghm, tmp_path):
    path = tmp_path / "v2.safetensors"
    save_artifact(path, GHM_FORMAT, "2", {"norm.mean": torch.zeros(2)}, {})
    with pytest.raises(TdflowError, match="unsupported GHM file version '2'"):
        tdflow.load(path)
    broken = tmp_path / "broken.safetensors"
    save_artifact(broken, GHM_FORMAT, GHM_VERSION, {"norm.mean": torch.zeros(2), "norm.std": torch.ones(2)},
                  {"norm": {"__tensor__": "meta/nowhere"}})
    with pytest.raises(TdflowError, match="does not hold"):
        tdflow.load(broken)


def test_meta_that_is_not_json_data_is_refused_before_writing(ghm, tmp_path):
    ghm.meta["odd"] = object()
    try:
        with pytest.raises(TdflowError, match=r"meta/odd is a object"):
            ghm.save(tmp_path / "odd.safetensors")
    finally:
        del ghm.meta["odd"]
    assert not (tmp_path / "odd.safetensors").exists()
