"""Maze coverage: free-space grid, per-room fractions, figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tdflow.data.coverage import ROOMS, dataset_coverage, free_mask, room_coverage
from tdflow.errors import TdflowError

CENTRES = np.linspace(-0.29, 0.29, 30)


def test_free_cells() -> None:
    free = free_mask(CENTRES, CENTRES)
    assert free.shape == (30, 30)
    # Cross dilated by the ball radius: |x| < 0.03 and |y| < 0.19 (and the transpose) is blocked;
    # centres on that boundary (the ball touching the wall) are free.
    i = {round(float(c), 2): k for k, c in enumerate(CENTRES)}
    assert not free[i[0.01], i[0.01]] and not free[i[-0.01], i[0.17]] and not free[i[0.17], i[-0.01]]
    assert free[i[0.03], i[0.11]] and free[i[0.01], i[0.19]]  # touching the wall
    assert free[i[0.01], i[0.21]]  # the passage between the top rooms
    assert free[i[-0.15], i[0.15]]
    # 900 cells minus the cross: 2 arms of 2 x 18 cells minus their 2 x 2 overlap.
    assert free.sum() == 900 - (2 * 2 * 18 - 4)
    # The four rooms are mirror images: the same number of free cells each.
    assert np.array_equal(free, free[::-1]) and np.array_equal(free, free[:, ::-1]) and np.array_equal(free, free.T)


def test_room_fractions() -> None:
    x, y = np.meshgrid(CENTRES, CENTRES, indexing="ij")
    every = np.stack([x.ravel(), y.ravel()], 1)
    fractions, counts = room_coverage(every)
    assert fractions == {room: 1.0 for room in ROOMS} and counts.sum() == 900
    top_left = every[(every[:, 0] < 0) & (every[:, 1] > 0)]
    fractions, _ = room_coverage(top_left[::2])
    assert 0.45 < fractions["top_left"] < 0.55
    assert fractions["top_right"] == fractions["bottom_left"] == fractions["bottom_right"] == 0.0
    with pytest.raises(TdflowError, match="coverage cell 0.07"):
        room_coverage(every, cell=0.07)


def test_dataset_coverage(maze_dir: Path, cheetah_dir: Path, tmp_path: Path) -> None:
    fractions, fig = dataset_coverage(maze_dir, tmp_path / "c.png", progress=False)
    assert fig is not None and fig.stat().st_size > 1000
    assert 0 < fractions["top_left"] < 1 and fractions["bottom_right"] == 0.0  # random actions barely move
    with pytest.raises(TdflowError, match="but domain 'maze' has"):
        dataset_coverage(cheetah_dir, None, progress=False)  # coverage is for maze datasets only
