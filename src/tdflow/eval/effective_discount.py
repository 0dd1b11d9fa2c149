"""The effective discount of a GHM: the discount whose Monte-Carlo successor measure its samples match.

A GHM trained at ``γ`` should generate ``m^π_γ(·|s_0, π(s_0))``. If its samples stay too close to the
start (the value under-estimate V̂ < V seen in every trained model) they look like samples of
``m^π_γ'`` for some ``γ' < γ``. This module finds that ``γ'``:

1. a grid of candidate discounts, spaced geometrically in **effective horizon** ``h' = 1/(1−γ')``
   over ``[lo·h, hi·h]`` of the model's own ``h = 1/(1−γ)`` (default ``[0.25 h, 1.5 h]``, 13 points),
   with ``γ`` itself always added (and any ``h' ≤ 1``, i.e. ``γ' ≤ 0``, dropped);
2. for each ``γ'`` the ground truth at ``γ'``, by **resampling the stored rollout trajectories** of the
   ground truth with offsets ``t ~ Geometric(1−γ')`` truncated to ``{1..H}``
   (:func:`tdflow.eval.geometric.resample_trajectories`; no new simulation). The resampling uses the
   same uniforms for every ``γ'`` (a fresh generator from ``seed`` each time: common random numbers),
   so the offsets grow monotonically with ``γ'`` and the EMD curve is smooth along the grid;
3. ``D(γ') = mean over starts of W1(model samples, ground truth at γ')`` — the exact EMD with the
   Euclidean cost of :mod:`tdflow.eval.emd`, the metric's ``emd_euclidean``;
4. the grid minimiser, refined by the vertex of the parabola through the minimum and its two
   neighbours in ``log h'`` (clipped to the grid), reported as ``effective_horizon`` and
   ``effective_gamma = 1 − 1/effective_horizon``; ``effective_horizon_ratio = effective_horizon / h``
   is 1 for an unbiased model and below 1 for a pessimistic (too short-sighted) one.
   ``effective_gamma_at_edge`` says that the minimum is the first or last grid point, so the true
   effective discount may lie outside the grid (the estimate is then that grid point, unrefined).

Cost. To stay a small fraction of a row's evaluation it runs on the first ``max_starts`` (16) starts
and **subsamples to ``num_points`` (256) points per start**: the first ``num_points`` model samples of
each start (the samples are i.i.d. given the start, so that is a uniform subsample of those
:func:`tdflow.eval.metrics.evaluate` already drew; the model is never sampled again) against
``num_points`` resampled ground-truth states per grid point. 16 starts × 14 grid points = 224 exact
EMDs of 256 × 256 points: 1.4–2.4 s on one core for maze rollouts, 2–5 % of a row's evaluation at 32
starts × 1,024 samples; at 512 points it took ~10× longer (``docs/evaluation.md`` §8).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from tdflow.errors import TdflowError, check_gamma
from tdflow.eval.emd import emd
from tdflow.eval.geometric import resample_trajectories

DEFAULT_HORIZON_RANGE: tuple[float, float] = (0.25, 1.5)
DEFAULT_NUM_GRID = 13
DEFAULT_MAX_STARTS = 16
DEFAULT_NUM_POINTS = 256
DEFAULT_SEED = 0

# The scalars a row stores (``metrics``) from :func:`effective_discount`'s result.
SCALARS: tuple[str, ...] = ("effective_gamma", "effective_horizon", "effective_horizon_ratio",
                            "effective_gamma_at_edge")


def _positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise TdflowError(f"effective discount: {name} must be a positive integer, got {value!r}")
    return int(value)


def horizon_grid(gamma: float, horizon_range: tuple[float, float] = DEFAULT_HORIZON_RANGE,
                 num_grid: int = DEFAULT_NUM_GRID) -> np.ndarray:
    """Candidate discounts ``γ'`` whose horizons ``1/(1−γ')`` are spaced geometrically over
    ``[lo·h, hi·h]`` (``h = 1/(1−γ)``), with ``γ`` itself added.

    Args:
        gamma: the model's discount, in (0, 1).
        horizon_range: ``(lo, hi)`` with ``0 < lo ≤ 1 ≤ hi``, ``lo < hi``: the grid's ends as
            multiples of ``h``.
        num_grid: points spaced geometrically from ``lo·h`` to ``hi·h`` (≥ 3), before ``γ`` is added.

    Returns:
        ``(G,)`` float64 discounts, ascending, ``G = num_grid`` or ``num_grid + 1``; points with
        ``h' ≤ 1`` (``γ' ≤ 0``) are left out, so ``G`` may be smaller for ``h`` close to 1.

    Raises:
        TdflowError: ``gamma`` outside (0, 1), fewer than 3 grid points or a bad range.
    """
    gamma = check_gamma(gamma)
    num_grid = _positive_int(num_grid, "num_grid")
    if num_grid < 3:
        raise TdflowError(f"effective discount: the grid needs at least 3 points (a minimum and two "
                          f"neighbours), got num_grid={num_grid}")
    try:
        lo, hi = (float(v) for v in horizon_range)
    except (TypeError, ValueError):
        raise TdflowError(f"effective discount: horizon_range must be two numbers (lo, hi), "
                          f"got {horizon_range!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= 1.0 <= hi and lo < hi):
        raise TdflowError(f"effective discount: horizon_range must satisfy 0 < lo <= 1 <= hi and lo < hi, "
                          f"got {horizon_range!r} (the grid is empty or leaves out gamma's own horizon)")
    h = 1.0 / (1.0 - gamma)
    ratios = np.geomspace(lo, hi, num_grid)
    if not np.isclose(ratios, 1.0, rtol=1e-9, atol=0.0).any():
        ratios = np.sort(np.append(ratios, 1.0))
    horizons = ratios * h
    gammas = 1.0 - 1.0 / horizons[horizons > 1.0]
    gammas[np.isclose(gammas, gamma, rtol=0.0, atol=1e-12)] = gamma  # exactly γ, not γ up to round-off
    return gammas


def _parabola_vertex(x: np.ndarray, y: np.ndarray) -> float:
    """Abscissa of the vertex of the parabola through three points ``(x[i], y[i])`` (``x`` ascending);
    ``x[1]`` when the three are collinear or the parabola is concave."""
    (x0, x1, x2), (y0, y1, y2) = x, y
    num = (x1 - x0) ** 2 * (y1 - y2) - (x1 - x2) ** 2 * (y1 - y0)
    den = (x1 - x0) * (y1 - y2) - (x1 - x2) * (y1 - y0)
    # den = −(x1−x0)(x2−x1)(x2−x0)·a for y = a x² + b x + c, so den < 0 ⇔ convex (a > 0)
    if den >= 0.0 or not np.isfinite(num / den):
        return float(x1)
    return float(np.clip(x1 - 0.5 * num / den, x0, x2))


def effective_discount_from_trajectories(
    model_samples: np.ndarray, trajectories: np.ndarray, gamma: float, *,
    horizon_range: tuple[float, float] = DEFAULT_HORIZON_RANGE, num_grid: int = DEFAULT_NUM_GRID,
    max_starts: int = DEFAULT_MAX_STARTS, num_points: int = DEFAULT_NUM_POINTS, seed: int = DEFAULT_SEED,
) -> dict[str, Any]:
    """The effective discount of model samples against rollouts (see the module docstring).

    Args:
        model_samples: ``(S, N, ds)`` model samples per start (row ``i`` conditioned on
            ``trajectories[i, 0]``).
        trajectories: ``(S, H+1, ds)`` rollout states ``S_0..S_H`` of the same ``S`` starts.
        gamma: the discount the model was trained at, in (0, 1).
        horizon_range: grid ends as multiples of the model's horizon ``h = 1/(1−γ)`` (see :func:`horizon_grid`).
        num_grid: geometrically spaced grid points (``γ`` is added to them).
        max_starts: use the first ``min(S, max_starts)`` starts.
        num_points: points per start on each side of every EMD: the first ``min(N, num_points)`` model
            samples, and as many resampled ground-truth states.
        seed: seed of the ground-truth resampling (the same uniforms for every grid point).

    Returns:
        dict with ``effective_gamma``, ``effective_horizon``, ``effective_horizon_ratio`` (floats),
        ``effective_gamma_at_edge`` (bool), ``gamma``, ``horizon`` (the model's), ``grid_gamma``,
        ``grid_horizon``, ``grid_emd`` (lists of ``G`` floats: the curve ``D(γ')``), ``grid_min_gamma``
        (the grid minimiser before refinement), ``num_starts``, ``num_points``, ``seconds`` and
        ``skipped = None``.

    Raises:
        TdflowError: bad ``gamma``, grid, sizes or array shapes (one line).
    """
    gammas = horizon_grid(gamma, horizon_range, num_grid)
    gamma = check_gamma(gamma)
    max_starts = _positive_int(max_starts, "max_starts")
    num_points = _positive_int(num_points, "num_points")
    x = np.asarray(model_samples, dtype=np.float64)
    traj = np.asarray(trajectories)
    if x.ndim != 3 or traj.ndim != 3 or traj.shape[1] < 2:
        raise TdflowError(f"effective discount: need model_samples (S, N, ds) and trajectories (S, H+1, ds) "
                          f"with H >= 1, got shapes {x.shape} and {traj.shape}")
    if x.shape[0] != traj.shape[0] or x.shape[2] != traj.shape[2] or x.shape[1] == 0:
        raise TdflowError(f"effective discount: model_samples {x.shape} and trajectories {traj.shape} "
                          "disagree on the number of starts or the state dimension")
    if not np.isfinite(x).all():
        raise TdflowError("effective discount: model_samples contain NaN or inf")
    t0 = time.perf_counter()
    S = min(x.shape[0], max_starts)
    n = min(x.shape[1], num_points)
    model = x[:S, :n]
    traj = traj[:S]
    curve = np.empty(len(gammas))
    for g, gp in enumerate(gammas):
        # A fresh generator per grid point: the same uniforms, so offsets are monotone in γ'.
        truth, _ = resample_trajectories(traj, float(gp), n, np.random.default_rng([seed, 0x656666]))
        curve[g] = np.mean([emd(truth[i], model[i], "euclidean") for i in range(S)])
    horizons = 1.0 / (1.0 - gammas)
    logs = np.log(horizons)
    k = int(np.argmin(curve))
    at_edge = k == 0 or k == len(gammas) - 1
    log_h = float(logs[k]) if at_edge else _parabola_vertex(logs[k - 1:k + 2], curve[k - 1:k + 2])
    h_eff = float(np.exp(np.clip(log_h, logs[0], logs[-1])))
    h = 1.0 / (1.0 - gamma)
    return {"effective_gamma": 1.0 - 1.0 / h_eff, "effective_horizon": h_eff, "effective_horizon_ratio": h_eff / h,
            "effective_gamma_at_edge": bool(at_edge), "gamma": gamma, "horizon": h,
            "grid_gamma": gammas.tolist(), "grid_horizon": horizons.tolist(), "grid_emd": curve.tolist(),
            "grid_min_gamma": float(gammas[k]), "num_starts": S, "num_points": n,
            "seconds": time.perf_counter() - t0, "skipped": None}


def effective_discount(model_samples: np.ndarray, gt: Any, *,
                       horizon_range: tuple[float, float] = DEFAULT_HORIZON_RANGE,
                       num_grid: int = DEFAULT_NUM_GRID, max_starts: int = DEFAULT_MAX_STARTS,
                       num_points: int = DEFAULT_NUM_POINTS, seed: int = DEFAULT_SEED) -> dict[str, Any]:
    """The effective discount of a GHM trained at ``gt.gamma`` from its samples and a ground truth.

    Args:
        model_samples: ``(S, N, ds)`` model samples at ``gt``'s starts (what
            :func:`tdflow.eval.metrics.sample_model` returns; ``S = gt.num_starts``).
        gt: a :class:`tdflow.eval.ground_truth.GroundTruth`; its ``trajectory (S, H+1, ds)`` is resampled.
        horizon_range, num_grid, max_starts, num_points, seed: see
            :func:`effective_discount_from_trajectories` (defaults: ``(0.25, 1.5)``, 13, 16, 256, 0).

    Returns:
        :func:`effective_discount_from_trajectories`'s dict; for a ground truth stored without its
        trajectory, a dict with every :data:`SCALARS` entry ``None`` and ``skipped`` saying why.

    Raises:
        TdflowError: bad grid arguments or shapes (checked even when the diagnostic is skipped).
    """
    horizon_grid(gt.gamma, horizon_range, num_grid)  # bad arguments are errors, trajectory or not
    if gt.trajectory is None:
        return {**dict.fromkeys(SCALARS), "gamma": gt.gamma, "horizon": 1.0 / (1.0 - gt.gamma),
                "skipped": "the ground truth was stored without its rollout trajectories "
                           "(keep_trajectory=False), so it cannot be resampled at other discounts"}
    return effective_discount_from_trajectories(model_samples, gt.trajectory, gt.gamma,
                                                horizon_range=horizon_range, num_grid=num_grid,
                                                max_starts=max_starts, num_points=num_points, seed=seed)
