"""The one artefact file format: a ``.safetensors`` file whose header names its format and version.

Header (safetensors ``__metadata__``, all strings): ``format`` (e.g. ``tdflow-td3-policy``), ``version``
and ``meta`` (a JSON object: dimensions, configs, provenance). Tensors are stored by name, on the CPU and
contiguous. TD3 policies (:mod:`tdflow.policies.io`), FB models (:mod:`tdflow.fb.model`) and one-step
dynamics models (:mod:`tdflow.planning.dynamics`) are written with :func:`save_artifact` and read with
:func:`load_artifact`, which checks the header and reports any bad file in one line naming it. (GHMs are
``.pt`` files written by :meth:`tdflow.api.GHM.save`, with their own format field.)
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from tdflow.errors import TdflowError


def save_artifact(path: str | os.PathLike[str], fmt: str, version: str, tensors: dict[str, torch.Tensor],
                  meta: dict[str, Any]) -> Path:
    """Write ``tensors`` and ``meta`` under the header ``format=fmt, version=version``; parent folders are
    created. Returns the path. The bytes depend only on the arguments (the same model gives the same file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    save_file(out, str(path), metadata={"format": fmt, "version": version, "meta": json.dumps(meta)})
    return path


def load_artifact(path: str | os.PathLike[str], fmt: str, version: str,
                  what: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """The tensors and ``meta`` of an artefact of format ``fmt`` and version ``version``.

    ``what`` names the kind of file in the messages (``"policy file"``, ``"FB file"``, ...).

    Raises:
        TdflowError: no such file, not a safetensors file, another format or version, or a ``meta`` that is
            not a JSON object (one line naming the file).
    """
    p = Path(path)
    if not p.is_file():
        raise TdflowError(f"{p}: {what} not found")
    try:
        tensors = load_file(str(p))
        with safe_open(str(p), framework="pt") as f:
            header = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        raise TdflowError(f"{p}: not a safetensors {what} ({str(e).splitlines()[0]})") from None
    if header.get("format") != fmt:
        raise TdflowError(f"{p}: metadata 'format' is {header.get('format')!r}, expected {fmt!r}")
    if header.get("version") != version:
        raise TdflowError(f"{p}: unsupported {what} version {header.get('version')!r} (expected {version!r})")
    try:
        meta = json.loads(header["meta"])
    except (KeyError, ValueError, TypeError) as e:
        raise TdflowError(f"{p}: bad {what} metadata ({e!r})") from None
    if not isinstance(meta, dict):
        raise TdflowError(f"{p}: bad {what} metadata (a JSON {type(meta).__name__}, expected an object)")
    return tensors, meta
