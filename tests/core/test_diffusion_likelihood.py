"""The diffusion GHMs' probability-flow likelihood with a perfect model: ``DiffusionMethod.log_prob`` run with
the exact noise predictor of a known Gaussian mixture must give the mixture's closed-form log-density, so
the error measured here is the likelihood path's alone (its ODE discretisation)."""

import math

import pytest
import torch

from tdflow.eval.exact import ExactNoiseNet, gaussian_mixture_eps
from tdflow.methods.diffusion import DiffusionConfig, DiffusionMethod

D = torch.float64


def _mixture():
    log_w = torch.log(torch.tensor([0.3, 0.7], dtype=D))
    means = torch.tensor([[-1.2, 0.4], [0.8, -0.3]], dtype=D)
    covs = torch.stack([torch.tensor([[0.09, 0.03], [0.03, 0.16]], dtype=D),
                        torch.tensor([[0.25, -0.05], [-0.05, 0.04]], dtype=D)])
    return log_w, means, covs


def _bias(spacing: str, steps: int, n: int = 2000, schedule: str = "linear") -> float:
    """Mean of ``log q_ode(x) - log p(x)`` per dimension over exact samples ``x ~ p`` (the exact noise of the
    method's own schedule)."""
    log_w, means, covs = _mixture()
    cfg = DiffusionConfig(prediction="eps", pf_ode_spacing=spacing, pf_ode_steps=steps, schedule=schedule)
    method = DiffusionMethod(cfg, None)
    eps = gaussian_mixture_eps(log_w, means, covs, cfg.schedule_obj)
    g = torch.Generator().manual_seed(0)
    k = torch.multinomial(log_w.exp(), n, replacement=True, generator=g)
    x = means[k] + torch.einsum("nij,nj->ni", torch.linalg.cholesky(covs)[k], torch.randn(n, 2, generator=g, dtype=D))
    log_p = torch.logsumexp(log_w + torch.distributions.MultivariateNormal(means, covs).log_prob(x[:, None]), -1)
    log_q = method.log_prob({"field": ExactNoiseNet(eps)}, x, torch.zeros(n, 1, dtype=D), None, "exact", 1, g)
    return float((log_q - log_p).mean()) / 2


def test_log_snr_likelihood_path_is_close_to_the_closed_form():
    """Linear schedule: 40 log-SNR steps within 0.01 nats/dim of the exact density; 20 log-SNR steps at least
    twice as close as 20 steps evenly spaced in tau (the paper's grid), which over-state the density."""
    fine, coarse, uniform = _bias("log-snr", 40), _bias("log-snr", 20), _bias("uniform", 20)
    assert abs(fine) < 0.01
    assert abs(coarse) < abs(uniform) / 2
    assert uniform > 0.01  # the uniform grid's error is a real, one-signed bias


def test_cosine_schedule_likelihood_path_is_close_to_the_closed_form():
    """The default (cosine) schedule: the default 20 log-SNR steps and 40 steps within 0.01 nats/dim (measured
    0.0078 and 0.0018; 20 steps evenly in tau 0.0029, since the cosine schedule is itself spread more evenly
    in log-SNR over tau)."""
    assert DiffusionConfig().schedule == "cosine"
    assert abs(_bias("log-snr", 20, schedule="cosine")) < 0.01
    assert abs(_bias("log-snr", 40, schedule="cosine")) < 0.01


@pytest.mark.parametrize("schedule", ["linear", "cosine"])
def test_log_snr_likelihood_converges_to_the_closed_form(schedule):
    """The change of variables to log-SNR time leaves the ODE unchanged: with many steps both spacings reach
    the exact density, on either schedule."""
    assert math.isclose(_bias("log-snr", 200, schedule=schedule), 0.0, abs_tol=2e-3)
    assert math.isclose(_bias("uniform", 400, schedule=schedule), 0.0, abs_tol=2e-3)


def test_bad_likelihood_spacing_is_refused():
    from tdflow.errors import TdflowError

    with pytest.raises(TdflowError, match="pf_ode_spacing"):
        DiffusionConfig(pf_ode_spacing="cosine")
