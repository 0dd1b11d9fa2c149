"""One parser for every ``device`` argument and ``--device`` flag: ``cpu``, ``cuda``, ``cuda:N`` or ``auto``."""

from __future__ import annotations

import torch

from tdflow.errors import TdflowError


def resolve_device(device: str | torch.device, name: str = "device") -> torch.device:
    """``device`` as a ``torch.device``: ``auto`` is CUDA when available, else the CPU.

    ``cuda`` (or ``cuda:N``) on a machine without CUDA is a one-line :class:`TdflowError`, never a silent
    CPU run; so is anything other than ``cpu``, ``cuda``, ``cuda:N`` and ``auto``. ``name`` is what the
    message calls the value (``--device`` for a flag).
    """
    if isinstance(device, torch.device):
        dev = device
    elif device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    elif not isinstance(device, str) or (device not in ("cpu", "cuda") and not _cuda_index(device)):
        raise TdflowError(f"{name} must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {device!r}")
    else:
        dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise TdflowError(f"{name} {str(device)!r}: CUDA is not available on this machine (use cpu or auto)")
    if dev.type not in ("cpu", "cuda"):
        raise TdflowError(f"{name} must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {str(device)!r}")
    return dev


def _cuda_index(text: str) -> bool:
    return text.startswith("cuda:") and text[5:].isdigit()
