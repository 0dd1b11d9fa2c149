"""A tiny 2-D linear world for the core tests: ``s' = 0.9 s + 0.1 a + noise``, and a linear policy."""

import numpy as np
import torch

import tdflow


def toy_data(n: int = 512, seed: int = 0) -> tdflow.Transitions:
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, 2, generator=g)
    a = torch.rand(n, 1, generator=g) * 2 - 1
    return tdflow.Transitions(s, a, 0.9 * s + 0.1 * a + 0.1 * torch.randn(n, 2, generator=g))


def toy_policy(obs):
    return np.clip(-0.5 * np.asarray(obs)[:, :1], -1, 1)
