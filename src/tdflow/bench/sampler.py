"""``tdflow bench sampler``: the diffusion samplers with a *perfect* model.

The project's DDIM code is run with the exact noise predictor ``eps*`` of known distributions, so its
error is the sampler's alone, separate from anything learned:

* 1-D Gaussians ``N(1.5, sigma^2)`` for several ``sigma`` (in the GHM's standardised units, where the
  data's std is 1), ``eps*`` in closed form;
* the linear-Gaussian world's successor measures (a mixture of Gaussians per condition, standardised
  with the world's dataset statistics as a GHM is), ``eps*`` from
  :func:`tdflow.eval.exact.gaussian_mixture_eps`.

For each sampler setting (spacing x order x steps) it prints the ratio of the sample variance to the true
variance (the trace of the covariance for the world), with the sampling noise of that ratio.

The likelihood path is checked the same way: ``DiffusionMethod.log_prob`` (the probability-flow ODE) run with
the exact noise predictor on exact samples of the world's successor measures gives ``mean(log q - log p)`` per
dimension, the density error of the ODE's discretisation alone, for each likelihood spacing and step count.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch

from tdflow.cliargs import discount, int_list, positive_int
from tdflow.envs.toy import LinearGaussianWorld
from tdflow.errors import TdflowError
from tdflow.eval.exact import ExactNoiseNet, evaluation_points, gaussian_mixture_eps
from tdflow.methods.diffusion import DiffusionConfig, DiffusionMethod
from tdflow.paths.schedules import SCHEDULES, SPACINGS, VPSchedule
from tdflow.paths.solvers import EpsFn, ddim_sample
from tdflow.progress import progress_bar

SIGMAS = (0.03, 0.1, 0.3, 1.0)


def gaussian_eps(schedule: VPSchedule, mu: float, sigma: float) -> EpsFn:
    """``eps*`` of ``N(mu, sigma^2)`` per coordinate: ``sqrt(1-ab) (x - sqrt(ab) mu) / (ab sigma^2 + 1 - ab)``."""
    def eps(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        ab = schedule.alpha_bar(tau)[:, None]
        return (1 - ab).sqrt() * (x - ab.sqrt() * mu) / (ab * sigma**2 + 1 - ab)
    return eps


def settings(spacings: list[str], orders: list[int], steps: tuple[int, ...] | list[int]) -> list[tuple[str, int, int]]:
    return [(sp, o, n) for sp in spacings for o in orders for n in steps]


def _world_mixtures(conditions: int, gamma: float, seed: int) -> tuple:
    """The linear-Gaussian world, its dataset's mean/std ``(d,)``, and the successor measures of ``conditions``
    evaluation points as Gaussian mixtures in standardised units: log-weights ``(K,)``, means ``(B, K, d)`` (raw
    units), covariances ``(K, d, d)`` (standardised), and the points ``(s, a)``."""
    world = LinearGaussianWorld()
    data = world.dataset(100_000, seed=seed)
    both = torch.cat([data.obs, data.next_obs]).double()
    mean, std = both.mean(0), both.std(0)
    s, a = evaluation_points(world, conditions, torch.Generator().manual_seed(10_000 + seed))
    log_w, means, covs = world.successor_mixture(s, a, gamma)
    return world, mean, std, log_w, means, covs / (std[:, None] * std[None, :]), (s, a)


def run_sampler_bench(schedule: VPSchedule, configs: list[tuple[str, int, int]], samples: int, conditions: int,
                      gamma: float, seed: int, progress: bool = True) -> dict:
    """Variance ratios of every sampler setting, on the 1-D Gaussians and the world's successor measures."""
    g = torch.Generator().manual_seed(seed)
    noise_1d = torch.randn(samples, 1, generator=g, dtype=torch.float64)
    world, mean, std, log_w, means, covs_n, (s, a) = _world_mixtures(conditions, gamma, seed)
    _, cov_true = world.successor_moments(s, a, gamma)
    noise_w = torch.randn(conditions, samples, world.state_dim, generator=g, dtype=torch.float64)
    rows = []
    bar = progress_bar(total=len(configs) * (len(SIGMAS) + conditions), desc="sampler bench", unit="run",
                       disable=not progress)
    for spacing, order, n in configs:
        row: dict = {"spacing": spacing, "order": order, "steps": n, "gaussian": {}, "world": []}
        for sigma in SIGMAS:
            x = ddim_sample(gaussian_eps(schedule, 1.5, sigma), noise_1d, schedule, n, spacing=spacing, order=order)
            row["gaussian"][str(sigma)] = float(x.var()) / sigma**2
            bar.update()
        for b in range(conditions):
            eps = gaussian_mixture_eps(log_w, (means[b] - mean) / std, covs_n, schedule)
            x = ddim_sample(eps, noise_w[b], schedule, n, spacing=spacing, order=order) * std + mean
            row["world"].append(float(torch.cov(x.T).trace() / cov_true[b].trace()))
            bar.update()
        w = torch.tensor(row["world"])
        row["world_mean"], row["world_min"], row["world_max"] = float(w.mean()), float(w.min()), float(w.max())
        rows.append(row)
    bar.close()
    return {"schedule": schedule.kind, "samples": samples, "conditions": conditions, "gamma": gamma, "seed": seed,
            "ratio_noise_sd": math.sqrt(2 / (samples - 1)), "rows": rows}


def normal_quantiles(n: int) -> torch.Tensor:
    """``(n, 1)`` float64 standard-normal quantiles at ``(i + 0.5) / n``: noise with no sampling error."""
    return torch.special.ndtri((torch.arange(n, dtype=torch.float64) + 0.5) / n)[:, None]


def chain_variance(schedule: VPSchedule, steps: tuple[int, ...] | list[int], levels: tuple[float, ...] | list[float],
                   samples: int, spacing: str = "log-snr", order: int = 2) -> list[dict]:
    """TD²-DD's bootstrap chain with a perfect model: the reverse process run from ``tau = 1`` *to a level*
    ``tau_end`` (``ddim_sample(..., tau_end=...)``, as ``bootstrap="level"`` does) in each step count, for the
    1-D ``N(1.5, sigma^2)`` of :data:`SIGMAS`. The exact marginal there has variance ``ab sigma^2 + 1 - ab``
    (``ab = alpha_bar(tau_end)``); each row gives ``k = (Var(x) - (1 - ab)) / (ab sigma^2)``, the data
    variance the chain's points imply (1 = exact; < 1: the bootstrap points are under-dispersed). The input noise
    sits at the normal quantiles, so the numbers carry no sampling noise."""
    x_T = normal_quantiles(samples)
    rows = []
    for n in steps:
        for tau in levels:
            ab = float(schedule.alpha_bar(torch.tensor([tau], dtype=torch.float64)))
            end = torch.full((samples,), float(tau), dtype=torch.float64)
            k = {}
            for sigma in SIGMAS:
                x = ddim_sample(gaussian_eps(schedule, 1.5, sigma), x_T, schedule, n, spacing=spacing, order=order,
                                tau_end=end)
                k[str(sigma)] = (float(x.var()) - (1 - ab)) / (ab * sigma**2)
            rows.append({"steps": n, "level": float(tau), "alpha_bar": ab, "k": k})
    return rows


def format_chain(rows: list[dict], schedule: str) -> str:
    head = " ".join(f"{'s=' + k:>7s}" for k in map(str, SIGMAS))
    lines = [f"bootstrap chain to a level, exact noise, schedule {schedule}: implied data variance / true "
             "(1 = exact; < 1: under-dispersed)", f"{'steps':>5s} {'level':>6s} {'abar':>6s} {head}"]
    lines += [f"{r['steps']:5d} {r['level']:6.3f} {r['alpha_bar']:6.3f} "
              + " ".join(f"{r['k'][str(s)]:7.3f}" for s in SIGMAS) for r in rows]
    return "\n".join(lines)


def likelihood_bias(schedule: VPSchedule, spacings: list[str], steps: tuple[int, ...] | list[int], samples: int,
                    conditions: int, gamma: float, seed: int, progress: bool = True) -> list[dict]:
    """Per likelihood setting: ``mean(log q_ode - log p) / d`` over exact samples of ``conditions`` successor
    measures of the linear-Gaussian world (standardised as a GHM is; ``> 0``: the ODE over-states the density)."""
    world, mean, std, log_w, means, covs_n, _ = _world_mixtures(conditions, gamma, seed)
    chol, d = torch.linalg.cholesky(covs_n), world.state_dim
    g = torch.Generator().manual_seed(seed)
    points = []
    for b in range(conditions):  # exact standardised samples and their closed-form log-density
        mu = (means[b] - mean) / std
        k = torch.multinomial(log_w.exp(), samples, replacement=True, generator=g)
        x = mu[k] + torch.einsum("nij,nj->ni", chol[k], torch.randn(samples, d, generator=g, dtype=torch.float64))
        log_p = torch.logsumexp(log_w + torch.distributions.MultivariateNormal(mu, covs_n).log_prob(x[:, None]), -1)
        points.append((ExactNoiseNet(gaussian_mixture_eps(log_w, mu, covs_n, schedule)), x, log_p))
    rows = []
    bar = progress_bar(total=len(spacings) * len(steps) * conditions, desc="likelihood check", unit="run",
                       disable=not progress)
    for spacing in spacings:
        for n in steps:
            cfg = DiffusionConfig(beta_min=schedule.beta_min, beta_max=schedule.beta_max, num_levels=schedule.num_steps,
                                  schedule=schedule.kind, prediction="eps", pf_ode_spacing=spacing, pf_ode_steps=n)
            method = DiffusionMethod(cfg, None)
            bias = []
            for net, x, log_p in points:
                log_q = method.log_prob({"field": net}, x, torch.zeros(samples, 1, dtype=torch.float64), None, "exact", 1, g)
                bias.append(float((log_q - log_p).mean()) / d)
                bar.update()
            rows.append({"spacing": spacing, "steps": n, "bias_per_dim": sum(bias) / len(bias), "per_condition": bias})
    bar.close()
    return rows


def format_likelihood(rows: list[dict]) -> str:
    lines = ["likelihood path with the exact noise predictor: mean(log q_ode - log p) per dim (0 = exact; > 0: the "
             "density is over-stated)", f"{'spacing':8s} {'steps':>5s} {'bias/dim':>9s}"]
    lines += [f"{r['spacing']:8s} {r['steps']:5d} {r['bias_per_dim']:9.4f}" for r in rows]
    return "\n".join(lines)


def format_table(result: dict) -> str:
    head = " ".join(f"{'s=' + k:>7s}" for k in map(str, SIGMAS))
    lines = [f"sample variance / true variance, schedule {result['schedule']}, {result['samples']} samples "
             f"(noise sd of a ratio ~{result['ratio_noise_sd']:.3f}); world: linear-gaussian, gamma "
             f"{result['gamma']}, {result['conditions']} conditions",
             f"{'spacing':8s} {'order':>5s} {'steps':>5s} {head}  {'world mean':>10s} {'min':>6s} {'max':>6s}"]
    for r in result["rows"]:
        gauss = " ".join(f"{r['gaussian'][str(s)]:7.3f}" for s in SIGMAS)
        lines.append(f"{r['spacing']:8s} {r['order']:5d} {r['steps']:5d} {gauss}  {r['world_mean']:10.3f} "
                     f"{r['world_min']:6.3f} {r['world_max']:6.3f}")
    return "\n".join(lines)


def _csv_of(kind, choices=None):
    def parse(text: str):
        items = [kind(v) for v in text.split(",") if v]
        for v in items:
            if choices is not None and v not in choices:
                raise argparse.ArgumentTypeError(f"{v!r} is not one of {', '.join(map(str, choices))}")
        if not items:
            raise argparse.ArgumentTypeError("empty list")
        return items
    return parse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--spacings", type=_csv_of(str, SPACINGS), default=list(SPACINGS),
                   help=f"comma list of grid spacings (default {','.join(SPACINGS)})")
    p.add_argument("--orders", type=_csv_of(int, (1, 2)), default=[1, 2], help="comma list of solver orders (default 1,2)")
    p.add_argument("--steps", type=int_list(), default=(20,), help="comma list of step counts (default 20)")
    p.add_argument("--schedule", default="linear", choices=SCHEDULES, help="the VP schedule (default linear)")
    p.add_argument("--samples", type=positive_int, default=16_384, help="samples per distribution (default 16384)")
    p.add_argument("--conditions", type=positive_int, default=8, help="world conditions (default 8)")
    p.add_argument("--gamma", type=discount, default=0.95, help="the world's discount (default 0.95)")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise and the conditions (default 0)")
    p.add_argument("--likelihood-steps", type=int_list(), default=(20, 40),
                   help="comma list of likelihood-ODE step counts checked per spacing (default 20,40)")
    p.add_argument("--likelihood-samples", type=positive_int, default=2000,
                   help="exact samples per condition for the likelihood check (default 2000)")
    p.add_argument("--chain-levels", type=_csv_of(float), default=None,
                   help="also run TD²-DD's bootstrap chain from tau = 1 to these levels (comma list in (0, 1), e.g. "
                        "0.05,0.1,0.2,0.4) and print the data variance its points imply")
    p.add_argument("--chain-steps", type=int_list(), default=(5, 10, 20, 40),
                   help="comma list of chain step counts for --chain-levels (default 5,10,20,40)")
    p.add_argument("--out", type=Path, default=None, help="write the result as JSON here")


def run(args: argparse.Namespace) -> int:
    if args.chain_levels is not None and not all(0.0 < v < 1.0 for v in args.chain_levels):
        raise TdflowError(f"--chain-levels must lie in (0, 1), got {args.chain_levels}")
    torch.set_num_threads(1)
    result = run_sampler_bench(VPSchedule(kind=args.schedule), settings(args.spacings, args.orders, args.steps),
                               args.samples, args.conditions, args.gamma, args.seed)
    print(format_table(result))
    schedule = VPSchedule(kind=args.schedule)
    result["likelihood"] = likelihood_bias(schedule, args.spacings, args.likelihood_steps, args.likelihood_samples,
                                           min(args.conditions, 4), args.gamma, args.seed)
    print()
    print(format_likelihood(result["likelihood"]))
    if args.chain_levels is not None:
        result["chain"] = chain_variance(schedule, args.chain_steps, args.chain_levels, args.samples)
        print()
        print(format_chain(result["chain"], schedule.kind))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
    return 0
