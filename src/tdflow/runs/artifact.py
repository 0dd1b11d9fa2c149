"""The one artefact file format: a ``.safetensors`` file whose header names its format and version.

Header (safetensors ``__metadata__``, all strings): ``format`` (e.g. ``tdflow-td3-policy``), ``version``
and ``meta`` (a JSON object: dimensions, configs, provenance). Tensors are stored by name, on the CPU and
contiguous. TD3 policies (:mod:`tdflow.policies.io`), FB models (:mod:`tdflow.fb.model`) and one-step
dynamics models (:mod:`tdflow.planning.dynamics`) are written with :func:`save_artifact` and read with
:func:`load_artifact`, which checks the header and reports any bad file in one line naming it; so are GHMs
(:meth:`tdflow.api.GHM.save`, format ``tdflow-ghm``), whose older ``.pt`` files :func:`tdflow.load` still reads.
Training checkpoints (:mod:`tdflow.training.checkpoint`: optimiser and RNG state, to resume) stay ``.pt``.
"""

from __future__ import annotations

import json
import os
import struct
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from tdflow.errors import TdflowError


def save_artifact(path: str | os.PathLike[str], fmt: str, version: str, tensors: dict[str, torch.Tensor],
                  meta: dict[str, Any]) -> Path:
    """Write ``tensors`` and ``meta`` under the header ``format=fmt, version=version``; parent folders are
    created. Returns the path. The tensors' bytes depend only on the arguments (the same model gives the
    same tensors; safetensors may order the header's keys differently from one write to the next).

    The file is written under a temporary name in the same folder, then renamed, so a crash mid-write never
    leaves a half-written file in place of a good one (the temporary name, ``<name>.pid<PID>.<random>.tmp``, is
    the training checkpoints' one, so ``training.checkpoint.remove_stale_tmp`` recognises a killed writer's).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    out = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    header = {"format": fmt, "version": version, "meta": json.dumps(meta)}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{path.name}.pid{os.getpid()}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file(out, tmp, metadata=header)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def artifact_format(path: str | os.PathLike[str]) -> str | None:
    """The ``format`` in the header of the safetensors file at ``path`` (``""`` when its header names none), or
    ``None`` when the file is not a safetensors file (e.g. a ``.pt`` torch file): a cheap look at the header
    alone, for readers that accept more than one kind of file. The file itself is checked by
    :func:`load_artifact`."""
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if len(head) < 8:
                return None
            # safetensors: an 8-byte little-endian header length, then the JSON header
            (n,) = struct.unpack("<Q", head)
            if not 2 <= n <= min(os.fstat(f.fileno()).st_size - 8, 100 << 20):
                return None
            header = json.loads(f.read(n))
    except (OSError, ValueError):
        return None
    if not isinstance(header, dict):
        return None
    meta = header.get("__metadata__")
    return str(meta.get("format", "")) if isinstance(meta, dict) else ""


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
