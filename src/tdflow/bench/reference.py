"""A plain reference implementation of the TD²-CFM train step, for ``tdflow bench speed``.

It is written the way a first implementation would be, so the real path can be measured against it:

- fp32 only, no autocast;
- the vector field is a straightforward module with the same architecture and size as
  :class:`tdflow.models.vector_field.VectorField` (U-Net MLP, FiLM on a non-affine LayerNorm), but the
  FiLM parameters are recomputed from ``concat(time_emb, cond_emb)`` by one Linear on every call (no
  caching of the condition part) and it uses ``torch.nn.Mish``;
- the bootstrap integration is done by ``torchdiffeq.odeint(method="midpoint")`` over one shared grid
  ``s`` in [0, 1] with time rescaling: ``x(s)`` is the flow at time ``t·s``, so
  ``dx/ds = t · v(x, t·s)`` and each sample reaches its own ``t`` at ``s = 1``;
- no fusion: the online network runs the one-step and the bootstrap rows in two separate passes, the
  EMA target update is a Python loop over parameters.

Because the parameterisation is the same, :func:`reference_from_field` copies a real ``VectorField``'s
weights into a :class:`ReferenceField` (the FiLM weight is the concatenation ``[film_t | film_c]``),
which lets the tests check that both implementations compute the same target and loss given the same
weights and the same noise.
"""

from __future__ import annotations

import copy
import math
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn
from torchdiffeq import odeint

from tdflow.models.vector_field import NetConfig, VectorField


def _mlp(sizes: list[int]) -> nn.Sequential:
    """``Linear -> Mish`` through ``sizes`` (Mish after every Linear, as in the paper's MLPs)."""
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.Mish()]
    return nn.Sequential(*layers)


def _sinusoidal(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal features of ``1000 t`` (``(B,) -> (B, dim)``), cos then sin, max period 10^4."""
    half = dim // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = 1000.0 * t.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return emb if dim % 2 == 0 else torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)


class _Time(nn.Module):
    def __init__(self, freq_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        self.freq_dim = freq_dim
        self.net = _mlp([freq_dim, *hidden])

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        return self.net(_sinusoidal(t, self.freq_dim))


class _Block(nn.Module):
    """``x -> Linear -> LN (no affine) * (1 + scale) + shift -> mish -> Linear`` plus a skip."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.lin1, self.lin2 = nn.Linear(in_dim, out_dim), nn.Linear(out_dim, out_dim)
        self.skip = nn.Identity() if in_dim == out_dim else nn.Linear(in_dim, out_dim, bias=False)
        self.act = nn.Mish()

    def forward(self, x: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        h = F.layer_norm(self.lin1(x), (self.lin1.out_features,))
        return self.lin2(self.act(h * (1.0 + scale) + shift)) + self.skip(x)


class ReferenceField(nn.Module):
    """Plain U-Net MLP ``v(x, t | c)``: ``(B, d), (B,), (B, cond_dim) -> (B, d)``; FiLM recomputed per call."""

    def __init__(self, state_dim: int, cond_dim: int, cfg: NetConfig = NetConfig()):
        super().__init__()
        w = list(cfg.widths)
        self.time = _Time(cfg.time_freq_dim, cfg.time_widths)
        self.cond = _mlp([cond_dim, *cfg.cond_widths])
        self.inp = nn.Linear(state_dim, w[0])
        ins = [w[0], *w[:-1]]
        self.down = nn.ModuleList([_Block(a, b) for a, b in zip(ins, w)])
        self.up = nn.ModuleList([_Block(2 * b, a) for a, b in zip(ins[::-1], w[::-1])])
        self.film = nn.Linear(cfg.time_widths[-1] + cfg.cond_widths[-1], 2 * (sum(w) + sum(ins)))
        self.out = nn.Linear(w[0], state_dim)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        film = self.film(torch.cat([self.time(t), self.cond(cond)], dim=-1))
        h, skips, k = self.inp(x), [], 0
        for blk in cast("list[_Block]", self.down):
            n = blk.lin1.out_features
            h = blk(h, film[:, k : k + n], film[:, k + n : k + 2 * n])
            skips.append(h)
            k += 2 * n
        for blk in cast("list[_Block]", self.up):
            n = blk.lin1.out_features
            h = blk(torch.cat([h, skips.pop()], dim=-1), film[:, k : k + n], film[:, k + n : k + 2 * n])
            k += 2 * n
        return self.out(h)


def reference_from_field(field: VectorField) -> ReferenceField:
    """A :class:`ReferenceField` computing the same function as ``field`` (weights copied)."""
    ref = ReferenceField(field.state_dim, field.cond_dim, field.cfg).to(field.inp.weight.device)
    src = field.state_dict()
    dst = {k: v for k, v in src.items() if not k.startswith("film_")}
    # film(concat(time, cond)) = film_t(time) + film_c(cond): the weights side by side, film_t's bias.
    dst["film.weight"] = torch.cat([src["film_t.weight"], src["film_c.weight"]], dim=1)
    dst["film.bias"] = src["film_t.bias"]
    ref.load_state_dict(dst)
    return ref


def reference_bootstrap(target: ReferenceField, next_cond: torch.Tensor, t: torch.Tensor, x0_boot: torch.Tensor,
                        num_steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Target flow integrated from ``x0_boot`` ``(B, d)`` at time 0 to each sample's ``t`` ``(B,)``.

    ``torchdiffeq.odeint`` midpoint over the shared grid ``s = 0, 1/num_steps, ..., 1`` of
    ``dx/ds = t · v(x, t·s)``. Returns ``x_boot`` and the target velocity ``v(x_boot, t)``, both ``(B, d)``.
    """
    t_col = t[:, None]

    def rescaled(s: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return t_col * target(x, t * s, next_cond)

    grid = torch.linspace(0.0, 1.0, num_steps + 1, device=x0_boot.device)
    x_boot = odeint(rescaled, x0_boot, grid, method="midpoint")[-1]
    return x_boot, target(x_boot, t, next_cond)


def reference_loss(online: ReferenceField, target: ReferenceField, cond: torch.Tensor, next_cond: torch.Tensor,
                   next_obs: torch.Tensor, t: torch.Tensor, x0_one: torch.Tensor, x0_boot: torch.Tensor,
                   gamma: float, num_steps: int) -> torch.Tensor:
    """TD²-CFM loss (eq. 9, linear path, deterministic ``(1-γ)/γ`` weighting) with explicit noise.

    ``cond``/``next_cond`` ``(B, cond_dim)`` are ``(S, A)`` and ``(S', π(S'))``; ``next_obs`` ``(B, d)``.
    """
    tt = t[:, None]
    x_t, u_one = tt * next_obs + (1.0 - tt) * x0_one, next_obs - x0_one
    with torch.no_grad():
        x_boot, u_boot = reference_bootstrap(target, next_cond, t, x0_boot, num_steps)
    l_one = ((online(x_t, t, cond) - u_one) ** 2).sum(-1)
    l_boot = ((online(x_boot, t, cond) - u_boot) ** 2).sum(-1)
    return ((1.0 - gamma) * l_one + gamma * l_boot).mean()


class ReferenceTrainer:
    """The reference TD²-CFM step: sample a batch, loss, AdamW step, EMA update (parameter loop).

    Args:
        field: the online network (its deep copy is the target).
        obs, action, next_obs, next_action: ``(N, ·)`` normalised transitions on the training device.
        gamma, ema, lr: as in :class:`tdflow.training.trainer.Trainer`. num_steps: bootstrap ODE steps.
    """

    def __init__(self, field: ReferenceField, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor,
                 next_action: torch.Tensor, batch_size: int, gamma: float, ema: float = 1e-3, lr: float = 1e-4,
                 num_steps: int = 10, seed: int = 0):
        self.online, self.target = field, copy.deepcopy(field).requires_grad_(False)
        self.data = (obs, action, next_obs, next_action)
        self.batch_size, self.gamma, self.ema, self.num_steps = batch_size, gamma, ema, num_steps
        self.opt = torch.optim.AdamW(field.parameters(), lr=lr, eps=1e-4, weight_decay=1e-3)
        self.generator = torch.Generator(device=obs.device).manual_seed(seed)

    def train_step(self) -> torch.Tensor:
        """One gradient step; returns the detached loss."""
        obs, action, next_obs, next_action = self.data
        g, dev = self.generator, obs.device
        idx = torch.randint(0, obs.shape[0], (self.batch_size,), generator=g, device=dev)
        s, a, s1, a1 = obs[idx], action[idx], next_obs[idx], next_action[idx]
        t = torch.rand(self.batch_size, generator=g, device=dev)
        x0_one = torch.randn(s1.shape, generator=g, device=dev)
        x0_boot = torch.randn(s1.shape, generator=g, device=dev)
        loss = reference_loss(self.online, self.target, torch.cat([s, a], -1), torch.cat([s1, a1], -1), s1, t,
                              x0_one, x0_boot, self.gamma, self.num_steps)
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            for p_bar, p in zip(self.target.parameters(), self.online.parameters()):
                p_bar.mul_(1.0 - self.ema).add_(p, alpha=self.ema)
        return loss.detach()
