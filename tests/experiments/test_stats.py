"""Bootstrap intervals and the IQM against cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from tdflow.errors import TdflowError
from tdflow.experiments.stats import bootstrap_ci, iqm, stratified_bootstrap_ci


def test_two_point_bootstrap_has_the_exact_percentile_interval() -> None:
    # Resampled means of {0, 1} are 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4, so the 2.5 % and
    # 97.5 % percentiles of the bootstrap distribution are exactly 0 and 1.
    ci = bootstrap_ci([0.0, 1.0], reps=4000, seed=1)
    assert (ci.point, ci.lo, ci.hi, ci.n) == (0.5, 0.0, 1.0, 2)
    # 80 % interval: P(mean = 0) = 1/4 > 10 %, so both 10 % quantiles sit at 0 / 1 as well, while a
    # 40 % interval (30 %/70 % quantiles) collapses onto the 1/2 atom.
    ci40 = bootstrap_ci([0.0, 1.0], reps=4000, alpha=0.6, seed=1)
    assert (ci40.lo, ci40.hi) == (0.5, 0.5)


def test_constant_scores_give_a_degenerate_interval() -> None:
    ci = stratified_bootstrap_ci([[2.0, 2.0, 2.0], [4.0, 4.0]])
    assert (ci.point, ci.lo, ci.hi) == (3.0, 3.0, 3.0)


def test_large_sample_interval_matches_the_normal_approximation() -> None:
    x = np.random.default_rng(0).normal(10.0, 2.0, size=400)
    ci = bootstrap_ci(x, reps=4000, seed=0)
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size)  # 0.196
    assert ci.point == pytest.approx(x.mean())
    assert (ci.hi - ci.lo) / 2 == pytest.approx(half, rel=0.1)
    assert ci.lo < x.mean() < ci.hi


def test_stratified_resampling_keeps_tasks_apart() -> None:
    # Task A's seeds are all 0, task B's all 10: resampling within tasks never mixes them, so the
    # mean of task means is always 5 (an unstratified bootstrap over the pooled 6 scores would vary).
    ci = stratified_bootstrap_ci([[0.0, 0.0, 0.0], [10.0, 10.0, 10.0]], reps=500)
    assert (ci.lo, ci.hi) == (5.0, 5.0)
    # Ragged strata: each task weighs the same in the mean of task means.
    assert stratified_bootstrap_ci([[1.0], [3.0, 3.0, 3.0]]).point == 2.0


def test_iqm_known_values() -> None:
    assert iqm(np.arange(8.0)) == pytest.approx(3.5)  # middle 4 of 0..7
    assert iqm(np.array([0.0, 1.0, 2.0, 100.0])) == pytest.approx(1.5)  # the outlier is trimmed
    ci = stratified_bootstrap_ci([[0.0, 1.0], [2.0, 100.0]], statistic="iqm", reps=200)
    assert ci.point == pytest.approx(1.5)


def test_missing_scores_and_bad_arguments() -> None:
    ci = bootstrap_ci([float("nan"), 1.0, 3.0])  # a missing metric (e.g. a GAN's NLL) is dropped
    assert ci.n == 2 and ci.point == 2.0
    assert bootstrap_ci([float("nan")]).n == 0 and bootstrap_ci([float("nan")]).format() == "—"
    with pytest.raises(TdflowError, match="statistic"):
        bootstrap_ci([1.0], statistic="median")
    with pytest.raises(TdflowError, match="alpha"):
        bootstrap_ci([1.0], alpha=1.5)
