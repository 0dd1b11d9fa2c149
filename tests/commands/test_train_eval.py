"""`tdflow train` on user data with a user policy, then `tdflow eval` against Monte-Carlo ground truth."""

from __future__ import annotations

import csv
import json
import os
import shutil
import warnings
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402

import tdflow  # noqa: E402
from tdflow.cli import main  # noqa: E402
from tdflow.data import save_npz  # noqa: E402
from tdflow.errors import TdflowError  # noqa: E402
from tdflow.policies.spec import resolve_policy  # noqa: E402

POLICY = '''
import numpy as np

def right(obs):
    return np.tile(np.array([1.0, 0.0], np.float32), (np.shape(obs)[0], 1))

def make():
    return lambda obs: np.zeros((np.shape(obs)[0], 2), np.float32)

def wrong_shape(obs):
    return np.zeros((np.shape(obs)[0], 3), np.float32)
'''


@pytest.fixture(scope="module")
def maze_npz(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """300 maze transitions under random actions, recorded through the simulator (tdflow.envs)."""
    from tdflow import envs

    root = tmp_path_factory.mktemp("user")
    env, rng = envs.make("maze-loop", seed=0), np.random.default_rng(0)
    obs, act, nxt = [], [], []
    for _ in range(3):
        o = env.reset()
        for _ in range(100):
            a = rng.uniform(-1, 1, 2).astype(np.float32)
            n, _, _ = env.step(a)
            obs.append(o)
            act.append(a)
            nxt.append(n)
            o = n
    save_npz(root / "maze.npz", tdflow.Transitions(np.array(obs), np.array(act), np.array(nxt)),
             terminal=np.arange(300) == 299)
    (root / "pol.py").write_text(POLICY)
    return root / "maze.npz"


def _err(capsys: pytest.CaptureFixture[str], argv: list[str], match: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert any(match in line for line in err), err
    assert not any("Traceback" in line for line in err)


@pytest.fixture(scope="module")
def trained(maze_npz: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run") / "ghm"
    rc = main(["train", "--data", str(maze_npz), "--policy", f"{maze_npz.parent / 'pol.py'}:right",
               "--method", "td2-cfm", "--gamma", "0.9", "--preset", "tiny", "--steps", "6", "--set", "log_every=3",
               "--set", "batch_size=32", "--task", "maze-loop", "--out", str(out)])
    assert rc == 0
    return out


def test_train_writes_model_curves_and_report(trained: Path, maze_npz: Path) -> None:
    assert {p.name for p in trained.iterdir()} >= {"model.safetensors", "model.json", "curves.csv", "report.md", "logs"}
    assert not (trained / "checkpoint.ckpt").exists()
    ghm = tdflow.load(trained / "model.safetensors")
    assert ghm.gamma == 0.9 and ghm.state_dim == 4 and ghm.meta["step"] == 6
    assert ghm.meta["train_config"]["batch_size"] == 32
    info = json.loads((trained / "model.json").read_text())
    assert info["task"] == "maze-loop" and info["method"] == "td2-cfm" and info["steps_done"] == 6
    assert info["data"]["format"] == "npz" and info["data"]["num_transitions"] == 300 and info["data"]["terminal"] == 1
    assert info["policy"]["kind"] == "python" and Path(info["policy"]["spec"].rsplit(":", 1)[0]).is_absolute()
    with open(trained / "curves.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["3", "6"] and "train/loss_model" in rows[0]
    report = (trained / "report.md").read_text()
    assert "300 transitions" in report and "tdflow eval --model" in report and "train/loss_model" in report


def test_eval_scores_against_the_monte_carlo_ground_truth(trained: Path, tmp_path: Path) -> None:
    from tdflow.eval import evaluate
    from tdflow.eval.ground_truth import ground_truth

    cache = tmp_path / "gt"
    argv = ["eval", "--model", str(trained / "model"), "--num-starts", "3", "--num-samples", "32",
            "--horizon", "30", "--seed", "1", "--metrics", "emd,mse_v", "--cache", str(cache)]
    assert main(argv) == 0
    res = json.loads((trained / "eval-maze-loop.json").read_text())
    assert res["task"] == "maze-loop" and res["ground_truth"]["num_starts"] == 3
    # the same numbers as the evaluation code computes directly on the same ground truth and seed
    info = json.loads((trained / "model.json").read_text())
    pol = resolve_policy(info["policy"]["spec"], 4, 2)
    assert pol.policy_id == info["policy"]["id"]
    gt = ground_truth("maze-loop", pol.policy, 0.9, seed=1, policy_id=pol.policy_id, num_starts=3, horizon=30,
                      num_samples=32, cache_dir=cache, progress=False)
    ghm = tdflow.load(trained / "model.safetensors")
    want = evaluate(ghm, gt, num_samples=32, metrics=("emd", "mse_v"),
                    generator=torch.Generator().manual_seed(1), progress=False)
    for k in ("emd_euclidean", "emd_sqeuclidean", "mse_v", "v_mc_mean"):
        assert res["metrics"][k] == pytest.approx(want[k], rel=1e-6), k


def test_a_folder_an_older_tdflow_trained_is_still_read(trained: Path, maze_npz: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    """An older ``tdflow train`` folder holds ``model.pt`` (a torch GHM file): ``--model`` finds it, its sidecar
    is read, and ``train`` treats the folder as trained."""
    from tdflow.commands.common import read_sidecar, resolve_model
    from tdflow.training.checkpoint import save_checkpoint

    old = tmp_path / "old"
    old.mkdir()
    ghm = tdflow.load(trained / "model.safetensors")
    save_checkpoint(old / "model.pt", {"meta": ghm.meta, "nets": ghm.nets.state_dict(), "target": {},
                                       "norm": {"mean": ghm.mean, "std": ghm.std}})
    shutil.copyfile(trained / "model.json", old / "model.json")
    assert resolve_model(old) == old / "model.pt" and read_sidecar(old / "model.pt")["task"] == "maze-loop"
    assert resolve_model(old / "model") == old / "model.pt"
    obs, act = torch.zeros(2, 4), torch.zeros(2, 2)
    assert torch.equal(tdflow.load(resolve_model(old)).sample(obs, act, 3, seed=0), ghm.sample(obs, act, 3, seed=0))
    _err(capsys, ["train", "--data", str(maze_npz), "--policy", f"{maze_npz.parent / 'pol.py'}:right",
                  "--preset", "tiny", "--steps", "2", "--out", str(old)], "already holds a trained model.pt")


def test_train_and_eval_refuse_bad_input_in_one_line(trained: Path, maze_npz: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    pol = f"{maze_npz.parent / 'pol.py'}"
    base = ["train", "--data", str(maze_npz), "--preset", "tiny", "--steps", "2"]
    _err(capsys, [*base, "--policy", f"{pol}:right", "--out", str(trained)], "already holds a trained model.safetensors")
    _err(capsys, [*base, "--policy", f"{pol}:right", "--out", str(tmp_path / "a"), "--set", "steps=3"],
         "use --steps instead")
    _err(capsys, [*base, "--policy", f"{pol}:right", "--out", str(tmp_path / "a"), "--set", "nope=3"],
         "unknown override 'nope'")
    _err(capsys, [*base, "--policy", f"{pol}:wrong_shape", "--out", str(tmp_path / "a")],
         "policy returned shape (64, 3)")
    _err(capsys, [*base, "--policy", f"{pol}:missing", "--out", str(tmp_path / "a")], "has no attribute 'missing'")
    _err(capsys, [*base, "--policy", "no_such_module_xyz:f", "--out", str(tmp_path / "a")],
         "importing no_such_module_xyz failed")
    _err(capsys, [*base, "--policy", f"{pol}:right", "--task", "walker-run", "--out", str(tmp_path / "a")],
         "--task walker-run: its states have 24 dims")
    _err(capsys, [*base, "--policy", f"{pol}:right", "--task", "maze-lop", "--out", str(tmp_path / "a")],
         "unknown task 'maze-lop'")
    _err(capsys, ["train", "--data", str(tmp_path / "none.npz"), "--policy", "zero", "--out", str(tmp_path / "a")],
         "none.npz: no such file or folder")
    assert not (tmp_path / "a" / "model.safetensors").exists()
    bare = tmp_path / "bare.pt"
    tdflow.load(trained / "model.safetensors").save(bare)
    _err(capsys, ["eval", "--model", str(bare)], "no task recorded with it; pass --task")
    _err(capsys, ["eval", "--model", str(tmp_path / "nothing")], "no model there")
    _err(capsys, ["eval", "--model", str(trained), "--task", "cheetah-run"], "task cheetah-run's have 17 and 6")
    _err(capsys, ["eval", "--model", str(trained), "--metrics", "emd,speed"], "choose from emd, nll, mse_v")


def test_policy_specs(maze_npz: Path, tmp_path: Path) -> None:
    import sys

    sys.path.insert(0, str(maze_npz.parent))
    try:
        made = resolve_policy("pol:make()", 4, 2)
        assert made.kind == "python" and np.all(made.policy(np.ones((5, 4))) == 0)
    finally:
        sys.path.remove(str(maze_npz.parent))
    const = resolve_policy("const:0.5,-1", 4, 2)
    assert const.kind == "constant" and const.policy(np.ones((2, 4))).tolist() == [[0.5, -1.0]] * 2
    with pytest.raises(TdflowError, match="needs 2 finite action values"):
        resolve_policy("const:1", 4, 2)
    # TorchScript: the module's own actions; the id changes with the weights
    net = torch.nn.Sequential(torch.nn.Linear(4, 2), torch.nn.Tanh())
    with warnings.catch_warnings():  # torch.jit is deprecated in favour of torch.export, still supported
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(net).save(str(tmp_path / "policy.pt"))
    ts = resolve_policy(str(tmp_path / "policy.pt"), 4, 2)
    x = np.random.default_rng(0).normal(size=(7, 4)).astype(np.float32)
    np.testing.assert_allclose(ts.policy(x), net(torch.from_numpy(x)).detach().numpy(), rtol=1e-6)
    assert ts.kind == "torchscript" and ts.file_sha256 is not None
    with torch.no_grad():
        net[0].bias += 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(net).save(str(tmp_path / "policy.pt"))
    assert resolve_policy(str(tmp_path / "policy.pt"), 4, 2).policy_id != ts.policy_id
    # a torch.export program with a dynamic batch dimension
    ep = torch.export.export(net, (torch.zeros(3, 4),), dynamic_shapes=({0: torch.export.Dim("batch")},))
    torch.export.save(ep, str(tmp_path / "policy.pt2"))
    exported = resolve_policy(str(tmp_path / "policy.pt2"), 4, 2)
    np.testing.assert_allclose(exported.policy(x), net(torch.from_numpy(x)).detach().numpy(), rtol=1e-6)
    # a pickled module is never unpickled
    torch.save(net, tmp_path / "pickled.pt")
    with pytest.raises(TdflowError, match="not a TorchScript file"):
        resolve_policy(str(tmp_path / "pickled.pt"), 4, 2)
    with pytest.raises(TdflowError, match="no such file, and not module:function"):
        resolve_policy(str(tmp_path / "missing.pt"), 4, 2)


def test_train_resume_checks_provenance_and_force_resume_overrides_it(maze_npz: Path, tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """`tdflow train --resume` continues an interrupted run only with the same data, policy and settings; with
    another policy it is one line naming what differs and the checkpoint is untouched; `--force-resume`
    resumes anyway and the model keeps the checkpoint's provenance next to its own."""
    import hashlib

    from tdflow.training.trainer import Trainer

    out = tmp_path / "ghm"
    pol = f"{maze_npz.parent / 'pol.py'}"
    base = ["train", "--data", str(maze_npz), "--preset", "tiny", "--steps", "6", "--set", "log_every=2",
            "--set", "checkpoint_every=2", "--set", "batch_size=32", "--out", str(out)]
    real_step = Trainer.train_step

    def stop_at_5(self: Trainer):  # type: ignore[no-untyped-def]
        if self.step == 5:
            raise KeyboardInterrupt
        return real_step(self)

    monkeypatch.setattr(Trainer, "train_step", stop_at_5)
    assert main([*base, "--policy", f"{pol}:right"]) == 130
    monkeypatch.setattr(Trainer, "train_step", real_step)
    ckpt = out / "checkpoint.ckpt"
    digest = hashlib.sha256(ckpt.read_bytes()).hexdigest()
    assert not (out / "model.safetensors").exists()
    capsys.readouterr()
    _err(capsys, [*base, "--policy", f"{pol}:make()", "--force-resume"], "--force-resume needs --resume")
    assert main([*base, "--policy", "const:0.5,0", "--resume"]) == 2
    captured = capsys.readouterr().err
    err = [line for line in captured.splitlines() if line.startswith("tdflow: error:")]
    assert len(err) == 1 and "Traceback" not in captured, captured
    assert str(ckpt) in err[0] and "policy differs" in err[0] and "--force-resume" in err[0], err
    assert hashlib.sha256(ckpt.read_bytes()).hexdigest() == digest and not (out / "model.safetensors").exists()
    assert main([*base, "--policy", "const:0.5,0", "--resume", "--force-resume"]) == 0
    forced = [line for line in capsys.readouterr().err.splitlines() if "force_resume" in line]
    assert len(forced) == 1 and "policy differs" in forced[0], forced
    meta = tdflow.load(out / "model.safetensors").meta
    assert meta["step"] == 6 and not ckpt.exists()
    (hist,) = meta["provenance_history"]
    assert hist["step"] == 4 and hist["provenance"]["policy"]["digest"] != meta["provenance"]["policy"]["digest"]
    assert any("policy differs" in f for f in hist["forced"])


def test_train_resume_of_a_finished_run_is_refused(trained: Path, maze_npz: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """A finished folder (model.safetensors, no checkpoint) has nothing to resume: `--resume` must not retrain it from
    scratch and replace the model."""
    before = (trained / "model.safetensors").read_bytes()
    _err(capsys, ["train", "--data", str(maze_npz), "--policy", f"{maze_npz.parent / 'pol.py'}:right", "--preset",
                  "tiny", "--steps", "6", "--out", str(trained), "--resume"], "nothing to resume")
    assert (trained / "model.safetensors").read_bytes() == before
