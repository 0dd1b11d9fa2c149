"""The planner contract and the model interfaces the planners are written against.

:class:`Planner` is what ``tdflow plan``, ``tdflow gpi-study`` and the validation scripts call; the
registry (:mod:`tdflow.planning.registry`) builds planners that satisfy it. :class:`GHMLike`,
:class:`FBLike` and :class:`DynamicsLike` are the parts of :class:`tdflow.api.GHM`,
:class:`tdflow.fb.model.FBModel` and :class:`tdflow.planning.dynamics.DynamicsModel` that the planners
use, so a stand-in with these members (the tests') plans as the real model does.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import torch


@runtime_checkable
class Planner(Protocol):
    """A stateful batched policy that plans, with per-planning-step records.

    Contract (every planner of the registry; ``tests/planning/test_registry.py`` checks it):

    * ``planner(obs)`` / :meth:`act`: ``obs (E, obs_dim) -> actions (E, action_dim)`` in ``[-1, 1]`` for
      ``E`` lockstep episodes; consecutive calls are consecutive env steps of the same episodes (the
      :class:`~tdflow.policies.base.Policy` base class converts numpy/torch around :meth:`act`). A planner
      may plan only every ``k``-th call and hold its plan in between.
    * :meth:`reset`: forget the episodes and restart every random stream, so that the same seed on the
      same observations gives the same actions again. :meth:`check_compatible` refuses (one-line
      ``TdflowError``) an env whose task or dims differ, then resets; ``evaluate_return`` calls it before
      its episodes.
    * :meth:`latency_summary`: the planning calls since the last reset, in the shape of
      :func:`tdflow.planning.latency.latency_summary` (``planning_steps`` always; ``{"planning_steps": 0}``
      for a planner that never plans, optionally with ``actor_steps`` and the actor's timings).
    * :meth:`choice_summary`: what the planner chose since the last reset, e.g. ``frac_w_r`` and
      ``decisions`` for the candidate planners; ``{}`` when it chooses among nothing (FB's zero-shot
      policy, MPPI).
    """

    obs_dim: int | None
    action_dim: int

    def __call__(self, obs: Any) -> Any: ...

    def act(self, obs: torch.Tensor) -> torch.Tensor: ...

    def reset(self) -> None: ...

    def check_compatible(self, task: str, obs_dim: int, action_dim: int, source: str = "env") -> None: ...

    def latency_summary(self) -> dict[str, float]: ...

    def choice_summary(self) -> dict[str, float]: ...


class FBLike(Protocol):
    """An FB model as the planners use it: the policy family ``π_z``, its Q and the embedding sphere."""

    @property
    def z_dim(self) -> int: ...

    @property
    def obs_dim(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    def act(self, obs: Any, z: Any) -> torch.Tensor:
        """``π_z(s)``: ``(N, obs_dim), (N, z_dim) -> (N, action_dim)``."""
        ...

    def q_value(self, obs: Any, action: Any, z: Any, w: Any) -> torch.Tensor:
        """``F(s, a, z)ᵀ w``: ``(N,)``."""
        ...

    def project(self, z: Any) -> torch.Tensor:
        """Rows of ``z`` onto the sphere of radius ``√z_dim``."""
        ...

    def sample_z_uniform(self, n: int, generator: torch.Generator) -> torch.Tensor: ...

    def sample_z(self, n: int, generator: torch.Generator, obs_pool: Any = None) -> torch.Tensor: ...

    def infer_z(self, next_obs: Any, rewards: Any) -> torch.Tensor:
        """The task embedding ``w_r = E[B(s') r]`` from reward-labelled states."""
        ...


class GHMLike(Protocol):
    """A (policy-conditioned) GHM as the planners use it: samples of ``m̃(· | s, a, z)`` and its discount."""

    @property
    def gamma(self) -> float: ...

    @property
    def state_dim(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    @property
    def meta(self) -> dict[str, Any]:
        """``domain`` and ``z_dim`` (``0``: not policy-conditioned) are read by the planners' checks."""
        ...

    @property
    def method(self) -> Any:
        """The generative method (``noise_dim(state_dim)`` for common random numbers)."""
        ...

    def sample(self, obs: Any, action: Any, num_samples: int, z: Any | None = None, *,
               generator: torch.Generator | None = None, num_steps: int | None = None,
               chunk: int = 65_536, noise: torch.Tensor | None = None) -> torch.Tensor:
        """``(num_samples, B, state_dim)`` samples for ``obs (B, ds), action (B, da)``."""
        ...


class DynamicsLike(Protocol):
    """A one-step model as MPPI uses it: ``predict(obs (N, ds), action (N, da)) -> next_obs (N, ds)``."""

    @property
    def obs_dim(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    def predict(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor: ...
