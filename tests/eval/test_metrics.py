"""NLL, value and the evaluate() driver against an analytic Gaussian GHM stand-in."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.eval.emd import emd
from tdflow.eval.metrics import evaluate
from tdflow.eval.nll import normalized_nll, standardized_nll, state_log_scale
from tdflow.eval.value import mse, value_from_samples

from .standins import GaussianGHM, gaussian_ground_truth


def test_nll_of_exact_model_is_entropy_per_dim() -> None:
    sigma, ds, S, N = 0.3, 4, 8, 1000
    gt = gaussian_ground_truth(S, N, ds, sigma, 0.9)
    nll, per_start = normalized_nll(GaussianGHM(0.9, sigma), gt.samples, gt.start_states, gt.start_actions,
                                    start_chunk=3, sample_chunk=256)
    entropy_per_dim = 0.5 * math.log(2 * math.pi * math.e * sigma**2)
    # −log p per sample = d/2·log(2πσ²) + ½χ²_d, so its per-dim std is sqrt(d/2)/d.
    se = math.sqrt(ds / 2) / ds / math.sqrt(S * N)
    assert per_start.shape == (S,)
    assert abs(nll - entropy_per_dim) < 4 * se
    # A wrong scale is detected: the cross-entropy exceeds the entropy by far more than 4 se.
    worse, _ = normalized_nll(GaussianGHM(0.9, 2 * sigma), gt.samples, gt.start_states, gt.start_actions)
    assert worse - entropy_per_dim > 50 * se  # KL per dim = ln 2 + 1/8 − 1/2 = 0.318


def test_standardized_nll_is_the_nll_of_the_standardised_samples() -> None:
    # The same Gaussian model written in z = (x − μ)/σ_norm coordinates has density N((s − μ)/σ_norm,
    # diag(σ²/σ_norm²)); the NLL of the standardised samples under it, computed directly, must equal
    # standardized_nll(raw NLL, mean log σ_norm) for a per-dimension (non-isotropic) σ_norm.
    sigma, ds, S, N = 0.3, 3, 4, 500
    gt = gaussian_ground_truth(S, N, ds, sigma, 0.9)
    mu, s_norm = np.array([0.1, -2.0, 5.0]), np.array([0.05, 0.1, 7.0])
    raw, _ = normalized_nll(GaussianGHM(0.9, sigma), gt.samples, gt.start_states, gt.start_actions)
    z = (gt.samples - mu) / s_norm
    z_mean = ((gt.start_states - mu) / s_norm)[:, None]
    z_std = sigma / s_norm
    log_p = (-0.5 * ((z - z_mean) / z_std) ** 2 - np.log(z_std) - 0.5 * math.log(2 * math.pi)).sum(-1)
    direct = float(-log_p.mean() / ds)
    scale = state_log_scale(torch.as_tensor(s_norm))
    assert scale == pytest.approx(np.log(s_norm).mean())
    assert standardized_nll(raw, scale) == pytest.approx(direct, rel=1e-6, abs=1e-6)
    assert direct - raw > 1.0  # the two units differ here by −mean log σ_norm = 1.12
    with pytest.raises(TdflowError, match="positive"):
        state_log_scale(torch.tensor([1.0, 0.0]))


def test_evaluate_reports_standardized_nll_only_with_a_normaliser() -> None:
    gt = gaussian_ground_truth(2, 40, 2, 0.5, 0.9)
    plain = evaluate(GaussianGHM(0.9, 0.5), gt, lambda s: s[:, 0], num_samples=40, metrics=("nll",),
                     progress=False)
    assert "nll_standardized" not in plain and "state_log_scale" not in plain
    model = GaussianGHM(0.9, 0.5)
    model.std = torch.tensor([0.1, 0.2])  # type: ignore[attr-defined]
    res = evaluate(model, gt, lambda s: s[:, 0], num_samples=40, metrics=("nll",), progress=False)
    assert res["nll"] == pytest.approx(plain["nll"])
    assert res["state_log_scale"] == pytest.approx(math.log(0.1 * 0.2) / 2)
    assert res["nll_standardized"] == pytest.approx(plain["nll"] - math.log(0.1 * 0.2) / 2)


def test_value_estimator_and_mse() -> None:
    samples = np.zeros((2, 4, 1))
    samples[0, :, 0] = [1, 1, 0, 0]
    samples[1, :, 0] = [1, 1, 1, 1]
    v = value_from_samples(samples, lambda s: s[:, 0], 0.9)
    np.testing.assert_allclose(v, [5.0, 10.0])
    assert mse(v, np.array([5.0, 8.0])) == pytest.approx(2.0)


def test_evaluate_exact_and_shifted_model() -> None:
    gamma, sigma, ds = 0.9, 0.2, 2
    gt = gaussian_ground_truth(4, 300, ds, sigma, gamma)
    reward = lambda s: s[:, 0]  # noqa: E731 - V = (1−γ)^{-1} E[x_0]
    g = torch.Generator().manual_seed(0)
    exact = evaluate(GaussianGHM(gamma, sigma), gt, reward, num_samples=300, generator=g, progress=False)
    shift = np.array([0.5, 0.0], dtype=np.float32)
    off = evaluate(GaussianGHM(gamma, sigma, shift), gt, reward, num_samples=300,
                   generator=torch.Generator().manual_seed(0), progress=False)
    # Same noise, translated samples: the EMDs of the shifted model are exactly those of moving
    # the exact model's samples by c, and the sqeuclidean one is at least about |c|² = 0.25.
    assert off["emd_sqeuclidean"] > exact["emd_sqeuclidean"] + 0.15
    assert off["emd_euclidean"] > exact["emd_euclidean"] + 0.2
    assert exact["nll"] < off["nll"]
    # The value of the shifted model is off by 0.5 / (1−γ) = 5 on every start.
    diff = off["per_start"]["v_ghm"] - exact["per_start"]["v_ghm"]
    np.testing.assert_allclose(diff, 5.0, rtol=1e-4)
    assert exact["mse_v_gt_samples"] == pytest.approx(mse(exact["per_start"]["v_gt_samples"], gt.returns))
    # Reproducible with the same generator.
    again = evaluate(GaussianGHM(gamma, sigma), gt, reward, num_samples=300,
                     generator=torch.Generator().manual_seed(0), metrics=("emd",), progress=False)
    assert again["emd_sqeuclidean"] == exact["emd_sqeuclidean"]
    assert "nll" not in again and "mse_v" not in again


def test_evaluate_emd_matches_direct_emd() -> None:
    gt = gaussian_ground_truth(2, 50, 3, 0.5, 0.8)
    z = torch.randn(50, 2, 3, generator=torch.Generator().manual_seed(5))
    model = GaussianGHM(0.8, 0.5)
    res = evaluate(model, gt, lambda s: s[:, 0], num_samples=50, metrics=("emd",),
                   generator=torch.Generator().manual_seed(5), progress=False)
    x = (torch.as_tensor(gt.start_states)[None] + 0.5 * z).numpy()
    want = np.mean([emd(gt.samples[i], x[:, i]) for i in range(2)])
    assert res["emd_sqeuclidean"] == pytest.approx(want, rel=1e-5)


def test_model_without_density_skips_nll_with_note() -> None:
    gt = gaussian_ground_truth(2, 40, 2, 0.5, 0.9)
    res = evaluate(GaussianGHM(0.9, 0.5, density=False), gt, lambda s: s[:, 0], num_samples=40,
                   progress=False)
    assert res["nll"] is None
    assert any("nll skipped" in n for n in res["notes"])
    assert np.isfinite(res["emd_sqeuclidean"]) and np.isfinite(res["mse_v"])
    # A model that declares has_density = False is skipped without calling log_prob.
    model = GaussianGHM(0.9, 0.5)
    model.has_density = False  # type: ignore[attr-defined]
    model.log_prob = None  # type: ignore[assignment, method-assign]
    res = evaluate(model, gt, lambda s: s[:, 0], num_samples=40, metrics=("nll",), progress=False)
    assert res["nll"] is None and "has_density" in res["notes"][0]


def test_evaluate_bad_inputs() -> None:
    gt = gaussian_ground_truth(2, 10, 2, 0.5, 0.9)
    with pytest.raises(TdflowError, match="unknown metric 'fid'"):
        evaluate(GaussianGHM(0.9, 0.5), gt, lambda s: s[:, 0], metrics=("fid",))
    with pytest.raises(TdflowError, match="gamma=0.99"):
        evaluate(GaussianGHM(0.99, 0.5), gt, lambda s: s[:, 0])
    with pytest.raises(TdflowError, match="num_samples"):
        evaluate(GaussianGHM(0.9, 0.5), gt, lambda s: s[:, 0], num_samples=0)
    with pytest.raises(TdflowError, match="reward_fn returned shape"):
        evaluate(GaussianGHM(0.9, 0.5), gt, lambda s: s, num_samples=10, metrics=("mse_v",))


def test_spread_ratio_scales_with_the_model_spread():
    """sqrt(tr Cov) ratio: a model that is the truth scaled by c about its mean reads c; dims select."""
    import numpy as np
    import pytest

    from tdflow.errors import TdflowError
    from tdflow.eval.metrics import spread_ratio

    rng = np.random.default_rng(0)
    truth = rng.normal(size=(3, 4000, 2)) * np.array([0.1, 0.3]) + np.array([1.0, -2.0])
    mean = truth.mean(axis=1, keepdims=True)
    for c in (0.25, 1.0, 3.0):
        assert np.allclose(spread_ratio(mean + c * (truth - mean), truth), c, rtol=1e-9)
    # only the first dimension is shrunk: selecting it reads 0.5, the pair reads between 0.5 and 1
    model = truth.copy()
    model[..., 0] = mean[..., 0] + 0.5 * (truth[..., 0] - mean[..., 0])
    assert np.allclose(spread_ratio(model, truth, dims=[0]), 0.5)
    assert ((spread_ratio(model, truth) > 0.5) & (spread_ratio(model, truth) < 1)).all()
    with pytest.raises(TdflowError, match="zero spread"):
        spread_ratio(truth, np.zeros_like(truth))
    with pytest.raises(TdflowError, match="need"):
        spread_ratio(truth[0], truth[0])
