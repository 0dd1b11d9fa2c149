"""Frozen TD3 policies and their code-free file format.

A policy file is one ``.safetensors`` file. Tensors: ``net.{i}.weight`` ``(out, in)`` and
``net.{i}.bias`` ``(out,)`` for the MLP's Linear layers in order (ReLU between them, tanh after the
last), plus ``obs_mean`` / ``obs_std`` ``(obs_dim,)``. The header's metadata holds
``format = "tdflow-policy"``, ``version = "1"`` and ``meta`` = JSON with task, domain, obs_dim,
action_dim, hidden, activation, output, config, seed and training summary. The action is
``tanh(MLP((obs - obs_mean) / obs_std))``; nothing else is needed to run it in another language.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from tdflow.errors import TdflowError
from tdflow.policies.base import Policy
from tdflow.policies.td3 import Actor
from tdflow.runs.artifact import load_artifact, save_artifact

FORMAT = "tdflow-policy"
VERSION = "1"


class TD3Policy(Policy):
    """A frozen deterministic actor for one task: ``policy(obs (N, ds)) -> action (N, da)`` in [-1, 1].

    Same obs always gives the same action (no exploration noise at evaluation).
    """

    def __init__(self, actor: Actor, meta: dict[str, Any], device: str | torch.device = "cpu") -> None:
        self.actor = actor.to(device).eval()
        self.actor.requires_grad_(False)
        self.meta = dict(meta)
        self.obs_dim, self.action_dim = actor.obs_dim, actor.action_dim

    @property
    def task(self) -> str | None:
        return self.meta.get("task")

    @property
    def domain(self) -> str | None:
        return self.meta.get("domain")

    def _device(self) -> torch.device:
        return self.actor.obs_mean.device

    def to(self, device: str | torch.device) -> TD3Policy:
        self.actor.to(device)
        return self

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)

    def check_compatible(self, task: str | None = None, obs_dim: int | None = None,
                         action_dim: int | None = None, source: str = "policy") -> None:
        """Raise a one-line TdflowError if this policy was not trained for ``task`` / these dims."""
        if task is not None and self.task is not None and task != self.task:
            raise TdflowError(f"{source}: policy was trained for task {self.task!r}, not {task!r}")
        if obs_dim is not None and int(obs_dim) != self.obs_dim:
            raise TdflowError(f"{source}: policy obs_dim is {self.obs_dim}, env has {obs_dim}")
        if action_dim is not None and int(action_dim) != self.action_dim:
            raise TdflowError(f"{source}: policy action_dim is {self.action_dim}, env has {action_dim}")

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the policy file (parent folders are created). Returns the path."""
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.actor.state_dict().items()}
        # nn.Sequential numbers every module; renumber the Linear layers 0..L-1 so the file does not
        # depend on how the ReLUs are laid out in code.
        linear = sorted({int(k.split(".")[1]) for k in tensors if k.startswith("net.")})
        out = {f"net.{j}.{p}": tensors[f"net.{i}.{p}"] for j, i in enumerate(linear) for p in ("weight", "bias")}
        out["obs_mean"], out["obs_std"] = tensors["obs_mean"], tensors["obs_std"]
        meta = {**self.meta, "obs_dim": self.obs_dim, "action_dim": self.action_dim,
                "hidden": list(self.actor.hidden), "activation": "relu", "output": "tanh"}
        return save_artifact(path, FORMAT, VERSION, out, meta)


def load_policy(
    path: str | os.PathLike[str],
    task: str | None = None,
    obs_dim: int | None = None,
    action_dim: int | None = None,
    device: str | torch.device = "cpu",
) -> TD3Policy:
    """Load a policy file; if ``task`` / dims are given, check them (one-line TdflowError on mismatch)."""
    p = Path(path)
    tensors, meta = load_artifact(p, FORMAT, VERSION, "policy file")
    try:
        hidden = tuple(int(h) for h in meta["hidden"])
        ds, da = int(meta["obs_dim"]), int(meta["action_dim"])
    except (KeyError, ValueError, TypeError) as e:
        raise TdflowError(f"{p}: bad policy metadata ({e!r})") from None
    actor = Actor(ds, da, hidden)
    # Map file layer j back to the Sequential index (Linear layers sit at even positions).
    state: dict[str, torch.Tensor | None] = {
        f"net.{2 * j}.{k.split('.')[2]}": v for k, v in tensors.items() if k.startswith("net.")
        for j in [int(k.split(".")[1])]}
    state["obs_mean"], state["obs_std"] = tensors.get("obs_mean"), tensors.get("obs_std")
    try:
        actor.load_state_dict(state, strict=True)
    except (RuntimeError, TypeError) as e:
        raise TdflowError(f"{p}: tensors do not match metadata ({str(e).splitlines()[0]})") from None
    policy = TD3Policy(actor, meta, device=device)
    policy.check_compatible(task, obs_dim, action_dim, source=str(p))
    return policy
