"""The trained FB representation (:class:`FBModel`), its fixed-z policies and its file format.

File: one ``.safetensors`` file with the online networks' tensors (``forward.*``, ``backward.*``,
``actor.*``) and ``obs_mean`` / ``obs_std``; header metadata ``format = "tdflow-fb"``, ``version = "1"``,
``meta`` = JSON (domain, obs_dim, action_dim, z_dim, gamma, config, seed, training summary).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tdflow.envs import domain_of
from tdflow.errors import TdflowError
from tdflow.fb.config import FBConfig
from tdflow.fb.losses import (
    orthonormality_error,
    project,
    reduce_ensemble,
    reward_embedding,
    sample_sphere,
    sample_training_z,
)
from tdflow.fb.networks import Actor, BackwardNet, ForwardEnsemble
from tdflow.policies.base import Policy
from tdflow.runs.artifact import load_artifact, save_artifact

FORMAT = "tdflow-fb"
VERSION = "1"
_CHUNK = 16_384  # rows per forward pass in the batched helpers


def build_networks(
    obs_dim: int, action_dim: int, config: FBConfig
) -> tuple[ForwardEnsemble, BackwardNet, Actor]:
    """Fresh (F ensemble, B, pi) for ``config`` (initialised from torch's global RNG)."""
    c = config
    return (ForwardEnsemble(obs_dim, action_dim, c.z_dim, c.forward_hidden, c.forward_feature, c.num_forward),
            BackwardNet(obs_dim, c.z_dim, c.backward_hidden),
            Actor(obs_dim, action_dim, c.z_dim, c.actor_hidden, c.actor_feature))


class FBModel:
    """A Forward-Backward representation of one domain with its ``z``-conditioned actor.

    ``M^{pi_z}(s, a, ds') ~= F(s, a, z)^T B(s') rho(ds')``; ``Q^{pi_z}_r(s, a) ~= F(s, a, z)^T w_r`` with
    ``w_r = E_rho[B(s') r(s')]``; ``pi_z`` is (approximately) greedy for ``F(s, a, z)^T z``. All public
    methods take raw environment observations (normalised inside with the stored dataset mean/std) and
    run without gradient.
    """

    def __init__(self, forward: ForwardEnsemble, backward: BackwardNet, actor: Actor, obs_mean: torch.Tensor,
                 obs_std: torch.Tensor, domain: str, config: FBConfig,
                 meta: dict[str, Any] | None = None) -> None:
        self.forward_net, self.backward_net, self.actor = forward, backward, actor
        for m in (forward, backward, actor):
            m.eval()
            m.requires_grad_(False)
        self.obs_mean, self.obs_std = obs_mean.float(), obs_std.float()
        self.domain, self.config = str(domain), config
        self.z_dim = int(config.z_dim)
        self.obs_dim = int(obs_mean.shape[0])
        first = forward.phi_sa.l1.weight
        self.action_dim = int(first.shape[1]) - self.obs_dim
        self.gamma = float(config.gamma)
        self.meta = dict(meta or {})

    # ------------------------------------------------------------------ helpers
    @property
    def device(self) -> torch.device:
        return self.obs_mean.device

    def to(self, device: str | torch.device) -> FBModel:
        for m in (self.forward_net, self.backward_net, self.actor):
            m.to(device)
        self.obs_mean, self.obs_std = self.obs_mean.to(device), self.obs_std.to(device)
        return self

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_mean) / self.obs_std

    def _tensor(self, x: Any, name: str, width: int | None, ndim: int = 2) -> torch.Tensor:
        try:
            t = x.detach() if isinstance(x, torch.Tensor) else torch.from_numpy(np.array(x, dtype=np.float32))
        except (TypeError, ValueError) as e:
            raise TdflowError(f"FBModel: cannot convert {name} to a float array ({e})") from None
        t = t.to(device=self.device, dtype=torch.float32)
        if t.ndim != ndim or (width is not None and t.shape[-1] != width):
            want = f"(N, {width})" if ndim == 2 else "(N,)"
            raise TdflowError(f"FBModel: {name} must have shape {want}, got {tuple(t.shape)}")
        return t

    def _rows(self, *xs: torch.Tensor) -> int:
        n = xs[0].shape[0]
        if any(x.shape[0] != n for x in xs):
            raise TdflowError(f"FBModel: inputs have different row counts {[int(x.shape[0]) for x in xs]}")
        return int(n)

    # ------------------------------------------------------------------ representations
    @torch.no_grad()
    def act(self, obs: Any, z: Any) -> torch.Tensor:
        """Deterministic ``pi_z(s)``: obs ``(N, obs_dim)``, z ``(N, z_dim)`` -> ``(N, action_dim)``."""
        o, zz = self._tensor(obs, "obs", self.obs_dim), self._tensor(z, "z", self.z_dim)
        self._rows(o, zz)
        return self.actor(self.normalize(o), zz)

    def policy(self, z: Any) -> FBPolicy:
        """The fixed-``z`` policy ``pi_z`` as a :class:`tdflow.policies.Policy` (numpy/torch in, same out)."""
        return FBPolicy(self, z)

    @torch.no_grad()
    def forward_rep(self, obs: Any, action: Any, z: Any) -> torch.Tensor:
        """``F(s, a, z)`` reduced over the heads by ``config.actor_reduction``: ``(N, z_dim)``.

        With ``min`` the reduction is element-wise over the ``d`` coordinates (the actor's pessimism
        acts on ``F^T z`` instead; use :meth:`q_value` for values).
        """
        f = self._heads(obs, action, z)
        return reduce_ensemble(f, self.config.actor_reduction)

    def _heads(self, obs: Any, action: Any, z: Any) -> torch.Tensor:
        o = self._tensor(obs, "obs", self.obs_dim)
        a = self._tensor(action, "action", self.action_dim)
        zz = self._tensor(z, "z", self.z_dim)
        self._rows(o, a, zz)
        with torch.no_grad():
            return self.forward_net(self.normalize(o), a, zz).float()

    @torch.no_grad()
    def backward_rep(self, obs: Any) -> torch.Tensor:
        """``B(s)`` with ``||B(s)|| = sqrt(z_dim)``: ``(N, obs_dim) -> (N, z_dim)``."""
        o = self._tensor(obs, "obs", self.obs_dim)
        out = [self.backward_net(self.normalize(o[i:i + _CHUNK])) for i in range(0, o.shape[0], _CHUNK)]
        return torch.cat(out) if out else torch.zeros(0, self.z_dim, device=self.device)

    @torch.no_grad()
    def q_value(self, obs: Any, action: Any, z: Any, w: Any) -> torch.Tensor:
        """FB's value ``reduce_k F_k(s, a, z)^T w``: ``(N,)``. ``w`` is ``(z_dim,)`` or ``(N, z_dim)``."""
        wt = self._tensor(w, "w", self.z_dim, ndim=1 if np.ndim(w) == 1 else 2)
        f = self._heads(obs, action, z)
        return reduce_ensemble((f * wt).sum(-1), self.config.actor_reduction)

    # ------------------------------------------------------------------ z
    def project(self, z: Any) -> torch.Tensor:
        """``sqrt(d) * z / ||z||`` on the last dim (``(..., z_dim)``)."""
        t = z.detach().float() if isinstance(z, torch.Tensor) else torch.as_tensor(np.asarray(z, np.float32))
        if t.ndim == 0 or t.shape[-1] != self.z_dim:
            raise TdflowError(f"FBModel.project: z must have last dim {self.z_dim}, got {tuple(t.shape)}")
        return project(t)

    def sample_z_uniform(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``(n, z_dim)`` uniform on the sphere of radius ``sqrt(z_dim)`` (on ``generator.device``)."""
        return sample_sphere(n, self.z_dim, generator)

    def sample_z(self, n: int, generator: torch.Generator, obs_pool: Any = None) -> torch.Tensor:
        """``(n, z_dim)`` from the training prior: with prob. ``goal_prob`` ``project(B(s))``, ``s`` uniform
        over ``obs_pool`` ``(P, obs_dim)`` (raw observations), else uniform on the sphere.

        ``obs_pool`` is required when the domain's ``goal_prob > 0`` (the maze).
        """
        pool = None if obs_pool is None else self._tensor(obs_pool, "obs_pool", self.obs_dim)
        return sample_training_z(n, self.z_dim, self.config.goal_prob, generator, self.backward_rep, pool)

    @torch.no_grad()
    def infer_z(self, next_obs: Any, rewards: Any) -> torch.Tensor:
        """Zero-shot task embedding ``w_r = project(mean_i B(s'_i) r_i)``: ``(N, ds)``, ``(N,)`` -> ``(d,)``.

        The estimate is projected onto the sphere of radius ``sqrt(d)`` (where the actor was trained); the
        direction, which is all ``pi_{w_r}`` and ``argmax_a F^T w_r`` depend on, is unchanged. Rewards
        that are all zero give ``w_r = 0`` and raise.
        """
        o = self._tensor(next_obs, "next_obs", self.obs_dim)
        r = self._tensor(rewards, "rewards", None, ndim=1)
        self._rows(o, r)
        if o.shape[0] == 0:
            raise TdflowError("infer_z: no samples")
        if not bool(torch.isfinite(r).all()):
            raise TdflowError("infer_z: rewards contain NaN or inf")
        w = reward_embedding(self.backward_rep(o).double(), r.double())
        if float(w.norm()) == 0.0:
            raise TdflowError("infer_z: E[B(s') r] = 0 (all rewards zero?): w_r has no direction")
        return project(w).float()

    def orthonormality_error(self, obs: Any) -> float:
        """``||E[B B^T] - I||_F / sqrt(d)`` on observations ``(N, obs_dim)`` (losses.orthonormality_error)."""
        return orthonormality_error(self.backward_rep(obs))

    # ------------------------------------------------------------------ io
    def _modules(self) -> tuple[tuple[str, torch.nn.Module], ...]:
        return (("forward", self.forward_net), ("backward", self.backward_net), ("actor", self.actor))

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the model file (parent folders are created). Returns the path."""
        tensors: dict[str, torch.Tensor] = {}
        for prefix, m in self._modules():
            tensors.update({f"{prefix}.{k}": v.detach().cpu().contiguous()
                            for k, v in m.state_dict().items()})
        tensors["obs_mean"], tensors["obs_std"] = self.obs_mean.cpu(), self.obs_std.cpu()
        meta = {**self.meta, "domain": self.domain, "obs_dim": self.obs_dim, "action_dim": self.action_dim,
                "z_dim": self.z_dim, "gamma": self.gamma, "config": self.config.to_dict()}
        return save_artifact(path, FORMAT, VERSION, tensors, meta)


class FBPolicy(Policy):
    """``pi_z`` for one fixed ``z`` ``(z_dim,)``: ``policy(obs (N, obs_dim)) -> action (N, action_dim)``."""

    def __init__(self, model: FBModel, z: Any) -> None:
        zt = z.detach().float() if isinstance(z, torch.Tensor) else torch.as_tensor(np.asarray(z, np.float32))
        if zt.ndim == 2 and zt.shape[0] == 1:
            zt = zt[0]
        if zt.shape != (model.z_dim,):
            raise TdflowError(f"FBModel.policy: z must have shape ({model.z_dim},), got {tuple(zt.shape)}")
        if not bool(torch.isfinite(zt).all()):
            raise TdflowError("FBModel.policy: z contains NaN or inf")
        self.model, self.z = model, zt.to(model.device)
        self.obs_dim, self.action_dim = model.obs_dim, model.action_dim

    def _device(self) -> torch.device:
        return self.model.device

    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return self.model.act(obs, self.z.expand(obs.shape[0], -1))

    def check_compatible(self, task: str | None = None, obs_dim: int | None = None,
                         action_dim: int | None = None, source: str = "policy") -> None:
        """Raise a one-line TdflowError if ``task`` is of another domain or the dims differ."""
        if task is not None and domain_of(task) != self.model.domain:
            raise TdflowError(f"{source}: FB model is for domain {self.model.domain!r}, "
                              f"not task {task!r}")
        if obs_dim is not None and int(obs_dim) != self.obs_dim:
            raise TdflowError(f"{source}: FB obs_dim is {self.obs_dim}, env has {obs_dim}")
        if action_dim is not None and int(action_dim) != self.action_dim:
            raise TdflowError(f"{source}: FB action_dim is {self.action_dim}, env has {action_dim}")


def load_fb(
    path: str | os.PathLike[str], domain: str | None = None, device: str | torch.device = "cpu"
) -> FBModel:
    """Load an FB file; with ``domain``, check it (one-line TdflowError on any mismatch or bad file)."""
    p = Path(path)
    tensors, meta = load_artifact(p, FORMAT, VERSION, "FB file")
    try:
        config = FBConfig.from_dict(meta["config"])
        ds, da, file_domain = int(meta["obs_dim"]), int(meta["action_dim"]), str(meta["domain"])
    except (KeyError, ValueError, TypeError) as e:
        raise TdflowError(f"{p}: bad FB metadata ({str(e).splitlines()[0] if str(e) else repr(e)})") from None
    if domain is not None and domain != file_domain:
        raise TdflowError(f"{p}: FB model is for domain {file_domain!r}, not {domain!r}")
    if int(meta.get("z_dim", config.z_dim)) != config.z_dim:
        raise TdflowError(f"{p}: meta z_dim {meta.get('z_dim')} differs from config z_dim {config.z_dim}")
    forward, backward, actor = build_networks(ds, da, config)
    for prefix, m in (("forward", forward), ("backward", backward), ("actor", actor)):
        state = {k[len(prefix) + 1:]: v for k, v in tensors.items() if k.startswith(prefix + ".")}
        try:
            m.load_state_dict(state, strict=True)
        except (RuntimeError, TypeError) as e:
            raise TdflowError(f"{p}: {prefix} tensors do not match the metadata "
                              f"({str(e).splitlines()[0][:200]})") from None
    mean, std = tensors.get("obs_mean"), tensors.get("obs_std")
    if mean is None or std is None or mean.shape != (ds,) or std.shape != (ds,):
        raise TdflowError(f"{p}: obs_mean / obs_std missing or not of shape ({ds},)")
    model = FBModel(forward, backward, actor, mean, std, file_domain, config,
                    {k: v for k, v in meta.items() if k not in ("config",)})
    return model.to(device)

