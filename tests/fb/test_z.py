"""z sampling: on the sphere of radius sqrt(d), uniform directions, goal_prob respected, seeded."""

from __future__ import annotations

import math

import pytest
import torch

from tdflow.errors import TdflowError


def _radii_ok(z: torch.Tensor, d: int) -> bool:
    return bool(torch.allclose(z.norm(dim=-1), torch.full((z.shape[0],), math.sqrt(d)), rtol=1e-5))


def test_uniform_z_on_sphere_and_isotropic(tiny_fb) -> None:
    d = tiny_fb.z_dim
    z = tiny_fb.sample_z_uniform(20_000, torch.Generator().manual_seed(0))
    assert z.shape == (20_000, d) and _radii_ok(z, d)
    # uniform on the sphere of radius sqrt(d): mean 0, E[z z^T] = I
    assert z.mean(0).abs().max().item() < 0.05
    cov = z.T @ z / z.shape[0]
    assert (cov - torch.eye(d)).abs().max().item() < 0.06


def test_project(tiny_fb) -> None:
    d = tiny_fb.z_dim
    z = torch.randn(7, d, generator=torch.Generator().manual_seed(1)) * 5.0
    p = tiny_fb.project(z)
    assert _radii_ok(p, d)
    assert torch.allclose(p / p.norm(dim=-1, keepdim=True), z / z.norm(dim=-1, keepdim=True), atol=1e-6)
    with pytest.raises(TdflowError):
        tiny_fb.project(torch.zeros(d))
    with pytest.raises(TdflowError):
        tiny_fb.project(torch.ones(d + 1))


def _goal_mask(fb, z: torch.Tensor, pool: torch.Tensor) -> torch.Tensor:
    """Rows of ``z`` that equal B(s) of some pool state."""
    b = fb.backward_rep(pool)
    dist = torch.cdist(z, b, compute_mode="donot_use_mm_for_euclid_dist")
    return dist.min(dim=1).values < 1e-4


@pytest.mark.parametrize("goal_prob", [0.0, 0.3, 1.0])
def test_goal_prob_respected(tiny_fb, maze_data, goal_prob) -> None:
    from tdflow.fb import FBModel

    t = tiny_fb
    fb = FBModel(t.forward_net, t.backward_net, t.actor, t.obs_mean, t.obs_std, "maze",
                 t.config.replace(goal_prob=goal_prob))
    pool = maze_data.next_obs[::400]  # 10 dataset states
    n = 4000
    z = fb.sample_z(n, torch.Generator().manual_seed(0), obs_pool=pool)
    assert z.shape == (n, fb.z_dim) and _radii_ok(z, fb.z_dim)
    frac = _goal_mask(fb, z, pool).float().mean().item()
    # binomial std at p = 0.3, n = 4000 is 0.007; 0.03 is > 4 std
    assert frac == pytest.approx(goal_prob, abs=0.03)


def test_sample_z_needs_pool_when_goal_prob_positive(tiny_fb) -> None:
    assert tiny_fb.config.goal_prob == 0.5
    with pytest.raises(TdflowError, match="obs_pool"):
        tiny_fb.sample_z(8, torch.Generator().manual_seed(0))
    with pytest.raises(TdflowError):
        tiny_fb.sample_z(8, torch.Generator().manual_seed(0), obs_pool=torch.zeros(3, 5))


def test_sample_z_is_seeded(tiny_fb, maze_data) -> None:
    pool = maze_data.next_obs[:100]
    a = tiny_fb.sample_z(64, torch.Generator().manual_seed(3), obs_pool=pool)
    b = tiny_fb.sample_z(64, torch.Generator().manual_seed(3), obs_pool=pool)
    c = tiny_fb.sample_z(64, torch.Generator().manual_seed(4), obs_pool=pool)
    assert torch.equal(a, b) and not torch.equal(a, c)
