"""Candidate embeddings for GPI: ``{w_r} ∪ {K − 1 draws from D(W)}`` (paper eq. 15, §6.2).

Every candidate lies on FB's embedding sphere ``W = S^{d−1}(√d)``; row 0 is always the task embedding
``w_r`` (projected onto the sphere, spec §9 item 11: the FB actor and the policy-conditioned GHM were
only ever trained on sphere points, so an off-sphere ``w_r`` would be an extrapolation for both). The
three ``D(W)`` of the paper:

* ``random``: uniform on the sphere (``fb.sample_z_uniform``);
* ``local``: ``w_r`` perturbed by the uniform distribution, ``project(w_r + U[−σ, σ]^d)`` with
  ``σ = local_scale`` (default 1.0). On the sphere of radius √d a coordinate has RMS 1, so σ = 1 adds
  a perturbation of norm ``σ √(d/3)`` ≈ 0.58 ‖w_r‖: the candidates sit at a cosine similarity of
  about ``1/√(1 + σ²/3)`` ≈ 0.87 (about 30°) from ``w_r``, whatever ``d``. σ → 0 gives copies of
  ``w_r``; σ ≫ 1 approaches ``random``;
* ``train``: FB's own training distribution (``fb.sample_z(n, generator, obs_pool)``; in the maze half of
  it are goal embeddings ``B(s)`` of dataset states, Table 8), with the dataset's observations as
  ``obs_pool``.

Whether the draws are renewed at every planning step is the planner's choice (``redraw``, see
``docs/planning.md``): the default is a fresh draw every planning step.
"""

from __future__ import annotations

from typing import Any

import torch

from tdflow.errors import TdflowError
from tdflow.planning.base import FBLike

CANDIDATE_KINDS = ("random", "local", "train")


def check_kind(kind: str) -> str:
    """``kind`` if it names a candidate distribution D(W), else a one-line TdflowError."""
    if kind not in CANDIDATE_KINDS:
        raise TdflowError(f"unknown candidate distribution {kind!r}; "
                          f"choose from {', '.join(CANDIDATE_KINDS)}")
    return kind


def project_w_r(fb: FBLike, w_r: Any) -> torch.Tensor:
    """``w_r`` ``(z_dim,)`` (or ``(1, z_dim)``) as a float32 tensor on FB's sphere -> ``(z_dim,)``."""
    w = torch.as_tensor(w_r, dtype=torch.float32).reshape(-1)
    if w.shape != (int(fb.z_dim),):
        got = tuple(torch.as_tensor(w_r).shape)
        raise TdflowError(f"w_r must have shape ({fb.z_dim},) for this FB model, got {got}")
    if not torch.isfinite(w).all() or float(w.norm()) == 0.0:
        raise TdflowError("w_r must be a finite, non-zero vector (did the reward inference see any reward?)")
    return fb.project(w[None])[0].float()


def draw_candidates(kind: str, fb: FBLike, w_r: torch.Tensor, k: int, generator: torch.Generator,
                    obs_pool: torch.Tensor | None = None, local_scale: float = 1.0) -> torch.Tensor:
    """``K`` candidate embeddings ``(k, z_dim)``: row 0 is ``w_r``, rows 1.. are draws from D(W).

    Args:
        kind: ``"random"``, ``"local"`` or ``"train"`` (see the module docstring).
        fb: the FB model (``z_dim``, ``project``, ``sample_z``, ``sample_z_uniform``).
        w_r: ``(z_dim,)`` task embedding, already on the sphere (:func:`project_w_r`).
        k: number of candidates including ``w_r`` (``k >= 1``).
        generator: the random stream of these draws (one per episode in the planners).
        obs_pool: ``(N, obs_dim)`` dataset observations for ``train`` (FB's goal embeddings ``B(s)``).
        local_scale: σ of the ``local`` perturbation ``U[−σ, σ]^d``.

    Returns:
        ``(k, z_dim)`` float32, every row of norm ``√z_dim``.
    """
    check_kind(kind)
    if k < 1:
        raise TdflowError(f"the number of candidates must be >= 1, got {k}")
    n = k - 1
    if n == 0:
        return w_r[None].clone()
    if kind == "random":
        draws = fb.sample_z_uniform(n, generator)
    elif kind == "local":
        if not local_scale > 0.0:
            raise TdflowError(f"local_scale must be > 0, got {local_scale!r}")
        noise = (torch.rand(n, w_r.shape[0], generator=generator) * 2.0 - 1.0) * float(local_scale)
        draws = fb.project(w_r[None] + noise)
    else:
        draws = fb.sample_z(n, generator, obs_pool=obs_pool)
    draws = torch.as_tensor(draws, dtype=torch.float32).reshape(n, -1)
    if draws.shape[1] != w_r.shape[0]:
        raise TdflowError(f"D(W) = {kind!r} returned embeddings of width {draws.shape[1]}, "
                          f"expected {w_r.shape[0]}")
    return torch.cat([w_r[None], draws.to(w_r.device)])
