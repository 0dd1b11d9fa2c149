"""Checkpoints: atomic writes, loadable without executing code (``torch.load(weights_only=True)``).

A checkpoint is a dict of tensors, numbers, strings, lists and dicts only: the GHM's metadata
(configs as plain dicts), the online and target networks' state dicts, the optimisers' state and the
RNG state. Writing goes to a temporary file in the same folder followed by ``os.replace``, so a crash
mid-write never leaves a half-written checkpoint in place of a good one.
"""

from __future__ import annotations

import glob
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from tdflow.config import get_preset
from tdflow.errors import TdflowError, brief

FORMAT_VERSION = 1


def resume_cadence(preset: str, overrides: dict[str, Any], parts: int = 20) -> dict[str, int]:
    """``checkpoint_every`` for a run of ``preset`` + ``overrides`` to checkpoint about ``parts`` times.

    The Trainer saves only on logged steps (where it has checked the losses are finite), so the cadence
    is a multiple of the run's ``log_every``. Returns ``{"checkpoint_every": n}`` to pass to ``tdflow.train``.
    """
    base = get_preset(preset)
    steps, log_every = int(overrides.get("steps", base.steps)), int(overrides.get("log_every", base.log_every))
    return {"checkpoint_every": cadence(steps, log_every, parts)}


def cadence(steps: int, log_every: int, parts: int = 20) -> int:
    """Steps between checkpoints for a run of ``steps`` to checkpoint about ``parts`` times, on logged steps:
    the nearest multiple of ``log_every`` (at least one) to ``steps / parts``."""
    return log_every * max(1, round(steps / parts / log_every))


def checkpoint_step(path: str | os.PathLike) -> int | None:
    """The training step a checkpoint at ``path`` was saved at, or ``None`` when there is none."""
    return int(load_checkpoint(path)["meta"]["step"]) if Path(path).is_file() else None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists (another user's), or cannot tell: keep its file
    return True


def remove_dead_temporaries(folder: str | os.PathLike, glob_pattern: str, name: re.Pattern[str]) -> list[Path]:
    """Delete the files of ``folder`` matching ``glob_pattern`` whose name fully matches ``name`` and whose
    ``pid`` group names a process that is gone (never this process's own); return what was removed.

    For writers that name their temporary files after their PID: what a killed writer left behind is removed
    by the next write, while a live writer's file in flight is kept.
    """
    removed: list[Path] = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for tmp in folder.glob(glob_pattern):
        match = name.fullmatch(tmp.name)
        if match is None:
            continue
        pid = int(match.group("pid"))
        try:
            if pid != os.getpid() and not _pid_alive(pid) and tmp.is_file():
                tmp.unlink()
                removed.append(tmp)
        except FileNotFoundError:
            continue  # removed meanwhile by another process
    return removed


def remove_stale_tmp(path: str | os.PathLike, min_age_s: float = 60.0) -> list[Path]:
    """Delete the temporary files that killed saves to ``path`` left beside it; return what was removed.

    A save's temporary file is ``<name>.pid<PID>.<random>.tmp``. It is stale when process PID is gone; one
    without a PID (an older tdflow's) when it is older than ``min_age_s``. Files of live processes, including
    this one (a save in another thread), are kept, so concurrent saves to one path never lose theirs.
    """
    path = Path(path)
    removed: list[Path] = []
    if not path.parent.is_dir():
        return removed
    now = time.time()
    # mkstemp's names: the prefix, then 8 random characters, then the suffix.
    pattern = re.compile(re.escape(path.name) + r"\.(?:pid(\d+)\.)?[A-Za-z0-9_]{8}\.tmp")
    for tmp in path.parent.glob(glob.escape(path.name) + ".*.tmp"):
        match = pattern.fullmatch(tmp.name)
        if match is None:
            continue  # not one of ours
        try:
            if match.group(1) is not None:
                pid = int(match.group(1))
                stale = pid != os.getpid() and not _pid_alive(pid)
            else:
                stale = now - tmp.stat().st_mtime > min_age_s
            if stale and tmp.is_file():
                tmp.unlink()
                removed.append(tmp)
        except FileNotFoundError:
            continue  # removed meanwhile by another process
    return removed


def _nearest_existing(path: Path) -> Path:
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    return parent


def check_file_target(path: Any, what: str = "checkpoint") -> Path:
    """``path`` as a :class:`Path` a file can be written to, else one-line TdflowError: not a path, a folder,
    or a path under a file (checked before anything is written)."""
    if not isinstance(path, (str, os.PathLike)) or str(path) == "":
        raise TdflowError(f"{what} must be a file path, got {path!r}")
    path = Path(path)
    if path.is_dir():
        raise TdflowError(f"{what} {path}: is a folder, expected a file path")
    parent = _nearest_existing(path)
    if parent.exists() and not parent.is_dir():
        raise TdflowError(f"{what} {path}: {parent} is not a folder")
    return path


def check_dir_target(path: Any, what: str) -> Path:
    """``path`` as a :class:`Path` a folder can be made at, else one-line TdflowError: not a path, a file, or
    a path under a file."""
    if not isinstance(path, (str, os.PathLike)) or str(path) == "":
        raise TdflowError(f"{what} must be a folder path, got {path!r}")
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise TdflowError(f"{what} {path}: is a file, expected a folder")
    parent = _nearest_existing(path)
    if parent.exists() and not parent.is_dir():
        raise TdflowError(f"{what} {path}: {parent} is not a folder")
    return path


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Atomically write ``payload`` (plain data and tensors only) to ``path``; temporary files that killed
    saves to the same path left behind are removed first (:func:`remove_stale_tmp`). A ``path`` that is a
    folder or lies under a file is one-line TdflowError, before anything is written."""
    path = check_file_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_tmp(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{path.name}.pid{os.getpid()}.", suffix=".tmp")
    os.close(fd)
    try:
        torch.save({"format_version": FORMAT_VERSION, **payload}, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (no code is executed)."""
    if not isinstance(path, (str, os.PathLike)) or str(path) == "":
        raise TdflowError(f"checkpoint must be a file path, got {path!r}")
    path = Path(path)
    if not path.is_file():
        raise TdflowError(f"checkpoint {path}: " + ("is a folder, not a file" if path.is_dir() else "no such file"))
    if path.stat().st_size == 0:
        raise TdflowError(f"checkpoint {path}: empty file (0 bytes); a save was interrupted or it was never written")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file for the user
        raise TdflowError(f"checkpoint {path}: unreadable, truncated or not a torch file ({brief(e)})") from None
    if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
        raise TdflowError(f"checkpoint {path}: not a tdflow checkpoint (format {payload.get('format_version')!r})"
                          if isinstance(payload, dict) else f"checkpoint {path}: not a tdflow checkpoint")
    return payload
