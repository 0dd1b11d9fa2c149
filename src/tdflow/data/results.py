"""What a collection returns (``CollectResult``) and the library versions a dataset records: shared by the
RND/random collector (``data/collect.py``) and the OGBench one (``data/ogbench.py``)."""

from __future__ import annotations

import platform
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import tdflow


@dataclass(frozen=True)
class CollectResult:
    """What a collection produced and how fast."""

    buffer: Path
    num_episodes: int
    steps: int
    wall_s: float
    steps_per_s: float  # environment steps per second, overall (acting + updates + writing)
    sim_steps_per_s: float | None  # simulator-only throughput of the domain (None: not measured)
    metadata: dict[str, Any]


def versions() -> dict[str, str]:
    """Versions of the libraries that define the data (MuJoCo drift makes datasets version-bound)."""
    out = {"tdflow": tdflow.__version__, "python": platform.python_version()}
    for dist in ("mujoco", "dm-control", "torch", "numpy"):
        try:
            out[dist.replace("-", "_")] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist.replace("-", "_")] = "not installed"
    return out
