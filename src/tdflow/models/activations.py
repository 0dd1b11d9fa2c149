"""A fast, exact mish.

``torch.nn.functional.mish`` on this CPU build costs ~1.1 ms per 65k floats (its ``softplus`` is not
vectorised), 40x more than ``silu``; in the U-Net MLP it was the single most expensive op. Using
``tanh(softplus(x)) = n / (n + 2)`` with ``n = e^x (e^x + 2)`` gives the same function from cheap
vectorised ops (~15x faster here, identical to float32 rounding; see tests/core/test_models.py).
"""

from __future__ import annotations

import torch
from torch import nn


def mish(x: torch.Tensor) -> torch.Tensor:
    """``x * tanh(softplus(x))``, computed as ``x * n / (n + 2)``, ``n = e^x (e^x + 2)``."""
    # Above 20, n/(n+2) == 1 in float32; clamping keeps exp finite (mish(x) = x there).
    if not (x.requires_grad and torch.is_grad_enabled()):
        # Inference (e.g. the 20 target evaluations of TD²-CFM's bootstrap): the same ops, in place on
        # the temporaries, so each call allocates two activations instead of six.
        e = x.clamp(max=20.0).exp_()
        n = (e + 2.0).mul_(e)
        return n.div_(n + 2.0).mul_(x)
    e = torch.exp(x.clamp(max=20.0))
    n = e * (e + 2.0)
    return x * (n / (n + 2.0))


class Mish(nn.Module):
    """Drop-in replacement for ``nn.Mish`` using :func:`mish`."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return mish(x)
