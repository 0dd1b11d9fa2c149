"""Fixed-step solvers: the batched midpoint integrator with per-sample end times, DDIM, and the ODE
log-likelihood with exact or Hutchinson divergence (paper §2.3, §5.3, §8 items 3-4).

A *velocity function* is ``v(x, t) -> dx/dt`` with ``x`` of shape ``(B, d)`` and ``t`` of shape
``(B,)``; conditioning is closed over by the caller. Everything is plain tensor code with a Python
loop over a fixed number of steps, so there is no host synchronisation inside the loop and it can be
captured by CUDA graphs / ``torch.compile``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from tdflow.errors import TdflowError
from tdflow.paths.schedules import VPSchedule

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _as_times(t: float | torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Broadcast a scalar or ``(B,)`` time to a ``(B,)`` tensor on ``x``'s device."""
    if isinstance(t, torch.Tensor):
        return t.to(device=x.device, dtype=x.dtype).expand(x.shape[0])
    return torch.full((x.shape[0],), float(t), device=x.device, dtype=x.dtype)


def midpoint(
    v: VelocityFn,
    x_0: torch.Tensor,
    t_0: float | torch.Tensor,
    t_1: float | torch.Tensor,
    num_steps: int,
) -> torch.Tensor:
    """Integrate ``dx/dt = v(x, t)`` from ``t_0`` to ``t_1`` with ``num_steps`` midpoint (RK2) steps.

    ``t_0`` and ``t_1`` may differ per sample (shape ``(B,)``): each sample takes steps of its own size
    ``h_i = (t_1,i - t_0,i) / num_steps``. This is what TD²-CFM needs to integrate the target flow from 0
    to each sample's own ``t`` in 10 steps of ``t / 10``.

    Args:
        v: velocity function.
        x_0: ``(B, d)`` initial points.
        t_0, t_1: start and end times, scalars or ``(B,)``.
        num_steps: number of midpoint steps (each costs two evaluations of ``v``).

    Returns:
        ``(B, d)`` points at ``t_1``.
    """
    if num_steps < 1:
        raise TdflowError(f"num_steps must be >= 1, got {num_steps}")
    t0 = _as_times(t_0, x_0)
    h = (_as_times(t_1, x_0) - t0) / num_steps
    h_col = h.unsqueeze(-1)
    x = x_0
    for k in range(num_steps):
        t = t0 + k * h  # recomputed from k, so round-off does not accumulate
        x_mid = x + 0.5 * h_col * v(x, t)
        x = x + h_col * v(x_mid, t + 0.5 * h)
    return x


def velocity_and_divergence(
    v: VelocityFn,
    x: torch.Tensor,
    t: torch.Tensor,
    divergence: str = "exact",
    num_probes: int = 1,
    generator: torch.Generator | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Return ``v(x, t)`` ``(B, d)`` and its divergence ``tr(dv/dx)`` ``(B,)``.

    ``"exact"`` computes all ``d`` rows of the Jacobian with one vmapped vector-Jacobian product (cheap
    for the state dimensions here, d <= ~80). ``"hutchinson"`` averages ``eps^T J eps`` over
    ``num_probes`` Rademacher probes (unbiased, variance falls as 1/num_probes).
    """
    with torch.enable_grad():
        x = x.detach()
        out, vjp_fn = torch.func.vjp(lambda y: v(y, t), x)  # type: ignore[misc]  # 3-tuple only with has_aux
        d = x.shape[-1]
        if divergence == "exact":
            basis = torch.eye(d, device=x.device, dtype=out.dtype).unsqueeze(1).expand(d, *out.shape)
            (rows,) = torch.func.vmap(vjp_fn)(basis)  # rows[i] = e_i^T J, shape (d, B, d)
            div = torch.diagonal(rows, dim1=0, dim2=2).sum(-1)
        elif divergence == "hutchinson":
            if num_probes < 1:
                raise TdflowError(f"num_probes must be >= 1, got {num_probes}")
            eps = torch.randint(0, 2, (num_probes, *out.shape), generator=generator, device=x.device)
            eps = eps.to(out.dtype) * 2 - 1
            (eps_j,) = torch.func.vmap(vjp_fn)(eps)
            div = (eps_j * eps).sum(-1).mean(0)
        else:
            raise TdflowError(f"divergence must be 'exact' or 'hutchinson', got {divergence!r}")
    return out.detach(), div.detach()


def standard_normal_log_prob(x: torch.Tensor) -> torch.Tensor:
    """``log N(x; 0, I)`` summed over the last dim: ``(..., d) -> (...)``."""
    d = x.shape[-1]
    return -0.5 * (x**2).sum(-1) - 0.5 * d * math.log(2 * math.pi)


def ode_log_prob(
    v: VelocityFn,
    x_1: torch.Tensor,
    num_steps: int,
    divergence: str = "exact",
    num_probes: int = 1,
    generator: torch.Generator | None = None,
    t_start: float = 0.0,
) -> torch.Tensor:
    """Log-density of ``x_1`` under the flow ``dx/dt = v`` from ``N(0, I)`` at ``t_start`` to ``t = 1``.

    Solves the instantaneous change-of-variables IVP (paper eq. 24) backward from ``t = 1`` with
    midpoint steps: ``d/dt [x, l] = [v, tr(dv/dx)]``, ``l(1) = 0``; then
    ``log p_1(x_1) = log N(x(t_start)) + l(t_start)``.

    Args:
        v: velocity function of the flow.
        x_1: ``(B, d)`` points to evaluate.
        num_steps: midpoint steps for the backward solve.
        divergence: ``"exact"`` or ``"hutchinson"``.
        t_start: time of the source; 0 for flows.

    Returns:
        ``(B,)`` log-densities.
    """
    h = -(1.0 - t_start) / num_steps
    x = x_1.detach()
    ell = torch.zeros(x.shape[0], device=x.device, dtype=x.dtype)
    for k in range(num_steps):
        t = _as_times(1.0 + k * h, x)
        with torch.no_grad():
            x_mid = x + 0.5 * h * v(x, t)
        dx, div = velocity_and_divergence(v, x_mid, t + 0.5 * h, divergence, num_probes, generator)
        x = x + h * dx
        ell = ell + h * div
    return standard_normal_log_prob(x) + ell


EpsFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def ddim_sample(
    eps_fn: EpsFn,
    x_T: torch.Tensor,
    schedule: VPSchedule,
    num_steps: int,
    stop_step: torch.Tensor | None = None,
    clip_x0: float | None = None,
    spacing: str = "uniform",
    order: int = 1,
    tau_end: torch.Tensor | None = None,
) -> torch.Tensor:
    """Deterministic DDIM (eta = 0) from noise ``x_T`` ``(B, d)``, first or second order.

    ``eps_fn(x, tau)`` predicts the noise at levels ``tau`` ``(B,)``. Each step forms the clean-data
    prediction ``x0 = (x - sqrt(1 - ab) eps) / sqrt(ab)`` and moves to the next level along the DDIM
    update ``x' = sqrt(ab') D + sqrt(1 - ab') (x - sqrt(ab) D) / sqrt(1 - ab)``: ``D = x0`` for
    ``order=1`` (DDIM) and, for ``order=2``, the multistep extrapolation of the last two ``x0``
    predictions in log-SNR (DPM-Solver++(2M), Lu et al. 2022), which costs no extra network call.
    The step that lands on ``tau = 0`` is always first order (it returns the clean prediction).

    ``clip_x0`` clamps each step's clean-data prediction to ``[-clip_x0, clip_x0]`` (in the GHM's
    normalised units), the usual guard against the ``1/sqrt(alpha_bar)`` amplification at high noise.

    The levels: ``schedule.ddim_grid(num_steps, spacing=spacing)`` from 1 to 0, or with ``tau_end``
    ``(B,)`` per-sample grids ``schedule.partial_grid`` from 1 down to each ``tau_end`` (TD²-DD's
    continuous bootstrap level). With ``stop_step`` ``(B,)`` of integers in ``[0, num_steps]``, sample
    ``i`` stops after ``stop_step[i]`` steps of the shared grid, at level ``grid[stop_step[i]]`` (the
    paper's TD²-DD bootstrap on the DDIM sub-grid).
    """
    if order not in (1, 2):
        raise TdflowError(f"DDIM order must be 1 or 2, got {order!r}")
    b = x_T.shape[0]
    if tau_end is None:
        grid = schedule.ddim_grid(num_steps, x_T.device, x_T.dtype, spacing)[:, None].expand(-1, b)
    else:
        grid = schedule.partial_grid(tau_end.to(x_T.dtype), num_steps, spacing)
    ab = torch.where(grid > 0, schedule.alpha_bar(grid), torch.ones_like(grid))  # tau = 0 is clean data
    sqrt_ab, sqrt_1m = ab.sqrt().unsqueeze(-1), (1 - ab).sqrt().unsqueeze(-1)
    log_snr = torch.log(sqrt_ab / sqrt_1m.clamp_min(1e-30))  # half the log-SNR; only differences are used
    x = x_T
    x0_prev: torch.Tensor | None = None
    last = num_steps if stop_step is None else int(stop_step.max())
    for k in range(last):
        eps = eps_fn(x, grid[k])
        x0_hat = (x - sqrt_1m[k] * eps) / sqrt_ab[k]
        if clip_x0 is not None:
            x0_hat = x0_hat.clamp(-clip_x0, clip_x0)
        d_hat = x0_hat
        if order == 2 and x0_prev is not None:
            h, h_prev = log_snr[k + 1] - log_snr[k], log_snr[k] - log_snr[k - 1]
            # D = x0 + (x0 - x0_prev) / (2 r), r = h_prev / h; zero-length steps (a grid ending at
            # tau = 1) and the step onto clean data stay first order.
            ok = (h_prev > 0) & (grid[k + 1] > 0).unsqueeze(-1)
            coef = torch.where(ok, h / (2 * torch.where(ok, h_prev, torch.ones_like(h_prev))), torch.zeros_like(h))
            d_hat = x0_hat + coef * (x0_hat - x0_prev)
        x0_prev = x0_hat
        x_next = sqrt_ab[k + 1] * d_hat + sqrt_1m[k + 1] * (x - sqrt_ab[k] * d_hat) / sqrt_1m[k]
        x = x_next if stop_step is None else torch.where((stop_step > k).unsqueeze(-1), x_next, x)
    return x
