"""The dataset cache (``.tdflow_cache``) never serves stale data and heals itself.

* An episode rewritten with the same size and mtime gets a new cache entry (the key hashes each file's first
  and last bytes, which hold the zip members' CRC-32s).
* A damaged entry (a truncated, missing, garbage or wrong-shape file) is rebuilt with a one-line notice on
  stderr, and the data served afterwards is the episodes' data.
* What killed builds left behind is removed once their process is gone.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tdflow.data import exorl
from tdflow.data.dataset import CACHE_DIR, load

from .synthetic import write_maze_folder


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    return write_maze_folder(tmp_path / "maze", episodes=3, length=40)


def _rewrite_same_size(path: Path, scale: float) -> int:
    """Rewrite an episode with other values, uncompressed (so the size is exactly the same) and its old mtime."""
    st = path.stat()
    ep = exorl.read_episode(path)
    arrays = {k: getattr(ep, k) for k in exorl.KEYS}
    arrays["observation"] = arrays["observation"] * np.float32(scale)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    size = path.stat().st_size
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert path.stat().st_mtime_ns == st.st_mtime_ns
    return size


def test_an_episode_changed_with_the_same_size_and_mtime_is_not_served_stale(folder: Path) -> None:
    ep = exorl.list_episodes(folder / "buffer")[1]
    _rewrite_same_size(ep, 1.0)  # an uncompressed file first, so the next rewrite keeps its size
    first = load(folder, progress=False)
    old = np.array(first.obs)
    size, st = ep.stat().st_size, ep.stat()
    _rewrite_same_size(ep, -2.0)
    assert ep.stat().st_size == size and ep.stat().st_mtime_ns == st.st_mtime_ns
    again = load(folder, progress=False)
    assert again.cache != first.cache
    rows = again.episode == 1
    np.testing.assert_array_equal(again.obs[rows], -2.0 * old[rows])
    np.testing.assert_array_equal(again.obs[~rows], old[~rows])


def _truncate(name: str):
    def damage(cache: Path) -> None:
        p = cache / name
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    return damage


def _write(name: str, data: bytes):
    return lambda cache: (cache / name).write_bytes(data)


def _short_array(name: str):
    return lambda cache: np.save(cache / name, np.zeros(5, np.int32))


DAMAGE = {
    "obs-truncated": _truncate("obs.npy"),
    "physics-truncated": _truncate("physics.npy"),
    "action-missing": lambda cache: (cache / "action.npy").unlink(),
    "next-obs-empty": _write("next_obs.npy", b""),
    "reward-garbage": _write("reward.npy", b"not an npy file" * 100),
    "info-garbage": _write("info.json", b"{truncated"),
    "info-missing-key": _write("info.json", b'{"version": 2}'),
    "step-wrong-shape": _short_array("step.npy"),
}


@pytest.mark.parametrize("damage", list(DAMAGE.values()), ids=list(DAMAGE))
def test_a_damaged_cache_entry_is_rebuilt_with_a_notice(folder: Path, damage, capsys) -> None:
    good = load(folder, progress=False)
    want = {k: np.array(good.arrays[k]) for k in ("obs", "action", "next_obs", "physics", "reward", "step")}
    capsys.readouterr()
    assert capsys.readouterr().err == ""
    damage(good.cache)
    del good
    healed = load(folder, progress=False)
    notes = capsys.readouterr().err.strip().splitlines()
    assert len(notes) == 1 and "rebuilding it" in notes[0] and str(healed.cache) in notes[0], notes
    for k, v in want.items():
        np.testing.assert_array_equal(healed.arrays[k], v)
    assert sorted(p.name for p in (folder / "buffer" / CACHE_DIR).iterdir()) == [healed.cache.name]
    load(folder, progress=False)
    assert capsys.readouterr().err == ""  # healed for good


def test_a_damaged_derived_array_is_recomputed_with_a_notice(folder: Path, capsys) -> None:
    ds = load(folder, progress=False)
    want = np.array(ds.state)
    (path,) = ds.cache.glob("state_*.npy")
    path.write_bytes(path.read_bytes()[:100])
    capsys.readouterr()
    state = load(folder, progress=False).state
    notes = capsys.readouterr().err.strip().splitlines()
    assert len(notes) == 1 and "recomputing it" in notes[0] and path.name in notes[0], notes
    np.testing.assert_array_equal(state, want)


def test_leftovers_of_killed_builds_are_removed(folder: Path) -> None:
    ds = load(folder, progress=False)
    root = ds.cache.parent
    dead = int(subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                              text=True, check=True).stdout)
    stale_dir, bad_dir = root / f"{ds.cache.name}x.tmp{dead}", root / f"abc.bad{dead}"
    for d in (stale_dir, bad_dir):
        d.mkdir()
        (d / "obs.npy").write_bytes(b"x" * 100)
    stale_file = ds.cache / f"state_abc.tmp{dead}.npy"
    stale_file.write_bytes(b"x")
    live = root / f"other.tmp{os.getppid()}"  # a build in flight in a live process
    live.mkdir()
    mine = ds.cache / "notes.txt"  # not a name tdflow makes
    mine.write_text("keep")
    load(folder, progress=False)
    assert not stale_dir.exists() and not bad_dir.exists() and not stale_file.exists()
    assert live.is_dir() and mine.is_file()
