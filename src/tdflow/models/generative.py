"""Residual MLPs with FiLM conditioning for the GAN and VAE baselines (paper Tables 6-7)."""

from __future__ import annotations

import torch
from torch import nn

from tdflow.models.activations import Mish
from tdflow.models.embeddings import mlp
from tdflow.models.vector_field import FiLMBlock, NetConfig


class ResMLP(nn.Module):
    """``f(x | c)``: ``(B, in_dim), (B, cond_dim) -> (B, out_dim)``; FiLM residual blocks, no time input."""

    state_dim: int  # set by the GAN on its generator: the width of its noise input

    def __init__(self, in_dim: int, out_dim: int, cond_dim: int, cfg: NetConfig = NetConfig(),
                 act: type[nn.Module] = Mish):
        super().__init__()
        w = list(cfg.widths)
        self.cond = mlp([cond_dim, *cfg.cond_widths], act=act)
        self.inp = nn.Linear(in_dim, w[0])
        self.blocks = nn.ModuleList([FiLMBlock(a, b, act=act) for a, b in zip([w[0], *w[:-1]], w)])
        self._film_sizes = [2 * b for b in w]
        self.film = nn.Linear(cfg.cond_widths[-1], sum(self._film_sizes))
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        self.out = nn.Linear(w[-1], out_dim)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        film = self.film(self.cond(cond)).split(self._film_sizes, dim=-1)
        h = self.inp(x)
        for blk, f in zip(self.blocks, film):
            h = blk(h, f)
        return self.out(h)
