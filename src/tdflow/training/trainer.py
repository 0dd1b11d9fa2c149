"""The one Trainer shared by every method. It never looks at the method's name: it samples batches,
asks the method for one loss per parameter group (in the method's ``groups`` order), steps that
group's AdamW, updates the EMA target networks, logs and checkpoints."""

from __future__ import annotations

import copy
import math
import shutil
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from tdflow.config import TrainConfig, ema_at, lr_factor
from tdflow.errors import TdflowError
from tdflow.methods.base import Batch, Context, Method, make_cond
from tdflow.progress import progress_bar as tqdm
from tdflow.training.checkpoint import save_checkpoint
from tdflow.training.logging import Logger


@dataclass
class DeviceData:
    """Normalised transitions kept on the training device; batches are sampled there (no host copies).

    ``next_action`` holds ``pi(S')`` precomputed once for a fixed policy. For policy-conditioned GHMs,
    ``z_sampler(B, generator) -> (B, dz)`` draws embeddings and ``next_action_fn(next_obs, z)``
    computes ``pi_z(S')`` per batch instead.
    """

    obs: torch.Tensor
    action: torch.Tensor
    next_obs: torch.Tensor
    next_action: torch.Tensor | None = None
    z_sampler: Callable[[int, torch.Generator], torch.Tensor] | None = None
    next_action_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        idx = torch.randint(0, self.obs.shape[0], (batch_size,), generator=generator, device=self.obs.device)
        z = None if self.z_sampler is None else self.z_sampler(batch_size, generator)
        next_obs = self.next_obs[idx]
        if self.next_action_fn is not None:
            assert z is not None, "a policy family (next_action_fn) needs a z_sampler"
            next_action = self.next_action_fn(next_obs, z)
        else:
            assert self.next_action is not None, "a fixed policy needs its precomputed next actions"
            next_action = self.next_action[idx]
        return Batch(self.obs[idx], self.action[idx], next_obs, next_action, z)


def horizon_schedule(gamma: float, step: int, steps: int, warmup: float, gamma_start: float) -> float:
    """Discount whose effective horizon ``1/(1-g)`` rises linearly from ``1/(1-gamma_start)`` to ``1/(1-gamma)``
    over the first ``warmup * steps`` steps, then stays at ``gamma``. Never above ``gamma``."""
    if warmup <= 0.0 or gamma_start >= gamma:
        return gamma
    frac = min(1.0, step / max(1.0, warmup * steps))
    h0, h1 = 1.0 / (1.0 - gamma_start), 1.0 / (1.0 - gamma)
    return 1.0 - 1.0 / (h0 + frac * (h1 - h0))


def can_compile(device: torch.device) -> bool:
    """Whether ``torch.compile`` can build kernels here: on CPU Inductor needs a C++ compiler. Without one,
    ``TrainConfig.compile`` falls back to eager training with a warning (same numbers, slower)."""
    if device.type != "cpu" or any(shutil.which(c) for c in ("c++", "g++", "clang++")):
        return True
    warnings.warn("TrainConfig.compile: no C++ compiler (c++/g++/clang++) on PATH, so torch.compile cannot "
                  "build CPU kernels; training eagerly", RuntimeWarning, stacklevel=3)
    return False


def enable_tf32(device: torch.device) -> None:
    """On CUDA, let fp32 matmuls and convolutions use TF32 tensor cores (bf16 runs are unaffected)."""
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True


def _compiled(nets: nn.ModuleDict) -> nn.ModuleDict:
    # torch.compile returns an OptimizedModule (an nn.Module) for a module argument; its stub says "callable".
    return nn.ModuleDict({k: torch.compile(m, dynamic=False) for k, m in nets.items()})  # type: ignore[misc]


def group_parameters(method: Method, nets: nn.ModuleDict, group: str) -> list[nn.Parameter]:
    return [p for name in method.group_nets[group] for p in nets[name].parameters()]


class Trainer:
    """Runs ``cfg.steps`` gradient steps of ``method`` on ``data``.

    Args:
        method: the method object (losses, sampling).
        nets: online networks; ``target`` is created as an EMA copy.
        data: the device-resident dataset.
        cfg: the training configuration. gamma: the discount.
        generator: the torch generator all randomness in training draws from (on ``device``).
        checkpoint: where to save checkpoints (``None`` = never). meta: metadata saved with them.
    """

    def __init__(self, method: Method, nets: nn.ModuleDict, data: DeviceData, cfg: TrainConfig, gamma: float,
                 ema: float, generator: torch.Generator, device: torch.device, log_dir: str | Path | None = None,
                 checkpoint: str | Path | None = None, meta: dict[str, Any] | None = None, progress: bool = True,
                 callback: Callable[[Trainer], None] | None = None):
        if cfg.amp not in ("none", "bf16"):  # "auto" is the caller's to resolve (training.precision)
            raise TdflowError(f"Trainer: amp must be 'none' or 'bf16' (resolve 'auto' first), "
                              f"got {cfg.amp!r}")
        self.method, self.nets, self.data, self.cfg = method, nets, data, cfg
        self.gamma, self.ema, self.generator, self.device = gamma, ema, generator, device
        enable_tf32(device)
        self.target = copy.deepcopy(nets).requires_grad_(False)
        # A Polyak average of the online weights for sampling only (cfg.sample_ema); never a TD target.
        self.averaged: nn.ModuleDict | None = None
        if cfg.sample_ema is not None:
            self.averaged = copy.deepcopy(nets).requires_grad_(False)
            self._averaged_params: list[torch.Tensor] = [p for p in self.averaged.parameters()]
        self.callback = callback
        self.optims = {
            g: torch.optim.AdamW(group_parameters(method, nets, g), lr=cfg.lr, betas=cfg.adam_betas,
                                 eps=cfg.adam_eps, weight_decay=cfg.weight_decay)
            for g in method.groups
        }
        self.step = 0
        self.logger = Logger(log_dir)
        self.checkpoint, self.meta, self.progress = checkpoint, meta or {}, progress
        self.last_good_step: int | None = None
        self.last_saved_step: int | None = None
        self._online_params: list[torch.Tensor] = [p for p in nets.parameters()]
        self._target_params: list[torch.Tensor] = [p for p in self.target.parameters()]
        # Under bf16 autocast the target nets are only ever evaluated in bf16. Autocast caches bf16 weight
        # copies only for parameters that require grad, so the frozen target would be re-cast on each of
        # its ~21 evaluations per step; a bf16 copy refreshed once per EMA update avoids that.
        self._target_eval = self.target
        if cfg.amp == "bf16":
            self._target_eval = copy.deepcopy(self.target).to(torch.bfloat16)
            self._target_eval_params: list[torch.Tensor] = [p for p in self._target_eval.parameters()]
        # What the losses see. With cfg.compile these are torch.compile wrappers sharing the parameters
        # (attribute access such as ``encode`` falls through to the module), used for training only: the
        # nets handed back to the GHM stay plain, so sampling at new batch sizes never recompiles.
        self._loss_nets, self._loss_target = nets, self._target_eval
        self.compiled = cfg.compile and can_compile(device)
        if self.compiled:
            if method.compile_online:
                self._loss_nets = _compiled(nets)
            self._loss_target = _compiled(self._target_eval)

    @property
    def sampling_nets(self) -> nn.ModuleDict:
        """The networks a GHM samples with: the sampling average when ``cfg.sample_ema`` is set, else the online
        networks (implementation detail 13 of docs/methods.md)."""
        return self.averaged if self.averaged is not None else self.nets

    def gamma_at(self, step: int) -> float:
        """The training discount at ``step``: ``gamma``, or the horizon curriculum of ``cfg.horizon_warmup``."""
        return horizon_schedule(self.gamma, step, self.cfg.steps, self.cfg.horizon_warmup, self.cfg.gamma_start)

    # ------------------------------------------------------------------ one step
    def train_step(self) -> dict[str, torch.Tensor]:
        """One update of every group, then the EMA target update; returns detached metrics."""
        batch = self.data.sample(self.cfg.batch_size, self.generator)
        ctx = Context(self.gamma_at(self.step), self.step, self.step / max(1, self.cfg.steps), self.generator)
        metrics: dict[str, torch.Tensor] = {}
        lr = self.cfg.lr * lr_factor(self.cfg.lr_schedule, self.step, self.cfg.steps, self.cfg.lr_warmup,
                                     self.cfg.lr_final)
        for group in self.method.groups:
            opt = self.optims[group]
            for k, v in {"lr": lr, **self.method.optim_hparams(group, ctx.progress)}.items():
                for pg in opt.param_groups:
                    pg[k] = v
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.cfg.amp == "bf16"):
                loss, m = self.method.loss(group, self._loss_nets, self._loss_target, batch, ctx)
            opt.zero_grad(set_to_none=True)
            loss.float().backward()
            opt.step()
            metrics[f"loss_{group}"] = loss.detach().float()
            metrics.update(m)
        with torch.no_grad():
            # theta_bar <- zeta theta_bar + (1 - zeta) theta, for all parameters at once.
            rate = ema_at(self.ema, self.cfg.ema_final, self.step, self.cfg.steps)
            torch._foreach_lerp_(self._target_params, self._online_params, rate)
            if self._target_eval is not self.target:
                torch._foreach_copy_(self._target_eval_params, self._target_params)
            if self.averaged is not None:
                assert self.cfg.sample_ema is not None
                torch._foreach_lerp_(self._averaged_params, self._online_params, self.cfg.sample_ema)
        self.step += 1
        return metrics

    # ------------------------------------------------------------------ loop
    def fit(self) -> None:
        cfg = self.cfg
        bar = tqdm(total=cfg.steps, initial=self.step, desc=f"{self.method.name}", disable=not self.progress,
                   dynamic_ncols=True, mininterval=0.5)
        t0, s0 = time.perf_counter(), self.step
        self.logger.start(self.step)
        try:
            while self.step < cfg.steps:
                metrics = self.train_step()
                bar.update(1)
                if self.callback is not None:
                    self.callback(self)
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    values = self._check_finite(metrics)
                    # The losses were computed before this step's update: the weights after it are what a
                    # checkpoint saves, so they are checked too before the step counts as good.
                    self._check_finite_weights()
                    self._check_finite_samples()
                    sps = (self.step - s0) / max(1e-9, time.perf_counter() - t0)
                    bar.set_postfix(loss=f"{values[f'loss_{self.method.groups[0]}']:.4g}", sps=f"{sps:.1f}")
                    self.logger.log(self.step, {**values, "steps_per_s": sps})
                    self.last_good_step = self.step
                    if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
                        self.save()
        finally:
            bar.close()
            self.logger.close()
        if self.checkpoint is not None:
            self.save()

    def _kept(self) -> str:
        if self.last_saved_step is None:
            return "no checkpoint had been written yet"
        return f"the last good checkpoint (step {self.last_saved_step}) is kept at {self.checkpoint}"

    def _check_finite(self, metrics: dict[str, torch.Tensor]) -> dict[str, float]:
        values = {k: float(v) for k, v in metrics.items()}
        bad = [k for k, v in values.items() if not math.isfinite(v)]
        if bad:
            raise TdflowError(f"non-finite {bad[0]} at step {self.step}; training stopped, {self._kept()}")
        return values

    def weight_sets(self) -> dict[str, nn.ModuleDict]:
        """The networks a checkpoint saves: online, target and (with ``cfg.sample_ema``) the sampling average."""
        return {"online": self.nets, "target": self.target,
                **({"averaged": self.averaged} if self.averaged is not None else {})}

    def _check_finite_weights(self) -> None:
        """Raise when any saved weight is NaN or inf (one device sync for all of them)."""
        sets = self.weight_sets()
        flags = torch.stack([torch.stack([torch.isfinite(p).all() for p in m.parameters()]).all()
                             for m in sets.values()]).cpu()
        if not bool(flags.all()):
            which = next(name for name, ok in zip(sets, flags.tolist()) if not ok)
            raise TdflowError(f"non-finite {which} weights after step {self.step}; training stopped, "
                              f"{self._kept()}")

    def _check_finite_samples(self, rows: int = 16) -> None:
        """Raise when samples of the sampling networks at the first ``rows`` training conditions are NaN or inf:
        finite weights can still define a sampler that blows up. Drawn with a fixed generator of its own, so
        the training's random stream (and a resumed run's) is untouched."""
        k = min(rows, self.data.obs.shape[0])
        g = torch.Generator(device=self.device).manual_seed(0)
        z = None if self.data.z_sampler is None else self.data.z_sampler(k, g)
        with torch.no_grad():
            x = self.method.sample(self.sampling_nets, make_cond(self.data.obs[:k], self.data.action[:k], z), g)
        if not bool(torch.isfinite(x).all()):
            raise TdflowError(f"non-finite samples after step {self.step} (the weights are finite); training "
                              f"stopped, {self._kept()}")

    # ------------------------------------------------------------------ state
    def state(self) -> dict[str, Any]:
        return {
            # the caller's train_config where it gave one (tdflow.train's keeps amp as requested, e.g. "auto")
            "meta": {**self.meta, "step": self.step, "ema": self.ema,
                     "train_config": self.meta.get("train_config", asdict(self.cfg))},
            "nets": self.nets.state_dict(),
            "target": self.target.state_dict(),
            **({"averaged": self.averaged.state_dict()} if self.averaged is not None else {}),
            "optims": {g: o.state_dict() for g, o in self.optims.items()},
            "generator": self.generator.get_state(),
        }

    def save(self) -> None:
        if self.checkpoint is None:
            raise TdflowError("Trainer.save: no checkpoint path was given")
        save_checkpoint(self.checkpoint, self.state())
        self.last_saved_step = self.step

    def load_state(self, payload: dict[str, Any]) -> None:
        self.nets.load_state_dict(payload["nets"])
        self.target.load_state_dict(payload["target"])
        if self.averaged is not None:
            if "averaged" not in payload:
                raise TdflowError("checkpoint has no sampling average (sample_ema); cannot resume with one")
            self.averaged.load_state_dict(payload["averaged"])
        if self._target_eval is not self.target:
            self._target_eval.load_state_dict(payload["target"])
        for g, o in self.optims.items():
            o.load_state_dict(payload["optims"][g])
        self.generator.set_state(payload["generator"].cpu())
        self.step = int(payload["meta"]["step"])
