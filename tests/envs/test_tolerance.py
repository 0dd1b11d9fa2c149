"""tolerance: the spec's test vectors, and agreement with dm_control's on random draws."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from dm_control.utils import rewards as dm_rewards

from tdflow.envs.tolerance import SIGMOIDS, tolerance
from tdflow.errors import TdflowError

INF = math.inf

# worlds.md §1 test vectors (dm_control values, 6 decimals).
VECTORS = [
    ((1.0, (1.2, INF), 0.6, "gaussian", 0.1), 0.774264),
    ((0.9, (1.2, INF), 0.6, "gaussian", 0.1), 0.562341),
    ((4.0, (8, INF), 4, "linear", 0.5), 0.5),
    ((-1.0, (8, INF), 4, "linear", 0.5), 0.0),
    ((3.0, (10, INF), 10, "linear", 0.0), 0.3),
    ((0.05, (0, 0.015), 0.09, "gaussian", 0.1), 0.705936),
    ((0.05, (0, 0.015), 0.015, "gaussian", 0.1), 0.000004),
    ((0.5, (0, 0), 1, "quadratic", 0.0), 0.75),
    ((0.2, (0, 0.015), 0.4, "long_tail", 0.1), 0.341862),
]


@pytest.mark.parametrize("args,expected", VECTORS)
def test_spec_vectors(args, expected):
    value = tolerance(*args)
    assert isinstance(value, float)
    assert value == pytest.approx(expected, abs=5e-7)


def test_matches_dm_control_on_random_draws():
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(2000):
        sigmoid = SIGMOIDS[rng.integers(len(SIGMOIDS))]
        lo = rng.uniform(-2, 2)
        hi = lo + rng.choice([0.0, rng.uniform(0, 2), INF])
        lo = -INF if rng.random() < 0.1 else lo
        margin = rng.choice([0.0, rng.uniform(0.01, 3)])
        strict = sigmoid in ("gaussian", "hyperbolic", "long_tail", "reciprocal", "tanh_squared")
        v = rng.uniform(0.01, 0.99) if strict or rng.random() < 0.8 else 0.0
        x = rng.uniform(-6, 6, size=8)
        ours = tolerance(x, (lo, hi), margin, sigmoid, v)
        ref = dm_rewards.tolerance(x, bounds=(lo, hi), margin=margin, sigmoid=sigmoid, value_at_margin=v)
        worst = max(worst, float(np.max(np.abs(ours - ref))))
    assert worst <= 1e-12


def test_torch_matches_numpy():
    x = np.linspace(-2, 2, 101)
    for sigmoid in SIGMOIDS:
        ref = tolerance(x, (-0.3, 0.5), 0.7, sigmoid, 0.2)
        out = tolerance(torch.tensor(x), (-0.3, 0.5), 0.7, sigmoid, 0.2)
        assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
        np.testing.assert_allclose(out.numpy(), ref, rtol=0, atol=1e-15)


def test_closed_forms():
    x = np.linspace(-3, 12, 301)
    np.testing.assert_allclose(tolerance(x, (5, INF), 5, "linear", 0.0), np.clip(x / 5, 0, 1), atol=1e-15)
    np.testing.assert_allclose(tolerance(x, (4, INF), 2, "linear", 0.5), np.clip(x / 4, 0, 1), atol=1e-15)
    np.testing.assert_allclose(tolerance(x, (4, INF), 4, "linear", 0.5), np.clip(0.5 + x / 8, 0, 1), atol=1e-15)


@pytest.mark.parametrize("kwargs", [dict(bounds=(1, 0)), dict(margin=-1), dict(sigmoid="nope"),
                                    dict(margin=1, value_at_margin=0.0), dict(margin=1, value_at_margin=1.0)])
def test_bad_arguments_raise(kwargs):
    with pytest.raises(TdflowError):
        tolerance(0.3, **kwargs)


def test_scalar_fast_path_matches_arrays_including_overflow():
    rng = np.random.default_rng(1)
    for sigmoid in SIGMOIDS:
        v = 0.3
        for x in [*rng.uniform(-5, 5, 50), 1e6, -1e6, 1e200]:
            scalar = tolerance(float(x), (-0.5, 0.25), 0.01, sigmoid, v)
            array = tolerance(np.array([x]), (-0.5, 0.25), 0.01, sigmoid, v)[0]
            assert isinstance(scalar, float)
            assert scalar == pytest.approx(float(array), abs=1e-15)
