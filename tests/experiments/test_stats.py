"""BCa bootstrap intervals (scipy), honest small samples, and the IQM against cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from tdflow.errors import TdflowError
from tdflow.experiments.stats import MIN_N, bootstrap_ci, describe_n, iqm, stratified_bootstrap_ci


def test_the_interval_is_scipys_bca() -> None:
    x = np.random.default_rng(3).exponential(size=12)  # skewed: BCa and percentile intervals differ
    ci = bootstrap_ci(x, reps=3000, seed=5)
    ref = scipy.stats.bootstrap((x,), np.mean, n_resamples=3000, method="BCa", rng=np.random.default_rng(5))
    assert ci.method == "BCa" and ci.has_interval and ci.n == 12
    assert (ci.lo, ci.hi) == pytest.approx((ref.confidence_interval.low, ref.confidence_interval.high), rel=1e-9)
    pct = scipy.stats.bootstrap((x,), np.mean, n_resamples=3000, method="percentile", rng=np.random.default_rng(5))
    assert abs(ci.lo - pct.confidence_interval.low) > 1e-4  # really BCa, not the percentile interval
    assert ci.point == pytest.approx(x.mean()) and ci.lo < ci.point < ci.hi


def test_fewer_than_three_scores_give_the_values_and_no_interval() -> None:
    assert MIN_N == 3
    one = bootstrap_ci([0.0414])
    assert one.n == 1 and one.method == "none" and not one.has_interval and np.isnan(one.lo)
    assert one.format() == "0.0414 (n = 1; no interval: fewer than 3 scores)"
    assert "[" not in one.format()  # never a zero-width "[0.0414, 0.0414]"
    two = bootstrap_ci([0.0414, 0.0520])
    assert two.format(3) == "0.0414, 0.052 (n = 2; mean 0.0467; no interval: fewer than 3 scores)"
    assert two.format(3, with_n=False) == "0.0414, 0.052 (mean 0.0467; no interval)"
    # stratified: a task with fewer than 3 seeds means no interval for the aggregate
    strat = stratified_bootstrap_ci([[1.0, 2.0, 3.0], [4.0, 5.0]])
    assert strat.method == "none" and strat.n == 5 and strat.strata == 2 and strat.point == pytest.approx(3.25)
    assert strat.format() == "3.25 (n = 5 in 2 tasks; no interval: a task has 2 < 3 scores)"


def test_equal_scores_say_so() -> None:
    ci = stratified_bootstrap_ci([[2.0, 2.0, 2.0], [4.0, 4.0, 4.0]])
    assert (ci.point, ci.lo, ci.hi, ci.method) == (3.0, 3.0, 3.0, "equal")
    assert ci.format() == "3 (n = 6 in 2 tasks, all equal)" and ci.format(with_n=False) == "3 (all equal)"
    # Task A's seeds are all 0, task B's all 10: resampling within tasks never mixes them, so the mean of task
    # means is always 5 (an unstratified bootstrap over the pooled 6 scores would vary).
    apart = stratified_bootstrap_ci([[0.0, 0.0, 0.0], [10.0, 10.0, 10.0]], reps=500)
    assert (apart.lo, apart.hi, apart.method) == (5.0, 5.0, "equal")
    # so is their pooled IQM (every replicate pools three 0s and three 10s): found from the replicates
    assert stratified_bootstrap_ci([[0.0, 0.0, 0.0], [10.0, 10.0, 10.0]], statistic="iqm").method == "equal"


def test_large_sample_interval_matches_the_normal_approximation() -> None:
    x = np.random.default_rng(0).normal(10.0, 2.0, size=400)
    ci = bootstrap_ci(x, reps=4000, seed=0)
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size)  # 0.196
    assert ci.point == pytest.approx(x.mean())
    assert (ci.hi - ci.lo) / 2 == pytest.approx(half, rel=0.1)
    assert ci.lo < x.mean() < ci.hi
    assert ci.format(with_n=True).endswith("(n = 400)")


def test_stratified_interval_resamples_within_tasks() -> None:
    g = np.random.default_rng(1)
    a, b = g.normal(0.0, 1.0, 8), g.normal(10.0, 0.1, 5)
    ci = stratified_bootstrap_ci([a, b], reps=2000, seed=2)
    def mean_of_means(x, y, axis=-1):  # noqa: ANN001, ANN202
        return (x.mean(axis=axis) + y.mean(axis=axis)) / 2

    ref = scipy.stats.bootstrap((a, b), mean_of_means, n_resamples=2000, method="BCa",
                                rng=np.random.default_rng(2))
    assert ci.method == "BCa" and ci.strata == 2 and ci.n == 13
    assert (ci.lo, ci.hi) == pytest.approx((ref.confidence_interval.low, ref.confidence_interval.high), rel=1e-9)
    # ragged strata: each task weighs the same in the mean of task means
    assert stratified_bootstrap_ci([[1.0], [3.0, 3.0, 3.0]]).point == 2.0


def test_iqm_known_values() -> None:
    assert iqm(np.arange(8.0)) == pytest.approx(3.5)  # middle 4 of 0..7
    assert iqm(np.array([0.0, 1.0, 2.0, 100.0])) == pytest.approx(1.5)  # the outlier is trimmed
    ci = stratified_bootstrap_ci([[0.0, 1.0, 0.5], [2.0, 100.0, 3.0]], statistic="iqm", reps=200)
    assert ci.point == pytest.approx(iqm(np.array([0.0, 1.0, 0.5, 2.0, 100.0, 3.0])))
    assert ci.has_interval


def test_missing_and_infinite_scores_and_bad_arguments() -> None:
    ci = bootstrap_ci([float("nan"), 1.0, 3.0, 2.0])  # a missing metric (e.g. a GAN's NLL) is dropped
    assert ci.n == 3 and ci.point == 2.0
    assert bootstrap_ci([float("nan")]).n == 0 and bootstrap_ci([float("nan")]).format() == "—"
    inf = bootstrap_ci([1.0, 2.0, float("inf")])
    assert inf.point == float("inf") and inf.method == "none" and "a score is infinite" in inf.format()
    with pytest.raises(TdflowError, match="statistic"):
        bootstrap_ci([1.0], statistic="median")
    with pytest.raises(TdflowError, match="alpha"):
        bootstrap_ci([1.0], alpha=1.5)


def test_describe_n() -> None:
    cis = [bootstrap_ci([1.0, 2.0, 3.0]), bootstrap_ci([1.0, 2.0]), None, bootstrap_ci([])]
    assert describe_n(cis) == "n = 2–3 seeds per cell"
    assert describe_n(cis[:1], "episodes") == "n = 3 episodes per cell"
    assert describe_n([None]) == ""


def test_ratio_of_means_ci() -> None:
    """mean(a) / mean(b) with a BCa interval over both samples: it holds the true ratio of two well-sampled
    normals and narrows with more values; constant samples give the exact ratio; no interval where the
    denominator's mean is not positive or a sample is too small."""
    from tdflow.experiments.stats import ratio_of_means_ci

    rng = np.random.default_rng(0)
    wide = ratio_of_means_ci(rng.normal(10, 2, 20), rng.normal(5, 2, 20))
    narrow = ratio_of_means_ci(rng.normal(10, 2, 2000), rng.normal(5, 2, 2000))
    assert wide.method == narrow.method == "BCa"
    assert narrow.lo < 2.0 < narrow.hi and narrow.hi - narrow.lo < 0.2 < wide.hi - wide.lo
    assert wide.lo < wide.point < wide.hi
    exact = ratio_of_means_ci([6.0, 6.0, 6.0], [2.0, 2.0, 2.0])
    assert (exact.point, exact.lo, exact.hi) == (3.0, 3.0, 3.0)
    assert ratio_of_means_ci([1.0, 2.0, 3.0], [0.0, 0.0, 0.0]).reason == "the denominator's mean is not positive"
    few = ratio_of_means_ci([1.0, 2.0], [1.0, 2.0])
    assert few.point == 1.0 and not few.has_interval
