"""Provenance on resume: a checkpoint records what it was trained on, and a resume with anything else is refused.

A training checkpoint records fingerprints of its data and policy, the seed and the resolved settings
(``meta["provenance"]``). Resuming with other ones is refused with one line naming what differs; with
``force_resume=True`` (``--force-resume``) it resumes and keeps the checkpoint's provenance next to the new one.
A checkpoint written before provenance existed resumes with a one-line notice.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import tdflow
from tdflow.envs.toy import LinearGaussianWorld
from tdflow.training.checkpoint import load_checkpoint
from tdflow.types import Transitions

from .synthetic import TinyFB, write_maze_folder

KW: dict[str, Any] = dict(method="td2-cfm", preset="tiny", progress=False, device="cpu", log_every=2)


@pytest.fixture(scope="module")
def world():
    return LinearGaussianWorld()


@pytest.fixture(scope="module")
def trained(world, tmp_path_factory):
    root = tmp_path_factory.mktemp("prov")
    data = world.dataset(300, seed=0)
    tdflow.train(data, world.policy, steps=4, checkpoint=root / "run.ckpt", **KW)
    return data, root / "run.ckpt"


@pytest.fixture
def ckpt(trained, tmp_path) -> Path:
    dst = tmp_path / "run.ckpt"
    shutil.copy(trained[1], dst)
    return dst


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _edited_data(d: Transitions) -> Transitions:
    """The same transitions with one value of one row changed (same shape and size)."""
    nxt = d.next_obs.clone()
    nxt[123, 1] += 1e-3
    return Transitions(d.obs, d.action, nxt)


def test_a_checkpoint_and_its_ghm_record_the_provenance(trained, world, tmp_path):
    data, ck = trained
    meta = load_checkpoint(ck)["meta"]
    prov = meta["provenance"]
    assert prov["seed"] == 0 and prov["data"]["rows"] == 300 and len(prov["data"]["digest"]) == 32
    assert prov["policy"]["probe"].shape == (64, data.action_dim)
    np.testing.assert_allclose(prov["policy"]["probe"].numpy(),
                               world.policy(data.next_obs[torch.linspace(0, 299, 64).round().long()].numpy()),
                               rtol=1e-5, atol=1e-6)
    assert {"log_every", "checkpoint_every", "steps"} <= set(prov["config"]["ignored"])
    ghm = tdflow.load(ck)
    assert ghm.meta["provenance"]["data"]["digest"] == prov["data"]["digest"]
    # The same data rebuilt from scratch has the same fingerprint; one changed value gives another.
    again = tdflow.train(world.dataset(300, seed=0), world.policy, steps=2, **KW)
    assert again.meta["provenance"]["data"] == prov["data"]
    assert again.meta["provenance"]["policy"]["digest"] == prov["policy"]["digest"]
    other = tdflow.train(_edited_data(data), world.policy, steps=2, **KW)
    assert other.meta["provenance"]["data"]["digest"] != prov["data"]["digest"]


def _half_policy(world):
    return lambda obs: 0.5 * world.policy(obs)


# (id, what changes, substrings of the one-line refusal)
REFUSALS = [
    ("other-data", lambda w, d: dict(data=w.dataset(300, seed=1)), ("data differs", "300 rows")),
    ("one-value-changed", lambda w, d: dict(data=_edited_data(d)), ("data differs",)),
    ("fewer-rows", lambda w, d: dict(data=w.dataset(200, seed=0)), ("data differs", "200 rows")),
    ("other-policy", lambda w, d: dict(policy=_half_policy(w)), ("policy differs", "64 probe states")),
    ("other-seed", lambda w, d: dict(seed=1), ("seed is 0, this run has 1",)),
    ("other-lr", lambda w, d: dict(lr=5e-4), ("lr is 0.001, this run has 0.0005",)),
    ("other-gamma", lambda w, d: dict(gamma=0.9), ("gamma is 0.99, this run has 0.9",)),
    ("data-and-seed", lambda w, d: dict(data=w.dataset(300, seed=1), seed=3), ("data differs", "seed is 0")),
]


@pytest.mark.parametrize("change,names", [c[1:] for c in REFUSALS], ids=[c[0] for c in REFUSALS])
def test_resume_with_other_provenance_is_refused(trained, world, ckpt, change, names):
    data, _ = trained
    kw = {"data": data, "policy": world.policy, **change(world, data)}
    before = _sha(ckpt)
    with pytest.raises(tdflow.TdflowError) as e:
        tdflow.train(kw.pop("data"), kw.pop("policy"), steps=6, checkpoint=ckpt, resume=True, **{**KW, **kw})
    msg = str(e.value)
    assert "\n" not in msg and str(ckpt) in msg and "force_resume=True / --force-resume" in msg, msg
    for name in names:
        assert name in msg, (name, msg)
    assert _sha(ckpt) == before


def test_force_resume_resumes_and_records_both_provenances(trained, world, ckpt, capsys):
    data, _ = trained
    old = load_checkpoint(ckpt)["meta"]["provenance"]
    other = world.dataset(300, seed=1)
    capsys.readouterr()
    ghm = tdflow.train(other, world.policy, steps=6, seed=2, checkpoint=ckpt, resume=True, force_resume=True, **KW)
    err = [line for line in capsys.readouterr().err.splitlines() if "force_resume" in line]
    assert len(err) == 1 and "data differs" in err[0] and "seed is 0" in err[0]
    assert ghm.meta["step"] == 6
    for meta in (ghm.meta, load_checkpoint(ckpt)["meta"]):
        new, (hist,) = meta["provenance"], meta["provenance_history"]
        assert new["data"]["digest"] != old["data"]["digest"] and new["seed"] == 2
        assert hist["step"] == 4 and hist["provenance"]["data"]["digest"] == old["data"]["digest"]
        assert hist["provenance"]["seed"] == 0 and any("data differs" in f for f in hist["forced"])
    # The checkpoint now carries the new provenance: resuming it with that run's data needs no force ...
    assert tdflow.train(other, world.policy, steps=8, seed=2, checkpoint=ckpt, resume=True, **KW).meta["step"] == 8
    # ... and with the first data it is refused again.
    with pytest.raises(tdflow.TdflowError, match="data differs"):
        tdflow.train(data, world.policy, steps=10, seed=2, checkpoint=ckpt, resume=True, **KW)


def test_force_resume_cannot_change_the_network(trained, world, ckpt):
    with pytest.raises(tdflow.TdflowError, match="network .*cannot resume"):
        tdflow.train(trained[0], world.policy, steps=6, checkpoint=ckpt, resume=True, force_resume=True,
                     widths=(16, 16), **KW)


def test_force_resume_must_be_a_bool(trained, world, ckpt):
    with pytest.raises(tdflow.TdflowError, match="force_resume must be True or False"):
        tdflow.train(trained[0], world.policy, steps=6, checkpoint=ckpt, resume=True, force_resume="yes", **KW)


def test_an_equivalent_policy_object_matches(trained, world, ckpt):
    """The policy is identified by its actions, not its identity: a torch version of the same map matches."""
    k = torch.as_tensor(world.policy(np.eye(2, dtype=np.float32)), dtype=torch.float32)  # rows = K^T

    def torch_policy(obs: torch.Tensor) -> torch.Tensor:
        if not isinstance(obs, torch.Tensor):
            raise TypeError("torch only")
        return obs @ k

    assert tdflow.train(trained[0], torch_policy, steps=6, checkpoint=ckpt, resume=True, **KW).meta["step"] == 6


def test_an_old_checkpoint_without_provenance_resumes_with_a_notice(trained, world, ckpt, capsys):
    payload = torch.load(ckpt, weights_only=True)
    del payload["meta"]["provenance"]
    torch.save(payload, ckpt)
    capsys.readouterr()
    ghm = tdflow.train(trained[0], world.policy, steps=6, checkpoint=ckpt, resume=True, **KW)
    notes = [line for line in capsys.readouterr().err.splitlines() if "no provenance" in line]
    assert len(notes) == 1 and str(ckpt) in notes[0]
    assert ghm.meta["step"] == 6
    meta = load_checkpoint(ckpt)["meta"]
    assert meta["provenance"]["seed"] == 0 and meta["provenance_history"][0]["provenance"] is None
    # Its seed was recorded before provenance existed, so another seed is still refused.
    payload = torch.load(ckpt, weights_only=True)
    del payload["meta"]["provenance"]
    torch.save(payload, ckpt)
    with pytest.raises(tdflow.TdflowError, match="seed is 0, this run has 5"):
        tdflow.train(trained[0], world.policy, steps=8, seed=5, checkpoint=ckpt, resume=True, **KW)


# ---------------------------------------------------------------------------------------------- CLI
@pytest.fixture
def cli_setup(tmp_path, monkeypatch):
    """`tdflow train-ghm` on a synthetic maze folder, with stand-in FB models (the file's text picks the seed)."""
    import tdflow.planning.train_ghm as train_ghm
    def load(path, domain, device="cpu"):
        return TinyFB(seed=int(Path(path).read_text()))

    monkeypatch.setattr(train_ghm, "load_fb_file", load)
    data = write_maze_folder(tmp_path / "maze", episodes=2, length=30)
    for seed in (0, 1):
        (tmp_path / f"fb{seed}.safetensors").write_text(str(seed))
    ck = tmp_path / "ck.pt"
    base = ["train-ghm", "maze", "--data", str(data), "--preset", "tiny", "--checkpoint", str(ck),
            "--checkpoint-every", "2", "--out", str(tmp_path / "g.pt"), "--no-progress"]
    return tmp_path, base, ck


def test_cli_train_ghm_refuses_another_fb_model_unless_forced(cli_setup, capsys):
    from tdflow.cli import main

    root, base, ck = cli_setup
    assert main([*base, "--fb", str(root / "fb0.safetensors"), "--steps", "2"]) == 0
    before = _sha(ck)
    capsys.readouterr()
    assert main([*base, "--fb", str(root / "fb1.safetensors"), "--steps", "4", "--resume"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(err) == 1 and "policy differs" in err[0] and "--force-resume" in err[0], err
    assert _sha(ck) == before
    assert main([*base, "--fb", str(root / "fb1.safetensors"), "--steps", "4", "--resume", "--force-resume"]) == 0
    meta = tdflow.load(root / "g.pt").meta
    assert meta["step"] == 4 and meta["fb"]["sha256"] == hashlib.sha256(b"1").hexdigest()
    (hist,) = meta["provenance_history"]
    assert hist["provenance"]["policy"]["digest"] != meta["provenance"]["policy"]["digest"]
    assert main([*base, "--fb", str(root / "fb1.safetensors"), "--force-resume"]) == 2
    assert "--force-resume needs --resume" in capsys.readouterr().err
