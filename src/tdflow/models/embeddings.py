"""Time embeddings (paper §7.1): sinusoidal features followed by a small mish MLP."""

from __future__ import annotations

import math
from typing import cast

import torch
from torch import nn

from tdflow.models.activations import Mish


def sinusoidal_embedding(t: torch.Tensor, dim: int, max_period: float = 10_000.0) -> torch.Tensor:
    """Transformer-style sinusoidal features of ``t`` ``(B,)`` -> ``(B, dim)``.

    ``t`` in [0, 1] is scaled by 1000 first, so the lowest frequencies still resolve the unit interval
    (flow time and diffusion level are both in [0, 1] here).
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = (1000.0 * t.float()).unsqueeze(-1) * freqs
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


def mlp(sizes: list[int], act: type[nn.Module] = Mish, final_act: bool = True) -> nn.Sequential:
    """``Linear -> act`` stack through ``sizes``; ``final_act`` keeps the activation after the last layer."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if final_act or i < len(sizes) - 2:
            layers.append(act())
    return nn.Sequential(*layers)


class TimeEmbedding(nn.Module):
    """Sinusoidal embedding of dim ``freq_dim`` then an MLP with widths ``hidden`` (paper: 256, (256, 256))."""

    def __init__(self, freq_dim: int = 256, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.freq_dim = freq_dim
        self.net = mlp([freq_dim, *hidden])
        self.out_dim = hidden[-1]

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        # Features in the weights' dtype, so a bf16 copy of the net runs without autocast.
        return self.net(sinusoidal_embedding(t, self.freq_dim).to(cast(nn.Linear, self.net[0]).weight.dtype))
