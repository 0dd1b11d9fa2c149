"""Seeding: one call seeds every library and returns an explicit generator."""

from __future__ import annotations

import random

import numpy as np
import torch


def seed_everything(seed: int, device: str | torch.device = "cpu") -> torch.Generator:
    """Seed python, numpy and torch, and return a ``torch.Generator`` on ``device`` seeded with ``seed``."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    g = torch.Generator(device=device)
    g.manual_seed(seed)
    return g
