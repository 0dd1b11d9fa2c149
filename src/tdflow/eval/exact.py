"""Metrics against exact successor measures of the worlds in :mod:`tdflow.envs.toy`, and baselines.

* :func:`kl_per_dim`: ``KL(m ‖ m̃) / ds`` estimated with exact samples ``x ~ m`` as the mean of
  ``log m(x) − log m̃(x)`` (the exact log-density is known, so this has no Monte-Carlo ground-truth
  error beyond the sample mean).
* :func:`emd_to_exact`: mean over conditioning points of the EMD between ``n`` model samples and
  ``n`` exact samples (squared-Euclidean cost by default, as in the paper's formula; see
  ``tdflow.eval.emd``).
* Baselines, each reported with the same EMD: the one-step predictor ``P(·|s, a)`` (what a γ = 0 model
  would predict), the best constant Gaussian ``N(μ, Σ)`` fitted to the pooled exact samples, and the
  finite-sample floor (EMD between two independent exact sample sets of size ``n``, which is > 0).

Conditioning points come from the policy's occupancy (:func:`evaluation_points`), never from the
training data. Shapes follow the GHM API: samples are ``(n, batch, ds)``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.stats
import torch

from tdflow.envs.toy import ExactWorld, RingWorld, _positive_int
from tdflow.errors import TdflowError, check_gamma
from tdflow.eval.emd import Cost, batched_emd
from tdflow.paths.schedules import VPSchedule

SampleFn = Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor]
"""``(s (B, ds), a (B, da), n) -> (n, B, ds)`` samples, e.g. ``ghm.sample``."""
LogProbFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
"""``(x (n, B, ds), s (B, ds), a (B, da)) -> (n, B)`` log-densities, e.g. ``ghm.log_prob``."""


def evaluation_points(world: ExactWorld, n: int, generator: torch.Generator | None = None,
                      horizon: int = 20) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` conditioning pairs ``(s, π(s))`` from the policy's occupancy.

    ``s_0`` is drawn from ``world.reset_states`` and the policy is rolled for ``t ~ Uniform{0, ...,
    horizon−1}`` steps, so ``s`` follows the policy's average state distribution over its first
    ``horizon`` steps.

    Returns:
        ``s (n, ds)`` and ``a = π(s) (n, da)``, float32.
    """
    n, horizon = _positive_int(n, "n"), _positive_int(horizon, "horizon")
    s = world.reset_states(n, generator)
    t = torch.randint(horizon, (n,), generator=generator)
    for k in range(int(t.max())):
        moving = t > k
        if moving.any():
            s_m = s[moving]
            s[moving] = world.step(s_m, world.policy(s_m), generator)
    return s, world.policy(s)


def _as_log_prob(out: object, n: int, b: int) -> torch.Tensor:
    lp = out.detach().cpu() if isinstance(out, torch.Tensor) else torch.as_tensor(np.asarray(out))
    if tuple(lp.shape) != (n, b):
        raise TdflowError(f"log_prob_fn: expected shape ({n}, {b}), got {tuple(lp.shape)}")
    return lp.to(torch.float64)


def kl_terms(world: ExactWorld, log_prob_fn: LogProbFn, s: torch.Tensor, a: torch.Tensor, gamma: float,
             n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Per-sample ``log m(x) − log m̃(x)`` for ``x ~ m^π(·|s, a)``, ``(n, B)`` float64."""
    gamma = check_gamma(gamma)
    x = world.successor_sample(s, a, gamma, n, generator)
    log_m = world.successor_log_prob(x, s, a, gamma)
    log_q = _as_log_prob(log_prob_fn(x, s, a), x.shape[0], x.shape[1])
    return log_m - log_q


def kl_per_dim(world: ExactWorld, log_prob_fn: LogProbFn, s: torch.Tensor, a: torch.Tensor, gamma: float,
               n: int, generator: torch.Generator | None = None) -> float:
    """``KL(m^π ‖ m̃) / ds`` averaged over the ``B`` conditioning points, from ``n`` exact samples each.

    Args:
        world: the exact world.
        log_prob_fn: the model's ``(x (n, B, ds), s, a) -> (n, B)`` log-density (e.g. ``ghm.log_prob``).
        s: ``(B, ds)`` conditioning states; a: ``(B, da)`` conditioning actions.
        gamma: discount of the successor measure.
        n: exact samples per conditioning point.

    Returns:
        The estimate in nats per state dimension (``+inf`` if the model gives a sample zero density).
    """
    return float(kl_terms(world, log_prob_fn, s, a, gamma, n, generator).mean()) / world.state_dim


def _emd(x: torch.Tensor, y: torch.Tensor, cost: Cost) -> np.ndarray:
    """Per-point EMD between ``x (n, B, ds)`` and ``y (m, B, ds)``: ``(B,)``."""
    return batched_emd(x.transpose(0, 1).double(), y.transpose(0, 1).double(), cost)


def _check_samples(out: object, n: int, b: int, ds: int) -> torch.Tensor:
    x = out.detach().cpu() if isinstance(out, torch.Tensor) else torch.as_tensor(np.asarray(out))
    if tuple(x.shape) != (n, b, ds):
        raise TdflowError(f"sample_fn: expected shape ({n}, {b}, {ds}), got {tuple(x.shape)}")
    return x


def emd_to_exact(world: ExactWorld, sample_fn: SampleFn, s: torch.Tensor, a: torch.Tensor, gamma: float,
                 n: int, generator: torch.Generator | None = None, cost: Cost = "sqeuclidean") -> float:
    """Mean over the ``B`` points of the EMD between ``n`` samples of ``sample_fn`` and ``n`` exact ones.

    Args:
        sample_fn: ``(s (B, ds), a (B, da), n) -> (n, B, ds)`` (e.g. ``ghm.sample``).
        s, a: ``(B, ds)``, ``(B, da)`` conditioning points.
        n: samples per point on each side.
        cost: ``"sqeuclidean"`` (paper formula; the value is W_2²) or ``"euclidean"`` (W_1).
    """
    gamma, n = check_gamma(gamma), _positive_int(n, "n")
    model = _check_samples(sample_fn(s, a, n), n, s.shape[0], world.state_dim)
    exact = world.successor_sample(s, a, gamma, n, generator)
    return float(_emd(model, exact, cost).mean())


def fit_constant_gaussian(world: ExactWorld, s: torch.Tensor, a: torch.Tensor, gamma: float, n: int,
                          generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``(ds,)`` and covariance ``(ds, ds)`` (float64) of ``n × B`` pooled exact successor samples.

    This is the maximum-likelihood single Gaussian that ignores ``(s, a)``: the best a model that
    cannot condition on the source state could do within the Gaussian family.
    """
    x = world.successor_sample(s, a, check_gamma(gamma), n, generator).reshape(-1, world.state_dim).double()
    return x.mean(0), torch.cov(x.T, correction=0).reshape(world.state_dim, world.state_dim)


def gaussian_sampler(mean: torch.Tensor, cov: torch.Tensor, generator: torch.Generator | None = None
                     ) -> SampleFn:
    """A ``sample_fn`` drawing from ``N(mean, cov)`` regardless of ``(s, a)``."""
    chol = torch.linalg.cholesky(cov.double())

    def sample(s: torch.Tensor, a: torch.Tensor, n: int) -> torch.Tensor:
        eps = torch.randn((n, s.shape[0], mean.shape[0]), generator=generator, dtype=torch.float64)
        return (mean.double() + eps @ chol.T).float()

    return sample


def gaussian_log_prob(mean: torch.Tensor, cov: torch.Tensor) -> LogProbFn:
    """A ``log_prob_fn`` of ``N(mean, cov)`` regardless of ``(s, a)``."""
    dist = torch.distributions.MultivariateNormal(mean.double(), covariance_matrix=cov.double())

    def log_prob(x: torch.Tensor, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return dist.log_prob(x.double())

    return log_prob


def baselines(world: ExactWorld, s: torch.Tensor, a: torch.Tensor, gamma: float, n: int,
              generator: torch.Generator | None = None, cost: Cost = "sqeuclidean") -> dict[str, float]:
    """Reference numbers a learned GHM should be compared with, at the points ``(s, a)``.

    Returns:
        ``emd_one_step``: EMD of ``P(·|s, a)`` to ``m^π``; ``emd_constant_gaussian``: EMD of the pooled
        Gaussian fit; ``emd_floor``: EMD between two independent exact ``n``-sample sets (the best any
        model can score with ``n`` samples); ``kl_per_dim_constant_gaussian``: ``KL(m ‖ N(μ, Σ)) / ds``.
    """
    gamma, n = check_gamma(gamma), _positive_int(n, "n")
    mean, cov = fit_constant_gaussian(world, s, a, gamma, n, generator)

    def one_step(s_: torch.Tensor, a_: torch.Tensor, n_: int) -> torch.Tensor:
        return world.one_step_sample(s_, a_, n_, generator)

    def exact(s_: torch.Tensor, a_: torch.Tensor, n_: int) -> torch.Tensor:
        return world.successor_sample(s_, a_, gamma, n_, generator)

    return {
        "emd_one_step": emd_to_exact(world, one_step, s, a, gamma, n, generator, cost),
        "emd_constant_gaussian": emd_to_exact(
            world, gaussian_sampler(mean, cov, generator), s, a, gamma, n, generator, cost),
        "emd_floor": emd_to_exact(world, exact, s, a, gamma, n, generator, cost),
        "kl_per_dim_constant_gaussian": kl_per_dim(world, gaussian_log_prob(mean, cov), s, a, gamma, n,
                                                   generator),
    }


def gaussian_mixture_eps(log_w: torch.Tensor, means: torch.Tensor, covs: torch.Tensor, schedule: VPSchedule
                         ) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """The exact noise predictor ``eps*(x, tau) = -sqrt(1 - ab) grad log p_tau(x)`` of one Gaussian mixture
    ``sum_k w_k N(mu_k, Sigma_k)`` under the VP forward process, whose marginal at level ``tau`` is
    ``sum_k w_k N(sqrt(ab) mu_k, ab Sigma_k + (1 - ab) I)``.

    Args:
        log_w: ``(K,)`` log-weights (normalised). means: ``(K, d)``. covs: ``(K, d, d)``.

    Returns:
        ``eps(x (n, d), tau (n,)) -> (n, d)``, in float64. Used to run the project's samplers with a
        perfect model, which separates the sampler's error from the learning error.
    """
    log_w, means, covs = log_w.double(), means.double(), covs.double()
    d = means.shape[-1]
    eye = torch.eye(d, dtype=torch.float64)

    def eps(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        x64, ab = x.double(), schedule.alpha_bar(tau.double())  # (n, d), (n,)
        # One level for all rows (a shared sampling grid): invert the K covariances once.
        lv = ab[:1] if bool((tau == tau[0]).all()) else ab
        c = lv[:, None, None, None] * covs + (1 - lv)[:, None, None, None] * eye  # (n or 1, K, d, d)
        c_inv, log_det = torch.linalg.inv(c), torch.linalg.slogdet(c)[1]  # (n or 1, K, d, d), (n or 1, K)
        diff = x64[:, None, :] - ab.sqrt()[:, None, None] * means  # (n, K, d)
        if c_inv.shape[0] == 1:  # C_k^-1 (x - sqrt(ab) mu_k), as K matmuls when the level is shared
            sol = torch.einsum("kij,nkj->nki", c_inv[0], diff)
        else:
            sol = torch.einsum("nkij,nkj->nki", c_inv, diff)
        logits = log_w - 0.5 * (diff * sol).sum(-1) - 0.5 * log_det  # (n, K), up to a constant
        resp = torch.softmax(logits, dim=-1)
        score = -(resp.unsqueeze(-1) * sol).sum(1)
        return (-(1 - ab).sqrt()[:, None] * score).to(x.dtype)

    return eps



class ExactNoiseNet(torch.nn.Module):
    """Stands in for a diffusion GHM's vector field with a known noise predictor ``eps(x (n, d), tau (n,))``
    (e.g. :func:`gaussian_mixture_eps`): ``encode`` passes the condition through and the forward pass ignores
    it. ``DiffusionMethod.sample`` / ``log_prob`` (with ``prediction="eps"``) then run the project's own
    sampler and likelihood ODE with a perfect model, so their error is the numerics' alone."""

    def __init__(self, eps: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]):
        super().__init__()
        self.eps = eps

    def encode(self, cond: torch.Tensor) -> torch.Tensor:
        return cond

    def forward(self, x: torch.Tensor, tau: torch.Tensor, encoded: torch.Tensor | None = None) -> torch.Tensor:
        return self.eps(x, tau)

def ring_mode_test(world: RingWorld, samples: torch.Tensor, s: torch.Tensor, a: torch.Tensor, gamma: float,
                   min_expected: float = 5.0) -> dict:
    """Does a model put mass on the ring's modes in the exact proportions?

    Each sample is assigned to its nearest blob; a sample outside every blob's disc is "off the ring"
    (the exact measure has no mass there). Per condition, Pearson's chi-square test compares the counts
    on the ring with the exact blob weights ``w`` (cells with an expected count below ``min_expected``
    pooled into one, the usual validity rule).

    Args:
        samples: ``(n, B, 2)`` model samples at the ``B`` conditions ``s (B, 2)``, ``a (B, 1)``.

    Returns:
        ``chi2`` and ``p_value`` per condition (lists), ``median_p``, ``frac_p_below_0.01``, the mean total
        variation distance ``tv`` between the observed and exact proportions, ``off_ring`` (fraction of
        samples off every disc), ``modes_hit`` (fraction of the blobs of weight >= 0.05 that received
        at least one sample), and the diagnosis of :func:`uniform_mixing` fitted to the proportions:
        ``uniform_mix`` (its ``lambda``) and ``tv_unmixed`` (the mean TV left once that mixing is allowed for).
    """
    x = samples.detach().to(torch.float64)
    n, b = x.shape[:2]
    w = world.successor_weights(s, a, gamma)  # (B, N)
    node = world.node(x)  # (n, B)
    d2 = ((x - world.centres[node]) ** 2).sum(-1)
    on = d2 <= world.config.noise_radius**2
    counts = torch.zeros_like(w)
    for j in range(b):
        counts[j] = torch.bincount(node[on[:, j], j], minlength=w.shape[1]).to(torch.float64)
    chi2, p = [], []
    for j in range(b):
        m = counts[j].sum()
        expected = w[j] * m
        big = expected >= min_expected
        if not bool(big.any()):  # too few samples on the ring for any cell of its own: no test (NaN)
            chi2.append(float("nan"))
            p.append(float("nan"))
            continue
        obs_cells = torch.cat([counts[j][big], counts[j][~big].sum().reshape(1)])
        exp_cells = torch.cat([expected[big], expected[~big].sum().reshape(1)])
        if float(exp_cells[-1]) < min_expected:  # too little pooled mass for a cell of its own: merge it
            obs_cells, exp_cells = obs_cells[:-1].clone(), exp_cells[:-1].clone()
            obs_cells[-1] += counts[j][~big].sum()
            exp_cells[-1] += expected[~big].sum()
        stat, pv = scipy.stats.chisquare(obs_cells.numpy(), exp_cells.numpy())
        chi2.append(float(stat))
        p.append(float(pv))
    props = counts / counts.sum(1, keepdim=True).clamp_min(1)
    heavy = w >= 0.05
    p_t = torch.tensor(p)
    has = counts.sum(1) > 0  # conditions with at least one sample on the ring
    lam = uniform_mixing(props[has], w[has]) if bool(has.any()) else float("nan")
    mixed = (1 - lam) * w + lam / w.shape[1]
    return {"chi2": chi2, "p_value": p, "median_p": float(p_t.median()),
            "frac_p_below_0.01": float((p_t < 0.01).double().mean()),
            "tv": float(0.5 * (props - w).abs().sum(1).mean()), "off_ring": float(1 - on.double().mean()),
            "modes_hit": float(((counts > 0) & heavy).sum() / heavy.sum()),
            "uniform_mix": lam, "tv_unmixed": float(0.5 * (props[has] - mixed[has]).abs().sum(1).mean())}


def uniform_mixing(props: torch.Tensor, w: torch.Tensor) -> float:
    """How much of a uniform component a model's mode proportions hold: the least-squares ``lambda`` in [0, 1] of
    ``props ≈ (1 − lambda) w + lambda / N`` over all conditions.

    Why this diagnosis: a TD-trained model whose conditioning on ``(s, a)`` is blurred by a fraction ``eps`` per
    Bellman step mixes in the data's marginal (near uniform on the ring) at its fixed point, amplified by the
    horizon: the fixed point of ``M = (1 − gamma) P + gamma P ((1 − eps) M + eps U)`` is
    ``(1 − lambda) W_{gamma (1 − eps)} + lambda U`` with ``lambda = gamma eps / (1 − gamma + gamma eps)``, so
    ``eps = 0.01`` gives ``lambda ≈ 0.16`` at ``gamma = 0.95`` (docs/methods.md). ``lambda = 0`` for a model in
    the exact proportions.

    Args:
        props: ``(B, N)`` observed proportions per condition (rows sum to 1). w: ``(B, N)`` exact weights.
    """
    d = torch.full_like(w, 1.0 / w.shape[1]) - w
    den = float((d * d).sum())
    if den == 0.0:  # every condition's exact weights are uniform already: nothing to tell apart
        return 0.0
    return min(1.0, max(0.0, float(((props - w) * d).sum()) / den))
