"""The memory-mapped cache: built once, reused, invalidated when the episode files change."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

from tdflow.data import exorl, load
from tdflow.data.dataset import CACHE_DIR


def test_cache_is_memmapped_and_reused(maze_copy: Path) -> None:
    ds = load(maze_copy)
    assert isinstance(ds.obs, np.memmap) and not ds.obs.flags.writeable
    assert ds.cache.parent == maze_copy / CACHE_DIR
    built = {p.name: p.stat().st_mtime_ns for p in ds.cache.iterdir()}
    time.sleep(0.01)
    again = load(maze_copy)
    assert again.cache == ds.cache
    # Nothing rewritten: the second load only opened the files.
    assert {p.name: p.stat().st_mtime_ns for p in again.cache.iterdir() if p.name in built} == built
    np.testing.assert_array_equal(again.next_obs, ds.next_obs)
    assert len(list((maze_copy / CACHE_DIR).iterdir())) == 1


def test_cache_invalidated_by_changed_files(maze_copy: Path) -> None:
    ds = load(maze_copy)
    f = exorl.list_episodes(maze_copy)[-1]
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # "rewritten" episode
    again = load(maze_copy)
    assert again.cache != ds.cache and len(again) == len(ds)
    f.unlink()  # one episode fewer
    fewer = load(maze_copy)
    assert len(fewer) == len(ds) - exorl.parse_episode_name(f)[1]


def test_ghm_states_cached(maze_copy: Path) -> None:
    ds = load(maze_copy)
    s = ds.state
    assert s.shape == (len(ds), 4) and s.dtype == np.float32
    np.testing.assert_array_equal(s, ds.obs)  # maze GHM state = observation
    files = list(ds.cache.glob("state_*.npy"))
    assert len(files) == 1
    assert isinstance(load(maze_copy).state, np.memmap)


def test_copied_dataset_reuses_its_cache(maze_copy: Path, tmp_path: Path) -> None:
    # copytree keeps names, sizes and mtimes, so the copied cache is valid and is used as is.
    load(maze_copy)
    dst = tmp_path / "copy"
    shutil.copytree(maze_copy, dst)
    ds = load(dst)
    assert ds.cache.parent == dst / CACHE_DIR and len(list((dst / CACHE_DIR).iterdir())) == 1
    assert len(ds) == 210


def test_read_only_dataset_caches_elsewhere(maze_copy: Path, tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TDFLOW_CACHE", str(tmp_path / "cache"))
    real_access = os.access
    # Permissions are not enforced for root, so say the dataset folder is read-only.
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == maze_copy else real_access(p, mode))
    ds = load(maze_copy)
    assert len(ds) == 210 and ds.cache.parent.parent == tmp_path / "cache" and not (maze_copy / CACHE_DIR).exists()
