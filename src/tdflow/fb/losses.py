"""FB losses and z utilities as pure functions (explicit inputs, explicit generators), tested by hand.

Notation: a minibatch of ``B`` rows ``(s_i, a_i, s'_i)`` with one ``z_i`` per row; ``n`` forward heads;
``d`` the embedding dim. ``M_k[i, j] = F_k(s_i, a_i, z_i)^T B(s'_j)`` and the target
``Mbar[i, j] = reduce_k Fbar_k(s'_i, a'_i, z_i)^T Bbar(s'_j)`` with ``a'_i = pi(s'_i, z_i)`` + clipped noise.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from tdflow.errors import TdflowError


def project(z: torch.Tensor) -> torch.Tensor:
    """Radial projection onto the sphere of radius ``sqrt(d)``: ``sqrt(d) * z / ||z||``; ``(..., d)``."""
    if z.ndim == 0 or z.shape[-1] < 1:
        raise TdflowError(f"project: z must have a last dim d >= 1, got shape {tuple(z.shape)}")
    norm = z.norm(dim=-1, keepdim=True)
    if not bool((norm > 0).all()):
        raise TdflowError("project: z = 0 has no direction and cannot be put on the sphere")
    return math.sqrt(z.shape[-1]) * z / norm


def sample_sphere(n: int, d: int, generator: torch.Generator) -> torch.Tensor:
    """``n`` i.i.d. draws, uniform on the sphere of radius ``sqrt(d)`` in R^d: ``(n, d)``.

    A standard Gaussian is rotation invariant, so its direction is uniform on the sphere.
    """
    if int(n) < 0:
        raise TdflowError(f"sample_z: n must be >= 0, got {n}")
    g = torch.randn(int(n), d, generator=generator, device=generator.device)
    return math.sqrt(d) * torch.nn.functional.normalize(g, dim=-1)


def sample_training_z(
    n: int,
    d: int,
    goal_prob: float,
    generator: torch.Generator,
    backward: Callable[[torch.Tensor], torch.Tensor] | None = None,
    obs_pool: torch.Tensor | None = None,
) -> torch.Tensor:
    """FB's training prior over z: ``(n, d)`` on the sphere of radius ``sqrt(d)``.

    Each row independently is, with probability ``goal_prob``, ``project(B(s))`` for ``s`` drawn uniformly
    (with replacement) from ``obs_pool`` ``(P, ds)``, else uniform on the sphere. ``backward`` maps
    ``(m, ds) -> (m, d)`` (no gradient is taken). The draws, in order: ``n`` sphere Gaussians, ``n``
    uniforms (the goal coin), ``n`` pool indices (only if ``goal_prob > 0``).
    """
    z = sample_sphere(n, d, generator)
    if goal_prob <= 0.0 or n == 0:
        return z
    if backward is None or obs_pool is None:
        raise TdflowError(f"sample_z: goal_prob is {goal_prob} > 0, so obs_pool (dataset states) is needed")
    if obs_pool.ndim != 2 or obs_pool.shape[0] == 0:
        raise TdflowError(f"sample_z: obs_pool must be a non-empty (P, obs_dim) array, "
                          f"got {tuple(obs_pool.shape)}")
    dev = generator.device
    goal = torch.rand(n, generator=generator, device=dev) < goal_prob
    idx = torch.randint(obs_pool.shape[0], (n,), generator=generator, device=dev)
    sel = goal.nonzero().squeeze(-1)
    if sel.numel():
        with torch.no_grad():
            zb = project(backward(obs_pool[idx[sel].to(obs_pool.device)]).float()).to(z.device)
        z = z.clone()
        z[sel.to(z.device)] = zb
    return z


def reduce_ensemble(x: torch.Tensor, how: str) -> torch.Tensor:
    """``min`` or ``mean`` over the ensemble dim 0: ``(n, ...) -> (...)``.

    For two heads ``min(x_1, x_2) = mean - |x_1 - x_2| / 2`` = mean minus the (population) std, so
    ``min`` is also the "mean - 1 std" pessimism of the FB-CPR line.
    """
    if how == "min":
        return x.min(dim=0).values
    if how == "mean":
        return x.mean(dim=0)
    raise TdflowError(f"unknown ensemble reduction {how!r}; choose min or mean")


def target_action(
    pi_next: torch.Tensor, noise: float, noise_clip: float, generator: torch.Generator
) -> torch.Tensor:
    """TD3 target smoothing ``clip(pi(s', z) + clip(noise * N(0, I), -c, c), -1, 1)``: ``(B, da)``."""
    eps = torch.randn(pi_next.shape, generator=generator, device=pi_next.device, dtype=pi_next.dtype) * noise
    return (pi_next + eps.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0)


def fb_loss(
    M: torch.Tensor, target_M: torch.Tensor, gamma: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The FB temporal-difference loss, summed over the forward heads.

    ``L = sum_k [ 1/2 * mean_{i != j} (M_k[i, j] - gamma * Mbar[i, j])^2 - mean_i M_k[i, i] ]``

    This is the sample form of the Bellman residual of ``M(s, a, ds') = F^T B(s') rho(ds')`` against
    ``delta_{s'}(ds') + gamma * P^pi M`` (Touati & Ollivier 2021, eq. 11): the diagonal pairs carry the
    ``delta`` term, the off-diagonal ones (independent ``s'_j ~ rho``) the squared residual.

    Args:
        M: ``(n, B, B)``, with gradient. target_M: ``(B, B)`` (no gradient).

    Returns:
        ``(loss, offdiag, diag)``: the scalar loss and its two parts (summed over heads).
    """
    if M.ndim != 3 or M.shape[1] != M.shape[2] or target_M.shape != M.shape[1:]:
        raise TdflowError(f"fb_loss: expected M (n, B, B) and target (B, B), got {tuple(M.shape)}, "
                          f"{tuple(target_M.shape)}")
    diff = M - gamma * target_M.unsqueeze(0)
    offdiag = 0.5 * _offdiag_mean_sq(diff).sum()
    diag = -torch.diagonal(M, dim1=1, dim2=2).mean(dim=1).sum()
    return offdiag + diag, offdiag, diag


def _offdiag_mean_sq(x: torch.Tensor) -> torch.Tensor:
    """``mean_{i != j} x[..., i, j]^2`` of square matrices ``(..., b, b)`` -> ``(...)``.

    A multiply by the off-diagonal 0/1 matrix: boolean-mask indexing cost a quarter of a cpu-preset step
    on one core (measured), and subtracting the diagonal from the full sum loses precision when the
    diagonal dominates (it does: M_ii >> M_ij).
    """
    b = x.shape[-1]
    off = 1.0 - torch.eye(b, dtype=x.dtype, device=x.device)
    return (x * off).square().sum(dim=(-2, -1)) / (b * (b - 1))


def orthonormality_loss(B: torch.Tensor) -> torch.Tensor:
    """Touati et al. 2023's orthonormality regulariser on ``B`` ``(b, d)``, rows ``B(s_i)``, ``s_i ~ rho``:

    ``L_orth = mean_{i != j} (B_i^T B_j)^2 - 2 * mean_i B_i^T B_i``,

    an unbiased estimate of ``||E_rho[B B^T] - I_d||_F^2 - d`` (independent ``s_i, s_j`` for ``i != j``).
    With ``||B|| = sqrt(d)`` the second term is the constant ``-2d``; it is kept so the function is the
    estimator for any ``B``. (The later FB-CPR code halves both terms; we keep the 2023 form.)
    """
    if B.ndim != 2 or B.shape[0] < 2:
        raise TdflowError(f"orthonormality_loss: expected B (b >= 2, d), got {tuple(B.shape)}")
    cov = B @ B.T
    return _offdiag_mean_sq(cov) - 2.0 * torch.diagonal(cov).mean()


def actor_loss(
    F_pi: torch.Tensor, z: torch.Tensor, reduction: str = "min"
) -> tuple[torch.Tensor, torch.Tensor]:
    """``-mean_i reduce_k F_k(s_i, pi(s_i, z_i), z_i)^T z_i``; F_pi ``(n, B, d)``, z ``(B, d)``.

    Returns ``(loss, Q)`` with ``Q`` the reduced ``(B,)`` values (detach for logging).
    """
    q = reduce_ensemble((F_pi * z.unsqueeze(0)).sum(-1), reduction)
    return -q.mean(), q


def reward_embedding(B_next: torch.Tensor, reward: torch.Tensor) -> torch.Tensor:
    """``w_r = E[B(s') r(s')]`` estimated by ``mean_i B(s'_i) r_i`` (before projection).

    ``(b, d)``, ``(b,)`` -> ``(d,)``.
    """
    if B_next.ndim != 2 or reward.ndim != 1 or reward.shape[0] != B_next.shape[0]:
        raise TdflowError(f"infer_z: expected B (N, d) and rewards (N,), got {tuple(B_next.shape)}, "
                          f"{tuple(reward.shape)}")
    return (B_next * reward.to(B_next.dtype).unsqueeze(-1)).mean(dim=0)


def orthonormality_error(B: torch.Tensor) -> float:
    """``||C - I_d||_F / sqrt(d)``, ``C = (1/N) sum_n B(s_n) B(s_n)^T`` the ``d x d`` second moment on data.

    0 for an orthonormal ``B`` (``E[B B^T] = I``); ``sqrt(d - 1)`` for a constant ``B`` (collapse) with
    ``||B|| = sqrt(d)``; about ``sqrt(d / N)`` from sampling noise alone for an ideal ``B``. ``B`` ``(N, d)``.
    """
    if B.ndim != 2 or B.shape[0] < 1:
        raise TdflowError(f"orthonormality_error: expected B (N, d), got {tuple(B.shape)}")
    b = B.double()
    c = b.T @ b / b.shape[0]
    eye = torch.eye(b.shape[1], dtype=c.dtype, device=c.device)
    return float(torch.linalg.matrix_norm(c - eye) / math.sqrt(b.shape[1]))
