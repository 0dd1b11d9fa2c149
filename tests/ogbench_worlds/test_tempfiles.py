"""Building OGBench environments leaves no temporary maze XML (and no open descriptor) behind."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

from tdflow import envs
from tdflow.envs import ogbench as og

pytest.importorskip("ogbench")


def _xml(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.xml"))


def _open_descriptors() -> int | None:
    d = "/proc/self/fd"
    return len(os.listdir(d)) if os.path.isdir(d) else None


@pytest.fixture
def private_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    # the package's mkstemp writes into tempfile's folder: a private one, so other processes' files do not count
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    return tmp_path


def test_the_package_itself_leaves_one_xml_per_env(private_tmp: Path) -> None:
    """The leak being fixed: the package's own constructor writes a file it never removes."""
    import ogbench

    env = ogbench.make_env_and_datasets("pointmaze-medium-navigate-v0", env_only=True)
    left = _xml(private_tmp)
    assert [str(p) for p in left] == [env.unwrapped.fullpath]
    og.release_maze_xml(env)  # what make_ogbench_env does after every build
    assert _xml(private_tmp) == []
    env.close()


def test_building_envs_leaves_no_temp_files(private_tmp: Path) -> None:
    og.maze_info("ogbench-pointmaze-large")  # cached: its own build happens once, here or earlier
    before_files, before_fds = _xml(private_tmp), _open_descriptors()
    worlds = [envs.make(f"ogbench-pointmaze-{maze}-task{k}", seed=k) for maze in ("medium", "large") for k in (1, 2)]
    for w in worlds:
        w.reset()
        w.step([0.5, 0.5])  # the model still steps: it was compiled before the file went
        w.close()
    raw = og.make_ogbench_env("ogbench-pointmaze-medium")
    raw.close()
    assert _xml(private_tmp) == before_files == []
    if before_fds is not None:
        assert _open_descriptors() == before_fds
