"""What ``tdflow train`` and ``tdflow eval`` share: the model folder's layout and ``--set`` values."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from tdflow.errors import TdflowError

MODEL_FILE = "model.safetensors"
LEGACY_MODEL_FILE = "model.pt"  # the model of a folder an older tdflow trained (a .pt GHM file), still read
SIDECAR = "model.json"
CURVES = "curves.csv"
REPORT = "report.md"
CHECKPOINT = "checkpoint.ckpt"
FORMAT = "tdflow-model-folder"
VERSION = 1


def resolve_model(path: str | Path) -> Path:
    """The model file of ``--model``: a folder written by ``tdflow train``, ``DIR/model`` (its model without
    the suffix), or any file written by ``GHM.save`` (an older tdflow's ``.pt`` ones included)."""
    p = Path(path).expanduser()
    for candidate in (p / MODEL_FILE, p / LEGACY_MODEL_FILE, p, p.with_name(p.name + ".safetensors"),
                      p.with_name(p.name + ".pt")):
        if candidate.is_file():
            return candidate
    raise TdflowError(f"--model {path}: no model there (expected a folder of `tdflow train` holding {MODEL_FILE}, "
                      f"or a saved GHM file)")


def trained_model(folder: Path) -> Path | None:
    """The model file of a folder ``tdflow train`` wrote (an older tdflow's ``model.pt`` too), or None."""
    return next((p for p in (folder / MODEL_FILE, folder / LEGACY_MODEL_FILE) if p.exists()), None)


def read_sidecar(model: Path) -> dict[str, Any]:
    """``model.json`` next to a model written by ``tdflow train`` (``{}`` when there is none)."""
    side = model.parent / SIDECAR
    if not side.is_file() or model.name not in (MODEL_FILE, LEGACY_MODEL_FILE):
        return {}
    try:
        info = json.loads(side.read_text())
    except ValueError as e:
        raise TdflowError(f"{side}: not valid JSON ({e})") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise TdflowError(f"{side}: not a `tdflow train` model description")
    return info


def write_json(path: Path, obj: Any) -> None:
    """Write JSON atomically (a temporary name, then a rename)."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=2, default=str) + "\n")
    tmp.replace(path)


def write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    tmp.replace(path)
