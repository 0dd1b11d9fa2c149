"""The reference TD²-CFM step (``tdflow.bench.reference``) against the real one: with the same weights
and the same noise they compute the same field, the same bootstrap target and the same loss/gradient."""

from __future__ import annotations

import torch

from tdflow.bench.reference import (
    ReferenceField,
    ReferenceTrainer,
    reference_bootstrap,
    reference_from_field,
    reference_loss,
)
from tdflow.config import TINY_NET
from tdflow.methods.flow import field_fn
from tdflow.methods.td2_cfm import td2_cfm_loss
from tdflow.models.vector_field import VectorField
from tdflow.paths.affine import CondOTPath
from tdflow.paths.solvers import midpoint

DS, DA, B = 3, 2, 16


# Tolerance: both nets run in float32 and the two integrators compute the evaluation times differently
# (t * s_k against k * t / 10), which differ by ~1 ulp; the time embedding multiplies t by 1000, so the
# field values differ by ~1e-5 relative. Each test also checks that a real discrepancy (a different
# number of ODE steps, a different time) is orders of magnitude above this tolerance.
REL = 1e-4


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """``|a - b| / |b|`` in the Frobenius norm."""
    return float((a - b).detach().norm() / b.detach().norm())


def _field(seed: int) -> VectorField:
    """A VectorField with every weight random (the FiLM maps start at zero; make them matter)."""
    g = torch.Generator().manual_seed(seed)
    vf = VectorField(DS, DS + DA, TINY_NET)
    with torch.no_grad():
        for p in vf.parameters():
            p.copy_(0.15 * torch.randn(p.shape, generator=g))
    return vf


def _inputs(seed: int = 1) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return {"cond": r(B, DS + DA), "next_cond": r(B, DS + DA), "next_obs": r(B, DS),
            "t": torch.rand(B, generator=g), "x0_one": r(B, DS), "x0_boot": r(B, DS)}


def test_reference_field_computes_the_same_function():
    vf = _field(0)
    ref = reference_from_field(vf)
    x = _inputs()
    out_real, out_ref = vf(x["x0_one"], x["t"], x["cond"]), ref(x["x0_one"], x["t"], x["cond"])
    assert out_real.abs().mean() > 0.1  # not a trivial zero field
    assert rel_err(out_ref, out_real) < REL
    assert rel_err(ref(x["x0_one"], x["t"] * 0.99, x["cond"]), out_real) > 100 * REL  # sensitive to t


def test_bootstrap_target_matches_midpoint_with_per_sample_end_time():
    """odeint midpoint of dx/ds = t v(x, t s) on [0, 1] == the real midpoint from 0 to t in steps of t/10."""
    vf = _field(0)
    ref = reference_from_field(vf)
    x = _inputs()
    with torch.no_grad():
        v = field_fn(vf, x["next_cond"])
        x_real = midpoint(v, x["x0_boot"], 0.0, x["t"], 10)
        u_real = v(x_real, x["t"])
        x_ref, u_ref = reference_bootstrap(ref, x["next_cond"], x["t"], x["x0_boot"], 10)
    assert (x_real - x["x0_boot"]).abs().mean() > 0.05  # the integration moved the points
    assert rel_err(x_ref, x_real) < REL and rel_err(u_ref, u_real) < REL
    with torch.no_grad():
        x_coarse, _ = reference_bootstrap(ref, x["next_cond"], x["t"], x["x0_boot"], 5)
    assert rel_err(x_coarse, x_real) > 100 * REL  # 5 steps instead of 10 is far outside the tolerance


def test_reference_loss_and_gradient_equal_the_real_loss():
    online, target = _field(0), _field(2)
    ref_on, ref_tg = reference_from_field(online), reference_from_field(target)
    x, gamma = _inputs(), 0.9
    loss_real, _ = td2_cfm_loss(field_fn(online, x["cond"], repeat=2), field_fn(target, x["next_cond"]),
                                CondOTPath(), x["next_obs"], x["t"], x["x0_one"], x["x0_boot"], gamma, 10)
    loss_ref = reference_loss(ref_on, ref_tg, x["cond"], x["next_cond"], x["next_obs"], x["t"], x["x0_one"],
                              x["x0_boot"], gamma, 10)
    assert rel_err(loss_ref, loss_real) < REL
    loss_real.backward()
    loss_ref.backward()
    for name in ("out.weight", "down.0.lin1.weight", "cond.0.weight"):
        g_real = dict(online.named_parameters())[name].grad
        g_ref = dict(ref_on.named_parameters())[name].grad
        assert rel_err(g_ref, g_real) < REL, name
    # The FiLM gradient of the reference is the real film_t / film_c gradients side by side.
    film_grad = torch.cat([online.film_t.weight.grad, online.film_c.weight.grad], 1)
    assert rel_err(ref_on.film.weight.grad, film_grad) < REL


def test_reference_trainer_step_updates_online_and_ema_target():
    g = torch.Generator().manual_seed(0)
    data = [torch.randn(64, d, generator=g) for d in (DS, DA, DS, DA)]
    torch.manual_seed(0)
    tr = ReferenceTrainer(ReferenceField(DS, DS + DA, TINY_NET), *data, batch_size=16, gamma=0.9, ema=0.5, lr=1e-2)
    before_on = [p.detach().clone() for p in tr.online.parameters()]
    before_tg = [p.detach().clone() for p in tr.target.parameters()]
    loss = tr.train_step()
    assert torch.isfinite(loss) and loss > 0
    moved = [not torch.equal(a, p) for a, p in zip(before_on, tr.online.parameters())]
    assert any(moved)
    for tb, ta, on in zip(before_tg, tr.target.parameters(), tr.online.parameters()):
        torch.testing.assert_close(ta, 0.5 * tb + 0.5 * on.detach())
