"""Shared fixtures: short real episodes from the simulator (never mocked)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import pytest  # noqa: E402

from tdflow.data.collect import CollectConfig, collect  # noqa: E402


def _collect(root: Path, domain: str, steps: int, episode_len: int, seed: int = 0) -> Path:
    out = root / f"{domain}_random"
    collect(CollectConfig(domain, "random", steps, out, seed=seed, episode_len=episode_len,
                          sim_steps=0), progress=False)
    return out


@pytest.fixture(scope="session")
def maze_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3 maze episodes of 60 steps plus one of 30 (random actions), as the collector writes them."""
    return _collect(tmp_path_factory.mktemp("maze"), "maze", 210, 60)


@pytest.fixture(scope="session")
def cheetah_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2 cheetah episodes of 40 steps."""
    return _collect(tmp_path_factory.mktemp("cheetah"), "cheetah", 80, 40)


@pytest.fixture()
def maze_copy(maze_dir: Path, tmp_path: Path) -> Path:
    """A private copy of the maze buffer folder that a test may damage."""
    dst = tmp_path / "buffer"
    shutil.copytree(maze_dir / "buffer", dst, ignore=shutil.ignore_patterns(".tdflow_cache"))
    return dst
