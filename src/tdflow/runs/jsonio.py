"""Atomic JSON: readers never see half a file (write to a temporary file in the same folder, then rename)."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` via a temporary file in the same folder and a rename.

    numpy scalars and arrays, dataclasses and paths are converted; parent folders are created.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=jsonable))
    os.replace(tmp, path)


def read_json(path: str | Path) -> dict[str, Any]:
    """The JSON object at ``path``, or ``{}`` if there is no such file."""
    path = Path(path)
    return json.loads(path.read_text()) if path.is_file() else {}


def jsonable(x: Any) -> Any:
    """``json.dumps(default=...)``: numpy arrays/scalars, dataclasses and paths; anything else is a TypeError."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return dataclasses.asdict(x)
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
