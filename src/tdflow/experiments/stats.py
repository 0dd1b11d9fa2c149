"""Confidence intervals over seeds: BCa bootstrap (``scipy.stats.bootstrap``), stratified over tasks, and the IQM.

Intervals are bias-corrected and accelerated (BCa) bootstrap intervals computed by ``scipy.stats.bootstrap``.
Across tasks the bootstrap is stratified as in ``rliable`` (Agarwal et al. 2021): each task is one sample of
``scipy.stats.bootstrap``, so every replicate resamples the runs (seeds) *within each task* with replacement,
and the statistic is the mean of the per-task means (each task weighs the same) or the interquartile mean of
all scores. The point estimate is the statistic of the original scores.

Honest small samples: with fewer than :data:`MIN_N` scores (in any task, for the stratified interval) no
interval is given; :meth:`CI.format` then prints the values (or the point and ``n``) and says that there is
no interval, never a zero-width ``[x, x]``. Scores that are all equal give the point and say so. Every
:class:`CI` carries its ``n``; tables state it (:func:`describe_n`).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tdflow.errors import TdflowError

STATISTICS = ("mean", "iqm")
MIN_N = 3
"""Fewest scores (per task, for a stratified interval) for which an interval is computed."""
METHODS = ("BCa", "percentile", "equal", "none")


@dataclass(frozen=True)
class CI:
    """A point estimate and, when there are enough scores, a ``1 - alpha`` bootstrap interval.

    Attributes:
        point: the statistic of the scores (NaN when there are none).
        lo, hi: the interval's ends; NaN when there is no interval (``method == "none"``).
        n: scores used (NaN scores are dropped). strata: tasks (1 for one task's seeds).
        method: ``"BCa"``; ``"percentile"`` where BCa cannot be computed (a degenerate jackknife);
            ``"equal"`` (all scores, or all replicates, are one value: ``lo == hi == point``); ``"none"``
            (fewer than :data:`MIN_N` scores in a task, or a non-finite score).
        values: the scores themselves when ``method == "none"`` and there is one task (for printing).
        reason: why there is no interval (``method == "none"``).
    """

    point: float
    lo: float
    hi: float
    n: int
    strata: int = 1
    method: str = "BCa"
    values: tuple[float, ...] = ()
    reason: str = ""

    @property
    def has_interval(self) -> bool:
        return self.method in ("BCa", "percentile")

    def format(self, digits: int = 3, with_n: bool | None = None) -> str:
        """``point [lo, hi]`` with ``digits`` significant digits; ``—`` when there are no scores.

        Without an interval: the values (one task, up to 2) or the point, and ``no interval``; all scores equal:
        the point and ``all equal``. ``with_n``: None (default) names ``n`` only where there is no interval,
        True always, False never (for a table that states ``n`` and the rule itself; the reason for a missing
        interval is then left out too).
        """
        if self.n == 0:
            return "—"
        f = _fmt(digits)
        n_text = f"n = {self.n}" + (f" in {self.strata} tasks" if self.strata > 1 else "")
        if self.method == "none":
            shown = ", ".join(f(v) for v in self.values) if self.values else f(self.point)
            # a table that states n (with_n=False) states the rule too: the cell stays short
            note = "no interval" + (f": {self.reason}" if self.reason and with_n is not False else "")
            if self.values and len(self.values) > 1:
                note = f"mean {f(self.point)}; {note}"
            return f"{shown} ({n_text + '; ' if with_n is not False else ''}{note})"
        if self.method == "equal":
            return f"{f(self.point)} ({n_text + ', ' if with_n is not False else ''}all equal)"
        text = f"{f(self.point)} [{f(self.lo)}, {f(self.hi)}]"
        return f"{text} ({n_text})" if with_n else text


def _fmt(digits: int):  # noqa: ANN202 - a tiny formatter factory
    def f(x: float) -> str:
        if not np.isfinite(x):
            return str(x)
        return f"{x:.{digits}g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.2e}"
    return f


def describe_n(cis: Iterable[CI | None], unit: str = "seeds") -> str:
    """``"n = 3 seeds per cell"`` (or ``"n = 1–3 ..."``) for a table's caption; ``""`` if it has no scores."""
    ns = sorted({c.n for c in cis if c is not None and c.n > 0})
    if not ns:
        return ""
    span = str(ns[0]) if len(ns) == 1 else f"{ns[0]}–{ns[-1]}"
    if span == "1" and unit.endswith("s"):
        unit = unit[:-1]  # "1 seed", "1 episode"
    return f"n = {span} {unit} per cell"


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


def _statistic(statistic: str) -> Any:
    """The aggregate over the last axis of each sample, as ``scipy.stats.bootstrap`` calls it."""
    if statistic == "mean":  # mean of per-task means (each task weighs the same)
        def mean_of_means(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
            return np.mean([s.mean(axis=axis) for s in samples], axis=0)
        return mean_of_means

    def pooled_iqm(*samples: np.ndarray, axis: int = -1) -> np.ndarray | float:
        return iqm(np.concatenate(samples, axis=axis), axis=axis)
    return pooled_iqm


def stratified_bootstrap_ci(groups: Sequence[Sequence[float] | np.ndarray], statistic: str = "mean",
                            reps: int = 2000, alpha: float = 0.05, seed: int = 0) -> CI:
    """Stratified BCa bootstrap interval of an aggregate over tasks (rliable's resampling, scipy's BCa).

    Args:
        groups: one sequence of per-seed scores per task (ragged allowed); NaN scores are dropped (a missing
            metric), ``inf`` is kept (an infinite NLL is a real outcome; the result then has no interval).
        statistic: ``"mean"`` (mean of per-task means) or ``"iqm"`` (interquartile mean of all scores).
        reps: bootstrap replicates. alpha: 0.05 for a 95 % interval. seed: the resampling RNG.

    Returns:
        A :class:`CI`; without an interval (``method == "none"``) when a task has fewer than :data:`MIN_N`
        scores or a score is infinite.
    """
    if statistic not in STATISTICS:
        raise TdflowError(f"unknown statistic {statistic!r}; choose from {', '.join(STATISTICS)}")
    if isinstance(reps, bool) or not isinstance(reps, (int, np.integer)) or reps < 1 or not 0.0 < alpha < 1.0:
        raise TdflowError(f"need reps >= 1 and 0 < alpha < 1, got reps={reps}, alpha={alpha}")
    arrs = [a[~np.isnan(a)] for a in (np.asarray(g, dtype=np.float64).ravel() for g in groups)]
    arrs = [a for a in arrs if a.size]
    n = int(sum(a.size for a in arrs))
    if n == 0:
        return CI(float("nan"), float("nan"), float("nan"), 0, 0, "none", reason="no scores")
    fn = _statistic(statistic)
    with np.errstate(invalid="ignore"):
        point = float(fn(*arrs))
    k = len(arrs)
    values = tuple(float(v) for v in arrs[0]) if k == 1 else ()
    nan = float("nan")
    if not all(np.isfinite(a).all() for a in arrs):
        return CI(point, nan, nan, n, k, "none", values, "a score is infinite")
    smallest = min(a.size for a in arrs)
    if smallest < MIN_N:
        reason = f"fewer than {MIN_N} scores" if k == 1 else f"a task has {smallest} < {MIN_N} scores"
        return CI(point, nan, nan, n, k, "none", values, reason)
    if all(np.all(a == a[0]) for a in arrs) and (statistic == "mean" or all(a[0] == arrs[0][0] for a in arrs)):
        return CI(point, point, point, n, k, "equal")
    return _bootstrap(arrs, fn, point, reps, alpha, seed)


def _bootstrap(arrs: list[np.ndarray], fn: Any, point: float, reps: int, alpha: float, seed: int) -> CI:
    """scipy's BCa interval of ``fn`` over the samples ``arrs`` (each resampled on its own); the percentile
    interval where BCa's jackknife is degenerate."""
    n, k = int(sum(a.size for a in arrs)), len(arrs)
    from scipy import stats  # start-up cost: scipy.stats only where an interval is computed

    with warnings.catch_warnings():
        # scipy warns (and returns NaN) where BCa's jackknife is degenerate; that case is handled below
        warnings.simplefilter("ignore")
        res = stats.bootstrap(tuple(arrs), fn, n_resamples=int(reps), confidence_level=1.0 - alpha,
                              method="BCa", rng=np.random.default_rng(seed), vectorized=True, axis=-1)
    lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if np.isfinite(lo) and np.isfinite(hi):
        return CI(point, lo, hi, n, k, "BCa")
    dist = np.asarray(res.bootstrap_distribution, np.float64)
    if np.ptp(dist) == 0:  # every replicate gives one value (e.g. tasks constant within themselves)
        return CI(point, float(dist[0]), float(dist[0]), n, k, "equal")
    plo, phi = np.percentile(dist, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return CI(point, float(plo), float(phi), n, k, "percentile")


def ratio_of_means_ci(numerator: Sequence[float] | np.ndarray, denominator: Sequence[float] | np.ndarray,
                      reps: int = 2000, alpha: float = 0.05, seed: int = 0) -> CI:
    """BCa interval of ``mean(numerator) / mean(denominator)``, the two samples resampled independently (e.g. a
    policy's and a random policy's episode returns on the same starts: "TD3 = 3.2x random").

    Returns:
        A :class:`CI` (``n`` counts both samples, ``k`` = 2); without an interval when a sample has fewer than
        :data:`MIN_N` values or the denominator's mean is not positive.
    """
    a = np.asarray(numerator, np.float64).ravel()
    b = np.asarray(denominator, np.float64).ravel()
    nan, n = float("nan"), int(a.size + b.size)
    if not (a.size and b.size and np.isfinite(a).all() and np.isfinite(b).all()):
        return CI(nan, nan, nan, n, 2, "none", reason="an empty or non-finite sample")
    point = float(a.mean() / b.mean()) if b.mean() > 0 else nan
    if not b.mean() > 0:
        return CI(point, nan, nan, n, 2, "none", reason="the denominator's mean is not positive")
    if min(a.size, b.size) < MIN_N:
        return CI(point, nan, nan, n, 2, "none", reason=f"fewer than {MIN_N} values")

    def ratio(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.asarray(x.mean(axis=axis) / y.mean(axis=axis))
    return _bootstrap([a, b], ratio, point, reps, alpha, seed)


def bootstrap_ci(scores: Sequence[float] | np.ndarray, statistic: str = "mean", reps: int = 2000,
                 alpha: float = 0.05, seed: int = 0) -> CI:
    """BCa bootstrap interval over the seeds of one task (a stratified bootstrap with one stratum)."""
    return stratified_bootstrap_ci([scores], statistic, reps, alpha, seed)
