"""Shared pieces of the denoising-diffusion methods (TD-DD, TD²-DD): the VP schedule, the network's
parametrisation (epsilon, v or x0 prediction), the DDIM sampler and the probability-flow-ODE likelihood
(paper §2.4, §5.3).

The defaults are tdflow's measured choice (``docs/methods.md``, "Diffusion"): a log-SNR-spaced,
second-order DDIM (DPM-Solver++(2M)), v-prediction, the cosine noise schedule, and TD²-DD's bootstrap
level drawn like the one-step term's, reached by the target's own reverse chain.
:data:`PAPER_FORMULATION` is the paper's reading (epsilon prediction, the linear schedule, 20 uniform
first-order DDIM steps, the bootstrap stopped on the DDIM sub-grid), kept so the ablation can be re-run:
``tdflow.train(..., **PAPER_FORMULATION)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from tdflow.configbase import check_fields, ranged
from tdflow.errors import TdflowError
from tdflow.methods.base import Method
from tdflow.models.vector_field import VectorField
from tdflow.paths.schedules import SCHEDULES, SPACINGS, VPSchedule
from tdflow.paths.solvers import EpsFn, ddim_sample, ode_log_prob

PREDICTIONS = ("eps", "v", "x0")
BOOTSTRAPS = ("level", "grid")
LOSS_WEIGHTS = ("none", "min-snr")

PAPER_FORMULATION: dict[str, Any] = {"prediction": "eps", "schedule": "linear", "spacing": "uniform",
                                     "solver_order": 1, "bootstrap": "grid"}
"""The paper's diffusion formulation, as overrides of :class:`DiffusionConfig`."""


@dataclass(frozen=True)
class DiffusionConfig:
    """DDPM/DDIM settings (Table 5 where the paper gives them). Unlike the other methods' configs, the ranges
    declared at the fields are checked at construction (they always refused a bad choice there); ``beta_min <
    beta_max`` is checked when ``tdflow.train`` starts (``validation``)."""

    beta_min: float = ranged(0.1, lo=0.0, lo_open=True)
    beta_max: float = ranged(20.0, lo=0.0, lo_open=True)
    num_levels: int = ranged(1000)
    """Discretisation of the VP SDE (T)."""
    schedule: str = ranged("cosine", choices=SCHEDULES)
    """``cosine`` (the default: more of the uniformly drawn training levels at low noise; on the
    linear-Gaussian world KL/dim 0.056 and 0.088 over two seeds against the linear schedule's 0.103,
    docs/methods.md) or ``linear`` (the paper's VP schedule; same end point)."""
    prediction: str = ranged("v", choices=PREDICTIONS)
    """What the network outputs: ``eps`` (the paper's), ``v = sqrt(ab) eps - sqrt(1 - ab) x0``, or ``x0``."""
    ddim_steps: int = ranged(20)
    """DDIM steps for sampling and for TD-DD's bootstrap samples (§9 item 2: 20, as Table 5; eta = 0)."""
    spacing: str = ranged("log-snr", choices=SPACINGS)
    """DDIM levels: ``uniform`` in tau (the paper's sub-grid) or evenly spaced in the log-SNR."""
    solver_order: int = ranged(2, lo=1, hi=2)
    """1: DDIM; 2: DDIM with the second-order multistep correction (DPM-Solver++(2M)); same cost."""
    bootstrap: str = ranged("level", choices=BOOTSTRAPS)
    """TD²-DD's bootstrap level. ``level``: the one-step term's level, reached by the target's reverse chain
    in ``bootstrap_steps`` steps. ``grid`` (the paper's): a uniform stop on the ``ddim_steps`` sampling grid."""
    bootstrap_steps: int = ranged(10)
    """Steps of the target's reverse chain to the bootstrap level (``bootstrap="level"``)."""
    pf_ode_steps: int = ranged(20)
    """Midpoint steps for the probability-flow likelihood ODE."""
    pf_ode_spacing: str = ranged("log-snr", choices=SPACINGS)
    """Steps of the likelihood ODE: evenly spaced in the log-SNR (the default) or in ``tau`` (``uniform``). With the
    exact noise predictor of the linear-Gaussian world, 20 uniform steps over-state the log-density by 0.042
    nats/dim, 20 log-SNR steps by 0.013 and 40 by 0.003 (docs/methods.md)."""
    clip_x0: float | None = ranged(6.0, lo=0.0, lo_open=True)
    """Clamp DDIM's clean-data prediction to +-clip_x0 training-data standard deviations (None = off)."""
    loss_weight: str = ranged("none", choices=LOSS_WEIGHTS)
    """Per-level weight of the regression. ``none``: the plain squared error of the ``prediction`` output
    (for ``v``, the clean-data error weighted by SNR + 1). ``min-snr``: min-SNR-gamma (Hang et al., 2023),
    the clean-data error weighted by ``min(SNR, min_snr_gamma)``, whatever the parametrisation."""
    min_snr_gamma: float = ranged(5.0, lo=0.0, lo_open=True)
    """The truncation of ``loss_weight="min-snr"``."""

    def __post_init__(self) -> None:
        check_fields(self)
        if self.spacing == "log-snr" and self.ddim_steps < 2:
            raise TdflowError(f"DiffusionConfig.ddim_steps must be >= 2 with log-snr spacing, got {self.ddim_steps}")

    @property
    def schedule_obj(self) -> VPSchedule:
        return VPSchedule(self.beta_min, self.beta_max, self.num_levels, self.schedule)


@dataclass(frozen=True)
class Sampler:
    """The DDIM settings a method samples with (bootstrap chains and evaluation alike)."""

    schedule: VPSchedule
    steps: int = 20
    spacing: str = "log-snr"
    order: int = 2
    clip_x0: float | None = 6.0

    def __call__(self, eps: EpsFn, x_T: torch.Tensor, steps: int | None = None, stop_step: torch.Tensor | None = None,
                 tau_end: torch.Tensor | None = None) -> torch.Tensor:
        """:func:`tdflow.paths.solvers.ddim_sample` from ``x_T`` ``(B, d)`` with these settings."""
        return ddim_sample(eps, x_T, self.schedule, steps or self.steps, stop_step=stop_step, clip_x0=self.clip_x0,
                           spacing=self.spacing, order=self.order, tau_end=tau_end)


def eps_from_prediction(prediction: str, schedule: VPSchedule, out: torch.Tensor, x: torch.Tensor,
                        tau: torch.Tensor) -> torch.Tensor:
    """The noise ``eps`` implied by a network output ``out`` ``(B, d)`` at ``x_tau`` ``(B, d)``, levels ``(B,)``.

    With ``x = sqrt(ab) x0 + sqrt(1 - ab) eps``: ``v = sqrt(ab) eps - sqrt(1 - ab) x0`` gives
    ``eps = sqrt(1 - ab) x + sqrt(ab) v``, and an ``x0`` output gives ``eps = (x - sqrt(ab) x0) / sqrt(1 - ab)``.
    """
    if prediction == "eps":
        return out
    ab = schedule.alpha_bar(tau).unsqueeze(-1)
    if prediction == "v":
        return (1 - ab).sqrt() * x + ab.sqrt() * out
    return (x - ab.sqrt() * out) / (1 - ab).sqrt()


def prediction_target(prediction: str, schedule: VPSchedule, x_0: torch.Tensor, eps: torch.Tensor,
                      tau: torch.Tensor) -> torch.Tensor:
    """The regression target of the one-step term: what the network should output for data ``x_0`` and noise
    ``eps`` ``(B, d)`` at levels ``tau`` ``(B,)``."""
    if prediction == "eps":
        return eps
    if prediction == "x0":
        return x_0
    ab = schedule.alpha_bar(tau).unsqueeze(-1)
    return ab.sqrt() * eps - (1 - ab).sqrt() * x_0


def level_weight(kind: str, prediction: str, schedule: VPSchedule,
                 min_snr_gamma: float = 5.0) -> Callable[[torch.Tensor], torch.Tensor] | None:
    """The per-level loss weight ``w(tau) (B,) -> (B,)`` of ``kind`` for a ``prediction`` output (None = 1).

    The squared errors of the three outputs are the clean-data error times a level factor:
    ``|eps err|^2 = SNR |x0 err|^2``, ``|v err|^2 = (SNR + 1) |x0 err|^2`` (``SNR = ab / (1 - ab)``), so
    min-SNR-gamma's clean-data weight ``min(SNR, gamma)`` is ``min(SNR, gamma) / factor`` on the output.
    """
    if kind == "none":
        return None
    factor = {"eps": lambda snr: snr, "v": lambda snr: snr + 1, "x0": lambda snr: torch.ones_like(snr)}[prediction]

    def weight(tau: torch.Tensor) -> torch.Tensor:
        snr = schedule.log_snr(tau).exp()
        return snr.clamp(max=min_snr_gamma) / factor(snr)

    return weight


def raw_fn(net: VectorField, cond: torch.Tensor, repeat: int = 1) -> EpsFn:
    """Bind the network to a condition; it returns its raw output (FiLM condition part computed once)."""
    encoded = net.encode(cond)
    if repeat > 1:
        encoded = encoded.repeat(repeat, 1)
    return lambda x, tau: net(x, tau, encoded=encoded)


def as_eps(fn: EpsFn, prediction: str, schedule: VPSchedule) -> EpsFn:
    """Wrap a raw-output function so that it returns the implied noise (what the samplers take)."""
    if prediction == "eps":
        return fn
    return lambda x, tau: eps_from_prediction(prediction, schedule, fn(x, tau), x, tau)


class DiffusionMethod(Method):
    config_cls = DiffusionConfig
    has_density = True

    def __init__(self, cfg: DiffusionConfig, net):
        super().__init__(cfg, net)
        self.schedule = cfg.schedule_obj
        self.sampler = Sampler(self.schedule, cfg.ddim_steps, cfg.spacing, cfg.solver_order, cfg.clip_x0)
        self.weight = level_weight(cfg.loss_weight, cfg.prediction, self.schedule, cfg.min_snr_gamma)

    def build(self, state_dim: int, cond_dim: int) -> nn.ModuleDict:
        return nn.ModuleDict({"field": VectorField(state_dim, cond_dim, self.net)})

    def eps(self, net: VectorField, cond: torch.Tensor, repeat: int = 1) -> EpsFn:
        return as_eps(raw_fn(net, cond, repeat), self.cfg.prediction, self.schedule)

    def sample(self, nets, cond, generator, num_steps=None, noise=None):
        net = nets["field"]
        x_T = self.source_noise(noise, cond.shape[0], net.state_dim, generator, cond.device)  # DDIM is deterministic
        return self.sampler(self.eps(net, cond), x_T, num_steps)

    def log_prob(self, nets, x, cond, num_steps, divergence, num_probes, generator):
        """PF-ODE likelihood from the source ``N(0, I)`` at ``tau = 1`` (exact up to ``alpha_bar(1) = 4.3e-5``)
        to ``tau_min = 1/T``, the smallest trained level (the ODE is singular at ``tau = 0``).

        Flow time ``s in [0, 1]`` maps to ``tau(s)``: with ``pf_ode_spacing="uniform"``,
        ``tau = 1 - s (1 - tau_min)``; with ``"log-snr"``, ``lambda(tau(s)) = lambda(1) + s (lambda(tau_min) -
        lambda(1))``, so equal steps in ``s`` are equal steps in the log-SNR, and the ODE's velocity is the
        drift times ``d tau / d s = -(1 - ab) / beta * (lambda(tau_min) - lambda(1))`` (``d lambda / d tau =
        -beta / (1 - ab)``). The change of variables leaves the ODE, hence the exact density, unchanged; only
        where the midpoint steps fall differs."""
        eps = self.eps(nets["field"], cond)
        sched, tau_min = self.schedule, 1.0 / self.cfg.num_levels
        if self.cfg.pf_ode_spacing == "uniform":
            def v(x_s: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
                tau = 1.0 - s * (1.0 - tau_min)
                return -(1.0 - tau_min) * sched.pf_ode_velocity(x_s, eps(x_s, tau), tau)
        else:
            ends = sched.log_snr(torch.tensor([1.0, tau_min], dtype=torch.float64))
            lam_0, span = float(ends[0]), float(ends[1] - ends[0])

            def v(x_s: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
                tau = sched.tau_of_log_snr(lam_0 + s * span).clamp(tau_min, 1.0)
                dtau_ds = -(1.0 - sched.alpha_bar(tau)) / sched.beta(tau) * span
                return dtau_ds.unsqueeze(-1) * sched.pf_ode_velocity(x_s, eps(x_s, tau), tau)

        return ode_log_prob(v, x, num_steps or self.cfg.pf_ode_steps, divergence, num_probes, generator)
