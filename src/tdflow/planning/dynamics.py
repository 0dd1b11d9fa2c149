"""A learned one-step dynamics model: the model MPPI plans with (paper §6.4, Table 9).

The paper's MPPI baseline uses "a one-step dynamics model of similar capacity to TD²-CFM" and says no
more. We use a deterministic residual MLP that predicts the state change ``Δs = s' − s`` from
``(s, a)``, all in standardised units:

* inputs ``x = [(s − μ_s) / σ_s, (a − μ_a) / σ_a]`` and target ``y = (Δs − μ_Δ) / σ_Δ``, with the
  per-dimension means and standard deviations of the training data (stored with the model);
* ``f(x) = W_out · mish(LN(h_L))``, ``h_0 = W_in x``, ``h_l = h_{l−1} + W_l2 · mish(LN(W_l1 · h_{l−1}))``
  (one pre-activation residual block per hidden width, LayerNorm without affine, as the U-Net field's
  blocks minus FiLM);
* prediction ``ŝ' = s + μ_Δ + σ_Δ · f(x)``; loss: mean squared error in ``y`` units (per member);
* an optional ensemble of ``ensemble`` independently initialised members, each with its own
  minibatches, evaluated together by batched matmuls; ``predict`` returns the members' mean.

The state is whatever the transitions hold; for MPPI it is the environment observation (the maze,
walker and cheetah GHM state *is* the observation, see :mod:`tdflow.planning.mppi` for the quadruped).
See ``docs/mppi.md`` for the presets and the measured errors.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tdflow.configbase import FrozenConfig, pick_preset, ranged
from tdflow.devices import resolve_device
from tdflow.errors import TdflowError
from tdflow.models.activations import mish
from tdflow.models.ensemble import EnsembleLinear
from tdflow.progress import progress_bar
from tdflow.runs.artifact import load_artifact, save_artifact
from tdflow.training.logging import Logger, make_logger
from tdflow.types import Transitions

FORMAT = "tdflow-dynamics"
VERSION = "1"


@dataclass(frozen=True)
class DynamicsConfig(FrozenConfig):
    """Training and architecture of the one-step model (defaults = the ``paper`` preset)."""

    steps: int = ranged(500_000)
    """Gradient steps (the paper gives none; see docs/mppi.md)."""
    batch_size: int = ranged(1024)
    hidden: tuple[int, ...] = (512, 512, 512)
    """One residual block per entry; all entries must be equal (the residual adds h to itself)."""
    ensemble: int = ranged(1)
    """Number of independently trained members; ``predict`` averages them."""
    lr: float = ranged(1e-4, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    weight_decay: float = ranged(1e-3, lo=0.0)
    adam_eps: float = ranged(1e-4, lo=0.0)
    lr_decay: bool = False
    """Cosine-decay the learning rate to 0 over ``steps`` (off for the paper preset, as Table 5)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(set(self.hidden)) != 1:
            raise TdflowError(f"DynamicsConfig.hidden must be equal positive widths, got {self.hidden!r}")


# paper: the field's width and depth (512 x 3), batch 1024 and Table 5's optimiser; steps assumed.
# cpu: a few minutes of one core (docs/mppi.md has the measured step costs). tiny: tests.
PRESETS: dict[str, DynamicsConfig] = {
    "paper": DynamicsConfig(),
    "cpu": DynamicsConfig(steps=10_000, batch_size=256, hidden=(256, 256), lr=1e-3, weight_decay=0.0,
                          adam_eps=1e-8, lr_decay=True),
    "tiny": DynamicsConfig(steps=300, batch_size=64, hidden=(32, 32), lr=3e-3, weight_decay=0.0,
                           adam_eps=1e-8, lr_decay=True),
}


def preset(name: str, **overrides: Any) -> DynamicsConfig:
    """Named config with overrides, e.g. ``preset("cpu", ensemble=3)``."""
    return pick_preset(PRESETS, name, "dynamics", **overrides)


_preset = preset  # train_dynamics has an argument named ``preset``


class ResidualDeltaNet(nn.Module):
    """The ensemble of residual MLPs ``f``: ``(n, B, ds + da) -> (n, B, ds)`` (normalised units)."""

    def __init__(self, in_dim: int, out_dim: int, hidden: tuple[int, ...], n: int) -> None:
        super().__init__()
        w = hidden[0]
        self.inp = EnsembleLinear(n, in_dim, w)
        self.blocks = nn.ModuleList(
            nn.ModuleList([EnsembleLinear(n, w, w), EnsembleLinear(n, w, w)]) for _ in hidden)
        self.out = EnsembleLinear(n, w, out_dim)
        self.width = w

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.inp(x)
        for block in self.blocks:
            lin1, lin2 = cast(nn.ModuleList, block)
            h = h + lin2(mish(F.layer_norm(lin1(h), (self.width,))))
        return self.out(mish(F.layer_norm(h, (self.width,))))


class DynamicsModel(nn.Module):
    """Deterministic one-step model ``ŝ' = s + Δ̂(s, a)`` with its normalisation statistics.

    Attributes:
        obs_dim, action_dim: state and action sizes. config: the :class:`DynamicsConfig`.
        meta: JSON-able facts saved with the model (seed, training summary, anything the caller adds).
    """

    # buffers (registered in __init__)
    obs_mean: torch.Tensor
    obs_std: torch.Tensor
    action_mean: torch.Tensor
    action_std: torch.Tensor
    delta_mean: torch.Tensor
    delta_std: torch.Tensor

    def __init__(self, obs_dim: int, action_dim: int, config: DynamicsConfig,
                 meta: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.config = int(obs_dim), int(action_dim), config
        self.meta: dict[str, Any] = dict(meta or {})
        ds, da = self.obs_dim, self.action_dim
        self.net = ResidualDeltaNet(ds + da, ds, config.hidden, config.ensemble)
        for name, dim in (("obs", self.obs_dim), ("action", self.action_dim), ("delta", self.obs_dim)):
            self.register_buffer(f"{name}_mean", torch.zeros(dim))
            self.register_buffer(f"{name}_std", torch.ones(dim))

    @property
    def device(self) -> torch.device:
        return self.obs_mean.device

    def num_parameters(self) -> int:
        """Trainable parameters of all members together."""
        return sum(p.numel() for p in self.net.parameters())

    def set_statistics(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> None:
        """Per-dimension mean/std of ``s``, ``a`` and ``Δs`` from data ``(N, ·)`` (std floored at 1e-6)."""
        delta = (next_obs - obs).double()
        for name, x in (("obs", obs.double()), ("action", action.double()), ("delta", delta)):
            getattr(self, f"{name}_mean").copy_(x.mean(0))
            std = x.std(0).clamp_min(1e-6) if x.shape[0] > 1 else torch.ones(x.shape[1])
            getattr(self, f"{name}_std").copy_(std)

    def inputs(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Normalised network input ``(..., ds + da)``."""
        obs_n = (obs - self.obs_mean) / self.obs_std
        return torch.cat([obs_n, (action - self.action_mean) / self.action_std], -1)

    def members(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Every member's normalised Δ prediction: ``(N, ds), (N, da) -> (n, N, ds)`` (with grad)."""
        x = self.inputs(obs, action).unsqueeze(0).expand(self.config.ensemble, -1, -1)
        return self.net(x)

    def _check(self, obs: Any, action: Any, what: str) -> tuple[torch.Tensor, torch.Tensor]:
        o, a = _as_float(obs, "obs", self.device), _as_float(action, "action", self.device)
        if o.ndim != 2 or o.shape[1] != self.obs_dim:
            raise TdflowError(f"DynamicsModel.{what}: obs must have shape (N, {self.obs_dim}), "
                              f"got {tuple(o.shape)}")
        want = (o.shape[0], self.action_dim) if what == "predict" else (o.shape[0], "H", self.action_dim)
        ok = a.ndim == len(want) and a.shape[0] == o.shape[0] and a.shape[-1] == self.action_dim
        if not ok:
            raise TdflowError(f"DynamicsModel.{what}: actions must have shape {want}, got {tuple(a.shape)}")
        return o, a

    def step(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Unchecked ensemble-mean next state ``(N, ds), (N, da) -> (N, ds)`` (the planner's inner loop)."""
        d = self.members(obs, action).mean(0)
        return obs + self.delta_mean + self.delta_std * d

    @torch.no_grad()
    def predict(self, obs: Any, action: Any) -> torch.Tensor:
        """Next states ``ŝ'``: obs ``(N, ds)``, action ``(N, da)`` -> ``(N, ds)`` float32 torch, no grad."""
        o, a = self._check(obs, action, "predict")
        return self.step(o, a)

    @torch.no_grad()
    def rollout(self, obs: Any, actions: Any) -> torch.Tensor:
        """Open-loop predicted states: obs ``(N, ds)``, actions ``(N, H, da)`` -> ``(N, H, ds)``.

        ``states[:, h]`` is the model's ``ŝ_{h+1}`` after applying ``actions[:, 0..h]`` from ``obs``.
        """
        s, a = self._check(obs, actions, "rollout")
        out = []
        for h in range(a.shape[1]):
            s = self.step(s, a[:, h])
            out.append(s)
        return torch.stack(out, 1) if out else s.new_zeros(s.shape[0], 0, self.obs_dim)

    def check_compatible(self, obs_dim: int | None = None, action_dim: int | None = None,
                         source: str = "dynamics model") -> None:
        """Raise a one-line TdflowError if the model's sizes differ from ``obs_dim`` / ``action_dim``."""
        if obs_dim is not None and int(obs_dim) != self.obs_dim:
            raise TdflowError(f"{source}: dynamics model obs_dim is {self.obs_dim}, expected {obs_dim}")
        if action_dim is not None and int(action_dim) != self.action_dim:
            raise TdflowError(f"{source}: dynamics model action_dim is {self.action_dim}, "
                              f"expected {action_dim}")

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write ``.safetensors`` (tensors + JSON meta in the header); parent folders are created."""
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        meta = {**self.meta, "obs_dim": self.obs_dim, "action_dim": self.action_dim,
                "config": self.config.to_dict()}
        return save_artifact(path, FORMAT, VERSION, tensors, meta)


def _as_float(x: Any, name: str, device: torch.device) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to(device=device, dtype=torch.float32)
    try:
        return torch.as_tensor(np.asarray(x, dtype=np.float32), device=device)
    except (TypeError, ValueError) as e:
        raise TdflowError(f"DynamicsModel: cannot convert {name} to a float array ({e})") from None


def load_dynamics(path: str | os.PathLike[str], obs_dim: int | None = None, action_dim: int | None = None,
                  device: str | torch.device = "cpu") -> DynamicsModel:
    """Load a model written by :meth:`DynamicsModel.save`; given dims are checked (one-line TdflowError)."""
    p = Path(path)
    tensors, meta = load_artifact(p, FORMAT, VERSION, "dynamics model")
    try:
        ds, da = int(meta.pop("obs_dim")), int(meta.pop("action_dim"))
        cfg = _config_from(meta.pop("config"))
    except (KeyError, ValueError, TypeError, TdflowError) as e:
        raise TdflowError(f"{p}: bad dynamics model metadata ({e})") from None
    model = DynamicsModel(ds, da, cfg, meta)
    try:
        model.load_state_dict(tensors, strict=True)
    except (RuntimeError, TypeError) as e:
        raise TdflowError(f"{p}: tensors do not match metadata ({str(e).splitlines()[0]})") from None
    model.check_compatible(obs_dim, action_dim, source=str(p))
    return model.to(device).eval()


def _config_from(d: dict[str, Any]) -> DynamicsConfig:
    d = dict(d)
    if "hidden" in d:
        d["hidden"] = tuple(d["hidden"])
    return DynamicsConfig().replace(**d)


# ---------------------------------------------------------------------------------------------
# Training and held-out errors


def train_dynamics(data: Transitions, preset: str | DynamicsConfig = "cpu", seed: int = 0,
                   steps: int | None = None, device: str | torch.device = "cpu", progress: bool = True,
                   log_dir: str | os.PathLike[str] | None = None, logger: Logger | None = None,
                   **overrides: Any) -> DynamicsModel:
    """Fit a :class:`DynamicsModel` to ``data`` by MSE on standardised ``Δs`` (AdamW, uniform minibatches).

    Args:
        data: reward-free ``Transitions(obs (N, ds), action (N, da), next_obs (N, ds))``.
        preset: a name in :data:`PRESETS` or a :class:`DynamicsConfig`; ``steps`` and ``**overrides``
            (any config field) replace its values.
        seed: seeds the initialisation (under ``fork_rng``: the global RNG is left alone) and minibatches.
        log_dir, logger: where the curve goes, every 200 steps: the MSE averaged over those steps (per
            member, standardised units), the learning rate and steps/s (a
            :class:`~tdflow.training.logging.Logger` of ``log_dir``, or ``logger``; neither: none).

    Returns:
        The model in eval mode; ``model.meta["train"]`` holds the final loss, wall and CPU seconds.
    """
    if not isinstance(data, Transitions):
        raise TdflowError(f"train_dynamics: data must be a tdflow.Transitions, got {type(data).__name__}")
    if steps is not None:
        overrides["steps"] = steps
    if isinstance(preset, DynamicsConfig):
        cfg = preset.replace(**overrides)
    else:
        cfg = _preset(str(preset), **overrides)
    dev = resolve_device(device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        model = DynamicsModel(data.state_dim, data.action_dim, cfg)
    model.set_statistics(data.obs, data.action, data.next_obs)
    model.to(dev).train()
    with torch.no_grad():
        obs, act, nxt = data.obs.to(dev), data.action.to(dev), data.next_obs.to(dev)
        x = model.inputs(obs, act)
        y = (nxt - obs - model.delta_mean) / model.delta_std
    opt = torch.optim.AdamW(model.net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay,
                            eps=cfg.adam_eps)
    sched = (torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 0.5 * (1.0 + math.cos(math.pi * i / cfg.steps)))
             if cfg.lr_decay else None)
    g = torch.Generator(device=dev).manual_seed(int(seed))
    n, t0, c0 = cfg.ensemble, time.perf_counter(), time.process_time()
    running: list[torch.Tensor] = []
    last = float("nan")
    log = make_logger(log_dir, logger, config=cfg.to_dict())
    bar = progress_bar(range(cfg.steps), desc="dynamics", disable=not progress, file=sys.stderr, mininterval=1.0)
    log.start(0)
    try:
        for i in bar:
            # Each member draws its own minibatch, so the members see different data orders.
            idx = torch.randint(x.shape[0], (n, cfg.batch_size), generator=g, device=dev)
            loss = ((model.net(x[idx]) - y[idx]) ** 2).mean(dim=(1, 2)).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            lr = opt.param_groups[0]["lr"]  # the rate this step used
            opt.step()
            if sched is not None:
                sched.step()
            running.append(loss.detach() / n)
            if len(running) == 200 or i + 1 == cfg.steps:
                last = float(torch.stack(running).mean())  # host sync only here
                running.clear()
                if not math.isfinite(last):
                    raise TdflowError(f"train_dynamics diverged at step {i + 1}: loss {last}")
                bar.set_postfix(mse=f"{last:.3g}", refresh=False)
                log.log(i + 1, {"mse": last, "lr": lr, "steps_per_s": (i + 1) / (time.perf_counter() - t0)})
    finally:
        log.close()
    model.eval()
    model.meta.update(seed=int(seed), train={
        "final_mse_normalised": last, "steps": cfg.steps, "transitions": len(data),
        "wall_seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0})
    return model


@torch.no_grad()
def one_step_error(model: DynamicsModel, data: Transitions, chunk: int = 65_536) -> dict[str, Any]:
    """Held-out one-step error of ``model`` on ``data``.

    Returns a dict with ``rmse`` ``(ds,)`` (state units), ``nmse`` (mean over dims of
    ``MSE_d / Var(Δs_d)`` on ``data``: 0 is perfect, 1 is no better than the mean change) and
    ``nmse_zero`` (the same for predicting ``ŝ' = s``, the copy-the-state baseline).
    """
    if not isinstance(data, Transitions):
        raise TdflowError(f"one_step_error: data must be a tdflow.Transitions, got {type(data).__name__}")
    model.check_compatible(data.state_dim, data.action_dim, source="one_step_error")
    se = torch.zeros(data.state_dim, dtype=torch.float64)
    for lo in range(0, len(data), chunk):
        o, a, o2 = (t[lo:lo + chunk].to(model.device) for t in (data.obs, data.action, data.next_obs))
        se += ((model.step(o, a) - o2).double() ** 2).sum(0).cpu()
    delta = (data.next_obs - data.obs).double()
    var = delta.var(0).clamp_min(1e-12)
    mse = se / len(data)
    return {"rmse": mse.sqrt(), "nmse": float((mse / var).mean()),
            "nmse_zero": float(((delta ** 2).mean(0) / var).mean())}


@torch.no_grad()
def open_loop_error(model: DynamicsModel, states: Any, actions: Any) -> torch.Tensor:
    """RMSE of open-loop predictions along true trajectories.

    Args:
        states: true states ``(N, H + 1, ds)`` (``states[:, 0]`` is the start).
        actions: the actions taken ``(N, H, da)``.

    Returns:
        ``(H, ds)`` float64: ``rmse[h, d]`` = RMS over the N windows of ``ŝ_{h+1} − s_{h+1}`` in dim d.
    """
    s = _as_float(states, "states", model.device)
    a = _as_float(actions, "actions", model.device)
    if s.ndim != 3 or a.ndim != 3 or s.shape[1] != a.shape[1] + 1 or s.shape[0] != a.shape[0]:
        raise TdflowError(f"open_loop_error: states must be (N, H+1, ds) and actions (N, H, da), "
                          f"got {tuple(s.shape)} and {tuple(a.shape)}")
    pred = model.rollout(s[:, 0], a)
    return ((pred - s[:, 1:]).double() ** 2).mean(0).sqrt().cpu()


def trajectory_windows(obs: Any, action: Any, next_obs: Any, episode: Any, horizon: int, num: int,
                       seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random length-``horizon`` windows of consecutive transitions that stay inside one episode.

    The rows must be in episode order, as ``tdflow.data.load`` stores them (transition ``k`` of an
    episode right after ``k − 1``). Returns ``(states (num, H+1, ds), actions (num, H, da))``.
    """
    ep = np.asarray(episode)
    h = int(horizon)
    if h < 1 or int(num) < 1:
        raise TdflowError(f"trajectory_windows: horizon and num must be >= 1, got {horizon} and {num}")
    starts = np.flatnonzero(ep[: len(ep) - h + 1] == ep[h - 1:]) if len(ep) >= h else np.array([], int)
    if starts.size == 0:
        raise TdflowError(f"trajectory_windows: no episode has {h} consecutive transitions")
    pick = np.sort(np.random.default_rng(seed).choice(starts, size=int(num), replace=starts.size < int(num)))
    rows = pick[:, None] + np.arange(h)[None]
    o, a, o2 = np.asarray(obs), np.asarray(action), np.asarray(next_obs)
    states = np.concatenate([o[pick][:, None], o2[rows]], axis=1).astype(np.float32)
    return states, a[rows].astype(np.float32)
