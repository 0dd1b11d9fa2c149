"""Earth mover's distance between two empirical point clouds (exact OT with POT).

The paper (Appendix C.1) computes, per source state, the EMD between 2,048 Monte-Carlo samples and
2,048 GHM samples with POT and averages over the 64 source states. Its prose says "Wasserstein-1 with
the Euclidean distance" while its formula uses the squared Euclidean cost, so both costs are exposed
and both are reported by :func:`tdflow.eval.metrics.evaluate` (see ``docs/evaluation.md``).

Both point sets get uniform weights; the problem is solved exactly by the network simplex
(``ot.emd2``) in float64. The value returned is the optimal transport cost itself (for
``"sqeuclidean"`` that is W_2², not W_2).
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from typing import Any, Literal

import numpy as np
import ot
import torch

from tdflow.errors import TdflowError
from tdflow.progress import progress_bar

Cost = Literal["sqeuclidean", "euclidean"]
COSTS: tuple[str, ...] = ("sqeuclidean", "euclidean")

# The network simplex needs O(n·m) iterations on 2048×2048 problems; POT's default (1e5) stops early
# and returns a non-optimal plan with a warning, which would make the metric silently wrong.
NUM_ITER_MAX: int = 10_000_000


def _as_points(a: np.ndarray | torch.Tensor, name: str, ndim: int) -> np.ndarray:
    """Convert ``a`` to a finite float64 array with ``ndim`` dimensions, or raise TdflowError."""
    if isinstance(a, torch.Tensor):
        a = a.detach().cpu().numpy()
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != ndim:
        raise TdflowError(f"emd: {name} must have {ndim} dimensions, got shape {arr.shape}")
    if arr.shape[-2] == 0:
        raise TdflowError(f"emd: {name} has no points (shape {arr.shape})")
    if not np.isfinite(arr).all():
        raise TdflowError(f"emd: {name} contains NaN or inf")
    return arr


def cost_matrix(x: np.ndarray, y: np.ndarray, cost: Cost = "sqeuclidean") -> np.ndarray:
    """Pairwise ground cost ``C[i, j] = c(x_i, y_j)``.

    Args:
        x: ``(n, d)`` float64.
        y: ``(m, d)`` float64.
        cost: ``"sqeuclidean"`` (``||x − y||²``) or ``"euclidean"`` (``||x − y||``).

    Returns:
        ``(n, m)`` float64 cost matrix.
    """
    if cost not in COSTS:
        raise TdflowError(f"emd: unknown cost {cost!r}; choose from {', '.join(COSTS)}")
    # ||x||² + ||y||² − 2 x·y can go slightly negative by round-off; clip so sqrt is defined and
    # identical point sets give exactly 0 on the diagonal up to ~1e-16.
    sq = (x * x).sum(1)[:, None] + (y * y).sum(1)[None, :] - 2.0 * (x @ y.T)
    np.maximum(sq, 0.0, out=sq)
    return np.sqrt(sq) if cost == "euclidean" else sq


def emd(x: np.ndarray | torch.Tensor, y: np.ndarray | torch.Tensor, cost: Cost = "sqeuclidean") -> float:
    """Exact optimal-transport cost between uniform empirical measures on ``x`` and ``y``.

    Args:
        x: ``(n, d)`` points (numpy or torch).
        y: ``(m, d)`` points, same ``d``.
        cost: ground cost, ``"sqeuclidean"`` or ``"euclidean"``.

    Returns:
        ``min_P Σ_ij P_ij c(x_i, y_j)`` over couplings of ``unif(n)`` and ``unif(m)``, as a float.
    """
    xa = _as_points(x, "x", 2)
    ya = _as_points(y, "y", 2)
    if xa.shape[1] != ya.shape[1]:
        raise TdflowError(f"emd: x has dimension {xa.shape[1]} but y has {ya.shape[1]}")
    M = cost_matrix(xa, ya, cost)
    a = np.full(xa.shape[0], 1.0 / xa.shape[0])
    b = np.full(ya.shape[0], 1.0 / ya.shape[0])
    # log=True exposes the solver's exit status so a non-converged solve is an error, not a number.
    value, log = ot.emd2(a, b, M, numItermax=NUM_ITER_MAX, log=True)
    warning = log.get("warning")
    if warning:
        raise TdflowError(f"emd: the exact OT solver did not converge ({warning})")
    return float(value)


def _emd_pair(args: tuple[np.ndarray, np.ndarray, str]) -> float:
    return emd(args[0], args[1], args[2])  # type: ignore[arg-type]


def batched_emd(
    X: np.ndarray | torch.Tensor, Y: np.ndarray | torch.Tensor, cost: Cost = "sqeuclidean",
    num_workers: int = 1, progress: bool = False,
) -> np.ndarray:
    """:func:`emd` for each pair ``(X[b], Y[b])``.

    Args:
        X: ``(B, n, d)``.
        Y: ``(B, m, d)``.
        cost: ground cost.
        num_workers: processes to spread the ``B`` independent problems over (the network simplex
            is single-threaded and holds the GIL; one 2048×2048 problem takes ~1–2 s).
        progress: show a progress bar over the ``B`` problems.

    Returns:
        ``(B,)`` float64 array of transport costs.
    """
    Xa = _as_points(X, "X", 3)
    Ya = _as_points(Y, "Y", 3)
    if Xa.shape[0] != Ya.shape[0] or Xa.shape[2] != Ya.shape[2]:
        raise TdflowError(f"batched_emd: X has shape {Xa.shape} but Y has {Ya.shape} (need same B and d)")
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 1:
        raise TdflowError(f"batched_emd: num_workers must be a positive integer, got {num_workers!r}")
    jobs = [(Xa[b], Ya[b], cost) for b in range(Xa.shape[0])]
    bar: dict[str, Any] = dict(total=len(jobs), desc=f"emd ({cost})", disable=not progress, mininterval=1.0)
    if num_workers == 1 or len(jobs) == 1:
        return np.array([_emd_pair(j) for j in progress_bar(jobs, **bar)], dtype=np.float64)
    with ProcessPoolExecutor(max_workers=min(num_workers, len(jobs))) as pool:
        return np.array(list(progress_bar(pool.map(_emd_pair, jobs), **bar)), dtype=np.float64)
