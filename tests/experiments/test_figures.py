"""The samples figure on tiny synthetic rows: a maze's walls (one patch per wall geom of the env), axis labels,
a legend and the samples per panel; a domain without walls draws none and keeps its labels and legend."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tdflow.envs import walls
from tdflow.experiments.figures import WALL_GID, build_samples_figure, samples_figure


def _rows(tmp_path: Path, task: str, domain: str, dim: int, n: int = 40) -> list[dict[str, Any]]:
    rng = np.random.default_rng(0)
    rows = []
    for seed, method in enumerate(("td2-cfm", "td-cfm")):
        f = tmp_path / f"{method}.npz"
        np.savez(f, model=rng.normal(0, 0.05, (2, n, dim)), truth=rng.normal(0, 0.05, (2, n, dim)),
                 start=rng.normal(0, 0.05, (2, dim)))
        rows.append({"task": task, "domain": domain, "method": method, "seed": seed, "variant": "g0.99",
                     "gamma": 0.99, "metrics": {"emd_euclidean": 0.01}, "samples_file": str(f)})
    return rows


@pytest.fixture(autouse=True)
def _close_figures() -> Any:
    import matplotlib.pyplot as plt

    yield
    plt.close("all")


def _walls_on(ax: Any) -> list[Any]:
    return [p for p in ax.patches if p.get_gid() == WALL_GID]


def _legend_labels(fig: Any) -> list[str]:
    assert len(fig.legends) == 1
    return [t.get_text() for t in fig.legends[0].get_texts()]


def test_maze_figure_draws_the_walls_labels_and_legend(tmp_path: Path) -> None:
    boxes = walls("maze")
    assert boxes is not None and boxes.shape == (6, 4)  # 4 outer walls and the 2 arms of the cross
    # the same walls as the coverage module's figure, written from worlds.md §3.1
    from tdflow.data.coverage import ARM, HALF, THICK

    assert {tuple(b) for b in boxes} == {(-HALF, -HALF, -HALF, HALF), (HALF, HALF, -HALF, HALF),
                                         (-HALF, HALF, -HALF, -HALF), (-HALF, HALF, HALF, HALF),
                                         (-ARM, ARM, -THICK, THICK), (-THICK, THICK, -ARM, ARM)}
    fig = build_samples_figure(_rows(tmp_path, "maze-loop", "maze", 4))
    axes = fig.axes
    assert len(axes) == 3  # the ground truth alone, then one panel per method
    for ax in axes:
        drawn = _walls_on(ax)
        assert len(drawn) == len(boxes)
        got = sorted((p.get_x(), p.get_x() + p.get_width(), p.get_y(), p.get_y() + p.get_height()) for p in drawn)
        np.testing.assert_allclose(got, sorted(map(tuple, boxes)))
        assert ax.get_xlabel() == "x position (m)"
        assert ax.get_xlim()[0] < boxes[:, 0].min() and ax.get_xlim()[1] > boxes[:, 1].max()
    assert axes[0].get_ylabel() == "y position (m)"
    assert _legend_labels(fig) == ["model samples", "ground-truth samples", "start state s0", "walls"]
    assert "n = 40 samples per panel" in fig._suptitle.get_text()
    out = samples_figure(_rows(tmp_path, "maze-loop", "maze", 4), tmp_path / "fig" / "samples.png")
    assert out is not None and out.stat().st_size > 1000


def test_figure_without_walls_keeps_labels_and_legend(tmp_path: Path) -> None:
    assert walls("walker") is None
    fig = build_samples_figure(_rows(tmp_path, "walker-run", "walker", 24, n=30))
    assert all(not _walls_on(ax) for ax in fig.axes)
    assert fig.axes[0].get_xlabel() == "state[0]" and fig.axes[0].get_ylabel() == "state[1]"
    assert _legend_labels(fig) == ["model samples", "ground-truth samples", "start state s0"]
    assert "n = 30 samples per panel" in fig._suptitle.get_text()


def test_no_stored_samples_no_figure(tmp_path: Path) -> None:
    assert build_samples_figure([{"task": "maze-loop", "samples_file": None}]) is None
    assert samples_figure([], tmp_path / "samples.png") is None


def test_ogbench_maze_figure_draws_its_wall_blocks(tmp_path: Path) -> None:
    pytest.importorskip("ogbench")
    from tdflow.envs.ogbench import maze_info

    domain = "ogbench-pointmaze-medium"
    info = maze_info(domain)
    boxes = walls(domain)
    assert boxes is not None and len(boxes) == int(info.maze_map.sum())
    # each block is a unit square on a wall cell's centre, and no block covers a free cell's centre
    np.testing.assert_allclose(boxes[:, 1] - boxes[:, 0], info.unit)
    free = info.centre(info.free_cells())
    inside = ((free[:, None, 0] > boxes[None, :, 0]) & (free[:, None, 0] < boxes[None, :, 1])
              & (free[:, None, 1] > boxes[None, :, 2]) & (free[:, None, 1] < boxes[None, :, 3]))
    assert not inside.any()
    fig = build_samples_figure(_rows(tmp_path, f"{domain}-task1", domain, 2))
    assert all(len(_walls_on(ax)) == len(boxes) for ax in fig.axes)
    assert fig.axes[0].get_xlabel() == "x position" and "walls" in _legend_labels(fig)
