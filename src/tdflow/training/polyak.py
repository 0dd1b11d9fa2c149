"""The Polyak (EMA) update of target networks, shared by TD3, FB and the RND explorer.

(The GHM trainer keeps its own fused update over prebuilt parameter lists, with its target-rate schedule;
``bench/reference.py`` keeps a deliberately plain parameter loop, the baseline it measures against.)
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn


@torch.no_grad()
def polyak_update(target: nn.Module | Iterable[torch.Tensor], online: nn.Module | Iterable[torch.Tensor],
                  rate: float) -> None:
    """``θ' <- (1 − rate) θ' + rate θ`` in place, as one fused ``torch._foreach_lerp_``.

    Args:
        target, online: two modules of the same architecture (parameters are averaged, buffers such as
            normalisation statistics are copied), or two equally long sequences of tensors (averaged).
        rate: the update rate in ``[0, 1]`` (TD3's and FB's ``tau``); 0 leaves the target as it is, 1 copies.
    """
    if not 0.0 <= float(rate) <= 1.0:
        raise ValueError(f"polyak_update: rate must lie in [0, 1], got {rate!r}")
    if isinstance(target, nn.Module) or isinstance(online, nn.Module):
        if not (isinstance(target, nn.Module) and isinstance(online, nn.Module)):
            raise TypeError("polyak_update: target and online must both be modules or both tensor sequences")
        polyak_update(list(target.parameters()), list(online.parameters()), rate)
        for bt, b in zip(target.buffers(), online.buffers()):
            bt.copy_(b)
        return
    t, o = list(target), list(online)
    if len(t) != len(o):
        raise ValueError(f"polyak_update: {len(t)} target tensors but {len(o)} online ones")
    if t:
        torch._foreach_lerp_(t, o, float(rate))
