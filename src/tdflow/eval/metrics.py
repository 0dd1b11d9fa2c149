"""The paper's three metrics for a GHM against a Monte-Carlo ground truth (paper §5.3, Table 1).

* ``emd_sqeuclidean`` / ``emd_euclidean``: per start, exact EMD between the ``N`` ground-truth and
  ``N`` model samples, averaged over starts.
* ``nll``: dimension-normalised NLL of the ground-truth samples under the model (models with a
  density only), in raw units; ``nll_standardized`` is the same in the model's standardised
  coordinates (models with a state normaliser ``std``), with ``state_log_scale = mean_d log σ_d``.
* ``mse_v``: ``mean_i (Ṽ_GHM(s_0^i) − Ṽ_MC(s_0^i))²``; ``mse_v_gt_samples`` is the same with the
  estimator applied to the ground-truth samples (a check of the estimator, not of the model).
* ``effective_gamma`` / ``effective_horizon`` / ``effective_horizon_ratio`` / ``effective_gamma_at_edge``:
  the discount whose Monte-Carlo ground truth (the same rollouts, resampled) is nearest in W1 to the
  model's samples (:mod:`tdflow.eval.effective_discount`); a diagnostic of the value bias, not a metric
  of the paper.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from tdflow import envs
from tdflow.errors import TdflowError
from tdflow.eval.effective_discount import SCALARS as EFFECTIVE_SCALARS
from tdflow.eval.effective_discount import effective_discount
from tdflow.eval.emd import COSTS, batched_emd
from tdflow.eval.ground_truth import GroundTruth
from tdflow.eval.nll import NoDensityError, model_device, normalized_nll, standardized_nll, state_log_scale
from tdflow.eval.value import RewardFn, mse, value_from_samples

METRICS: tuple[str, ...] = ("emd", "nll", "mse_v")


def sample_model(ghm: Any, gt: GroundTruth, num_samples: int, generator: torch.Generator | None = None,
                 z: Any | None = None, start_chunk: int = 8) -> np.ndarray:
    """Draw ``num_samples`` model samples per start: ``(S, num_samples, ds)`` float32 numpy.

    The GHM is conditioned on the ground truth's GHM start states and actions ``π(s_0)`` (and on the
    policy latent ``z`` of a policy-conditioned GHM, shape ``(da_z,)`` or ``(1, dz)``). A
    ``generator`` is passed to ``ghm.sample(..., generator=...)`` for reproducible samples.
    """
    if isinstance(num_samples, bool) or not isinstance(num_samples, (int, np.integer)) or num_samples <= 0:
        raise TdflowError(f"num_samples must be a positive integer, got {num_samples!r}")
    dev = model_device(ghm)
    S, ds = gt.num_starts, gt.state_dim
    out = np.empty((S, num_samples, ds), dtype=np.float32)
    kwargs: dict[str, Any] = {}
    if z is not None:
        kwargs["z"] = z
    if generator is not None:
        kwargs["generator"] = generator
    for i0 in range(0, S, start_chunk):
        obs = torch.as_tensor(gt.start_states[i0:i0 + start_chunk], dtype=torch.float32, device=dev)
        act = torch.as_tensor(gt.start_actions[i0:i0 + start_chunk], dtype=torch.float32, device=dev)
        b = obs.shape[0]
        with torch.no_grad():
            x = ghm.sample(obs, act, num_samples, **kwargs)
        if tuple(x.shape) != (num_samples, b, ds):
            raise TdflowError(f"ghm.sample returned shape {tuple(x.shape)}, expected {(num_samples, b, ds)}")
        out[i0:i0 + b] = x.detach().float().cpu().numpy().transpose(1, 0, 2)
    if not np.isfinite(out).all():
        raise TdflowError("ghm.sample returned NaN or inf samples")
    return out


def emd_metrics(model_samples: np.ndarray, gt: GroundTruth, costs: Sequence[str] = COSTS,
                num_workers: int = 1, progress: bool = True) -> dict[str, Any]:
    """Per-start EMD for each cost; returns ``{"emd_<cost>": mean, "per_start": {...: (S,)}}``."""
    out: dict[str, Any] = {"per_start": {}}
    for cost in costs:
        vals = batched_emd(gt.samples, model_samples, cost,  # type: ignore[arg-type]
                           num_workers=num_workers, progress=progress)
        out[f"emd_{cost}"] = float(vals.mean())
        out["per_start"][f"emd_{cost}"] = vals
    return out


def spread_ratio(model_samples: np.ndarray, truth_samples: np.ndarray,
                 dims: Sequence[int] | None = None) -> np.ndarray:
    """How spread out the model's samples are against the truth's, per start: ``sqrt(tr Cov_model / tr Cov_truth)``.

    ``model_samples`` ``(S, N, d)`` and ``truth_samples`` ``(S, M, d)``; ``dims`` restricts both to those state
    dimensions (e.g. the maze's ``(x, y)``). Returns ``(S,)``: 1 = as spread as the truth, < 1 concentrated,
    > 1 diffuse. It is a scale diagnostic only (a model can match it with the wrong shape; EMD checks that).
    """
    model, truth = np.asarray(model_samples, dtype=np.float64), np.asarray(truth_samples, dtype=np.float64)
    if model.ndim != 3 or truth.ndim != 3 or model.shape[0] != truth.shape[0] or model.shape[2] != truth.shape[2]:
        raise TdflowError(f"spread_ratio: need (S, N, d) and (S, M, d) samples, got {model.shape} and {truth.shape}")
    if dims is not None:
        model, truth = model[..., list(dims)], truth[..., list(dims)]
    var_model, var_truth = model.var(axis=1).sum(-1), truth.var(axis=1).sum(-1)
    if not (var_truth > 0).all():
        raise TdflowError("spread_ratio: the truth samples of some start have zero spread")
    return np.sqrt(var_model / var_truth)


def value_metrics(model_samples: np.ndarray, gt: GroundTruth, reward_fn: RewardFn) -> dict[str, Any]:
    """MSE(V) of the model's estimate, and of the same estimator on the ground-truth samples."""
    v_ghm = value_from_samples(model_samples, reward_fn, gt.gamma)
    v_gt = value_from_samples(gt.samples, reward_fn, gt.gamma)
    return {"mse_v": mse(v_ghm, gt.returns), "mse_v_gt_samples": mse(v_gt, gt.returns),
            "v_ghm_mean": float(v_ghm.mean()), "v_mc_mean": float(gt.returns.mean()),
            "per_start": {"v_ghm": v_ghm, "v_gt_samples": v_gt, "v_mc": gt.returns}}


def evaluate(ghm: Any, gt: GroundTruth, reward_fn: RewardFn | None = None, num_samples: int = 2048,
             metrics: Sequence[str] = METRICS, generator: torch.Generator | None = None,
             emd_costs: Sequence[str] = COSTS, z: Any | None = None,
             nll_kwargs: dict[str, Any] | None = None, emd_workers: int = 1,
             progress: bool = True, discount_diagnostic: bool = True,
             discount_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """All requested metrics of ``ghm`` against ``gt``.

    Args:
        ghm: GHM-like object (``sample``, ``log_prob``, optional ``gamma``).
        gt: the ground truth.
        reward_fn: batched reward on GHM states; default ``tdflow.envs.reward_fn(gt.task)``.
        num_samples: model samples per start (paper: 2,048).
        metrics: subset of ``("emd", "nll", "mse_v")``.
        generator: torch generator passed to ``ghm.sample`` (reproducible samples).
        emd_costs: which EMD ground costs to report.
        z: policy latent for a policy-conditioned GHM (passed to ``sample`` and ``log_prob``).
        nll_kwargs: extra keyword arguments for ``ghm.log_prob`` (e.g. ``num_steps``, ``divergence``).
        emd_workers: processes for the per-start EMDs (64 × 2 costs × ~1.5 s serially).
        progress: show a progress bar over the start states of each EMD.
        discount_diagnostic: also compute the effective discount
            (:func:`tdflow.eval.effective_discount.effective_discount`) from the model samples drawn for
            ``"emd"``/``"mse_v"`` (none are drawn for it alone); skipped with a note when ``gt`` has no
            trajectory.
        discount_kwargs: keyword arguments of ``effective_discount`` (grid, ``max_starts``,
            ``num_points``, ``seed``).

    Returns:
        Flat dict of floats (``emd_sqeuclidean``, ``emd_euclidean``, ``nll``, ``mse_v``,
        ``mse_v_gt_samples``, ``v_ghm_mean``, ``v_mc_mean``; with a normaliser also ``nll_standardized``
        and ``state_log_scale``; with the diagnostic ``effective_gamma``, ``effective_horizon``,
        ``effective_horizon_ratio`` and ``effective_gamma_at_edge``, None when skipped), ``notes`` (list of
        str), ``effective_discount`` (the diagnostic's whole dict: its grid and EMD curve) and
        ``per_start`` (dict of ``(S,)`` arrays). A model without a density gets ``nll = None`` and a note.
    """
    unknown = [m for m in metrics if m not in METRICS]
    if unknown:
        raise TdflowError(f"unknown metric {unknown[0]!r}; choose from {', '.join(METRICS)}")
    model_gamma = getattr(ghm, "gamma", None)
    if model_gamma is not None and abs(float(model_gamma) - gt.gamma) > 1e-12:
        raise TdflowError(f"the GHM has gamma={float(model_gamma)} but the ground truth has gamma={gt.gamma}")
    result: dict[str, Any] = {"notes": [], "per_start": {}, "num_starts": gt.num_starts,
                              "num_samples": int(num_samples)}
    model_samples = None
    if "emd" in metrics or "mse_v" in metrics:
        model_samples = sample_model(ghm, gt, num_samples, generator, z)
    if "emd" in metrics:
        assert model_samples is not None
        part = emd_metrics(model_samples, gt, emd_costs, emd_workers, progress)
        result["per_start"].update(part.pop("per_start"))
        result.update(part)
    if "nll" in metrics and getattr(ghm, "has_density", True) is False:
        result["nll"] = None
        result["notes"].append("nll skipped: the model has no density (has_density is False)")
    elif "nll" in metrics:
        extra = dict(nll_kwargs or {})
        if z is not None:
            extra["z"] = z
        try:
            nll, per_start = normalized_nll(ghm, gt.samples, gt.start_states, gt.start_actions,
                                            log_prob_kwargs=extra)
            result["nll"] = nll
            result["per_start"]["nll"] = per_start
            if getattr(ghm, "std", None) is not None:
                log_scale = state_log_scale(ghm.std)
                result["state_log_scale"] = log_scale
                result["nll_standardized"] = standardized_nll(nll, log_scale)
        except NoDensityError as e:
            result["nll"] = None
            result["notes"].append(f"nll skipped: the model has no density ({e})")
    if "mse_v" in metrics:
        assert model_samples is not None
        if reward_fn is None:
            reward_fn = envs.reward_fn(gt.task)
        part = value_metrics(model_samples, gt, reward_fn)
        result["per_start"].update(part.pop("per_start"))
        result.update(part)
    if discount_diagnostic and model_samples is not None:
        diag = effective_discount(model_samples, gt, **dict(discount_kwargs or {}))
        result.update({k: diag[k] for k in EFFECTIVE_SCALARS})
        result["effective_discount"] = diag
        if diag["skipped"]:
            result["notes"].append(f"effective discount skipped: {diag['skipped']}")
    return result
