"""Small worlds whose successor measures are known exactly (tests and learning checks).

Every world here is an MDP with a fixed deterministic evaluation policy ``π`` for which the normalised
successor measure of ``docs/architecture.md`` / spec §1.2,

    m^π(X | s, a) = (1−γ) Σ_{k≥0} γ^k Pr(S_{k+1} ∈ X | S_0 = s, A_0 = a, π),

(``X = S_t`` with ``t ~ Geometric(1−γ)`` on ``{1, 2, ...}``) can be sampled and evaluated in closed
form. Derivations and default parameters are in ``docs/toy_worlds.md``.

* :class:`LinearGaussianWorld`: ``s' = A s + B a + w``, ``π(s) = K s``; m^π is a geometric mixture
  of Gaussians along a slowly contracting rotation.
* :class:`RingWorld`: a hidden chain on ``N`` blobs placed on a circle; m^π is an exact mixture of
  ``N`` disc-truncated Gaussian blobs (multi-modal).

All sampling methods take an explicit ``torch.Generator``; outputs are float32 torch tensors, while
the densities are computed in float64 internally.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import overload

import numpy as np
import scipy.linalg
import torch

from tdflow.errors import TdflowError, check_gamma
from tdflow.types import Transitions

Array = np.ndarray | torch.Tensor
_F64 = torch.float64
# Max number of float64 elements of one (K, chunk, batch) block in the linear world's log-density.
_LOGPROB_BLOCK = 4_000_000


def _as_batch(x: Array, dim: int, name: str) -> torch.Tensor:
    """``x`` as a float64 tensor of shape ``(B, dim)``; a single ``(dim,)`` row is promoted."""
    t = x.detach() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    t = t.to(_F64).cpu()
    if t.ndim == 1:
        t = t[None]
    if t.ndim != 2 or t.shape[1] != dim:
        raise TdflowError(f"{name}: expected shape (batch, {dim}), got {tuple(t.shape)}")
    return t


def _check_xsa(world: ExactWorld, x: Array, s: Array, a: Array) -> tuple[torch.Tensor, ...]:
    """Validate ``x (n, B, ds)``, ``s (B, ds)``, ``a (B, da)`` and return float64 tensors."""
    s_t = _as_batch(s, world.state_dim, "s")
    a_t = _as_batch(a, world.action_dim, "a")
    x_t = (x.detach() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))).to(_F64).cpu()
    if x_t.ndim != 3 or x_t.shape[1:] != (s_t.shape[0], world.state_dim):
        raise TdflowError(f"x: expected shape (n, {s_t.shape[0]}, {world.state_dim}), got {tuple(x_t.shape)}")
    if a_t.shape[0] != s_t.shape[0]:
        raise TdflowError(f"a: has {a_t.shape[0]} rows but s has {s_t.shape[0]}")
    return x_t, s_t, a_t


def _positive_int(value: int, name: str) -> int:
    if int(value) != value or value < 1:
        raise TdflowError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def truncated_geometric(gamma: float, k_max: int, shape: tuple[int, ...], generator: torch.Generator | None
                        ) -> torch.Tensor:
    """Draw ``k`` with ``P(k) ∝ (1−γ)γ^{k−1}`` on ``{1, ..., k_max}`` (exact inverse-CDF sampling).

    With ``U ~ Uniform(γ^{k_max}, 1)``, ``k = 1 + ⌊log U / log γ⌋`` has exactly the renormalised
    geometric law on ``{1..k_max}``. Returns an int64 tensor of ``shape``.
    """
    low = gamma**k_max
    u = low + (1.0 - low) * torch.rand(shape, generator=generator, dtype=_F64)
    k = 1 + torch.floor(torch.log(u) / math.log(gamma)).to(torch.int64)
    return k.clamp_(1, k_max)  # u == low has probability 0 but would give k_max + 1


class ExactWorld(ABC):
    """Common interface of a world with an exact successor measure under its evaluation policy.

    Subclasses implement the dynamics (:meth:`step`), the policy, the start and behaviour
    distributions, and the exact successor sampler / log-density.
    """

    name: str
    state_dim: int
    action_dim: int

    @abstractmethod
    def _policy(self, s: torch.Tensor) -> torch.Tensor:
        """Deterministic ``π``: float64 ``(B, ds)`` -> ``(B, da)``."""

    @overload
    def policy(self, obs: torch.Tensor) -> torch.Tensor: ...

    @overload
    def policy(self, obs: np.ndarray) -> np.ndarray: ...

    def policy(self, obs: Array) -> Array:
        """Evaluation policy ``a = π(obs)``, batched ``(N, ds) -> (N, da)`` (a ``(ds,)`` row gives ``(da,)``).

        numpy in gives a float32 numpy array out; torch in gives a tensor of the input's float
        dtype (float32 for integer input) on the input's device.
        """
        if not isinstance(obs, torch.Tensor):
            obs = np.asarray(obs)
        single = obs.ndim == 1
        a = self._policy(_as_batch(obs, self.state_dim, "policy obs"))
        if single:
            a = a[0]
        if isinstance(obs, torch.Tensor):
            dtype = obs.dtype if torch.is_floating_point(obs) else torch.float32
            return a.to(device=obs.device, dtype=dtype)
        return a.numpy().astype(np.float32)

    @abstractmethod
    def reset_states(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` start states ``(n, ds)`` (the distribution the policy's occupancy is measured from)."""

    @abstractmethod
    def _step(self, s: torch.Tensor, a: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """One exact draw ``s' ~ P(·|s, a)`` per row, float64 ``(B, ds)``."""

    def step(self, s: Array, a: Array, generator: torch.Generator | None = None) -> torch.Tensor:
        """Batched exact transition ``s' ~ P(·|s, a)``: ``s (B, ds)``, ``a (B, da)`` -> ``(B, ds)`` float32."""
        s_t = _as_batch(s, self.state_dim, "s")
        a_t = _as_batch(a, self.action_dim, "a")
        if a_t.shape[0] != s_t.shape[0]:
            raise TdflowError(f"a: has {a_t.shape[0]} rows but s has {s_t.shape[0]}")
        return self._step(s_t, a_t, generator).float()

    def one_step_sample(self, s: Array, a: Array, n: int, generator: torch.Generator | None = None
                        ) -> torch.Tensor:
        """``n`` samples of ``P(·|s, a)``, shape ``(n, B, ds)`` (the prediction of a γ = 0 model)."""
        n = _positive_int(n, "n")
        s_t = _as_batch(s, self.state_dim, "s")
        a_t = _as_batch(a, self.action_dim, "a")
        nxt = self.step(s_t.repeat(n, 1), a_t.repeat(n, 1), generator)
        return nxt.reshape(n, s_t.shape[0], self.state_dim)

    @abstractmethod
    def behaviour_states(self, n: int, generator: torch.Generator | None) -> torch.Tensor:
        """``(n, ds)`` states of the offline data (cover the policy's occupancy)."""

    @abstractmethod
    def behaviour_actions(self, s: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        """``(B, da)`` behaviour actions at ``s`` (never the evaluated policy)."""

    def dataset(self, n: int, seed: int = 0) -> Transitions:
        """``n`` off-policy transitions ``(s, a, s')``: ``s`` and ``a`` from the behaviour distributions."""
        n = _positive_int(n, "dataset n")
        g = torch.Generator().manual_seed(int(seed))
        s = self.behaviour_states(n, g).to(_F64)
        a = self.behaviour_actions(s, g).to(_F64)
        return Transitions(obs=s.float(), action=a.float(), next_obs=self._step(s, a, g).float())

    @abstractmethod
    def successor_sample(self, s: Array, a: Array, gamma: float, n: int,
                         generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` exact samples of ``m^π(·|s, a)``: ``(n, B, ds)`` float32."""

    @abstractmethod
    def successor_log_prob(self, x: Array, s: Array, a: Array, gamma: float) -> torch.Tensor:
        """Exact ``log m^π(x|s, a)`` for ``x (n, B, ds)``: ``(n, B)`` float64."""

    @abstractmethod
    def successor_moments(self, s: Array, a: Array, gamma: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Closed-form mean ``(B, ds)`` and covariance ``(B, ds, ds)`` of ``m^π(·|s, a)`` (float64)."""

    def simulate_successor(self, s: Array, a: Array, gamma: float, n: int,
                           generator: torch.Generator | None = None) -> torch.Tensor:
        """Monte-Carlo ``m^π`` samples by rolling :meth:`step` with geometric stopping: ``(n, B, ds)``.

        Independent of the closed forms (uses only the dynamics and the policy), so it is the
        reference the exact sampler is checked against. The rollout stops at ``t ~ Geometric(1−γ)``
        with ``t ≥ 1``, truncated at the step where the remaining mass is < 1e-12.
        """
        gamma = check_gamma(gamma)
        n = _positive_int(n, "n")
        s_t = _as_batch(s, self.state_dim, "s").repeat(n, 1)
        a_t = _as_batch(a, self.action_dim, "a").repeat(n, 1)
        k_max = max(1, math.ceil(math.log(1e-12) / math.log(gamma)))
        t = truncated_geometric(gamma, k_max, (s_t.shape[0],), generator)
        out = self._step(s_t, a_t, generator)
        live = torch.nonzero(t > 1)[:, 0]  # rows still walking; only these are stepped (cost ~ n·E[t])
        for k in range(2, int(t.max()) + 1):
            x = out[live]
            out[live] = self._step(x, self._policy(x), generator)
            live = live[t[live] > k]
        return out.reshape(n, -1, self.state_dim).float()


# ====================================================================================== linear


@dataclass(frozen=True)
class LinearGaussianConfig:
    """Parameters of :class:`LinearGaussianWorld` (defaults: see ``docs/toy_worlds.md``)."""

    state_dim: int = 2
    """``ds``; the closed-loop ``M`` is block-diagonal in 2-D rotations (odd ``ds``: last block 1-D)."""
    action_dim: int = 2
    """``da ≥ ds``; ``B = [I_ds, 0]`` so extra action dimensions have no effect."""
    rho: float = 0.99
    """Spectral radius of ``M = A + B K`` (per-step contraction)."""
    angle: float = 0.1
    """Rotation per step (radians) of each 2-D block of ``M``."""
    noise_std: float = 0.05
    """``w ~ N(0, noise_std² I)``."""
    reset_std: float = 1.0
    """Start states ``~ N(0, reset_std² I)``: far from the origin compared with the noise, so the
    successor measure is a spiral arm towards 0 whose shape depends on ``s``."""
    data_state_std: float = 1.5
    """Behaviour states ``~ N(0, data_state_std² I)``, wider than the policy's occupancy."""
    data_action_std: float = 0.3
    """Behaviour actions ``~ N(0, std² I)`` independent of ``s`` (about 2× the policy's action scale)."""
    tail_mass: float = 1e-12
    """Mixture truncation: ``K_max`` is the first ``K`` with ``γ^K`` below this."""

    def __post_init__(self) -> None:
        if int(self.state_dim) != self.state_dim or self.state_dim < 1:
            raise TdflowError(f"LinearGaussianConfig.state_dim must be ≥ 1, got {self.state_dim!r}")
        if int(self.action_dim) != self.action_dim or self.action_dim < self.state_dim:
            raise TdflowError(f"LinearGaussianConfig.action_dim must be ≥ state_dim, got {self.action_dim!r}")
        if not 0.0 < self.rho < 1.0:
            raise TdflowError(f"LinearGaussianConfig.rho must lie in (0, 1), got {self.rho!r}")
        for field in ("noise_std", "reset_std", "data_state_std", "data_action_std"):
            if not getattr(self, field) > 0:
                raise TdflowError(f"LinearGaussianConfig.{field} must be > 0, got {getattr(self, field)!r}")
        if not 0.0 < self.tail_mass < 1e-3:
            raise TdflowError(f"LinearGaussianConfig.tail_mass must lie in (0, 1e-3), got {self.tail_mass!r}")


class LinearGaussianWorld(ExactWorld):
    """``s' = A s + B a + w``, ``w ~ N(0, Σ_w)``, evaluation policy ``π(s) = K s``.

    Given ``(s, a)``: ``S_1 ~ N(A s + B a, Σ_w)`` and ``S_{k+1} = M S_k + w`` with ``M = A + B K``,
    so ``S_k ~ N(μ_k, Σ_k)`` with ``μ_k = M^{k−1}(A s + B a)`` and ``Σ_k = Σ_{j<k} M^j Σ_w M^jᵀ``, and
    ``m^π = Σ_{k≥1} (1−γ)γ^{k−1} N(μ_k, Σ_k)``, truncated at ``K_max`` and renormalised.
    """

    name = "linear-gaussian"

    def __init__(self, config: LinearGaussianConfig | None = None) -> None:
        self.config = cfg = config or LinearGaussianConfig()
        self.state_dim, self.action_dim = cfg.state_dim, cfg.action_dim
        d = cfg.state_dim
        c, sn = math.cos(cfg.angle), math.sin(cfg.angle)
        M = np.zeros((d, d))
        for i in range(0, d - 1, 2):
            M[i : i + 2, i : i + 2] = cfg.rho * np.array([[c, -sn], [sn, c]])
        if d % 2:
            M[-1, -1] = cfg.rho
        self.A = np.eye(d)
        self.B = np.eye(d, cfg.action_dim)
        self.K = self.B.T @ (M - self.A)  # B Bᵀ = I, so A + B K = M exactly
        self.M = self.A + self.B @ self.K
        self.noise_cov = cfg.noise_std**2 * np.eye(d)
        # Σ_∞ = M Σ_∞ Mᵀ + Σ_w, the policy's stationary covariance (reference only; std ≈ 0.35 by default).
        self.stationary_cov = scipy.linalg.solve_discrete_lyapunov(self.M, self.noise_cov)
        self._K_t = torch.as_tensor(self.K)
        self._A_t, self._B_t = torch.as_tensor(self.A), torch.as_tensor(self.B)
        self._tables: dict[str, torch.Tensor] = {}

    def k_max(self, gamma: float) -> int:
        """Number of mixture components kept: the first ``K`` with ``γ^K < tail_mass``."""
        return max(1, math.ceil(math.log(self.config.tail_mass) / math.log(gamma)) + 1)

    def _table(self, k: int) -> dict[str, torch.Tensor]:
        """Per-component ``M^{k−1}`` (P), Cholesky ``L_k``, ``W = L_k⁻¹``, ``V = W P``, ``½ log|Σ_k|``."""
        if self._tables and self._tables["P"].shape[0] >= k:
            return {key: v[:k] for key, v in self._tables.items()}
        size = max(k, 64)  # build a little more than asked so small γ changes do not rebuild
        d = self.state_dim
        P, S = np.empty((size, d, d)), np.empty((size, d, d))
        P[0], S[0] = np.eye(d), self.noise_cov
        for j in range(1, size):  # Σ_{k+1} = M Σ_k Mᵀ + Σ_w
            P[j] = self.M @ P[j - 1]
            S[j] = self.M @ S[j - 1] @ self.M.T + self.noise_cov
        L = torch.linalg.cholesky(torch.as_tensor(S))
        W = torch.linalg.solve_triangular(L, torch.eye(d, dtype=_F64).expand(size, d, d), upper=False)
        P_t = torch.as_tensor(P)
        self._tables = {"P": P_t, "L": L, "W": W, "V": W @ P_t,
                        "half_logdet": torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)}
        return self._table(k)

    def _mean1(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """``μ_1 = A s + B a`` for each row, ``(B, ds)``."""
        return s @ self._A_t.T + a @ self._B_t.T

    def _log_weights(self, gamma: float, k: int) -> torch.Tensor:
        """``log`` of the renormalised truncated geometric weights on ``{1..k}``, ``(k,)``."""
        j = torch.arange(k, dtype=_F64)
        return math.log1p(-gamma) + j * math.log(gamma) - math.log1p(-(gamma**k))

    def _policy(self, s: torch.Tensor) -> torch.Tensor:
        return s @ self._K_t.T

    def reset_states(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Start states ``N(0, reset_std² I)``, ``(n, ds)`` float32."""
        z = torch.randn((_positive_int(n, "n"), self.state_dim), generator=generator, dtype=_F64)
        return (self.config.reset_std * z).float()

    def _step(self, s: torch.Tensor, a: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        w = self.config.noise_std * torch.randn(s.shape, generator=generator, dtype=_F64)
        return self._mean1(s, a) + w

    def behaviour_states(self, n: int, generator: torch.Generator | None) -> torch.Tensor:
        return self.config.data_state_std * torch.randn((n, self.state_dim), generator=generator, dtype=_F64)

    def behaviour_actions(self, s: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        return self.config.data_action_std * torch.randn(
            (s.shape[0], self.action_dim), generator=generator, dtype=_F64)

    def successor_sample(self, s: Array, a: Array, gamma: float, n: int,
                         generator: torch.Generator | None = None) -> torch.Tensor:
        gamma = check_gamma(gamma)
        n = _positive_int(n, "n")
        s_t, a_t = _as_batch(s, self.state_dim, "s"), _as_batch(a, self.action_dim, "a")
        k_max = self.k_max(gamma)
        tab = self._table(k_max)
        k = truncated_geometric(gamma, k_max, (n, s_t.shape[0]), generator) - 1  # component index
        mu = torch.einsum("nbij,bj->nbi", tab["P"][k], self._mean1(s_t, a_t))
        eps = torch.randn((n, s_t.shape[0], self.state_dim), generator=generator, dtype=_F64)
        return (mu + torch.einsum("nbij,nbj->nbi", tab["L"][k], eps)).float()

    def successor_log_prob(self, x: Array, s: Array, a: Array, gamma: float) -> torch.Tensor:
        gamma = check_gamma(gamma)
        x_t, s_t, a_t = _check_xsa(self, x, s, a)
        k_max = self.k_max(gamma)
        tab = self._table(k_max)
        # log π_k − ½ log|Σ_k| − d/2 log 2π per component; then z_k = W_k x − V_k μ_1.
        const = self._log_weights(gamma, k_max) - tab["half_logdet"] - 0.5 * self.state_dim * math.log(2 * math.pi)
        vm = torch.einsum("kij,bj->kbi", tab["V"], self._mean1(s_t, a_t))  # (K, B, d)
        n, b = x_t.shape[:2]
        chunk = max(1, _LOGPROB_BLOCK // (k_max * b))
        out = torch.empty((n, b), dtype=_F64)
        for i in range(0, n, chunk):  # bounded memory: the (K, chunk, B, d) block is the big one
            z = torch.einsum("kij,cbj->kcbi", tab["W"], x_t[i : i + chunk]) - vm[:, None]
            out[i : i + chunk] = torch.logsumexp(const[:, None, None] - 0.5 * (z * z).sum(-1), dim=0)
        return out

    def successor_mixture(self, s: Array, a: Array, gamma: float
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``m^π(·|s, a)`` as its Gaussian mixture: log-weights ``(K,)``, means ``(B, K, d)`` and
        covariances ``(K, d, d)`` (float64), the form the exact noise predictor of
        :func:`tdflow.eval.exact.gaussian_mixture_eps` takes."""
        gamma = check_gamma(gamma)
        s_t, a_t = _as_batch(s, self.state_dim, "s"), _as_batch(a, self.action_dim, "a")
        k_max = self.k_max(gamma)
        tab = self._table(k_max)
        means = torch.einsum("kij,bj->bki", tab["P"], self._mean1(s_t, a_t))
        return self._log_weights(gamma, k_max), means, tab["L"] @ tab["L"].transpose(-1, -2)

    def successor_moments(self, s: Array, a: Array, gamma: float) -> tuple[torch.Tensor, torch.Tensor]:
        gamma = check_gamma(gamma)
        s_t, a_t = _as_batch(s, self.state_dim, "s"), _as_batch(a, self.action_dim, "a")
        k_max = self.k_max(gamma)
        tab = self._table(k_max)
        w = self._log_weights(gamma, k_max).exp()
        mu_k = torch.einsum("kij,bj->kbi", tab["P"], self._mean1(s_t, a_t))  # (K, B, d)
        mean = torch.einsum("k,kbi->bi", w, mu_k)
        second = torch.einsum("k,kij->ij", w, tab["L"] @ tab["L"].transpose(-1, -2))
        second = second + torch.einsum("k,kbi,kbj->bij", w, mu_k, mu_k)
        return mean, second - mean[:, :, None] * mean[:, None, :]


# ======================================================================================== ring


@dataclass(frozen=True)
class RingConfig:
    """Parameters of :class:`RingWorld` (defaults: see ``docs/toy_worlds.md``)."""

    num_nodes: int = 8
    """``N`` blobs with centres ``c_j = radius (cos 2πj/N, sin 2πj/N)``."""
    radius: float = 1.0
    """Radius of the circle the centres lie on."""
    noise_std: float = 0.08
    """``σ`` of the isotropic Gaussian blob around each centre (before truncation)."""
    noise_radius: float = 0.24
    """Blobs are truncated to the disc ``|s − c_j| ≤ noise_radius`` so ``node(s)`` is exact."""
    stay_prob: float = 0.2
    """Probability of staying on the current node, whatever the action."""
    drift: float = 0.9
    """Amplitude of the evaluation policy's action ``a_i = −drift · sin(2π · basins · i / N)``."""
    basins: int = 2
    """Number of attracting nodes of the evaluation policy (the policy's sine has this frequency)."""

    def __post_init__(self) -> None:
        if int(self.num_nodes) != self.num_nodes or self.num_nodes < 3:
            raise TdflowError(f"RingConfig.num_nodes must be an integer ≥ 3, got {self.num_nodes!r}")
        if not (self.radius > 0 and self.noise_std > 0 and self.noise_radius > 0):
            raise TdflowError(
                f"RingConfig: radius, noise_std, noise_radius must be > 0, got "
                f"{self.radius!r}, {self.noise_std!r}, {self.noise_radius!r}")
        half_gap = self.radius * math.sin(math.pi / self.num_nodes)
        if self.noise_radius >= half_gap:
            raise TdflowError(
                f"RingConfig.noise_radius must be < radius·sin(π/N) = {half_gap:.4g} so that blobs stay "
                f"in their own Voronoi cell, got {self.noise_radius!r}")
        if not 0.0 <= self.stay_prob < 1.0:
            raise TdflowError(f"RingConfig.stay_prob must lie in [0, 1), got {self.stay_prob!r}")
        if not 0.0 <= self.drift <= 1.0:
            raise TdflowError(f"RingConfig.drift must lie in [0, 1], got {self.drift!r}")
        if int(self.basins) != self.basins or self.basins < 1:
            raise TdflowError(f"RingConfig.basins must be a positive integer, got {self.basins!r}")


class RingWorld(ExactWorld):
    """A hidden chain on ``N`` blobs on a circle; 2-D state, 1-D action in ``[−1, 1]`` (clipped).

    ``node(s)`` is the nearest centre. From ``s`` with action ``a`` the next node is ``node(s)``
    with prob ``p``, ``node(s) ± 1`` with prob ``(1−p)(1 ± a)/2``; then ``s' = c_{z'} + ε`` with ``ε`` a
    disc-truncated Gaussian. Because ``ε`` never leaves the node's Voronoi cell, ``node(S_k) = Z_k``
    exactly and ``m^π(·|s,a) = Σ_j w_j q(· − c_j)`` with ``w = (1−γ) P_a[node(s)] (I − γ P_π)⁻¹``.
    """

    name = "ring"
    state_dim = 2
    action_dim = 1

    def __init__(self, config: RingConfig | None = None) -> None:
        self.config = cfg = config or RingConfig()
        theta = 2 * math.pi * torch.arange(cfg.num_nodes, dtype=_F64) / cfg.num_nodes
        self.centres = cfg.radius * torch.stack([torch.cos(theta), torch.sin(theta)], dim=1)  # (N, 2)
        self.node_actions = -cfg.drift * torch.sin(cfg.basins * theta)  # (N,) π on each node
        idx = torch.arange(cfg.num_nodes)
        self.P_pi = self._rows(idx, self.node_actions)  # (N, N)
        u0 = cfg.noise_radius**2 / (2 * cfg.noise_std**2)  # |ε|²/(2σ²) ~ Exp(1) truncated at u0
        self._trunc_mass = -math.expm1(-u0)  # Z = 1 − e^{−u0}
        self._log_norm = math.log(2 * math.pi * cfg.noise_std**2 * self._trunc_mass)
        # Per-coordinate variance of ε: σ² E[u | u < u0] with E[u | u < u0] = 1 − u0 e^{−u0} / Z.
        self.noise_var = cfg.noise_std**2 * (1.0 - u0 * math.exp(-u0) / self._trunc_mass)
        self._green: dict[float, torch.Tensor] = {}

    def node(self, x: torch.Tensor) -> torch.Tensor:
        """Nearest centre index of each point, ``(..., 2) -> (...)`` int64."""
        d2 = ((x.to(_F64)[..., None, :] - self.centres) ** 2).sum(-1)
        return d2.argmin(-1)

    def _rows(self, nodes: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Transition rows ``P_a[node, ·]``, ``(B,) , (B,) -> (B, N)``."""
        n, p = self.config.num_nodes, self.config.stay_prob
        a = a.to(_F64).clamp(-1.0, 1.0)
        rows = torch.zeros((nodes.shape[0], n), dtype=_F64)
        b = torch.arange(nodes.shape[0])
        rows[b, nodes] = p  # N ≥ 3, so the three cells of a row are distinct
        rows[b, (nodes + 1) % n] = (1 - p) * (1 + a) / 2
        rows[b, (nodes - 1) % n] = (1 - p) * (1 - a) / 2
        return rows

    def green(self, gamma: float) -> torch.Tensor:
        """``(I − γ P_π)⁻¹``, ``(N, N)``, cached per γ."""
        gamma = check_gamma(gamma)
        if gamma not in self._green:
            eye = torch.eye(self.config.num_nodes, dtype=_F64)
            self._green[gamma] = torch.linalg.inv(eye - gamma * self.P_pi)
        return self._green[gamma]

    def successor_weights(self, s: Array, a: Array, gamma: float) -> torch.Tensor:
        """Blob weights ``w = (1−γ) P_a[node(s)] (I − γ P_π)⁻¹`` of ``m^π(·|s, a)``, ``(B, N)``."""
        gamma = check_gamma(gamma)
        s_t, a_t = _as_batch(s, 2, "s"), _as_batch(a, 1, "a")
        w = (1 - gamma) * self._rows(self.node(s_t), a_t[:, 0]) @ self.green(gamma)
        return w.clamp_min(0.0)  # round-off can leave −1e-17 where the true weight is tiny

    def _noise(self, shape: tuple[int, ...], generator: torch.Generator | None) -> torch.Tensor:
        """Disc-truncated isotropic Gaussian ``ε``, ``shape + (2,)``, by exact inverse CDF of ``|ε|``."""
        u = torch.rand(shape, generator=generator, dtype=_F64)
        r = self.config.noise_std * torch.sqrt(-2.0 * torch.log1p(-u * self._trunc_mass))
        phi = 2 * math.pi * torch.rand(shape, generator=generator, dtype=_F64)
        return torch.stack([r * torch.cos(phi), r * torch.sin(phi)], dim=-1)

    def _policy(self, s: torch.Tensor) -> torch.Tensor:
        return self.node_actions[self.node(s)][:, None]

    def _at_nodes(self, z: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        return self.centres[z] + self._noise(tuple(z.shape), generator)

    def reset_states(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """Start states: a uniform node plus blob noise, ``(n, 2)`` float32."""
        z = torch.randint(self.config.num_nodes, (_positive_int(n, "n"),), generator=generator)
        return self._at_nodes(z, generator).float()

    def _step(self, s: torch.Tensor, a: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        rows = self._rows(self.node(s), a[:, 0])
        z = torch.multinomial(rows, 1, replacement=True, generator=generator)[:, 0]
        return self._at_nodes(z, generator)

    def behaviour_states(self, n: int, generator: torch.Generator | None) -> torch.Tensor:
        return self.reset_states(n, generator).to(_F64)

    def behaviour_actions(self, s: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
        return 2.0 * torch.rand((s.shape[0], 1), generator=generator, dtype=_F64) - 1.0

    def successor_sample(self, s: Array, a: Array, gamma: float, n: int,
                         generator: torch.Generator | None = None) -> torch.Tensor:
        n = _positive_int(n, "n")
        w = self.successor_weights(s, a, check_gamma(gamma))  # (B, N)
        z = torch.multinomial(w, n, replacement=True, generator=generator).T  # (n, B)
        return self._at_nodes(z, generator).float()

    def successor_log_prob(self, x: Array, s: Array, a: Array, gamma: float) -> torch.Tensor:
        """Exact log-density; ``−inf`` outside every blob's disc (the measure has no mass there)."""
        x_t, s_t, a_t = _check_xsa(self, x, s, a)
        log_w = torch.log(self.successor_weights(s_t, a_t, check_gamma(gamma)))  # (B, N)
        j = self.node(x_t)  # discs are disjoint: at most one blob has density at x
        d2 = ((x_t - self.centres[j]) ** 2).sum(-1)
        log_q = -d2 / (2 * self.config.noise_std**2) - self._log_norm
        log_q = torch.where(d2 <= self.config.noise_radius**2, log_q, torch.full_like(log_q, -math.inf))
        return log_q + torch.gather(log_w.T, 0, j)

    def successor_moments(self, s: Array, a: Array, gamma: float) -> tuple[torch.Tensor, torch.Tensor]:
        w = self.successor_weights(s, a, check_gamma(gamma))
        mean = w @ self.centres
        second = torch.einsum("bj,ji,jk->bik", w, self.centres, self.centres)
        second = second + self.noise_var * torch.eye(2, dtype=_F64)
        return mean, second - mean[:, :, None] * mean[:, None, :]


WORLDS: dict[str, type[ExactWorld]] = {"linear-gaussian": LinearGaussianWorld, "ring": RingWorld}


def make_world(name: str) -> ExactWorld:
    """A world with its default config by name (``"linear-gaussian"`` or ``"ring"``)."""
    if name not in WORLDS:
        raise TdflowError(f"unknown exact world {name!r}; choose from {', '.join(WORLDS)}")
    return WORLDS[name]()
