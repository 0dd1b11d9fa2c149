"""tdflow: Temporal Difference Flows (Farebrother et al., ICML 2025).

The top-level names are imported lazily so that ``import tdflow`` stays cheap.
"""

from __future__ import annotations

import importlib
import os
from typing import Any

os.environ.setdefault("MUJOCO_GL", "disable")

__version__ = "0.1.0"

_LAZY = {
    "Transitions": ("tdflow.types", "Transitions"),
    "TdflowError": ("tdflow.errors", "TdflowError"),
    "train": ("tdflow.api", "train"),
    "load": ("tdflow.api", "load"),
    "GHM": ("tdflow.api", "GHM"),
}

__all__ = list(_LAZY) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        module, attr = _LAZY[name]
        return getattr(importlib.import_module(module), attr)
    raise AttributeError(f"module 'tdflow' has no attribute {name!r}")
