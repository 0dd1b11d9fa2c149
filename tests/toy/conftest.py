"""Shared checks for the exact-world tests: moment comparisons with sampling-error tolerances."""

from __future__ import annotations

import pytest
import torch

# Every sampling comparison allows Z standard errors. With a few dozen comparisons per test the chance
# of a false failure is below 1e-5, while a wrong mean/covariance formula is off by far more.
Z = 5.0


def check_moments(x: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor, z: float = Z) -> None:
    """Assert the sample mean/covariance of ``x (n, B, d)`` match ``mean (B, d)``, ``cov (B, d, d)``.

    The tolerance of each entry is ``z`` standard errors: ``sqrt(C_ii / n)`` for the mean, and the
    sample standard deviation of ``(x_i − μ_i)(x_j − μ_j)`` over ``sqrt(n)`` for the covariance (this
    accounts for the mixtures' non-Gaussian fourth moments).
    """
    x = x.double()
    n = x.shape[0]
    se_mean = torch.sqrt(torch.diagonal(cov, dim1=-2, dim2=-1) / n)
    assert ((x.mean(0) - mean).abs() <= z * se_mean).all(), (x.mean(0), mean, se_mean)
    c = x - mean  # centred on the true mean: the product's expectation is exactly cov
    prod = c[..., :, None] * c[..., None, :]  # (n, B, d, d)
    se_cov = prod.std(0) / n**0.5
    assert ((prod.mean(0) - cov).abs() <= z * se_cov).all(), (prod.mean(0), cov, se_cov)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


@pytest.fixture
def moments_ok():
    """The :func:`check_moments` assertion, as a fixture (test modules here are not a package)."""
    return check_moments
