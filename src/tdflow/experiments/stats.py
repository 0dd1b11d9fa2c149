"""Confidence intervals over seeds: percentile bootstrap, stratified bootstrap and the IQM.

This follows what ``rliable`` (Agarwal et al. 2021) does, reimplemented with numpy (rliable is not
installed): scores are grouped by task (the strata); each bootstrap replicate resamples the runs
(seeds) *within every task* with replacement, recomputes the aggregate (mean of per-task means, or
the interquartile mean of all scores), and the interval is the percentile interval of the
replicates. The point estimate is the aggregate of the original scores.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tdflow.errors import TdflowError

STATISTICS = ("mean", "iqm")


@dataclass(frozen=True)
class CI:
    """A point estimate with a ``1 - alpha`` bootstrap interval over ``n`` scores."""

    point: float
    lo: float
    hi: float
    n: int

    def format(self, digits: int = 3) -> str:
        """``mean [lo, hi]`` with ``digits`` significant digits (``—`` when there are no scores)."""
        if self.n == 0:
            return "—"
        f = _fmt(digits)
        return f"{f(self.point)} [{f(self.lo)}, {f(self.hi)}]"


def _fmt(digits: int):  # noqa: ANN202 - a tiny formatter factory
    def f(x: float) -> str:
        if not np.isfinite(x):
            return str(x)
        return f"{x:.{digits}g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"
    return f


def iqm(x: np.ndarray, axis: int = -1) -> np.ndarray | float:
    """Interquartile mean: the mean of the middle 50 % of the scores (25 % trimmed from each end).

    For ``n`` scores, as ``scipy.stats.trim_mean(x, 0.25)``: ``floor(0.25 n)`` scores are cut from
    each end after sorting (rliable's definition).
    """
    x = np.sort(np.asarray(x, dtype=np.float64), axis=axis)
    n = x.shape[axis]
    k = int(np.floor(0.25 * n))
    kept = np.take(x, np.arange(k, n - k), axis=axis)
    return kept.mean(axis=axis)


def _aggregate(groups: Sequence[np.ndarray], statistic: str) -> np.ndarray | float:
    """Aggregate over the last axis of each group: ``(..., n_g)`` arrays -> ``(...)``."""
    if statistic == "mean":  # mean of per-task means (each task weighs the same)
        return np.mean([g.mean(axis=-1) for g in groups], axis=0)
    return iqm(np.concatenate(groups, axis=-1), axis=-1)


def stratified_bootstrap_ci(groups: Sequence[Sequence[float] | np.ndarray], statistic: str = "mean",
                            reps: int = 2000, alpha: float = 0.05, seed: int = 0) -> CI:
    """Stratified percentile bootstrap CI of an aggregate over tasks (rliable's interval).

    Args:
        groups: one sequence of per-seed scores per task (ragged allowed); non-finite NaN scores are
            dropped (a missing metric), ``inf`` is kept (an infinite NLL is a real outcome).
        statistic: ``"mean"`` (mean of per-task means) or ``"iqm"`` (interquartile mean of all scores).
        reps: bootstrap replicates. alpha: 0.05 for a 95 % interval. seed: the resampling RNG.
    """
    if statistic not in STATISTICS:
        raise TdflowError(f"unknown statistic {statistic!r}; choose from {', '.join(STATISTICS)}")
    if reps < 1 or not 0.0 < alpha < 1.0:
        raise TdflowError(f"need reps >= 1 and 0 < alpha < 1, got reps={reps}, alpha={alpha}")
    arrs = [a[~np.isnan(a)] for a in (np.asarray(g, dtype=np.float64).ravel() for g in groups)]
    arrs = [a for a in arrs if a.size]
    n = int(sum(a.size for a in arrs))
    if n == 0:
        return CI(float("nan"), float("nan"), float("nan"), 0)
    rng = np.random.default_rng(seed)
    point = float(_aggregate(arrs, statistic))
    boot = _aggregate([a[rng.integers(0, a.size, size=(reps, a.size))] for a in arrs], statistic)
    with np.errstate(invalid="ignore"):
        lo, hi = np.percentile(boot, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return CI(point, float(lo), float(hi), n)


def bootstrap_ci(scores: Sequence[float] | np.ndarray, statistic: str = "mean", reps: int = 2000,
                 alpha: float = 0.05, seed: int = 0) -> CI:
    """Percentile bootstrap CI over the seeds of one task (a stratified bootstrap with one stratum)."""
    return stratified_bootstrap_ci([scores], statistic, reps, alpha, seed)
