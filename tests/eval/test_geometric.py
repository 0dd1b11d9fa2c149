"""The geometric resampler against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from tdflow.errors import TdflowError
from tdflow.eval.geometric import (
    resample_trajectories,
    sample_offsets,
    successor_measure_tabular,
    truncated_geometric_pmf,
)

# Chi-square tests at this level: a correct implementation fails with probability 1e-4 per test
# (and the seeds are fixed, so the outcome is deterministic); a wrong one is rejected (see power test).
ALPHA = 1e-4


def _chi2_pvalue(counts: np.ndarray, probs: np.ndarray) -> float:
    """Pearson goodness-of-fit p-value, pooling cells with expected count < 5 into one cell."""
    n = counts.sum()
    expected = probs * n
    small = expected < 5
    if small.any():
        counts = np.append(counts[~small], counts[small].sum())
        expected = np.append(expected[~small], expected[small].sum())
    keep = expected > 0
    return float(stats.chisquare(counts[keep], expected[keep]).pvalue)


def _random_chain(n: int, rng: np.random.Generator) -> np.ndarray:
    P = rng.random((n, n)) ** 3  # skewed rows so that states have clearly different masses
    return P / P.sum(1, keepdims=True)


def _simulate(P: np.ndarray, s0: int, num: int, horizon: int, rng: np.random.Generator) -> np.ndarray:
    """``num`` independent chains from ``s0``; returns states ``(num, horizon+1)``."""
    cdf = np.cumsum(P, axis=1)
    cdf[:, -1] = 1.0
    traj = np.empty((num, horizon + 1), dtype=np.int64)
    traj[:, 0] = s0
    for k in range(horizon):
        u = rng.random(num)[:, None]
        traj[:, k + 1] = (u > cdf[traj[:, k]]).sum(1)
    return traj


def test_pmf_sums_to_one_and_matches_geometric() -> None:
    w = truncated_geometric_pmf(0.99, 1000)
    assert w.sum() == pytest.approx(1.0, abs=1e-12)
    assert w[0] == pytest.approx(0.01 / (1 - 0.99**1000))
    assert w[1] / w[0] == pytest.approx(0.99)


@pytest.mark.parametrize(("gamma", "horizon"), [(0.9, 30), (0.99, 1000), (0.5, 3)])
def test_offsets_follow_truncated_geometric(gamma: float, horizon: int) -> None:
    t = sample_offsets(gamma, horizon, 200_000, np.random.default_rng(0))
    assert t.min() >= 1 and t.max() <= horizon
    counts = np.bincount(t, minlength=horizon + 1)[1:]
    assert _chi2_pvalue(counts, truncated_geometric_pmf(gamma, horizon)) > ALPHA


def test_resampled_chain_matches_closed_form() -> None:
    """Empirical visitation of resampled chain states vs (1−γ)(I−γP)^{-1}P (t starts at 1)."""
    rng = np.random.default_rng(1)
    n, gamma, horizon, s0 = 6, 0.9, 200, 2  # γ^H = 7e-10: truncation is negligible here
    P = _random_chain(n, rng)
    traj = _simulate(P, s0, 40_000, horizon, rng)
    # One sample per independent chain, so the samples are i.i.d. from m(·|s0).
    samples, offsets = resample_trajectories(traj[:, :, None].astype(np.float64), gamma, 1, rng)
    assert offsets.min() >= 1
    counts = np.bincount(samples[:, 0, 0].astype(np.int64), minlength=n)
    m = successor_measure_tabular(P, gamma)[s0]
    assert m.sum() == pytest.approx(1.0)
    assert _chi2_pvalue(counts, m) > ALPHA
    # Power check: the same test rejects the off-by-one law that starts at S_0 (t ≥ 0).
    wrong = (1 - gamma) * np.eye(n)[s0] + gamma * successor_measure_tabular(P, gamma)[s0]
    assert np.abs(wrong - m).max() > 0.02
    assert _chi2_pvalue(counts, wrong) < ALPHA


def test_short_horizon_matches_truncated_closed_form() -> None:
    rng = np.random.default_rng(2)
    n, gamma, horizon, s0 = 5, 0.95, 8, 0  # γ^H = 0.66: truncation matters and must be renormalised
    P = _random_chain(n, rng)
    traj = _simulate(P, s0, 40_000, horizon, rng)
    samples, _ = resample_trajectories(traj[:, :, None].astype(np.float64), gamma, 1, rng)
    counts = np.bincount(samples[:, 0, 0].astype(np.int64), minlength=n)
    m_trunc = successor_measure_tabular(P, gamma, horizon=horizon)[s0]
    assert m_trunc.sum() == pytest.approx(1.0)
    assert _chi2_pvalue(counts, m_trunc) > ALPHA


def test_resample_shapes_and_values() -> None:
    traj = np.arange(2 * 11 * 3, dtype=np.float32).reshape(2, 11, 3)
    samples, offsets = resample_trajectories(traj, 0.8, 50, np.random.default_rng(0))
    assert samples.shape == (2, 50, 3) and offsets.shape == (2, 50)
    np.testing.assert_array_equal(samples[1, 7], traj[1, offsets[1, 7]])


def test_bad_inputs() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(TdflowError, match="gamma"):
        sample_offsets(1.0, 10, 5, rng)
    with pytest.raises(TdflowError, match="horizon"):
        sample_offsets(0.9, 0, 5, rng)
    with pytest.raises(TdflowError, match="num_samples"):
        resample_trajectories(np.zeros((1, 3, 2)), 0.9, 0, rng)
    with pytest.raises(TdflowError, match="trajectories"):
        resample_trajectories(np.zeros((3, 2)), 0.9, 4, rng)
