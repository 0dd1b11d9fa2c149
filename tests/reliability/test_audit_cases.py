"""An audit of the bad-input and fault cases that were found handled badly or poorly, one row per case.

Each row of :data:`AUDIT` is one case as it was reported (``reported``: what used to happen) and a check that
runs it the way a user would, through the API or the ``tdflow`` command, and asserts what a good case does:

* a refused call raises :class:`tdflow.TdflowError` (the CLI: exit status 2 and one ``tdflow: error:`` line on
  stderr, no traceback), with a message of one line that names the offending field, file or value;
* nothing on disk is lost or changed: every file of the case's folder has the same name and bytes after the
  call as before it (a training checkpoint, a saved GHM, data, rows), and nothing new is written;
* the fault cases (divergence, a changed or damaged data cache, leftover temporary files) end in the state
  they promise: a finite checkpoint named by its step, fresh data, a rebuilt cache, no stale files.

The ``id`` of each row is its test id (``pytest tests/reliability/test_audit_cases.py -k <id>``), and
docs/reliability.md lists them next to the cases.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import tdflow
from tdflow.cli import main
from tdflow.envs.toy import LinearGaussianWorld
from tdflow.training.checkpoint import load_checkpoint
from tdflow.types import Transitions

from .synthetic import TinyFB, write_maze_folder

KW: dict[str, Any] = dict(method="td2-cfm", preset="tiny", progress=False, device="cpu", log_every=2)


@dataclass
class Env:
    root: Path
    """The case's own folder (a copy of the module's): everything in it is watched by :func:`snapshot`."""
    world: LinearGaussianWorld
    data: Transitions
    ghm: tdflow.GHM
    ckpt: Path
    """A training checkpoint (td2-cfm, tiny, 4 steps, seed 0) of ``data`` and the world's policy."""
    ghm_file: Path
    maze: Path
    """A synthetic maze dataset folder (ExORL format) whose cache is built."""
    capsys: pytest.CaptureFixture[str]
    monkeypatch: pytest.MonkeyPatch

    @property
    def obs(self) -> np.ndarray:
        return np.zeros((3, self.data.state_dim), np.float32)

    @property
    def act(self) -> np.ndarray:
        return np.zeros((3, self.data.action_dim), np.float32)


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, LinearGaussianWorld, Transitions]:
    from tdflow.data.dataset import load

    root = tmp_path_factory.mktemp("audit")
    w = LinearGaussianWorld()
    data = w.dataset(300, seed=0)
    ghm = tdflow.train(data, w.policy, steps=4, checkpoint=root / "good.ckpt", **KW)
    ghm.save(root / "good.ghm")
    for name, seed in (("maze", 0), ("maze2", 1)):
        write_maze_folder(root / name, episodes=2, length=30, seed=seed)
        load(root / name, domain="maze", progress=False).transitions()  # the caches are built here, not in a case
    return root, w, data


@pytest.fixture
def env(base, tmp_path: Path, capsys, monkeypatch) -> Env:
    root, w, data = base
    case = tmp_path / "case"
    shutil.copytree(root, case)
    return Env(case, w, data, tdflow.load(case / "good.ghm"), case / "good.ckpt", case / "good.ghm", case / "maze",
               capsys, monkeypatch)


def snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


def _bare(msg: str, e: Env) -> str:
    """The message with the case folder's path taken out (pytest names it after the test id)."""
    return msg.replace(str(e.root), "<root>")


def refused(e: Env, call: Callable[[], Any], *names: str) -> str:
    """``call`` raises one TdflowError line containing ``names`` and leaves the case's folder as it was."""
    before = snapshot(e.root)
    with pytest.raises(tdflow.TdflowError) as info:
        call()
    msg = str(info.value)
    assert msg and "\n" not in msg, msg
    for name in names:
        assert name in _bare(msg, e), f"{name!r} not in {msg!r}"
    assert snapshot(e.root) == before, "a refused call changed the files on disk"
    return msg


def cli_refused(e: Env, argv: list[str], *names: str) -> str:
    """``tdflow ARGV`` exits 2 with one ``tdflow: error:`` line containing ``names``, no traceback, and
    leaves the case's folder as it was. (Other stderr lines are notices and status lines, before it.)"""
    before = snapshot(e.root)
    e.capsys.readouterr()
    rc = main(argv)
    err = e.capsys.readouterr().err
    lines = err.strip().splitlines()
    errors = [line for line in lines if line.startswith("tdflow: error:")]
    assert rc == 2 and len(errors) == 1 and lines[-1] == errors[0] and "Traceback" not in err, (rc, err)
    for name in names:
        assert name in _bare(errors[0], e), f"{name!r} not in {errors[0]!r}"
    assert snapshot(e.root) == before, "a refused command changed the files on disk"
    return errors[0]


def train(e: Env, **kw: Any) -> tdflow.GHM:
    args = {**KW, "steps": 2, **kw}
    return tdflow.train(args.pop("data", e.data), args.pop("policy", e.world.policy), **args)


def never_trains(e: Env, **kw: Any) -> Callable[[], Any]:
    """A training call that must be refused before its first step (a callback counts the steps taken), with
    a log folder and a checkpoint path inside the case folder that must not appear."""
    steps: list[int] = []

    def call() -> Any:
        try:
            args: dict[str, Any] = dict(log_dir=e.root / "logs", checkpoint=e.root / "new.ckpt")
            args.update(kw)
            return train(e, callback=lambda t: steps.append(t.step), **args)
        finally:
            assert not steps, f"refused only after {len(steps)} training steps"
    return call


def edited_checkpoint(e: Env, edit: Callable[[dict[str, Any]], Any]) -> Path:
    payload = torch.load(e.ckpt, weights_only=True)
    edit(payload)
    torch.save(payload, e.root / "edited.ckpt")
    return e.root / "edited.ckpt"


def _first_weight(payload: dict[str, Any]) -> torch.Tensor:
    return next(v for v in payload["nets"].values() if v.is_floating_point())


def _nan(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a.flat[0] = np.nan
    return a


def _dead_pid() -> int:
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    return int(done.stdout)


# ------------------------------------------------------------------------------------------- the checks
def bad_divergence(e: Env, method: str, must_keep: bool) -> None:
    """The reported reproduction: lr = 0.1 on 2000 transitions, a checkpoint every 10 steps. ``must_keep``: the
    run diverges after its first checkpoint (td-cfm, at step 40), so one must be kept and named."""
    d = e.world.dataset(2000, seed=0)
    ckpt = e.root / "div.ckpt"
    with pytest.raises(tdflow.TdflowError) as info:
        tdflow.train(d, e.world.policy, method=method, preset="tiny", steps=300, lr=0.1, checkpoint=ckpt,
                     checkpoint_every=10, log_every=10, progress=False, device="cpu")
    msg = str(info.value)
    assert "\n" not in msg and "non-finite" in msg and re.search(r"after step \d+", msg), msg
    kept = re.search(r"checkpoint \(step (\d+)\) is kept at (\S+)$", msg)
    if kept is None:  # stopped at its first logged step: says so, and no checkpoint that samples NaN exists
        assert not must_keep and "no checkpoint had been written yet" in msg and not ckpt.exists(), msg
        return
    assert kept.group(2) == str(ckpt), msg
    payload = load_checkpoint(ckpt)
    assert int(payload["meta"]["step"]) == int(kept.group(1))
    for key in ("nets", "target", "averaged"):
        for name, v in payload.get(key, {}).items():
            assert not v.is_floating_point() or bool(torch.isfinite(v).all()), f"{key}/{name} is not finite"
    ghm = tdflow.load(ckpt)
    assert bool(torch.isfinite(ghm.sample(torch.zeros(8, ghm.state_dim), torch.zeros(8, ghm.action_dim), 4, seed=0)).all())


def bad_resume_api(e: Env, change: dict[str, Any], *names: str) -> None:
    kw = {k: (v(e) if callable(v) else v) for k, v in change.items()}
    msg = refused(e, lambda: train(e, steps=6, checkpoint=e.ckpt, resume=True, **kw), "<root>/good.ckpt", *names)
    assert "force_resume=True / --force-resume" in msg


def bad_resume_cli(e: Env, change: list[str], *names: str) -> None:
    """``tdflow train-ghm --resume`` with another FB model, data folder or seed (stand-in FB models: the file's
    text is the seed of a fixed random map)."""
    import tdflow.planning.train_ghm as train_ghm

    e.monkeypatch.setattr(train_ghm, "load_fb_file",
                          lambda path, domain, device="cpu": TinyFB(seed=int(Path(path).read_text())))
    for seed in (0, 1):
        (e.root / f"fb{seed}.safetensors").write_text(str(seed))
    base = ["train-ghm", "maze", "--preset", "tiny", "--checkpoint", str(e.root / "ck.pt"), "--checkpoint-every",
            "2", "--out", str(e.root / "g.pt"), "--no-progress"]
    first = {"--fb": str(e.root / "fb0.safetensors"), "--data": str(e.maze), "--seed": "0"}
    assert main([*base, *(x for kv in first.items() for x in kv), "--steps", "2"]) == 0
    second = {**first, **dict(zip(change[::2], [c.replace("ROOT", str(e.root)) for c in change[1::2]]))}
    line = cli_refused(e, [*base, *(x for kv in second.items() for x in kv), "--steps", "4", "--resume"],
                       "<root>/ck.pt", *names)
    assert "--force-resume" in line


def bad_config(e: Env, **kw: Any) -> None:
    (field, value), = kw.items()
    refused(e, never_trains(e, **kw), field, repr(value))


def bad_changed_episode(e: Env) -> None:
    """An episode rewritten with other values but the same size and mtime: the data served is the new one."""
    from tdflow.data import exorl
    from tdflow.data.dataset import load

    ep = exorl.list_episodes(e.maze / "buffer")[1]

    def rewrite(scale: float) -> None:
        st = ep.stat()
        z = exorl.read_episode(ep)
        arrays = {k: getattr(z, k) for k in exorl.KEYS}
        arrays["observation"] = arrays["observation"] * np.float32(scale)
        with open(ep, "wb") as f:
            np.savez(f, **arrays)  # uncompressed: the same arrays always give the same size
        os.utime(ep, ns=(st.st_atime_ns, st.st_mtime_ns))

    rewrite(1.0)
    first = load(e.maze, progress=False)
    old = np.array(first.obs)
    size, mtime = ep.stat().st_size, ep.stat().st_mtime_ns
    rewrite(-2.0)
    assert (ep.stat().st_size, ep.stat().st_mtime_ns) == (size, mtime)
    again = load(e.maze, progress=False)
    rows = np.asarray(again.episode) == 1
    np.testing.assert_array_equal(again.obs[rows], -2.0 * old[rows])
    np.testing.assert_array_equal(again.obs[~rows], old[~rows])


def bad_edited_checkpoint(e: Env, edit: Callable[[dict[str, Any]], Any], *names: str) -> None:
    path = edited_checkpoint(e, edit)
    refused(e, lambda: tdflow.load(path), "<root>/edited.ckpt", *names)


def poor_zero_byte_resume(e: Env) -> None:
    (e.root / "empty.ckpt").write_bytes(b"")
    refused(e, never_trains(e, checkpoint=e.root / "empty.ckpt", resume=True), "<root>/empty.ckpt", "empty")


def poor_zero_byte_run(e: Env) -> None:
    """``tdflow run`` with a zero-byte training checkpoint of a row: the row fails with one line naming the file,
    and the file is left for the user. The prepare stage (data, TD3 policy, ground truth) and the ground truth's
    load are stubbed: the row reaches its training checkpoint on the case's maze folder."""
    import tdflow.experiments.rows as rows
    import tdflow.experiments.runner as runner
    from tdflow import envs

    def prepare(pending: Iterable[Any], *a: Any, **k: Any) -> tuple[dict[Any, Any], dict[str, Any]]:
        prep = runner.Prepared(str(e.maze), "policy.safetensors", "file:x", "gt")
        return ({(key.task, v.gamma): prep for key, v in pending},
                {key.task: {"policy": {"return_mean": 0.0}} for key, _ in pending})

    spec = envs.make("maze-loop").spec
    e.monkeypatch.setattr(runner, "prepare", prepare)
    e.monkeypatch.setattr(rows, "load_inputs", lambda job: (spec, lambda obs: np.zeros((len(obs), 2)), None))
    out = e.root / "run"
    row = "maze-loop__td2-cfm__g0.99__s0"
    (out / "checkpoints").mkdir(parents=True)
    (out / "checkpoints" / f"{row}.ckpt").write_bytes(b"")
    argv = ["run", "table1", "--preset", "tiny", "--tasks", "maze-loop", "--methods", "td2-cfm", "--seeds", "1",
            "--jobs", "1", "--out", str(out), "--cache", str(e.root / "cache")]
    assert main(argv) == 2  # the first call also writes the run's bookkeeping (preset.json, tasks.json) ...
    cli_refused(e, argv,  # ... and the second one changes nothing at all
                f"{row}: checkpoint <root>/run/checkpoints/{row}.ckpt", "empty")


def poor_truncated_cache(e: Env) -> None:
    """A truncated array in ``.tdflow_cache``: rebuilt with one line naming the entry; the episodes untouched
    and the data served equal to theirs."""
    from tdflow.data.dataset import load

    ds = load(e.maze, progress=False)
    want = np.array(ds.obs)
    episodes = snapshot(e.maze / "buffer")
    episodes = {k: v for k, v in episodes.items() if not k.startswith(".tdflow_cache")}
    p = ds.cache / "obs.npy"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    del ds
    e.capsys.readouterr()
    healed = load(e.maze, progress=False)
    notes = e.capsys.readouterr().err.strip().splitlines()
    assert len(notes) == 1 and str(healed.cache) in notes[0] and "rebuilding it" in notes[0], notes
    np.testing.assert_array_equal(healed.obs, want)
    after = {k: v for k, v in snapshot(e.maze / "buffer").items() if not k.startswith(".tdflow_cache")}
    assert after == episodes


def poor_row_json(e: Env) -> None:
    """``tdflow report`` on a run folder with a row file that is a JSON list: one line naming the file."""
    run = e.root / "run"
    (run / "rows").mkdir(parents=True)
    (run / "rows" / "maze-loop__td2-cfm__g0.99__s0.json").write_text(json.dumps([1, 2, 3]))
    cli_refused(e, ["report", str(run), "--no-figures"], "maze-loop__td2-cfm__g0.99__s0.json", "not a row", "list")


def poor_run_row_json(e: Env) -> None:
    """``tdflow run`` whose run folder holds a planned row's file of the wrong shape: one line naming the file
    before any work (the first call writes the run's preset.json; the second must change nothing)."""
    run = e.root / "run"
    bad = run / "rows" / "maze-loop__td2-cfm__g0.99__s0.json"
    bad.parent.mkdir(parents=True)
    bad.write_text(json.dumps(["not", "a", "row"]))
    argv = ["run", "table1", "--preset", "tiny", "--tasks", "maze-loop", "--methods", "td2-cfm", "--seeds", "1",
            "--out", str(run), "--cache", str(e.root / "cache")]
    assert main(argv) == 2
    cli_refused(e, argv, bad.name, "not a row", "list")


def poor_run_out_file(e: Env) -> None:
    (e.root / "a_file").write_text("keep me")
    cli_refused(e, ["run", "table1", "--preset", "tiny", "--out", str(e.root / "a_file")], "--out", "is a file")


def poor_leftover_tmp(e: Env) -> None:
    """A killed save's ``<name>.pid<PID>.<random>.tmp`` is removed by the next save to that path; a live
    process's temporary file and files tdflow does not name this way are kept."""
    dead = e.root / f"good.ckpt.pid{_dead_pid()}.abcd1234.tmp"
    dead.write_bytes(b"x" * 4096)
    live = e.root / f"good.ckpt.pid{os.getppid()}.zzzzzzzz.tmp"
    live.write_bytes(b"x")
    mine = e.root / "good.ckpt.mine.tmp"
    mine.write_bytes(b"x")
    os.utime(mine, (0, 0))
    e.ghm.save(e.ckpt)
    assert not dead.exists() and live.exists() and mine.exists()
    assert tdflow.load(e.ckpt).state_dim == e.data.state_dim


def poor_leftover_ground_truth_tmp(e: Env) -> None:
    """The same for a ground truth's ``.<stem>.<PID>.tmp.npz`` / ``.tmp.json``, which can be large; and a save
    that fails partway (disk full) leaves none and keeps the previous files byte for byte."""
    from tdflow.eval.ground_truth import GroundTruth, GroundTruthKey

    s, n, h = 3, 4, 5
    key = GroundTruthKey(task="maze-loop", policy_id="zero", gamma=0.9, seed=0, num_starts=s, num_samples=n, horizon=h)
    z = np.zeros((s, 4), np.float32)
    gt = GroundTruth(key, z.astype(np.float64), z, z, np.zeros((s, 2), np.float32), np.zeros((s, n, 4), np.float32),
                     np.ones((s, n), np.int64), np.zeros((s, h)), np.zeros((s, h)), np.zeros(s))
    stem = e.root / "gt" / key.filename()
    gt.save(stem)
    pid = _dead_pid()
    dead = [stem.with_name(f".{stem.name}.{pid}.tmp.npz"), stem.with_name(f".{stem.name}.{pid}.tmp.json")]
    live = stem.with_name(f".{stem.name}.{os.getppid()}.tmp.npz")
    for p in (*dead, live):
        p.write_bytes(b"x" * 4096)
    gt.save(stem)
    assert not any(p.exists() for p in dead) and live.exists()
    before = snapshot(e.root)

    def disk_full(f: Any, **arrays: Any) -> None:
        Path(f).write_bytes(b"partial")
        raise OSError(28, "No space left on device")

    e.monkeypatch.setattr(np, "savez", disk_full)
    with pytest.raises(OSError):
        gt.save(stem)
    assert snapshot(e.root) == before
    e.monkeypatch.undo()
    assert GroundTruth.load(stem).num_starts == s


# ------------------------------------------------------------------------------------------- the table
@dataclass(frozen=True)
class Audit:
    id: str
    reported: str
    check: Callable[[Env], Any]


def _sample(**kw: Any) -> Callable[[Env], Any]:
    def check(e: Env) -> Any:
        args = {"obs": e.obs, "action": e.act, "num_samples": 2, **{k: v(e) if callable(v) else v for k, v in kw.items()}}
        field = next(iter(kw))
        return refused(e, lambda: e.ghm.sample(**args), field, *(() if callable(kw[field]) else (repr(kw[field]),)))
    return check


AUDIT = [
    # -- the five bad ones: silently wrong results or a lost guarantee
    Audit("divergence-td-cfm-keeps-a-finite-checkpoint",
          "NaN divergence kept a checkpoint with 26,464 non-finite parameters and called it the last good one",
          lambda e: bad_divergence(e, "td-cfm", must_keep=True)),
    Audit("divergence-td2-cfm-nan-samples",
          "td2-cfm kept finite parameters whose samples are NaN", lambda e: bad_divergence(e, "td2-cfm", must_keep=False)),
    Audit("resume-other-data", "tdflow.train(resume=True) with other data resumed and rewrote the provenance",
          lambda e: bad_resume_api(e, {"data": lambda e: e.world.dataset(300, seed=1)}, "data differs")),
    Audit("resume-other-seed", "resume with another seed resumed silently",
          lambda e: bad_resume_api(e, {"seed": 1}, "seed is 0, this run has 1")),
    Audit("train-ghm-resume-other-fb", "train-ghm --resume with another --fb resumed silently",
          lambda e: bad_resume_cli(e, ["--fb", "ROOT/fb1.safetensors"], "policy differs")),
    Audit("train-ghm-resume-other-data", "train-ghm --resume with another --data resumed silently",
          lambda e: bad_resume_cli(e, ["--data", "ROOT/maze2"], "data differs")),
    Audit("train-ghm-resume-other-seed", "train-ghm --resume with another --seed resumed silently",
          lambda e: bad_resume_cli(e, ["--seed", "1"], "seed is 0, this run has 1")),
    Audit("config-ema-2", "ema=2.0 trained, with a sample error of 1.7e12", lambda e: bad_config(e, ema=2.0)),
    Audit("config-widths-0", "widths=(0,) was accepted", lambda e: bad_config(e, widths=(0,))),
    Audit("cache-changed-episode-same-size-and-mtime",
          "an episode changed with the same size and mtime was served from the old cache", bad_changed_episode),
    Audit("load-nan-weights", "a checkpoint edited to hold NaN weights loaded and sampled NaN",
          lambda e: bad_edited_checkpoint(e, lambda p: _first_weight(p).view(-1).__setitem__(0, float("nan")),
                                          "NaN or inf", "nets/")),
    Audit("load-std-0", "a checkpoint edited to std 0 loaded and sampled NaN",
          lambda e: bad_edited_checkpoint(e, lambda p: p["meta"]["norm"]["std"].zero_(), "std")),
    Audit("load-gamma-1.5", "a checkpoint edited to gamma 1.5 loaded",
          lambda e: bad_edited_checkpoint(e, lambda p: p["meta"].__setitem__("gamma", 1.5), "gamma", "1.5")),
    # -- the poor ones: tracebacks, misleading or silent
    Audit("type-steps-2.5", "steps=2.5 ran 3 steps", lambda e: bad_config(e, steps=2.5)),
    Audit("type-steps-str", "steps='10' failed inside torch or was coerced", lambda e: bad_config(e, steps="10")),
    Audit("type-lr-str", "lr='fast' failed inside torch", lambda e: bad_config(e, lr="fast")),
    Audit("type-seed-str", "seed='a' failed inside torch", lambda e: bad_config(e, seed="a")),
    Audit("log-every-0", "log_every=0 raised ZeroDivisionError", lambda e: bad_config(e, log_every=0)),
    Audit("load-zero-byte-checkpoint", "a zero-byte checkpoint crashed the error handler (IndexError)",
          lambda e: ((e.root / "empty.ckpt").write_bytes(b""),
                     refused(e, lambda: tdflow.load(e.root / "empty.ckpt"), "<root>/empty.ckpt", "empty"))),
    Audit("resume-zero-byte-checkpoint", "resuming a zero-byte checkpoint crashed the error handler",
          poor_zero_byte_resume),
    Audit("run-zero-byte-row-checkpoint", "tdflow run failed the row without naming the zero-byte file",
          poor_zero_byte_run),
    Audit("checkpoint-every-without-checkpoint", "checkpoint_every without checkpoint crashed after training",
          lambda e: refused(e, never_trains(e, checkpoint=None, checkpoint_every=1), "checkpoint_every",
                            "checkpoint")),
    Audit("checkpoint-is-a-folder", "a folder as checkpoint crashed after training, and the training was lost",
          lambda e: refused(e, never_trains(e, checkpoint=e.root / "maze"), "<root>/maze", "folder")),
    Audit("sample-n-neg", "ghm.sample(n=-1) gave a torch error", _sample(num_samples=-1)),
    Audit("sample-chunk-0", "ghm.sample(chunk=0) gave a torch error", _sample(chunk=0)),
    Audit("q-value-reward-wrong-shape", "q_value with a reward of the wrong shape gave a torch error",
          lambda e: refused(e, lambda: e.ghm.q_value(lambda x: np.zeros((len(x), 2)), e.obs, e.act, 2, num_steps=2),
                            "reward_fn", "shape")),
    Audit("sample-nan-obs", "NaN obs to sample gave NaN samples without a word", _sample(obs=lambda e: _nan(e.obs))),
    Audit("log-prob-nan-x", "NaN x to log_prob gave NaN without a word",
          lambda e: refused(e, lambda: e.ghm.log_prob(np.full((2, 3, e.data.state_dim), np.nan), e.obs, e.act, num_steps=2),
                            "x", "NaN")),
    Audit("transitions-action-dim-0", "Transitions with action_dim 0 were accepted",
          lambda e: refused(e, lambda: Transitions(np.zeros((4, 2)), np.zeros((4, 0)), np.zeros((4, 2))),
                            "Transitions.action", "0 columns")),
    Audit("transitions-complex", "complex arrays were accepted by Transitions",
          lambda e: refused(e, lambda: Transitions(np.zeros((4, 2), np.complex64), np.zeros((4, 1)), np.zeros((4, 2))),
                            "Transitions.obs", "complex")),
    Audit("sample-complex-obs", "complex arrays were accepted by sample",
          lambda e: refused(e, lambda: e.ghm.sample(e.obs.astype(np.complex64), e.act, 2), "obs", "complex")),
    Audit("cache-truncated-file", "a truncated file in .tdflow_cache gave 'ValueError: EOF', no path, no recovery",
          poor_truncated_cache),
    Audit("report-row-json-wrong-shape", "a row JSON of the wrong shape ended in a traceback", poor_row_json),
    Audit("run-row-json-wrong-shape", "a row JSON of the wrong shape in a run folder ended tdflow run in a traceback",
          poor_run_row_json),
    Audit("run-out-is-a-file", "tdflow run --out pointing at a file ended in a traceback", poor_run_out_file),
    Audit("train-policy-episodes-neg", "train-policy --episodes -2 silently skipped evaluation",
          lambda e: cli_refused(e, ["train-policy", "maze-loop", "--episodes", "-2"], "--episodes", "'-2'")),
    Audit("leftover-tmp-removed-on-next-save", "killed saves left .tmp files behind (one was 39 MB)",
          poor_leftover_tmp),
    Audit("leftover-ground-truth-tmp-removed-on-next-save", "a killed ground-truth save left its .tmp.npz behind",
          poor_leftover_ground_truth_tmp),
]


@pytest.mark.parametrize("case", AUDIT, ids=[a.id for a in AUDIT])
def test_audited_case(case: Audit, env: Env) -> None:
    case.check(env)


def test_audit_ids_are_unique() -> None:
    assert len({a.id for a in AUDIT}) == len(AUDIT)
