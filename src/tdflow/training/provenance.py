"""Provenance of a training run: fingerprints of what it was trained on, checked when a run resumes.

A training checkpoint's ``meta["provenance"]`` records

* ``data``: the transitions' shape and a BLAKE2b digest of their bytes (``obs``, ``action``, ``next_obs``
  as float32). Up to :data:`FULL_HASH_BYTES` every byte is hashed; a larger dataset hashes its first and
  last rows and an evenly spaced sample of about :data:`SAMPLE_BYTES` (``"sampled": True``), so a 10M
  transition dataset costs well under a second.
* ``policy``: the evaluated policy's actions on a fixed probe of the data's next states (for a policy
  family, the probe's ``z`` from ``z_sampler`` with a fixed seed and the actions ``pi_z``), with their digest.
  The probe identifies any callable, numpy or torch, by what it does on this data; it is compared with a
  small tolerance, so the same policy on another device still matches.
* ``seed`` and ``config``: the training seed, and a digest of the resolved training config (gamma, the
  method's config and the train config without the fields a resumed run may change: cadence, precision,
  compile and the number of steps).

``tdflow.train(..., resume=True)`` compares the checkpoint's provenance with its own and refuses, with one
line naming what differs, unless ``force_resume=True``; a forced resume keeps the checkpoint's provenance
in ``meta["provenance_history"]`` next to the new one in ``meta["provenance"]``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterable
from typing import Any

import torch

PROVENANCE_VERSION = 1
FULL_HASH_BYTES = 256 << 20
SAMPLE_BYTES = 64 << 20
PROBE_ROWS = 64
PROBE_SEED = 20_240_917
# Probe actions of the same policy computed on another device or thread count agree to ~1e-6.
POLICY_RTOL, POLICY_ATOL = 1e-4, 1e-5


def _digest(parts: Iterable[Any]) -> str:
    h = hashlib.blake2b(digest_size=16)
    for p in parts:
        h.update(p if isinstance(p, bytes) else memoryview(p))
    return h.hexdigest()


def _rows_bytes(t: torch.Tensor, idx: torch.Tensor | None) -> Any:
    t = t.detach().to(device="cpu", dtype=torch.float32)
    if idx is not None:
        t = t.index_select(0, idx)
    return t.contiguous().numpy()


def data_fingerprint(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> dict[str, Any]:
    """Shape and content digest of a dataset's transitions (see the module docstring)."""
    n = int(obs.shape[0])
    row_bytes = 4 * (int(obs.shape[1]) * 2 + int(action.shape[1]))
    idx = None
    if n * row_bytes > FULL_HASH_BYTES:
        k = max(2, SAMPLE_BYTES // row_bytes)
        idx = torch.unique(torch.cat([torch.arange(min(n, 1024)), torch.linspace(0, n - 1, k).long(),
                                      torch.arange(max(0, n - 1024), n)]))
    header = json.dumps([list(obs.shape), list(action.shape), list(next_obs.shape)]).encode()
    digest = _digest([header, *(_rows_bytes(t, idx) for t in (obs, action, next_obs))])
    return {"rows": n, "state_dim": int(obs.shape[1]), "action_dim": int(action.shape[1]), "digest": digest,
            "sampled": idx is not None}


def probe_index(n: int, k: int = PROBE_ROWS) -> torch.Tensor:
    """``min(k, n)`` evenly spaced row indices of a dataset of ``n`` rows (the policy probe's states)."""
    return torch.linspace(0, n - 1, min(k, n)).round().long()


def policy_fingerprint(probe: torch.Tensor) -> dict[str, Any]:
    """The policy's probe (actions, or ``z`` and actions of a family) and its digest."""
    p = probe.detach().to(device="cpu", dtype=torch.float32).contiguous()
    return {"probe": p, "digest": _digest([json.dumps(list(p.shape)).encode(), p.numpy()])}


def family_probe(policy: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
                 z_sampler: Callable[[int, torch.Generator], torch.Tensor], next_obs: torch.Tensor,
                 device: torch.device) -> torch.Tensor:
    """``[z, pi_z(s')]`` on the probe states, with ``z`` drawn by ``z_sampler`` under a fixed seed."""
    idx = probe_index(int(next_obs.shape[0]))
    z = z_sampler(len(idx), torch.Generator(device=device).manual_seed(PROBE_SEED)).to(device)
    with torch.no_grad():
        a = policy(next_obs[idx].to(device), z)
    return torch.cat([z.float(), torch.as_tensor(a).float().to(device)], dim=1)


def config_fingerprint(gamma: float, train_config: dict[str, Any], method_config: dict[str, Any],
                       ignore: Iterable[str]) -> dict[str, Any]:
    ignored = sorted(ignore)
    train = {k: v for k, v in train_config.items() if k not in ignored}
    blob = json.dumps({"gamma": float(gamma), "train_config": train, "method_config": method_config},
                      sort_keys=True, default=str).encode()
    return {"digest": _digest([blob]), "ignored": ignored}


def make(data: dict[str, Any], policy: dict[str, Any], seed: int, config: dict[str, Any]) -> dict[str, Any]:
    return {"version": PROVENANCE_VERSION, "data": data, "policy": policy, "seed": int(seed), "config": config}


def _short(fp: dict[str, Any]) -> str:
    return str(fp.get("digest", "?"))[:8]


def data_difference(old: dict[str, Any], new: dict[str, Any]) -> str | None:
    """The phrase for a checkpoint's provenance ``old`` whose data digest is not this run's ``new``, else None."""
    od, nd = old.get("data") or {}, new["data"]
    if od.get("digest") == nd["digest"]:
        return None
    return (f"data differs from the checkpoint's ({od.get('rows')} rows, digest {_short(od)} there; "
            f"{nd['rows']} rows, digest {_short(nd)} here)")


def differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """What differs between a checkpoint's provenance ``old`` and this run's ``new`` (data, policy), as
    phrases for a one-line message; ``[]`` when they agree. Seed and config are compared by the caller,
    which can name the field."""
    out = [d] if (d := data_difference(old, new)) else []
    op, np_ = old.get("policy") or {}, new["policy"]
    if op.get("digest") != np_["digest"]:
        a, b = op.get("probe"), np_["probe"]
        if not isinstance(a, torch.Tensor) or a.shape != b.shape:
            out.append(f"policy differs from the checkpoint's (probe digest {_short(op)} there, "
                       f"{_short(np_)} here)")
        elif not torch.allclose(a, b, rtol=POLICY_RTOL, atol=POLICY_ATOL):
            gap = float((a - b).abs().max())
            out.append(f"policy differs from the checkpoint's (its actions on {b.shape[0]} probe states "
                       f"differ by up to {gap:.3g})")
    return out
