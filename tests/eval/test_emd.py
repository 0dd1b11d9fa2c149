"""EMD on point sets with known optimal-transport costs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment

from tdflow.errors import TdflowError
from tdflow.eval.emd import batched_emd, cost_matrix, emd


def test_identical_sets_have_zero_cost() -> None:
    x = np.random.default_rng(0).normal(size=(300, 5))
    assert emd(x, x) == pytest.approx(0.0, abs=1e-12)
    assert emd(x, x, "euclidean") == pytest.approx(0.0, abs=1e-6)


def test_translate_costs_norm_of_shift() -> None:
    # For a translate y = x + c the identity coupling is optimal (for both costs: for sqeuclidean the
    # cross term vanishes for any coupling of equal marginals; for euclidean |c| is a lower bound
    # by Jensen), so the costs are exactly |c|² and |c|.
    rng = np.random.default_rng(1)
    x = rng.normal(size=(400, 3))
    c = np.array([0.3, -0.4, 1.2])
    y = x + c
    assert emd(x, y, "sqeuclidean") == pytest.approx(float(c @ c), rel=1e-9)
    assert emd(x, y, "euclidean") == pytest.approx(float(np.linalg.norm(c)), rel=1e-9)


@pytest.mark.parametrize("cost", ["sqeuclidean", "euclidean"])
def test_matches_assignment_problem(cost: str) -> None:
    # With n = m and uniform weights the optimal plan is a permutation (Birkhoff), so the EMD equals
    # the mean cost of the optimal assignment.
    rng = np.random.default_rng(2)
    x = rng.normal(size=(60, 4))
    y = rng.normal(size=(60, 4)) * 1.5 + 0.2
    M = cost_matrix(x, y, cost)  # type: ignore[arg-type]
    r, c = linear_sum_assignment(M)
    assert emd(x, y, cost) == pytest.approx(M[r, c].mean(), rel=1e-10)  # type: ignore[arg-type]


def test_unequal_sizes_and_torch_inputs() -> None:
    # Two points vs their 3-fold replication: the same measure, so zero cost.
    x = torch.tensor([[0.0, 0.0], [1.0, 2.0]])
    y = torch.cat([x, x, x])
    assert emd(x, y) == pytest.approx(0.0, abs=1e-12)
    # One point at 0 vs {−1, +1} on a line: each unit of mass moves distance 1.
    assert emd(np.zeros((1, 1)), np.array([[-1.0], [1.0]]), "euclidean") == pytest.approx(1.0)


def test_batched_matches_loop() -> None:
    rng = np.random.default_rng(3)
    X = rng.normal(size=(3, 50, 2))
    Y = rng.normal(size=(3, 40, 2))
    out = batched_emd(X, Y, "euclidean")
    assert out.shape == (3,)
    np.testing.assert_allclose(out, [emd(X[b], Y[b], "euclidean") for b in range(3)])
    np.testing.assert_array_equal(batched_emd(X, Y, "euclidean", num_workers=2), out)
    with pytest.raises(TdflowError, match="num_workers must be a positive integer, got 0"):
        batched_emd(X, Y, num_workers=0)


def test_bad_inputs() -> None:
    x = np.zeros((4, 2))
    with pytest.raises(TdflowError, match="dimension"):
        emd(x, np.zeros((4, 3)))
    with pytest.raises(TdflowError, match="unknown cost 'l1'"):
        emd(x, x, "l1")  # type: ignore[arg-type]
    with pytest.raises(TdflowError, match="NaN"):
        emd(x, np.full((4, 2), np.nan))
    with pytest.raises(TdflowError, match="no points"):
        emd(np.zeros((0, 2)), x)
    with pytest.raises(TdflowError, match="3 dimensions"):
        batched_emd(x, x)
