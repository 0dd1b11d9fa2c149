"""Fault tests: a process killed with SIGKILL (``kill -9``) in the middle of its work loses nothing that was done.

Each test runs the work in a child process, waits until the child is at the chosen point (it writes a marker
file there and waits), kills it with SIGKILL and then checks what it left on disk:

* killed during training: resuming from its last checkpoint ends with the same parameters, bit for bit, as a
  run that was never interrupted;
* killed during a checkpoint save (half the new file written): the previous checkpoint is intact, loads and
  resumes, and the half-written temporary file is removed by the next save;
* killed while building the dataset cache: the next load builds it and removes the killed build's folder;
* two processes writing the same rows of one run folder at once (and one of them killed): every row file a
  reader ever sees is a complete row of one writer.

They are marked ``fault`` (``pytest -m fault`` runs them alone) and each has a timeout.
"""

from __future__ import annotations

import io
import json
import multiprocessing as mp
import os
import signal
import time
from pathlib import Path
from typing import Any

import pytest
import torch

import tdflow
from tdflow.training.checkpoint import load_checkpoint

pytestmark = [pytest.mark.fault, pytest.mark.timeout(120)]

# The children are forks of this (single-threaded: tests/conftest.py sets one torch thread) test process, so
# they start at once, with torch and tdflow already imported, in the same state as the runs they are compared
# with. Each is a separate process that SIGKILL ends without any cleanup.
_FORK = mp.get_context("fork")


def _hang(marker: Path, text: str) -> None:
    marker.write_text(text)
    time.sleep(300)


def _killed_in_training(ckpt: Path, marker: Path, at: int) -> None:
    def callback(trainer: Any) -> None:
        if trainer.step == at:
            _hang(marker, str(trainer.step))

    _train(ckpt, callback=callback)


def _killed_in_save(ckpt: Path, marker: Path, at: int) -> None:
    import tdflow.training.checkpoint as ck

    real_save = torch.save

    def slow_save(obj: Any, f: Any) -> None:
        if int(obj["meta"]["step"]) != at:
            return real_save(obj, f)
        buf = io.BytesIO()
        real_save(obj, buf)
        with open(f, "wb") as out:  # half of the new checkpoint is on disk when the process dies
            out.write(buf.getvalue()[: len(buf.getvalue()) // 2])
            out.flush()
            os.fsync(out.fileno())
        _hang(marker, str(f))

    ck.torch.save = slow_save  # type: ignore[assignment]  (in the child only)
    _train(ckpt)


def _killed_in_cache_build(folder: Path, marker: Path) -> None:
    import tdflow.data.dataset as ds

    real, seen = ds.read_episode, []

    def slow_read(path: Any) -> Any:
        seen.append(path)
        if len(seen) == 2:  # the first episode is in the cache's temporary folder
            _hang(marker, "building")
        return real(path)

    ds.read_episode = slow_read  # type: ignore[assignment]  (in the child only)
    ds.load(folder, progress=False)


def _row_writer(out: Path, writer: str, rounds: int) -> None:
    from tdflow.experiments.runner import atomic_write_json

    for i in range(rounds):
        for r in range(4):
            row = {"experiment": "table1", "variant": "g0.99", "domain": "maze", "task": "maze-loop",
                   "method": "td2-cfm", "seed": r, "metrics": {}, "eval": {}, "writer": writer, "round": i,
                   "check": [writer] * 20000}
            atomic_write_json(out / "rows" / f"r{r}.json", row)
        if i == 0:
            (out / f"started_{writer}").write_text("1")


def spawn(target: Any, *args: Any) -> Any:
    proc = _FORK.Process(target=target, args=args, daemon=True)
    proc.start()
    return proc


def kill_when(proc: Any, marker: Path, timeout: float = 90.0) -> None:
    """Wait for the child to write ``marker``, then SIGKILL it (it is sleeping at the chosen point)."""
    t0 = time.monotonic()
    while not marker.exists():
        if not proc.is_alive():
            raise AssertionError(f"child exited ({proc.exitcode}) before the marker")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError("child never reached the marker")
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.join(timeout=30)
    assert proc.exitcode == -signal.SIGKILL


def _train(ckpt: Path, **kw: Any) -> tdflow.GHM:
    from tdflow.envs.toy import LinearGaussianWorld

    w = LinearGaussianWorld()
    args: dict[str, Any] = dict(method="td2-cfm", preset="tiny", steps=20, seed=3, checkpoint_every=5,
                                log_every=5, progress=False, device="cpu")
    return tdflow.train(w.dataset(400, seed=0), w.policy, checkpoint=ckpt, **{**args, **kw})


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> dict[str, dict[str, torch.Tensor]]:
    ck = tmp_path_factory.mktemp("straight") / "run.ckpt"
    _train(ck)
    payload = load_checkpoint(ck)
    assert int(payload["meta"]["step"]) == 20
    return {"nets": payload["nets"], "target": payload["target"]}


def _assert_bitwise(ckpt: Path, want: dict[str, dict[str, torch.Tensor]]) -> None:
    got = load_checkpoint(ckpt)
    assert int(got["meta"]["step"]) == 20
    for part in ("nets", "target"):
        assert got[part].keys() == want[part].keys()
        for k, v in want[part].items():
            assert torch.equal(got[part][k], v), f"{part}/{k} differs from the uninterrupted run"


def test_killed_during_training_resumes_bit_for_bit(tmp_path, uninterrupted):
    ckpt, marker = tmp_path / "run.ckpt", tmp_path / "at_step"
    kill_when(spawn(_killed_in_training, ckpt, marker, 13), marker)
    assert int(load_checkpoint(ckpt)["meta"]["step"]) == 10  # the last checkpoint before the kill
    resumed = _train(ckpt, resume=True)
    assert resumed.meta["step"] == 20
    _assert_bitwise(ckpt, uninterrupted)


def test_killed_during_a_checkpoint_save_keeps_the_previous_one(tmp_path, uninterrupted):
    ckpt, marker = tmp_path / "run.ckpt", tmp_path / "in_save"
    proc = spawn(_killed_in_save, ckpt, marker, 10)
    kill_when(proc, marker)
    half = Path(marker.read_text())
    assert half.parent == tmp_path and half.name.startswith(f"run.ckpt.pid{proc.pid}.") and half.is_file()
    payload = load_checkpoint(ckpt)  # the step-5 checkpoint, whole
    assert int(payload["meta"]["step"]) == 5
    assert tdflow.load(ckpt).meta["step"] == 5
    with pytest.raises(tdflow.TdflowError, match="truncated"):
        tdflow.load(half)  # what the killed save had written is not a checkpoint
    _train(ckpt, resume=True)
    assert not half.exists()  # the next save removed the dead process's temporary file
    _assert_bitwise(ckpt, uninterrupted)


def test_killed_during_a_cache_build_then_the_next_load_builds_it(tmp_path):
    from tdflow.data.dataset import CACHE_DIR, load

    from .synthetic import write_maze_folder

    folder = write_maze_folder(tmp_path / "maze", episodes=3, length=30)
    marker = tmp_path / "building"
    proc = spawn(_killed_in_cache_build, folder, marker)
    kill_when(proc, marker)
    root = folder / "buffer" / CACHE_DIR
    (left,) = root.iterdir()
    assert left.name.endswith(f".tmp{proc.pid}")  # the killed build's folder, never renamed into place
    ds = load(folder, progress=False)
    assert len(ds) == 90 and sorted(p.name for p in root.iterdir()) == [ds.cache.name]


def test_concurrent_row_writers_never_leave_a_partial_row(tmp_path):
    from tdflow.experiments.report import load_rows

    out = tmp_path / "run"
    (out / "rows").mkdir(parents=True)
    writers = [spawn(_row_writer, out, name, rounds) for name, rounds in (("a", 10), ("b", 10), ("k", 10_000))]
    killed = writers[2]
    seen, t0 = 0, time.monotonic()
    while any(p.is_alive() for p in writers[:2]) and time.monotonic() - t0 < 90:
        for p in sorted((out / "rows").glob("*.json")):
            row = json.loads(p.read_text())  # a partial file would not parse
            assert row["check"] == [row["writer"]] * 20000, p
            seen += 1
        if (out / "started_k").exists() and killed.is_alive():
            os.kill(killed.pid, signal.SIGKILL)
    killed.join(timeout=30)
    assert killed.exitcode == -signal.SIGKILL
    for p in writers[:2]:
        p.join(timeout=60)
        assert p.exitcode == 0
    assert seen > 0 and (out / "started_k").exists()
    rows = sorted((out / "rows").glob("*.json"))
    assert [p.name for p in rows] == [f"r{i}.json" for i in range(4)]
    for p in rows:
        row = json.loads(p.read_text())
        assert row["writer"] in ("a", "b", "k") and row["check"] == [row["writer"]] * 20000
    # A killed writer may leave its hidden temporary file; the report never picks it up.
    assert all(t.name.startswith(".") for t in (out / "rows").iterdir() if t.suffix != ".json")
    assert sorted(r["seed"] for r in load_rows(out)) == [0, 1, 2, 3]
