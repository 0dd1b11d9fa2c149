"""Checkpoints: atomic writes, loadable without executing code (``torch.load(weights_only=True)``).

A checkpoint is a dict of tensors, numbers, strings, lists and dicts only: the GHM's metadata
(configs as plain dicts), the online and target networks' state dicts, the optimisers' state and the
RNG state. Writing goes to a temporary file in the same folder followed by ``os.replace``, so a crash
mid-write never leaves a half-written checkpoint in place of a good one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from tdflow.errors import TdflowError

FORMAT_VERSION = 1


def resume_cadence(preset: str, overrides: dict[str, Any], parts: int = 20) -> dict[str, int]:
    """``checkpoint_every`` for a run of ``preset`` + ``overrides`` to checkpoint about ``parts`` times.

    The Trainer saves only on logged steps (where it has checked the losses are finite), so the cadence
    is a multiple of the run's ``log_every``. Returns ``{"checkpoint_every": n}`` to pass to ``tdflow.train``.
    """
    from tdflow.config import get_preset

    base = get_preset(preset)
    steps, log_every = int(overrides.get("steps", base.steps)), int(overrides.get("log_every", base.log_every))
    return {"checkpoint_every": log_every * max(1, round(steps / parts / log_every))}


def checkpoint_step(path: str | os.PathLike) -> int | None:
    """The training step a checkpoint at ``path`` was saved at, or ``None`` when there is none."""
    return int(load_checkpoint(path)["meta"]["step"]) if Path(path).is_file() else None


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Atomically write ``payload`` (plain data and tensors only) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    os.close(fd)
    try:
        torch.save({"format_version": FORMAT_VERSION, **payload}, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (no code is executed)."""
    path = Path(path)
    if not path.is_file():
        raise TdflowError(f"checkpoint {path}: no such file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file for the user
        raise TdflowError(f"checkpoint {path}: unreadable ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
        raise TdflowError(f"checkpoint {path}: not a tdflow checkpoint (format {payload.get('format_version')!r})"
                          if isinstance(payload, dict) else f"checkpoint {path}: not a tdflow checkpoint")
    return payload
