"""Layers of ``n`` independent networks evaluated together (TD3's twin critics, FB's ensembles, the
dynamics model's members): one batched matmul per layer instead of a Python loop over members."""

from __future__ import annotations

import math

import torch
from torch import nn


class EnsembleLinear(nn.Module):
    """``n`` independent linear layers applied in one batched matmul: ``(n, B, i) -> (n, B, o)``."""

    def __init__(self, n: int, in_features: int, out_features: int) -> None:
        super().__init__()
        # Same init as nn.Linear: U(-1/sqrt(in), 1/sqrt(in)) for weight and bias.
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(n, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # cast for bf16 autocast callers (FB); a no-op in fp32
        return torch.baddbmm(self.bias.to(x.dtype), x, self.weight.to(x.dtype))
