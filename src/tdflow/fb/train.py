"""Offline FB pre-training on a reward-free dataset: :class:`FBLearner` (one update) and :func:`train_fb`.

One update on a minibatch ``(s_i, a_i, s'_i)``, ``i = 1..b``:

1. ``z_i`` from the training prior (``losses.sample_training_z``), goals ``s'`` of the same batch;
2. ``a'_i = clip(pi(s'_i, z_i) + clip(N(0, 0.2^2), -0.3, 0.3), -1, 1)`` (online actor);
3. ``Mbar = reduce_k Fbar_k(s', a', z) Bbar(s')^T`` with the EMA targets, ``M_k = F_k(s, a, z) B(s')^T``;
4. F and B step on ``fb_loss(M, Mbar, gamma) + ortho_coef * orthonormality_loss(B(s'))``;
5. every ``policy_update_freq`` steps, pi steps on ``-mean reduce_k F_k(s, pi(s, z), z)^T z``;
6. ``Fbar, Bbar <- (1 - tau) * bar + tau * online``.
"""

from __future__ import annotations

import copy
import math
import os
import sys
import time
from contextlib import nullcontext
from typing import Any

import torch

from tdflow.devices import resolve_device
from tdflow.envs import all_task_names, task_spec
from tdflow.errors import TdflowError
from tdflow.fb.config import FB_DOMAINS, FBConfig, get_fb_preset
from tdflow.fb.losses import (
    actor_loss,
    fb_loss,
    orthonormality_loss,
    reduce_ensemble,
    sample_training_z,
    target_action,
)
from tdflow.fb.model import FBModel, build_networks
from tdflow.fb.networks import Actor, BackwardNet, ForwardEnsemble
from tdflow.policies.td3 import _frozen_copy
from tdflow.progress import progress_bar
from tdflow.training import provenance
from tdflow.training.checkpoint import cadence, check_file_target, load_checkpoint, save_checkpoint
from tdflow.training.logging import Logger, make_logger
from tdflow.training.polyak import polyak_update
from tdflow.training.precision import resolve_amp
from tdflow.types import Transitions

STD_FLOOR = 1e-3  # keeps (near-)constant observation features from being blown up by the normalisation


class FBLearner:
    """Online and target FB networks with their optimisers; all randomness comes from ``seed``."""

    def __init__(self, data: Transitions, config: FBConfig, seed: int = 0,
                 device: str | torch.device = "cpu") -> None:
        self.config = c = config
        dev = resolve_device(device)
        ds, da = data.state_dim, data.action_dim
        # Network init draws from the global RNG: fork it so seeding here leaves the caller's stream alone.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            fwd, bwd, actor = build_networks(ds, da, c)
        self.forward, self.backward, self.actor = fwd.to(dev), bwd.to(dev), actor.to(dev)
        self.forward_target, self.backward_target = _frozen_copy(self.forward), _frozen_copy(self.backward)
        # config.model_ema: running averages of the three nets, which the trained model is made of
        on = c.model_ema is not None
        self.forward_average: ForwardEnsemble | None = _frozen_copy(self.forward) if on else None
        self.backward_average: BackwardNet | None = _frozen_copy(self.backward) if on else None
        self.actor_average: Actor | None = _frozen_copy(self.actor) if on else None
        self.average_from = c.model_ema_start  # where the averages start (a resumed run without them: later)
        obs = data.obs.to(dev)
        if c.normalize_obs:
            self.obs_mean, self.obs_std = obs.mean(0), obs.std(0).clamp_min(STD_FLOOR)
        else:
            self.obs_mean, self.obs_std = torch.zeros(ds, device=dev), torch.ones(ds, device=dev)
        # Normalise the whole dataset once rather than every minibatch.
        self.obs_n = (obs - self.obs_mean) / self.obs_std
        self.next_obs_n = (data.next_obs.to(dev) - self.obs_mean) / self.obs_std
        self.action = data.action.to(dev)
        # fused Adam: one kernel for all parameters (the per-tensor loop was ~10 % of a cpu-preset step)
        adam: dict[str, Any] = dict(betas=c.adam_betas, eps=c.adam_eps, fused=True)
        self.opt_f = torch.optim.Adam(self.forward.parameters(), lr=c.lr_f, **adam)
        self.opt_b = torch.optim.Adam(self.backward.parameters(), lr=c.lr_b, **adam)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=c.lr_actor, **adam)
        self.generator = torch.Generator(device=dev).manual_seed(seed)
        self.device = dev
        requested = "auto" if c.bf16 == "auto" else "bf16" if c.bf16 else "none"
        self.amp = resolve_amp(requested, dev)  # "none" or "bf16" ("auto" prints one line: what and why)
        self.step = 0

    def _autocast(self) -> Any:
        if self.amp != "bf16":
            return nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)

    def update(self) -> dict[str, torch.Tensor]:
        """One FB step (and an actor step every ``policy_update_freq``); detached metrics, no host sync."""
        c, g = self.config, self.generator
        idx = torch.randint(self.obs_n.shape[0], (c.batch_size,), generator=g, device=self.device)
        s, a, s2 = self.obs_n[idx], self.action[idx], self.next_obs_n[idx]
        z = sample_training_z(c.batch_size, c.z_dim, c.goal_prob, g, self.backward, s2)
        with torch.no_grad(), self._autocast():
            a2 = target_action(self.actor(s2, z), c.policy_noise, c.noise_clip, g)
            target_f = self.forward_target(s2, a2, z).float()
            target_b = self.backward_target(s2).float()
            target_m = reduce_ensemble(target_f @ target_b.T, c.target_reduction)
        with self._autocast():
            f = self.forward(s, a, z).float()
            b = self.backward(s2).float()
        m = f @ b.T
        loss_fb, offdiag, diag = fb_loss(m, target_m, c.gamma)
        loss_orth = orthonormality_loss(b)
        loss = loss_fb + c.ortho_coef * loss_orth
        self.opt_f.zero_grad(set_to_none=True)
        self.opt_b.zero_grad(set_to_none=True)
        loss.backward()
        self.opt_f.step()
        self.opt_b.step()
        self.step += 1
        out = {"fb_loss": loss_fb.detach(), "offdiag": offdiag.detach(), "diag": diag.detach(),
               "orth_loss": loss_orth.detach()}
        if self.step % c.policy_update_freq == 0:
            out.update(self._actor_step(s, z))
        polyak_update(self.forward_target, self.forward, c.tau)
        polyak_update(self.backward_target, self.backward, c.tau)
        if c.model_ema is not None and self.step >= c.model_ema_start:
            # at the start step the averages become copies of the online nets (rate 1), then the recursion
            rate = 1.0 if self.step == c.model_ema_start else c.model_ema
            for name in self._NETS:
                polyak_update(getattr(self, name + "_average"), getattr(self, name), rate)
        return out

    def _actor_step(self, s: torch.Tensor, z: torch.Tensor) -> dict[str, torch.Tensor]:
        self.forward.requires_grad_(False)  # the actor loss must not leave gradients on F
        with self._autocast():
            pi = self.actor(s, z)
            f_pi = self.forward(s, pi, z).float()
        loss, q = actor_loss(f_pi, z, self.config.actor_reduction)
        self.opt_actor.zero_grad(set_to_none=True)
        loss.backward()
        self.opt_actor.step()
        self.forward.requires_grad_(True)
        return {"actor_loss": loss.detach(), "q": q.detach().mean()}

    _NETS = ("forward", "backward", "actor")
    _MODULES = ("forward", "backward", "actor", "forward_target", "backward_target")
    _AVERAGES = ("forward_average", "backward_average", "actor_average")
    _OPTIMIZERS = ("opt_f", "opt_b", "opt_actor")

    def _saved(self) -> tuple[str, ...]:
        return self._MODULES + (self._AVERAGES if self.config.model_ema is not None else ()) + self._OPTIMIZERS

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs to continue bit for bit: the online and target networks (and the
        averages of ``config.model_ema``), the three Adam states, the minibatch / noise generator's state and the
        step (tensors and plain data only)."""
        extra = {"average_from": self.average_from} if self.config.model_ema is not None else {}
        return {"step": self.step, "generator": self.generator.get_state(), **extra,
                **{k: getattr(self, k).state_dict() for k in self._saved()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output (of a learner built on the same data and config). A state saved
        without the averages that ``config.model_ema`` asks for (a run trained without them) starts them from
        its online networks, at its step."""
        for k in self._saved():
            if k in self._AVERAGES and k not in state:
                continue
            getattr(self, k).load_state_dict(state[k])
        self.generator.set_state(state["generator"].cpu())  # a generator's state is a CPU byte tensor
        self.step = int(state["step"])
        if self.config.model_ema is not None:
            if self._AVERAGES[0] in state:
                self.average_from = int(state["average_from"])
            else:  # from the checkpoint's nets on, or from model_ema_start if that is later
                for name in self._NETS:
                    getattr(self, name + "_average").load_state_dict(getattr(self, name).state_dict())
                self.average_from = max(self.step, self.config.model_ema_start)

    def model(self, domain: str, meta: dict[str, Any] | None = None) -> FBModel:
        """An :class:`FBModel` with copies of the networks (training can go on independently): the averages of
        ``config.model_ema`` once they have started, else the online networks (a run stopped before
        ``model_ema_start`` has no average yet)."""
        fwd, bwd, actor = self.forward, self.backward, self.actor
        if (self.forward_average is not None and self.backward_average is not None and self.actor_average is not None
                and self.step >= self.average_from):
            fwd, bwd, actor = self.forward_average, self.backward_average, self.actor_average
        return FBModel(copy.deepcopy(fwd), copy.deepcopy(bwd), copy.deepcopy(actor),
                       self.obs_mean.clone(), self.obs_std.clone(), domain, self.config, meta)


def _check_data(data: Any, domain: str) -> None:
    if not isinstance(data, Transitions):
        raise TdflowError(f"train_fb: data must be tdflow.Transitions, got {type(data).__name__}")
    if domain not in FB_DOMAINS:
        raise TdflowError(f"train_fb: unknown domain {domain!r}; choose from {', '.join(FB_DOMAINS)}")
    spec = task_spec(next(t for t in all_task_names() if t.startswith(domain + "-")))
    if (data.state_dim, data.action_dim) != (spec.obs_dim, spec.action_dim):
        raise TdflowError(f"train_fb: data has obs_dim {data.state_dim}, action_dim {data.action_dim}; the "
                          f"{domain} env has {spec.obs_dim}, {spec.action_dim} "
                          "(pass env observations, not GHM states)")
    if data.action.abs().max() > 1.0 + 1e-5:
        raise TdflowError(f"train_fb: actions must lie in [-1, 1], "
                          f"max |a| = {float(data.action.abs().max()):.3g}")


def _checkpoint_every(every: int | None, steps: int, log_every: int) -> int:
    """The checkpoint cadence: ``every``, or ``steps / 20`` rounded to a multiple of ``log_every``. Checkpoints go
    on logged steps only (where the losses were checked finite), so ``every`` must be a multiple of it."""
    if every is None:
        return cadence(steps, log_every)
    if isinstance(every, bool) or not isinstance(every, int) or every < 1 or every % log_every:
        raise TdflowError(f"train_fb: checkpoint_every must be a positive multiple of log_every ({log_every}), "
                          f"got {every!r}")
    return every


def fb_checkpoint_step(path: str | os.PathLike[str]) -> int | None:
    """The step a :func:`train_fb` checkpoint at ``path`` was saved at, or ``None`` when there is none."""
    if not os.path.isfile(path):
        return None
    return int(_fb_checkpoint(path, load_checkpoint(path))["learner"]["step"])


def _fb_checkpoint(path: Any, state: dict[str, Any]) -> dict[str, Any]:
    """``state`` if it is a :func:`train_fb` checkpoint (learner state and provenance), else a one-line error."""
    if "learner" not in state or not state.get("provenance"):
        raise TdflowError(f"checkpoint {path}: not an FB training checkpoint (train_fb writes those)")
    return state


def _provenance(data: Transitions, seed: int, config: FBConfig) -> dict[str, Any]:
    """What a resumed run must share with its checkpoint: the data's digest, the seed and every config field
    but ``steps`` (a resumed run may train longer)."""
    return {"data": provenance.data_fingerprint(data.obs, data.action, data.next_obs), "seed": int(seed),
            "config_fields": {k: v for k, v in config.to_dict().items() if k != "steps"}}


# a field added to FBConfig after checkpoints were written: one saved before it held the field's default
_DEFAULT_FIELDS = {k: v for k, v in FBConfig().to_dict().items() if k != "steps"}


def _check_resume(path: Any, state: dict[str, Any], prov: dict[str, Any], steps: int) -> None:
    old = _fb_checkpoint(path, state)["provenance"]
    problems = [d] if (d := provenance.data_difference(old, prov)) else []
    if old.get("seed") != prov["seed"]:
        problems.append(f"seed {old.get('seed')} there, {prov['seed']} here")
    was, now = {**_DEFAULT_FIELDS, **old.get("config_fields", {})}, prov["config_fields"]
    changed = [k for k in sorted(set(was) | set(now)) if was.get(k) != now.get(k)]
    if was["model_ema"] is None and "forward_average" not in state["learner"]:
        # averaging may start on a run saved without it (from its step on, or from model_ema_start if later)
        changed = [k for k in changed if k not in ("model_ema", "model_ema_start")]
    if changed:
        problems.append("other settings (" + ", ".join(f"{k}: {was.get(k)!r} -> {now.get(k)!r}" for k in changed)
                        + ")")
    if problems:
        raise TdflowError(f"cannot resume from {path}: " + "; ".join(problems) + " (delete it or pass another path)")
    if int(state["learner"]["step"]) > steps:
        raise TdflowError(f"cannot resume from {path}: it is at step {int(state['learner']['step'])}, past the "
                          f"{steps} steps asked for")


def train_fb(
    data: Transitions,
    domain: str,
    preset: str | FBConfig = "cpu",
    seed: int = 0,
    steps: int | None = None,
    device: str | torch.device = "cpu",
    progress: bool = True,
    log_every: int = 100,
    log_dir: str | os.PathLike[str] | None = None,
    logger: Logger | None = None,
    max_seconds: float | None = None,
    checkpoint: str | os.PathLike[str] | None = None,
    checkpoint_every: int | None = None,
    resume: bool = False,
    **overrides: Any,
) -> FBModel:
    """Train FB offline on ``data`` (env observations, actions in [-1, 1]) of ``domain``.

    Args:
        data: ``Transitions(obs (N, obs_dim), action (N, action_dim), next_obs (N, obs_dim))``.
        domain: maze, walker, cheetah, quadruped or an OGBench point maze (``ogbench-pointmaze-medium``,
            ``-large``); the dims are checked against its env.
        preset: ``"paper"``, ``"cpu"`` or ``"tiny"`` (per domain, :func:`get_fb_preset`), or an FBConfig.
        steps: overrides ``config.steps``; ``overrides``: any other :class:`FBConfig` field.
        log_dir, logger: where the curves go, every ``log_every`` steps: the FB, orthonormality and actor
            losses and Q averaged over those steps, and steps/s (a :class:`~tdflow.training.logging.Logger`
            of ``log_dir``, or ``logger``; neither: none).
        max_seconds: a wall-clock budget for the updates: training stops after the first step that ends past
            it (``None``: run all ``config.steps``). ``meta["train"]["steps"]`` says how many ran.
        checkpoint: a training checkpoint file (:meth:`FBLearner.state_dict` and the run's provenance), written
            atomically every ``checkpoint_every`` steps (a multiple of ``log_every``; default: ``config.steps /
            20`` rounded to a multiple of it), when ``max_seconds`` stops training, and at the end.
        resume: continue from ``checkpoint`` if it exists (bit for bit the run that was not stopped), up to
            ``config.steps``, which may be raised; a checkpoint of other data, seed or settings (any FBConfig
            field but ``steps``) is refused in one line. ``meta["train"]["resumed_from"]`` gives its step. One
            exception: ``model_ema`` (and ``model_ema_start``) may be set on a run saved without it; its averages
            then start from the checkpoint's networks, or at ``model_ema_start`` if that is later
            (``meta["train"]["average_from"]`` gives the step they started at).

    Returns:
        The :class:`FBModel` (on ``device``); ``model.meta["train"]`` holds the losses averaged over the
        last ``log_every`` steps, wall and CPU seconds and steps/s.
    """
    _check_data(data, domain)
    if max_seconds is not None and not max_seconds > 0:
        raise TdflowError(f"train_fb: max_seconds must be > 0, got {max_seconds!r}")
    if steps is not None:
        overrides["steps"] = steps
    if isinstance(preset, FBConfig):
        config = preset.replace(**overrides)
    else:
        config = get_fb_preset(domain, preset, **overrides)
    if resume and checkpoint is None:
        raise TdflowError("train_fb: resume=True needs a checkpoint path")
    ckpt_path = check_file_target(checkpoint) if checkpoint is not None else None
    every = _checkpoint_every(checkpoint_every, config.steps, log_every)
    learner = FBLearner(data, config, seed=seed, device=device)
    prov = _provenance(data, seed, config)
    start = 0
    if resume and ckpt_path is not None and ckpt_path.is_file():
        state = load_checkpoint(ckpt_path, map_location=learner.device)
        _check_resume(ckpt_path, state, prov, config.steps)
        learner.load_state_dict(state["learner"])
        start = learner.step
    log = make_logger(log_dir, logger, config=config.to_dict())
    t0, c0 = time.perf_counter(), time.process_time()
    sums: dict[str, torch.Tensor] = {}
    last: dict[str, float] = {}
    bar = progress_bar(range(start, config.steps), desc=f"fb {domain}", disable=not progress, file=sys.stderr,
                       mininterval=1.0, initial=start, total=config.steps)
    log.start(start)
    done, since_log = start, 0
    try:
        for i in bar:
            for k, v in learner.update().items():
                sums[k] = sums[k] + v if k in sums else v
            since_log += 1
            done = i + 1
            out_of_time = max_seconds is not None and time.perf_counter() - t0 > max_seconds
            if (i + 1) % log_every == 0 or i + 1 == config.steps or out_of_time:
                # steps since the last log: a resumed run's first log may follow a budget stop off the grid
                last = {k: float(v) / since_log for k, v in sums.items()}  # host sync only here
                sums, since_log = {}, 0
                if not math.isfinite(last["fb_loss"]):
                    raise TdflowError(f"FB diverged at step {i + 1}: fb loss {last['fb_loss']}")
                sps = (i + 1 - start) / (time.perf_counter() - t0)
                bar.set_postfix(fb=f"{last['fb_loss']:.3g}", orth=f"{last['orth_loss']:.3g}",
                                q=f"{last.get('q', float('nan')):.3g}", sps=f"{sps:.1f}", refresh=False)
                log.log(i + 1, {**last, "steps_per_s": sps})
                if ckpt_path is not None and ((i + 1) % every == 0 or i + 1 == config.steps or out_of_time):
                    save_checkpoint(ckpt_path, {"learner": learner.state_dict(), "provenance": prov})
            if out_of_time:
                break
    finally:
        bar.close()  # also when the budget ends the loop early
        log.close()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    summary = {**last, "steps": done, "train_seconds": wall, "cpu_seconds": cpu,
               "steps_per_second": (done - start) / max(wall, 1e-9), "threads": torch.get_num_threads(),
               "resumed_from": start}
    if config.model_ema is not None:
        summary["average_from"] = learner.average_from
    meta = {"seed": int(seed), "num_transitions": len(data), "train": summary, "amp_resolved": learner.amp,
            "normalization": {"mean": learner.obs_mean.tolist(), "std": learner.obs_std.tolist()}}
    return learner.model(domain, meta)
