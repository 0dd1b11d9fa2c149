"""State coverage of a maze dataset (``tdflow coverage DIR [--out fig.png]``).

The maze is the 0.6 x 0.6 box ``[-0.3, 0.3]^2`` with a "+" cross of inner walls (arm half-length
0.18, thickness 0.04) that splits it into four rooms joined by 0.10-wide passages at the arm ends
(worlds.md §3.1). Coverage is measured on a grid of ``cell`` = 0.02 m cells: a cell is *free* if its
centre is reachable by the ball centre (``|x|, |y| <= 0.29`` minus the cross dilated by the ball
radius 0.01), and *visited* if some stored state lies in it. Each room's fraction is visited free cells
over free cells of that quadrant (cells are assigned to rooms by the sign of their centre, so the
passage cells are split between the two rooms they join).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tdflow.cliargs import out_file, positive_float
from tdflow.data.dataset import load
from tdflow.errors import TdflowError

HALF = 0.3  # outer box half-size
LIMIT = 0.29  # joint range of the ball centre
ARM, THICK, RADIUS = 0.18, 0.02, 0.01  # cross arm half-length, wall half-thickness, ball radius
ROOMS: dict[str, tuple[int, int]] = {  # name -> (sign of x, sign of y)
    "top_left": (-1, 1), "top_right": (1, 1), "bottom_left": (-1, -1), "bottom_right": (1, -1),
}


def free_mask(centres_x: np.ndarray, centres_y: np.ndarray) -> np.ndarray:
    """Boolean ``(nx, ny)``: cell centre reachable by the ball centre.

    A centre exactly on the dilated wall's boundary (ball touching the wall) counts as free. Centres
    are rounded to 1e-9 m first, so that ``linspace`` round-off cannot make the mask asymmetric.
    """
    x, y = np.meshgrid(np.round(centres_x, 9), np.round(centres_y, 9), indexing="ij")
    inside = (np.abs(x) <= LIMIT) & (np.abs(y) <= LIMIT)
    d, arm = THICK + RADIUS, ARM + RADIUS
    wall = ((np.abs(x) < d) & (np.abs(y) < arm)) | ((np.abs(y) < d) & (np.abs(x) < arm))
    return inside & ~wall


def room_coverage(positions: np.ndarray, cell: float = 0.02) -> tuple[dict[str, float], np.ndarray]:
    """Per-room visited fractions and the visit histogram.

    Args:
        positions: ball positions ``(N, 2)``.
        cell: grid cell size in metres (``0.6 / cell`` must be an integer).

    Returns:
        ``({room: fraction}, counts (nx, ny))``.
    """
    n = int(round(2 * HALF / cell))
    if n < 2 or abs(n * cell - 2 * HALF) > 1e-9:
        raise TdflowError(f"coverage cell {cell} must divide the 0.6 m box into a whole number of cells")
    edges = np.linspace(-HALF, HALF, n + 1)
    counts, _, _ = np.histogram2d(positions[:, 0], positions[:, 1], bins=[edges, edges])
    centres = (edges[:-1] + edges[1:]) / 2
    free = free_mask(centres, centres)
    x, y = np.meshgrid(centres, centres, indexing="ij")
    out = {}
    for room, (sx, sy) in ROOMS.items():
        in_room = free & (np.sign(x) == sx) & (np.sign(y) == sy)
        out[room] = float((counts[in_room] > 0).sum() / in_room.sum())
    return out, counts


def plot_coverage(counts: np.ndarray, fractions: dict[str, float], path: str | Path, title: str) -> Path:
    """Write the visit histogram (log colour scale) with the walls drawn, to ``path`` (PNG)."""
    # start-up cost: matplotlib, only for the figure
    import matplotlib

    matplotlib.use("Agg")
    # start-up cost: matplotlib, only for the figure
    import matplotlib.pyplot as plt

    # start-up cost: matplotlib, only for the figure
    from matplotlib.colors import LogNorm

    # start-up cost: matplotlib, only for the figure
    from matplotlib.patches import Rectangle

    fig, ax = plt.subplots(figsize=(5.6, 5))
    masked = np.ma.masked_where(counts.T == 0, counts.T)
    im = ax.imshow(masked, origin="lower", extent=(-HALF, HALF, -HALF, HALF), cmap="viridis",
                   norm=LogNorm(vmin=1, vmax=max(2.0, float(counts.max()))), interpolation="nearest")
    for (x0, y0, w, h) in ((-THICK, -ARM, 2 * THICK, 2 * ARM), (-ARM, -THICK, 2 * ARM, 2 * THICK)):
        ax.add_patch(Rectangle((x0, y0), w, h, color="0.35"))
    ax.add_patch(Rectangle((-HALF, -HALF), 2 * HALF, 2 * HALF, fill=False, lw=2, color="0.35"))
    for room, (sx, sy) in ROOMS.items():
        ax.text(sx * 0.15, sy * 0.27, f"{fractions[room]:.0%}", ha="center", va="center", fontsize=9,
                color="crimson", bbox={"facecolor": "white", "alpha": 0.75, "edgecolor": "none", "pad": 1})
    ax.set(xlim=(-HALF, HALF), ylim=(-HALF, HALF), xlabel="x (m)", ylabel="y (m)")
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal")
    fig.colorbar(im, ax=ax, label="visits per 0.02 m cell", shrink=0.8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def dataset_coverage(path: str | Path, out: str | Path | None = None, cell: float = 0.02,
                     progress: bool = True) -> tuple[dict[str, float], Path | None]:
    """Coverage of a maze dataset folder: per-room fractions, and the figure written to ``out``."""
    ds = load(path, domain="maze", progress=progress)
    # s' of every transition plus the reset states: every state the dataset holds.
    first = ds.obs[np.asarray(ds.step) == 1, :2]
    positions = np.concatenate([np.asarray(ds.next_obs[:, :2]), first])
    fractions, counts = room_coverage(positions, cell)
    fig = None
    if out is not None:
        title = f"{Path(path).name}: {len(ds):,} transitions, {ds.num_episodes} episodes"
        fig = plot_coverage(counts, fractions, out, title)
    return fractions, fig


def format_fractions(fractions: dict[str, float]) -> str:
    """``top_left 0.93  top_right 0.41 ...`` on one line."""
    return "  ".join(f"{room} {frac:.3f}" for room, frac in fractions.items())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("dir", help="maze dataset folder (the buffer/ folder or its parent)")
    parser.add_argument("--out", type=out_file, default=None, help="figure path (PNG); default DIR/coverage.png")
    parser.add_argument("--cell", type=positive_float, default=0.02, help="grid cell size in metres (default 0.02)")


def run(args: argparse.Namespace) -> int:
    out = args.out if args.out is not None else Path(args.dir) / "coverage.png"
    fractions, fig = dataset_coverage(args.dir, out, args.cell)
    print(f"visited fraction of {args.cell:g} m cells per room: {format_fractions(fractions)}")
    print(f"figure: {fig}")
    return 0
