"""The public Python API: ``tdflow.train``, ``tdflow.load`` and the :class:`GHM` they return.

States are standardised per dimension (mean/std of the training data) before they reach a method,
and samples are mapped back, so every method works on O(1)-scaled inputs whatever the domain's units;
``log_prob`` adds the Jacobian ``-sum(log std)`` so densities are in the caller's units (§9 item 17).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from tdflow.config import apply_overrides, auto_ema, get_preset
from tdflow.devices import resolve_device
from tdflow.errors import TdflowError, brief, check_gamma
from tdflow.methods import get_method
from tdflow.methods.base import Method, make_cond
from tdflow.models.vector_field import NetConfig
from tdflow.runs.artifact import artifact_format, load_artifact, save_artifact
from tdflow.seeding import seed_everything
from tdflow.training import provenance
from tdflow.training.checkpoint import check_file_target, load_checkpoint, remove_stale_tmp
from tdflow.training.precision import check_amp, resolve_amp, trained_amp
from tdflow.training.trainer import DeviceData, Trainer
from tdflow.types import Transitions
from tdflow.validation import (
    check_bool,
    check_int,
    validate_checkpoint_target,
    validate_log_dir,
    validate_method_config,
    validate_train_config,
)

Policy = Callable[[Any], Any]


def _to_tensor(x: Any, name: str, device: torch.device) -> torch.Tensor:
    """``x`` (array-like or tensor) as a float32 tensor on ``device``; one line naming ``name`` if it is not a
    real numeric array or holds NaN or inf (one reduction over the input, no per-element Python)."""
    if isinstance(x, torch.Tensor):
        t = x.detach()
    else:
        try:
            arr = np.asarray(x)
        except Exception as e:  # noqa: BLE001 - ragged lists and the like
            raise TdflowError(f"{name}: cannot convert to an array ({type(e).__name__})") from None
        if arr.dtype.kind not in "biuf":
            raise TdflowError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
        t = torch.as_tensor(arr)
    if t.is_complex() or not (t.is_floating_point() or t.dtype in _REAL_INT_DTYPES):
        raise TdflowError(f"{name}: expected a real numeric array, got dtype {t.dtype}")
    t = t.to(device=device, dtype=torch.float32)
    if not bool(torch.isfinite(t).all()):
        raise TdflowError(f"{name}: contains NaN or inf")
    return t


_REAL_INT_DTYPES = (torch.bool, torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64)


def _check_count(name: str, value: Any, optional: bool = False) -> int:
    """``value`` as an int if it is a positive integer, else a one-line error naming ``name``. With ``optional``
    ``None`` passes too (and is returned as 0: the caller keeps its own ``None``)."""
    if optional and value is None:
        return 0
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise TdflowError(f"{name} must be an integer >= 1{' or None' if optional else ''}, got {value!r}")
    return int(value)


def call_policy(policy: Policy, obs: torch.Tensor, action_dim: int | None = None) -> torch.Tensor:
    """Evaluate a batched policy on ``obs`` ``(N, ds)`` and check its output ``(N, da)``.

    The policy is called with a numpy array first (any numpy policy works); if that raises, with a
    torch tensor (for ``nn.Module`` policies).
    """
    try:
        out = policy(obs.detach().cpu().numpy())
    except Exception:  # noqa: BLE001 - retry with the other array kind
        try:
            out = policy(obs)
        except Exception as e:  # noqa: BLE001
            raise TdflowError(f"policy failed on a batch of shape {tuple(obs.shape)}: {type(e).__name__}: {e}") from None
    out_t = torch.as_tensor(out.detach().cpu().numpy() if isinstance(out, torch.Tensor) else np.asarray(out),
                            dtype=torch.float32)
    if out_t.ndim != 2 or out_t.shape[0] != obs.shape[0] or (action_dim is not None and out_t.shape[1] != action_dim):
        want = f"({obs.shape[0]}, {action_dim})" if action_dim is not None else f"({obs.shape[0]}, action_dim)"
        raise TdflowError(f"policy returned shape {tuple(out_t.shape)} for {obs.shape[0]} states; expected {want}")
    if not torch.isfinite(out_t).all():
        raise TdflowError("policy returned NaN or inf actions")
    return out_t


class GHM:
    """A trained geometric horizon model ``m(x | s, a[, z])``."""

    def __init__(self, method: Method, nets: nn.ModuleDict, meta: dict[str, Any], mean: torch.Tensor,
                 std: torch.Tensor, device: torch.device):
        self.method, self.nets, self.meta, self.device = method, nets.eval(), meta, device
        self.mean, self.std = mean.to(device), std.to(device)

    # ------------------------------------------------------------------ properties
    @property
    def gamma(self) -> float:
        return float(self.meta["gamma"])

    @property
    def state_dim(self) -> int:
        return int(self.meta["state_dim"])

    @property
    def action_dim(self) -> int:
        return int(self.meta["action_dim"])

    @property
    def has_density(self) -> bool:
        return self.method.has_density

    def __repr__(self) -> str:
        return (f"GHM(method={self.method.name!r}, gamma={self.gamma}, state_dim={self.state_dim}, "
                f"action_dim={self.action_dim}, steps={self.meta.get('step')})")

    # ------------------------------------------------------------------ helpers
    def _cond(self, obs: Any, action: Any, z: Any | None) -> torch.Tensor:
        obs_t, act_t = _to_tensor(obs, "obs", self.device), _to_tensor(action, "action", self.device)
        if obs_t.ndim != 2 or obs_t.shape[1] != self.state_dim:
            raise TdflowError(f"obs must have shape (batch, {self.state_dim}), got {tuple(obs_t.shape)}")
        if act_t.shape != (obs_t.shape[0], self.action_dim):
            raise TdflowError(f"action must have shape ({obs_t.shape[0]}, {self.action_dim}), got {tuple(act_t.shape)}")
        z_dim = int(self.meta.get("z_dim", 0))
        z_t = None
        if z_dim:
            if z is None:
                raise TdflowError(f"this GHM is policy-conditioned: pass z of shape (batch, {z_dim})")
            z_t = _to_tensor(z, "z", self.device)
            if z_t.ndim == 1:
                z_t = z_t.unsqueeze(0)
            if z_t.ndim != 2 or z_t.shape[1] != z_dim or z_t.shape[0] not in (1, obs_t.shape[0]):
                raise TdflowError(f"z must have shape ({obs_t.shape[0]}, {z_dim}) or (1, {z_dim}), "
                                  f"got {tuple(z_t.shape)}")
            z_t = z_t.expand(obs_t.shape[0], z_dim)
        elif z is not None:
            raise TdflowError("this GHM is not policy-conditioned: z must be None")
        return make_cond((obs_t - self.mean) / self.std, act_t, z_t)

    def _generator(self, seed: int | None, generator: torch.Generator | None) -> torch.Generator | None:
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
            raise TdflowError(f"seed must be an integer >= 0 or None, got {seed!r}")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TdflowError(f"generator must be a torch.Generator or None, got {type(generator).__name__}")
        if generator is None and seed is not None:
            seed = int(seed)
            generator = torch.Generator(device=self.device).manual_seed(seed)
        return generator

    # ------------------------------------------------------------------ API
    @torch.no_grad()
    def sample(self, obs: Any, action: Any, num_samples: int, z: Any | None = None, *, seed: int | None = None,
               generator: torch.Generator | None = None, num_steps: int | None = None,
               chunk: int = 65_536, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Samples of ``m(. | s, a[, z])``: ``obs (B, ds), action (B, da) -> (num_samples, B, ds)``.

        ``noise`` ``(num_samples, B, noise_dim)`` (``noise_dim`` = ``method.noise_dim(ds)``, ``ds`` for the
        flows, diffusion and GAN, ``2 ds`` for the VAE) fixes each sample's source noise instead of
        drawing it: samples sharing a noise row are common-random-number draws for their conditions.
        """
        num_samples, chunk = _check_count("num_samples", num_samples), _check_count("chunk", chunk)
        _check_count("num_steps", num_steps, optional=True)
        cond = self._cond(obs, action, z)
        g = self._generator(seed, generator)
        rep = cond.repeat(num_samples, 1)  # sample-major: row i*B + b is sample i of condition b
        conds = rep.split(chunk)
        noises: Any = [None] * len(conds)
        if noise is not None:
            d = self.method.noise_dim(self.state_dim)
            noise_t = _to_tensor(noise, "noise", self.device)
            if tuple(noise_t.shape) != (num_samples, cond.shape[0], d):
                raise TdflowError(f"noise must have shape ({num_samples}, {cond.shape[0]}, {d}), "
                                  f"got {tuple(noise_t.shape)}")
            noises = noise_t.reshape(-1, d).split(chunk)
        out = torch.cat([self.method.sample(self.nets, c, g, num_steps, noise=e) for c, e in zip(conds, noises)])
        return (out * self.std + self.mean).view(num_samples, cond.shape[0], self.state_dim)

    def log_prob(self, x: Any, obs: Any, action: Any, z: Any | None = None, *, divergence: str = "exact",
                 num_probes: int = 1, num_steps: int | None = None, seed: int | None = None,
                 chunk: int = 8192) -> torch.Tensor:
        """``log m(x | s, a[, z])`` for ``x (n, B, ds)`` -> ``(n, B)`` (flows and diffusion only).

        Solves the change-of-variables ODE with an exact divergence by default
        (``divergence="hutchinson"`` with ``num_probes`` Rademacher probes is the cheap option).
        """
        if not self.method.has_density:
            empty = torch.empty(0, self.state_dim)
            self.method.log_prob(self.nets, empty, empty, None, divergence, num_probes, None)  # raises
        chunk = _check_count("chunk", chunk)
        _check_count("num_probes", num_probes)
        _check_count("num_steps", num_steps, optional=True)
        if divergence not in ("exact", "hutchinson"):
            raise TdflowError(f"divergence must be 'exact' or 'hutchinson', got {divergence!r}")
        cond = self._cond(obs, action, z)
        x_t = _to_tensor(x, "x", self.device)
        if x_t.ndim != 3 or x_t.shape[1:] != (cond.shape[0], self.state_dim):
            raise TdflowError(f"x must have shape (n, {cond.shape[0]}, {self.state_dim}), got {tuple(x_t.shape)}")
        n = x_t.shape[0]
        flat = ((x_t - self.mean) / self.std).reshape(-1, self.state_dim)
        rep = cond.repeat(n, 1)
        g = self._generator(seed, None)
        lp = torch.cat([
            self.method.log_prob(self.nets, xc, cc, num_steps, divergence, num_probes, g)
            for xc, cc in zip(flat.split(chunk), rep.split(chunk))
        ])
        return (lp - torch.log(self.std).sum()).view(n, cond.shape[0])

    def q_value(self, reward_fn: Callable[[Any], Any], obs: Any, action: Any, num_samples: int,
                z: Any | None = None, **kw: Any) -> torch.Tensor:
        """``Q(s, a) = E_{X ~ m(.|s,a)}[r(X)] / (1 - gamma)`` (eq. 2): ``(B,)``."""
        if not callable(reward_fn):
            raise TdflowError(f"reward_fn must be callable, got {type(reward_fn).__name__}")
        x = self.sample(obs, action, num_samples, z, **kw)
        n = x.shape[0] * x.shape[1]
        r_t = _to_tensor(reward_fn(x.reshape(-1, self.state_dim)), "reward_fn's output", x.device)
        if tuple(r_t.shape) not in ((n,), (n, 1)):
            raise TdflowError(f"reward_fn's output must have shape ({n},) (one reward per state of the "
                              f"({n}, {self.state_dim}) batch it was given), got {tuple(r_t.shape)}")
        return r_t.view(num_samples, -1).mean(0) / (1.0 - self.gamma)

    def save(self, path: str | Path) -> None:
        """Write the GHM atomically to ``path`` in the artefact format (:mod:`tdflow.runs.artifact`, format
        ``tdflow-ghm``; ``.safetensors`` by convention, whatever the suffix).

        Tensors: ``nets.<name>`` (the sampling networks' state dict), ``norm.mean`` and ``norm.std``
        ``(state_dim,)`` (the state normaliser). Header ``meta``: :attr:`meta` as JSON, its tensors stored as
        ``meta/<key path>`` entries and its tuples tagged, so :func:`load` gives back the same ``meta``.
        (Training checkpoints, which also hold the optimisers' and the RNG's state, stay ``.pt``:
        :mod:`tdflow.training.checkpoint`.)
        """
        path = check_file_target(path, "GHM file")
        remove_stale_tmp(path)
        tensors: dict[str, torch.Tensor] = {f"nets.{k}": v for k, v in self.nets.state_dict().items()}
        tensors["norm.mean"], tensors["norm.std"] = self.mean, self.std
        meta = _encode_meta(self.meta, "meta", tensors)
        # clones: safetensors refuses tensors that share memory (a tied weight, meta's norm being self.mean)
        save_artifact(path, GHM_FORMAT, GHM_VERSION, {k: v.detach().cpu().clone() for k, v in tensors.items()},
                      meta)


# The GHM file: an artefact of this format and version (runs/artifact.py); GHM.save writes it, load reads it
# and the older torch files (save_checkpoint's) that GHM.save wrote before.
GHM_FORMAT, GHM_VERSION = "tdflow-ghm", "1"
_TENSOR, _TUPLE = "__tensor__", "__tuple__"  # the tags of a tensor and a tuple in a GHM file's JSON meta


def _encode_meta(obj: Any, where: str, tensors: dict[str, torch.Tensor]) -> Any:
    """``obj`` (a GHM's meta, or a value in it at key path ``where``) as JSON data: each tensor goes into
    ``tensors`` under ``where`` and is replaced by ``{"__tensor__": where}``, each tuple becomes
    ``{"__tuple__": [...]}`` (JSON has no tuples, and configs compare equal only as they were saved)."""
    if isinstance(obj, torch.Tensor):
        tensors[where] = obj
        return {_TENSOR: where}
    if isinstance(obj, tuple):
        return {_TUPLE: [_encode_meta(v, f"{where}/{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_encode_meta(v, f"{where}/{i}", tensors) for i, v in enumerate(obj)]
    if isinstance(obj, dict):
        bad = next((k for k in obj if not isinstance(k, str)), None)
        if bad is not None:
            raise TdflowError(f"GHM.save: {where} has the key {bad!r}; a GHM's meta takes string keys only")
        return {k: _encode_meta(v, f"{where}/{k}", tensors) for k, v in obj.items()}
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TdflowError(f"GHM.save: {where} is a {type(obj).__name__}; a GHM's meta holds JSON data and tensors only")


def _decode_meta(obj: Any, tensors: dict[str, torch.Tensor], path: Path) -> Any:
    """The inverse of :func:`_encode_meta`; a tag naming no stored tensor is one line naming ``path``."""
    if isinstance(obj, list):
        return [_decode_meta(v, tensors, path) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if set(obj) == {_TENSOR}:
        if obj[_TENSOR] not in tensors:
            raise TdflowError(f"GHM file {path}: its meta names the tensor {obj[_TENSOR]!r}, which it does not hold")
        return tensors[obj[_TENSOR]]
    if set(obj) == {_TUPLE} and isinstance(obj[_TUPLE], list):
        return tuple(_decode_meta(v, tensors, path) for v in obj[_TUPLE])
    return {k: _decode_meta(v, tensors, path) for k, v in obj.items()}


def read_ghm_file(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The contents of a GHM file as one payload ``{"meta", "nets", "norm": {"mean", "std"}}``, whichever way
    it was written: the artefact format (:meth:`GHM.save`), or an older ``.pt`` GHM or a training checkpoint
    (:func:`~tdflow.training.checkpoint.load_checkpoint`, whose payload is returned as it is). Nothing is
    checked beyond the file's format (:func:`check_payload` does that); tensors are on ``map_location``.

    Raises:
        TdflowError: one line naming the file: not there, unreadable, or an artefact of another kind (a policy,
            an FB model, ...), naming the kind found.
    """
    p = Path(path) if isinstance(path, (str, os.PathLike)) and str(path) != "" else None
    fmt = artifact_format(p) if p is not None and p.is_file() else None
    if p is None or fmt is None:
        return load_checkpoint(path, map_location=map_location)  # a torch file, or its one-line error
    if fmt != GHM_FORMAT:
        found = f"a {fmt!r} file" if fmt else "a safetensors file that names no tdflow format"
        raise TdflowError(f"{p}: {found}, not a GHM ({GHM_FORMAT!r}); tdflow.load reads the files GHM.save writes")
    stored, header = load_artifact(p, GHM_FORMAT, GHM_VERSION, "GHM file")
    stored = {k: v.to(map_location) for k, v in stored.items()}
    nets = {k.removeprefix("nets."): v for k, v in stored.items() if k.startswith("nets.")}
    meta = _decode_meta(header, stored, p)
    if "norm.mean" not in stored or "norm.std" not in stored:
        raise TdflowError(f"GHM file {p}: no state normaliser (tensors norm.mean and norm.std)")
    return {"meta": meta, "nets": nets, "norm": {"mean": stored["norm.mean"], "std": stored["norm.std"]}}


def _build(meta: dict[str, Any]) -> tuple[Method, nn.ModuleDict]:
    cls = get_method(meta["method"])
    method = cls(cls.config_cls(**meta["method_config"]), NetConfig(**_tuples(meta["train_config"]["net"])))
    cond_dim = meta["state_dim"] + meta["action_dim"] + meta.get("z_dim", 0)
    return method, method.build(meta["state_dim"], cond_dim)


def _tuples(d: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def saved_norm(payload: dict[str, Any]) -> dict[str, Any]:
    """The state normaliser ``{"mean", "std"}`` of a saved GHM or training checkpoint payload: a saved
    GHM holds it at the top level, a training checkpoint in its ``meta``."""
    return payload.get("norm") or payload["meta"]["norm"]


def _first_nonfinite(state: Any) -> str | None:
    """The name of the first floating-point tensor of a state dict holding NaN or inf, else ``None``."""
    names = [k for k, v in state.items() if isinstance(v, torch.Tensor) and v.is_floating_point()]
    if not names:
        return None
    flags = torch.stack([torch.isfinite(state[k]).all() for k in names]).cpu().tolist()
    return next((k for k, ok in zip(names, flags) if not ok), None)


def check_payload(path: str | Path, payload: dict[str, Any], weights: tuple[str, ...] = ("nets",)) -> None:
    """One-line TdflowError naming ``path`` unless a loaded GHM or training checkpoint is usable: its metadata
    (method, gamma in (0, 1), positive state and action dims), a normaliser of the state's shape with finite
    mean and finite std > 0, and finite tensors in each of the ``weights`` state dicts it has."""
    meta = payload.get("meta")
    if not isinstance(meta, dict):
        raise TdflowError(f"checkpoint {path}: no metadata ('meta'); not a GHM or training checkpoint")
    for key in ("method", "gamma", "state_dim", "action_dim", "method_config", "train_config"):
        if key not in meta:
            raise TdflowError(f"checkpoint {path}: metadata has no {key!r}")
    if not isinstance(meta["method"], str):
        raise TdflowError(f"checkpoint {path}: method is {meta['method']!r}, not a name")
    try:
        get_method(meta["method"])
    except TdflowError as e:
        raise TdflowError(f"checkpoint {path}: {e}") from None
    g = meta["gamma"]
    if isinstance(g, bool) or not isinstance(g, (int, float)) or not 0.0 < float(g) < 1.0:
        raise TdflowError(f"checkpoint {path}: gamma is {g!r}, must lie in the open interval (0, 1)")
    for key, lo in (("state_dim", 1), ("action_dim", 1), ("z_dim", 0)):
        v = meta.get(key, 0)
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise TdflowError(f"checkpoint {path}: {key} is {v!r}, must be an integer >= {lo}")
    if not isinstance(payload.get("nets"), dict):
        raise TdflowError(f"checkpoint {path}: no network weights ('nets')")
    try:
        norm = saved_norm(payload)
    except (KeyError, TypeError):
        norm = None
    if not isinstance(norm, dict) or not all(isinstance(norm.get(k), torch.Tensor) for k in ("mean", "std")):
        raise TdflowError(f"checkpoint {path}: no state normaliser (norm mean and std)")
    ds = meta["state_dim"]
    for key in ("mean", "std"):
        t = norm[key]
        if tuple(t.shape) != (ds,):
            raise TdflowError(f"checkpoint {path}: norm {key} has shape {tuple(t.shape)}, state_dim is {ds}")
        if not bool(torch.isfinite(t).all()):
            raise TdflowError(f"checkpoint {path}: norm {key} holds NaN or inf")
    if not bool((norm["std"] > 0).all()):
        raise TdflowError(f"checkpoint {path}: norm std has an entry <= 0 ({norm['std'].min().item():g})")
    for key in weights:
        state = payload.get(key)
        if isinstance(state, dict) and (bad := _first_nonfinite(state)) is not None:
            raise TdflowError(f"checkpoint {path}: weight {key}/{bad} holds NaN or inf")


def load(path: str | Path, device: str | torch.device = "cpu") -> GHM:
    """Load a GHM saved by :meth:`GHM.save`, an older ``.pt`` GHM file, or a training checkpoint (no code runs:
    safetensors, or ``torch.load(weights_only=True)``).

    The file is checked first (:func:`check_payload`): finite weights and normaliser, std > 0, gamma in
    (0, 1), dims that match; a bad one, or a file of another kind (a policy, an FB model), is refused with one
    line naming it.
    """
    dev = resolve_device(device)
    payload = read_ghm_file(path, map_location=dev)
    # A training checkpoint with a sampling average (TrainConfig.sample_ema) samples with it, as the GHM
    # that training returns does.
    weights = "averaged" if "averaged" in payload else "nets"
    check_payload(path, payload, (weights,))
    meta = payload["meta"]
    try:
        method, nets = _build(meta)
        nets.load_state_dict(payload[weights])
    except TdflowError as e:
        raise TdflowError(f"checkpoint {path}: {e}") from None
    except (TypeError, ValueError, RuntimeError, KeyError) as e:
        raise TdflowError(f"checkpoint {path}: its networks do not match its metadata ({brief(e)})") from None
    norm = saved_norm(payload)
    return GHM(method, nets.to(dev), meta, torch.as_tensor(norm["mean"]), torch.as_tensor(norm["std"]), dev)


def _policy_actions(policy: Policy, next_obs: torch.Tensor, action_dim: int, chunk: int = 65_536) -> torch.Tensor:
    """``A' = pi(S')`` for every next state, computed once (the evaluated policy is fixed)."""
    return torch.cat([call_policy(policy, c, action_dim) for c in next_obs.split(chunk)])


def to_device(x: torch.Tensor, dev: torch.device) -> torch.Tensor:
    """``x`` on ``dev``; host-to-GPU copies go through pinned memory (one copy of the whole dataset, made
    at the start of training, so batches are then sampled on the device). A no-op on the CPU."""
    if dev.type == "cuda" and x.device.type == "cpu":
        return x.pin_memory().to(dev, non_blocking=True)
    return x.to(dev)


def _policy_family(
    policy: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], z_sampler: Callable[..., torch.Tensor],
    data: Transitions, mean: torch.Tensor, std: torch.Tensor, dev: torch.device,
) -> tuple[int, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]]:
    """Check a policy family and its z sampler on a probe batch; return ``z_dim`` and ``pi_z(S')``.

    The returned function takes *normalised* next states (the trainer's space) and un-normalises them
    before calling the policy, which sees raw observations like everywhere else.
    """
    probe = z_sampler(2, torch.Generator(device=dev).manual_seed(0))
    if not isinstance(probe, torch.Tensor) or probe.ndim != 2 or probe.shape[0] != 2:
        got: tuple[int, ...] | str = tuple(probe.shape) if isinstance(probe, torch.Tensor) else type(probe).__name__
        raise TdflowError(f"z_sampler(n, generator) must return a tensor of shape (n, z_dim), got {got} for n = 2")
    z_dim = int(probe.shape[1])
    try:
        a = policy(data.next_obs[:2].to(dev), probe.to(dev))
    except TypeError as e:
        raise TdflowError(f"with z_sampler, policy must be called as policy(obs, z): {e}") from None
    if not isinstance(a, torch.Tensor) or tuple(a.shape) != (2, data.action_dim):
        got = tuple(a.shape) if hasattr(a, "shape") else type(a).__name__
        raise TdflowError(f"policy(obs, z) must return a torch tensor of shape (N, {data.action_dim}), got {got}")

    def next_action_fn(next_obs: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return policy(next_obs * std + mean, z).float()

    return z_dim, next_action_fn


def _norm_stats(data: Transitions, normalize: bool) -> tuple[torch.Tensor, torch.Tensor]:
    if not normalize:
        return torch.zeros(data.state_dim), torch.ones(data.state_dim)
    both = torch.cat([data.obs, data.next_obs]).double()
    std = both.std(0)
    # A constant dimension (std 0) would blow up; leave it unscaled.
    std = torch.where(std > 1e-8, std, torch.ones_like(std))
    return both.mean(0).float(), std.float()


# Training settings that change how a run is carried out, not what it computes. The precision (``amp``)
# is one: master weights, EMA and optimiser state stay fp32 in either, so a checkpoint trained in bf16
# resumes in fp32 and vice versa (a note says so), and a cached model trained with ``amp="bf16"`` still
# serves a preset that now says ``"auto"``. (The training fingerprint does see the precision a model ran
# in: ``training.precision.trained_config``.)
HOW_FIELDS = frozenset({"checkpoint_every", "log_every", "compile", "amp"})
# ... and what a resumed run may change besides: how long it runs.
_RESUMABLE_CHANGES = HOW_FIELDS | {"steps"}


def config_difference(saved: dict[str, Any], train_config: dict[str, Any], method_config: dict[str, Any],
                      ignore: frozenset[str] = HOW_FIELDS) -> tuple[str, Any, Any] | None:
    """The first ``(field, saved value, new value)`` in which a model's saved ``meta`` (its ``train_config`` and
    ``method_config``) differs from the given configs (``dataclasses.asdict``), ``ignore``'d train fields
    aside; ``None`` if they agree."""
    for part, new in (("train_config", train_config), ("method_config", method_config)):
        old = saved.get(part, {})
        diff = sorted(k for k in set(old) | set(new)
                      if old.get(k) != new.get(k) and not (part == "train_config" and k in ignore))
        if diff:
            return diff[0], old.get(diff[0]), new.get(diff[0])
    return None


def expected_configs(preset: str, method: str, overrides: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``train_config`` and ``method_config`` (as saved in a GHM's meta) of ``tdflow.train(preset=, method=,
    **overrides)``."""
    cfg, mcfg = apply_overrides(get_preset(preset), get_method(method).config_cls(), dict(overrides))
    return dataclasses.asdict(cfg), dataclasses.asdict(mcfg)


_FORCE_HINT = "pass force_resume=True / --force-resume to resume anyway, or start a fresh run"


def _check_resume(checkpoint: str | Path, saved: dict[str, Any], meta: dict[str, Any], force: bool) -> None:
    """Compare a checkpoint with the run resuming it; on a match (or with ``force``) record the provenance.

    What can never be resumed (another method, dims or network) is refused with one line. What a run could
    continue from but would then not be the run it claims to be (another gamma, setting, seed, data or
    policy) is refused with one line naming each difference unless ``force``; a forced resume says so on
    stderr and keeps the checkpoint's provenance in ``meta["provenance_history"]``. A checkpoint written
    before provenance was recorded resumes with a one-line notice.
    """
    for key in ("method", "state_dim", "action_dim", "z_dim"):
        if saved.get(key, 0 if key == "z_dim" else None) != meta[key]:
            raise TdflowError(f"checkpoint {checkpoint}: {key} is {saved.get(key)!r}, "
                              f"this run has {meta[key]!r}; cannot resume")
    old_net, new_net = saved["train_config"].get("net"), meta["train_config"]["net"]
    if old_net != new_net:
        raise TdflowError(f"checkpoint {checkpoint}: its network is {old_net!r}, this run's is {new_net!r}; "
                          f"cannot resume")
    diffs = []
    if saved["gamma"] != meta["gamma"]:
        diffs.append(f"gamma is {saved['gamma']!r}, this run has {meta['gamma']!r}")
    if (diff := config_difference(saved, meta["train_config"], meta["method_config"], _RESUMABLE_CHANGES)):
        k, old, new = diff
        diffs.append(f"{k} is {old!r}, this run has {new!r}")
    if "seed" in saved and saved["seed"] != meta["seed"]:
        diffs.append(f"seed is {saved['seed']!r}, this run has {meta['seed']!r}")
    old_prov = saved.get("provenance")
    if isinstance(old_prov, dict):
        diffs += provenance.differences(old_prov, meta["provenance"])
    history = list(saved.get("provenance_history") or [])
    if diffs and not force:
        raise TdflowError(f"checkpoint {checkpoint}: {'; '.join(diffs)}; cannot resume ({_FORCE_HINT})")
    if not isinstance(old_prov, dict):
        print(f"tdflow: resuming {checkpoint}, which records no provenance (an older tdflow wrote it): its data "
              f"and policy are not checked", file=sys.stderr, flush=True)
        history.append({"step": int(saved.get("step", 0)), "provenance": None, "forced": diffs})
    elif diffs:
        print(f"tdflow: force_resume: resuming {checkpoint} although {'; '.join(diffs)}; its provenance is kept "
              f"in meta['provenance_history']", file=sys.stderr, flush=True)
        history.append({"step": int(saved.get("step", 0)), "provenance": old_prov, "forced": diffs})
    meta["provenance_history"] = history


def train(
    data: Transitions, policy: Policy, method: str = "td2-cfm", gamma: float = 0.99, steps: int | None = None,
    seed: int = 0, device: str | torch.device = "auto", *, preset: str = "cpu", log_dir: str | Path | None = None,
    checkpoint: str | Path | None = None, resume: bool = False, force_resume: bool = False, progress: bool = True,
    z_sampler: Callable[[int, torch.Generator], torch.Tensor] | None = None,
    callback: Callable[[Trainer], None] | None = None, **overrides: Any,
) -> GHM:
    """Train a GHM of ``policy``'s successor measure from off-policy transitions.

    Args:
        data: ``Transitions(obs, action, next_obs)``.
        policy: batched deterministic policy ``obs (N, ds) -> action (N, da)`` (numpy or torch). With
            ``z_sampler`` it is a policy *family* ``policy(obs (N, ds), z (N, dz)) -> action (N, da)``
            called on torch tensors (e.g. ``tdflow.fb.FBModel.act``).
        z_sampler: makes the GHM policy-conditioned (paper §5.2): ``z_sampler(n, generator) -> (n, dz)``
            draws the embeddings of each batch (e.g. FB's training distribution); the network is
            conditioned on ``(s, a, z)`` and bootstraps with ``A' = pi_z(S')``. Sample with
            ``ghm.sample(obs, action, n, z=...)``.
        method: a name in ``tdflow.methods.METHODS``.
        gamma: discount in (0, 1).
        steps: gradient steps (default: the preset's).
        seed: seeds the network initialisation and every random draw of training.
        device: ``"cpu"``, ``"cuda"`` or ``"auto"``.
        preset: a name in ``tdflow.config.PRESETS`` (``"cpu"`` by default; ``"paper"`` for Table 5).
        log_dir: CSV + TensorBoard logs. checkpoint: checkpoint path; with ``resume=True`` training
            continues from it. The checkpoint records the run's provenance (fingerprints of the data and
            the policy, the seed and the settings: ``tdflow.training.provenance``); resuming with other ones
            is refused with one line naming what differs, unless ``force_resume=True``, which resumes and
            keeps the checkpoint's provenance in ``meta["provenance_history"]``.
        callback: called as ``callback(trainer)`` after every training step (e.g. to evaluate at milestones:
            ``trainer.step``, ``trainer.sampling_nets``; see ``tdflow.bench.accuracy``).
        **overrides: any field of TrainConfig, NetConfig or the method's config.

    Returns:
        The trained :class:`GHM` (online network).
    """
    gamma = check_gamma(gamma)
    if not isinstance(data, Transitions):
        raise TdflowError(f"data must be a tdflow.Transitions, got {type(data).__name__}")
    cls = get_method(method)
    if steps is not None:
        overrides["steps"] = steps
    cfg, mcfg = apply_overrides(get_preset(preset), cls.config_cls(), overrides)
    # Validation at the door: every setting is checked before any work (or any file) is touched.
    validate_train_config(cfg)
    validate_method_config(mcfg)
    check_amp(cfg.amp)
    seed = check_int("seed", seed, minimum=0)
    check_bool("resume", resume)
    check_bool("force_resume", force_resume)
    validate_checkpoint_target(checkpoint, cfg)
    validate_log_dir(log_dir)
    if not callable(policy):
        raise TdflowError(f"policy must be callable, got {type(policy).__name__}")
    for name, fn in (("z_sampler", z_sampler), ("callback", callback)):
        if fn is not None and not callable(fn):
            raise TdflowError(f"{name} must be callable or None, got {type(fn).__name__}")
    dev = resolve_device(device)
    # "auto" -> "none" or "bf16" for this device (one line says which and why); the Trainer runs the
    # resolved value, the saved train_config keeps the requested one and meta["amp_resolved"] what ran.
    amp = resolve_amp(cfg.amp, dev)
    generator = seed_everything(seed, dev)
    mean, std = _norm_stats(data, cfg.normalize)
    z_dim, next_action, next_action_fn = 0, None, None
    if z_sampler is None:
        next_action = _policy_actions(policy, data.next_obs, data.action_dim).to(dev)
        probe = next_action[provenance.probe_index(len(data)).to(dev)]
    else:
        # with a z_sampler, `policy` is a family policy(obs, z) (checked on a probe batch by _policy_family)
        z_dim, next_action_fn = _policy_family(policy, z_sampler, data, mean.to(dev), std.to(dev), dev)  # type: ignore[arg-type]
        probe = provenance.family_probe(policy, z_sampler, data.next_obs, dev)  # type: ignore[arg-type]
    ema = cfg.ema if cfg.ema is not None else auto_ema(gamma, cfg.steps)
    method_obj = cls(mcfg, cfg.net)
    nets = method_obj.build(data.state_dim, data.state_dim + data.action_dim + z_dim).to(dev)
    meta = {"method": method, "gamma": gamma, "state_dim": data.state_dim, "action_dim": data.action_dim,
            "z_dim": z_dim, "seed": seed, "method_config": dataclasses.asdict(mcfg),
            "train_config": dataclasses.asdict(cfg), "amp_resolved": amp, "norm": {"mean": mean, "std": std}}
    # What this run is trained on (checked when it resumes): data, policy, seed and settings.
    meta["provenance"] = provenance.make(
        provenance.data_fingerprint(data.obs, data.action, data.next_obs), provenance.policy_fingerprint(probe),
        seed, provenance.config_fingerprint(gamma, dataclasses.asdict(cfg), dataclasses.asdict(mcfg),
                                            _RESUMABLE_CHANGES))
    dd = DeviceData(to_device((data.obs - mean) / std, dev), to_device(data.action, dev),
                    to_device((data.next_obs - mean) / std, dev), next_action, z_sampler, next_action_fn)
    run_cfg = dataclasses.replace(cfg, amp=amp)
    trainer = Trainer(method_obj, nets, dd, run_cfg, gamma, ema, generator, dev, log_dir, checkpoint, meta,
                      progress, callback)
    if resume and checkpoint is not None and Path(checkpoint).exists():
        payload = load_checkpoint(checkpoint, map_location=dev)
        check_payload(checkpoint, payload, ("nets", "target", "averaged"))
        _check_resume(checkpoint, payload["meta"], meta, force_resume)
        if (was := trained_amp(payload["meta"])) != amp:
            print(f"tdflow: resuming {checkpoint} (trained so far with amp={was!r}) with amp={amp!r}",
                  file=sys.stderr, flush=True)
        trainer.load_state(payload)
    trainer.fit()
    return GHM(method_obj, trainer.sampling_nets, {**meta, "step": trainer.step, "ema": ema}, mean, std, dev)
