"""Geometric-horizon resampling of rollouts: Monte-Carlo samples of the successor measure.

Eq. (1) of the paper: ``m^π(·|s,a) = (1−γ) Σ_{k≥0} γ^k Pr(S_{k+1} ∈ ·)``, i.e. ``X = S_t`` with
``t ~ Geometric(1−γ)`` on ``{1, 2, ...}``, ``P(t = k) = (1−γ) γ^{k−1}``. The successor measure starts
at the *next* state ``S_1``; the current state ``S_0`` is never a sample.

A rollout has finitely many steps ``H``. We sample ``t`` from the geometric law **truncated to
{1, ..., H} and renormalised**, ``P(t = k) = (1−γ) γ^{k−1} / (1 − γ^H)``. The discarded mass is
``γ^H`` (4.3e-5 for γ = 0.99, H = 1000), so the truncated law is within total variation ``γ^H`` of
the exact one; clipping to ``H`` instead would put all of that mass on the last state, and
rejection-resampling is the same law as renormalising. See ``docs/evaluation.md``.
"""

from __future__ import annotations

import numpy as np

from tdflow.errors import TdflowError, check_gamma


def _check_positive_int(value: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise TdflowError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def truncated_geometric_pmf(gamma: float, horizon: int) -> np.ndarray:
    """Probabilities ``P(t = k)`` for ``k = 1..horizon`` of the truncated geometric law.

    Returns:
        ``(horizon,)`` float64, entry ``k−1`` is ``(1−γ) γ^{k−1} / (1 − γ^H)``; sums to 1.
    """
    gamma = check_gamma(gamma)
    horizon = _check_positive_int(horizon, "horizon")
    k = np.arange(horizon, dtype=np.float64)
    # -expm1(H log γ) = 1 − γ^H without cancellation when γ^H is close to 1 (short horizons).
    return (1.0 - gamma) * np.exp(k * np.log(gamma)) / -np.expm1(horizon * np.log(gamma))


def sample_offsets(
    gamma: float, horizon: int, size: int | tuple[int, ...], rng: np.random.Generator
) -> np.ndarray:
    """Draw stopping times ``t ∈ {1, ..., horizon}`` from the truncated geometric law.

    Inverse CDF: ``F(k) = (1 − γ^k) / (1 − γ^H)``, so ``t = ceil(log(1 − u (1 − γ^H)) / log γ)`` for
    ``u ~ U(0, 1)``.

    Args:
        gamma: discount in (0, 1).
        horizon: ``H``, the number of steps in the rollout.
        size: output shape.
        rng: numpy generator (the only source of randomness).

    Returns:
        int64 array of shape ``size`` with values in ``[1, horizon]``.
    """
    gamma = check_gamma(gamma)
    horizon = _check_positive_int(horizon, "horizon")
    u = rng.random(size)
    log_g = np.log(gamma)
    mass = -np.expm1(horizon * log_g)  # 1 − γ^H
    t = np.ceil(np.log1p(-u * mass) / log_g)
    # u = 0 gives t = 0 and round-off can give H + 1 at u → 1; both have probability ~0, clip them.
    return np.clip(t, 1, horizon).astype(np.int64)


def resample_trajectories(
    trajectories: np.ndarray, gamma: float, num_samples: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Monte-Carlo successor-measure samples from rollouts.

    Args:
        trajectories: ``(B, H+1, ds)`` states ``S_0, ..., S_H`` of ``B`` rollouts.
        gamma: discount in (0, 1).
        num_samples: samples per rollout, drawn with replacement.
        rng: numpy generator.

    Returns:
        ``(samples, offsets)``: ``samples[b, j] = trajectories[b, offsets[b, j]]`` with shape
        ``(B, num_samples, ds)``, and ``offsets`` int64 ``(B, num_samples)`` in ``[1, H]``.
    """
    num_samples = _check_positive_int(num_samples, "num_samples")
    if trajectories.ndim != 3 or trajectories.shape[1] < 2:
        raise TdflowError(
            f"trajectories must have shape (B, H+1, ds) with H >= 1, got {trajectories.shape}"
        )
    B, H1, _ = trajectories.shape
    offsets = sample_offsets(gamma, H1 - 1, (B, num_samples), rng)
    samples = np.take_along_axis(trajectories, offsets[:, :, None], axis=1)
    return samples, offsets


def successor_measure_tabular(P: np.ndarray, gamma: float, horizon: int | None = None) -> np.ndarray:
    """Closed-form successor measure of a finite Markov chain (used to test the resampler).

    Args:
        P: ``(n, n)`` row-stochastic transition matrix.
        gamma: discount in (0, 1).
        horizon: ``None`` for the exact ``(1−γ)(I − γP)^{-1} P``; an integer ``H`` for the law of
            :func:`sample_offsets`, ``Σ_{k=1}^H (1−γ)γ^{k−1} P^k / (1 − γ^H)``.

    Returns:
        ``(n, n)`` matrix whose row ``s`` is ``m(·|s)``.
    """
    gamma = check_gamma(gamma)
    n = P.shape[0]
    if horizon is None:
        return (1.0 - gamma) * np.linalg.solve(np.eye(n) - gamma * P, P)
    w = truncated_geometric_pmf(gamma, horizon)
    out = np.zeros_like(P, dtype=np.float64)
    Pk = np.eye(n)
    for k in range(horizon):
        Pk = Pk @ P
        out += w[k] * Pk
    return out
