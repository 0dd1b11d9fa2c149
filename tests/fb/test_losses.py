"""FB losses, reductions and the orthonormality measure, checked by hand."""

from __future__ import annotations

import math

import pytest
import torch

from tdflow.errors import TdflowError
from tdflow.fb.losses import (
    actor_loss,
    fb_loss,
    orthonormality_error,
    orthonormality_loss,
    reduce_ensemble,
    reward_embedding,
    target_action,
)


def test_fb_loss_by_hand() -> None:
    M = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]], requires_grad=True)  # one head, batch 2
    target = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    loss, off, diag = fb_loss(M, target, gamma=0.5)
    # diff = M - 0.5 * target = [[1, 1.5], [2.5, 4]]; off-diagonal: 1/2 * (1.5^2 + 2.5^2) / 2 = 2.125
    # diagonal: -(1 + 4) / 2 = -2.5
    assert off.item() == pytest.approx(2.125)
    assert diag.item() == pytest.approx(-2.5)
    assert loss.item() == pytest.approx(-0.375)
    loss.backward()
    # dL/dM_ii = -1/B = -0.5; dL/dM_ij = diff_ij / (B (B - 1)) = diff_ij / 2
    assert torch.allclose(M.grad, torch.tensor([[[-0.5, 0.75], [1.25, -0.5]]]))


def test_fb_loss_sums_heads_and_ignores_target_diagonal() -> None:
    g = torch.Generator().manual_seed(0)
    M = torch.randn(2, 5, 5, generator=g)
    target = torch.randn(5, 5, generator=g)
    total = fb_loss(M, target, 0.9)[0]
    per_head = fb_loss(M[:1], target, 0.9)[0].item() + fb_loss(M[1:], target, 0.9)[0].item()
    assert total.item() == pytest.approx(per_head, rel=1e-5)
    t2 = target.clone()
    t2.diagonal().add_(100.0)  # the diagonal pairs carry the delta term only: the target's diagonal is unused
    assert fb_loss(M, t2, 0.9)[0].item() == pytest.approx(total.item(), rel=1e-6)
    with pytest.raises(TdflowError):
        fb_loss(M[0], target, 0.9)


def test_orthonormality_loss_by_hand() -> None:
    B = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    # Cov = B B^T = [[1,0,1],[0,1,1],[1,1,2]]; off-diagonal squares (6 of them): 0,1,0,1,1,1 -> mean 4/6
    # diagonal mean (1 + 1 + 2)/3 = 4/3 -> 4/6 - 8/3 = -2
    assert orthonormality_loss(B).item() == pytest.approx(-2.0)


def test_orthonormality_loss_estimates_frobenius_distance() -> None:
    """For B ~ N(0, Sigma): E[L_orth] = tr(Sigma^2) - 2 tr(Sigma) = ||Sigma - I||_F^2 - d."""
    g = torch.Generator().manual_seed(0)
    sig = torch.tensor([0.25, 1.0, 2.0, 3.0])
    draws = [orthonormality_loss(torch.randn(512, 4, generator=g) * sig.sqrt()) for _ in range(40)]
    est = torch.stack(draws).mean()
    exact = float(((sig - 1.0) ** 2).sum() - 4.0)
    assert est.item() == pytest.approx(exact, abs=0.15)


def test_reduce_ensemble_min_is_mean_minus_std() -> None:
    x = torch.tensor([[1.0, 5.0, -2.0], [3.0, 4.0, -6.0]])
    assert torch.equal(reduce_ensemble(x, "min"), torch.tensor([1.0, 4.0, -6.0]))
    mean, std = x.mean(0), x.std(0, unbiased=False)
    assert torch.allclose(reduce_ensemble(x, "min"), mean - std)
    assert torch.allclose(reduce_ensemble(x, "mean"), mean)
    with pytest.raises(TdflowError):
        reduce_ensemble(x, "max")


def test_actor_loss_by_hand() -> None:
    F_pi = torch.tensor([[[1.0, 0.0], [0.0, 2.0]], [[2.0, 1.0], [1.0, 1.0]]])  # 2 heads, B = 2, d = 2
    z = torch.tensor([[1.0, 1.0], [0.0, 1.0]])
    # F^T z per head: head 1 [1, 2], head 2 [3, 1]; min -> [1, 1]
    loss, q = actor_loss(F_pi, z, "min")
    assert torch.equal(q, torch.tensor([1.0, 1.0])) and loss.item() == pytest.approx(-1.0)
    loss, q = actor_loss(F_pi, z, "mean")
    assert loss.item() == pytest.approx(-(2.0 + 1.5) / 2)


def test_target_action_noise_is_clipped() -> None:
    g = torch.Generator().manual_seed(0)
    a = target_action(torch.zeros(4096, 2), noise=10.0, noise_clip=0.3, generator=g)
    assert a.abs().max().item() == pytest.approx(0.3)
    a = target_action(torch.full((64, 2), 0.95), noise=0.2, noise_clip=0.3, generator=g)
    assert a.max().item() <= 1.0  # then clipped to the action box
    assert torch.equal(target_action(torch.zeros(3, 2), 0.0, 0.3, g), torch.zeros(3, 2))


def test_reward_embedding_closed_form() -> None:
    B = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]])
    r = torch.tensor([2.0, 1.0, 0.0])
    # (2 * [1, 0] + 1 * [0, 2] + 0 * [1, 1]) / 3 = [2/3, 2/3]
    assert torch.allclose(reward_embedding(B, r), torch.tensor([2.0, 2.0]) / 3)
    with pytest.raises(TdflowError):
        reward_embedding(B, r[:2])


def test_orthonormality_error_extremes() -> None:
    d = 8
    orth = math.sqrt(d) * torch.eye(d).repeat(5, 1)  # each basis direction equally often: E[B B^T] = I
    assert orthonormality_error(orth) == pytest.approx(0.0, abs=1e-6)
    const = torch.full((40, d), 1.0)  # ||B|| = sqrt(d), collapsed onto one direction
    assert orthonormality_error(const) == pytest.approx(math.sqrt(d - 1), rel=1e-6)
