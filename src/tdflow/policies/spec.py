"""A policy named on the command line: ``tdflow train --policy SPEC`` and ``tdflow eval --policy SPEC``.

========================  ===========================================================================
SPEC                      policy
========================  ===========================================================================
``module:function``       the callable ``function`` of an importable module (``pkg.mod:obj.method``)
``file.py:function``      the same from a Python file
``...:make_policy()``     a trailing ``()`` calls it with no arguments and uses what it returns
``policy.pt``             a TorchScript module (``torch.jit.script(m).save("policy.pt")``); no unpickling
``policy.pt2``            a ``torch.export`` program (``torch.export.save(torch.export.export(m, ...), p)``)
``policy.safetensors``    a tdflow TD3 policy file (``tdflow train-policy``)
``zero``, ``const:a,b``   the constant policies of ``tdflow ground-truth``
========================  ===========================================================================

A policy is deterministic and batched, ``obs (N, obs_dim) -> action (N, action_dim)`` (numpy or torch in,
numpy or torch out). It is checked on a probe batch when resolved, and its id carries a hash of its
actions on that batch, so a changed policy never reuses a cached ground truth made for the old one.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdflow.api import call_policy
from tdflow.errors import TdflowError, brief
from tdflow.eval.cli import ConstantPolicy
from tdflow.policies.io import load_policy
from tdflow.runs.hashing import file_sha256

PROBE_ROWS = 64


@dataclass(frozen=True)
class ResolvedPolicy:
    """A resolved ``--policy``: the callable, its id (cache key) and how it was found."""

    policy: Callable[[Any], Any]
    policy_id: str
    kind: str  # "python", "torchscript", "td3", "constant"
    spec: str
    file_sha256: str | None = None

    @property
    def portable_spec(self) -> str:
        """``spec`` with a file's path made absolute, so that it resolves from any folder."""
        if self.kind in ("torchscript", "td3"):
            return str(Path(self.spec).expanduser().resolve())
        head, _, tail = self.spec.rpartition(":")
        if self.kind == "python" and head.endswith(".py"):
            return f"{Path(head).expanduser().resolve()}:{tail}"
        return self.spec


class TorchScriptPolicy:
    """A TorchScript module called on float32 tensors without gradients; numpy in, numpy out."""

    def __init__(self, module: Any) -> None:
        self.module = module

    def __call__(self, obs: Any) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs, np.float32) if not isinstance(obs, torch.Tensor) else obs,
                                dtype=torch.float32)
            out = self.module(x)
        if not isinstance(out, torch.Tensor):
            raise TdflowError(f"the TorchScript policy returned {type(out).__name__}, not a tensor")
        return out.detach().float().cpu().numpy()


def _import_target(spec: str) -> Callable[[Any], Any]:
    module_name, _, attr = spec.rpartition(":")
    call = attr.endswith("()")
    attr = attr.removesuffix("()")
    if not module_name or not attr:
        raise TdflowError(f"--policy {spec!r}: expected module:function (or file.py:function)")
    try:
        if module_name.endswith(".py"):
            path = Path(module_name).expanduser()
            if not path.is_file():
                raise TdflowError(f"--policy {spec!r}: no such file {path}")
            name = f"tdflow_user_policy_{hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:8]}"
            loader_spec = importlib.util.spec_from_file_location(name, path)
            if loader_spec is None or loader_spec.loader is None:
                raise TdflowError(f"--policy {spec!r}: cannot import {path}")
            module = importlib.util.module_from_spec(loader_spec)
            sys.modules[name] = module
            loader_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(module_name)
    except TdflowError:
        raise
    except Exception as e:  # noqa: BLE001 - the user's module failed to import: one line
        raise TdflowError(f"--policy {spec!r}: importing {module_name} failed ({brief(e)})") from None
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise TdflowError(f"--policy {spec!r}: {module_name} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if call:
        try:
            obj = obj()
        except Exception as e:  # noqa: BLE001
            raise TdflowError(f"--policy {spec!r}: calling {attr}() failed ({brief(e)})") from None
    if not callable(obj):
        raise TdflowError(f"--policy {spec!r}: {attr} is a {type(obj).__name__}, not a callable policy")
    return obj


def _load_torchscript(path: Path, spec: str) -> TorchScriptPolicy:
    if path.suffix == ".pt2":  # torch.export.save of an ExportedProgram
        try:
            return TorchScriptPolicy(torch.export.load(str(path)).module())
        except Exception as e:  # noqa: BLE001
            raise TdflowError(f"--policy {spec!r}: not a torch.export program ({brief(e)})") from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # torch >= 2.10 steers towards torch.export
            module = torch.jit.load(str(path), map_location="cpu")
    except Exception as e:  # noqa: BLE001 - not TorchScript (a pickled module is never unpickled)
        raise TdflowError(f"--policy {spec!r}: not a TorchScript file ({brief(e)}); save one with "
                          f"torch.jit.script(module).save(path) or torch.export.save (.pt2), or pass "
                          f"module:function") from None
    module.eval()
    return TorchScriptPolicy(module)


def _probe_id(policy: Callable[[Any], Any], spec: str, obs_dim: int, action_dim: int) -> str:
    """Check ``policy`` on a fixed probe batch; a hash of its actions there."""
    obs = np.random.default_rng(0x7064).normal(size=(PROBE_ROWS, obs_dim)).astype(np.float32)
    try:
        actions = call_policy(policy, torch.from_numpy(obs), action_dim)
    except TdflowError as e:
        raise TdflowError(f"--policy {spec!r}: {e}") from None
    return hashlib.sha256(np.ascontiguousarray(actions.numpy(), np.float32).tobytes()).hexdigest()[:16]


def resolve_policy(spec: str, obs_dim: int, action_dim: int) -> ResolvedPolicy:
    """Resolve ``spec`` (module docstring) into a policy for ``obs_dim``-dimensional observations, checked."""
    spec = str(spec).strip()
    if not spec:
        raise TdflowError("--policy is empty; pass module:function, a TorchScript .pt file, zero or const:...")
    path = Path(spec).expanduser()
    sha = None
    if spec == "zero" or spec.startswith("const:"):
        if spec == "zero":
            a = np.zeros(action_dim)
        else:
            try:
                a = np.array([float(v) for v in spec[len("const:"):].split(",")])
            except ValueError:
                raise TdflowError(f"--policy {spec!r}: const:a1,a2,... needs numbers") from None
            if a.shape != (action_dim,) or not np.isfinite(a).all():
                raise TdflowError(f"--policy {spec!r}: needs {action_dim} finite action values")
        policy: Callable[[Any], Any] = ConstantPolicy(a)
        kind = "constant"
    elif path.is_file() and path.suffix != ".py":
        sha = file_sha256(path)
        if path.suffix == ".safetensors":
            policy, kind = load_policy(path, obs_dim=obs_dim, action_dim=action_dim), "td3"
        else:
            policy, kind = _load_torchscript(path, spec), "torchscript"
    elif ":" in spec:
        policy, kind = _import_target(spec), "python"
    else:
        raise TdflowError(f"--policy {spec!r}: no such file, and not module:function, zero or const:...")
    digest = _probe_id(policy, spec, obs_dim, action_dim)
    # the id names a file by its base name, so that a relative and an absolute path give the same id
    head, _, tail = spec.rpartition(":")
    name = path.name if sha else f"{Path(head).name}:{tail}" if kind == "python" and head.endswith(".py") else spec
    return ResolvedPolicy(policy, f"{kind}:{name}:{digest}", kind, spec, sha)
