"""``tdflow bench plan-latency``: the cost of one GPI planning step at a planner preset, without the simulator.

One planning step of GHM-GPI (eq. 15) for ``E`` states is: ``π_z(s)`` for the ``E·K`` candidates, ``M`` GHM
samples of each (``E·K·M`` ODE solves in one batch), the reward of every sample and a mean. Its cost
depends on the network sizes, ``K``, ``M``, the ODE steps and the device, not on the trained weights or on
the state reached, so this bench builds *untrained* networks of the preset sizes (a policy-conditioned
GHM and an FB actor/critic of the sizes of the planning study's preset ``--study`` for the domain) and times
:func:`~tdflow.planning.gpi.ghm_values` (GHM-GPI) and :func:`~tdflow.planning.baselines.fb_values` (FB-GPI).
It needs only PyTorch, so it runs on a GPU image without MuJoCo (``scripts/gpu_check.sh``). The reward is a
stand-in (a quadratic in the state, the same cost class as the maze's and DMC's state rewards, all far
cheaper than the sampling); in the simulator, ``tdflow plan --latency-steps`` measures the same step with
the real reward.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from tdflow.api import GHM
from tdflow.bench.speed import _sync
from tdflow.cliargs import parse_set
from tdflow.config import apply_overrides, get_preset
from tdflow.devices import resolve_device
from tdflow.errors import TdflowError
from tdflow.experiments.planning_study import get_study_preset
from tdflow.fb.config import get_fb_preset
from tdflow.fb.model import FBModel, build_networks
from tdflow.methods import get_method
from tdflow.planning.baselines import fb_values
from tdflow.planning.gpi import GPIConfig, default_chunk, ghm_values, gpi_preset
from tdflow.training.settings import check_settings

# (state = observation dim, action dim) of the planning domains; tests check them against tdflow.envs.
# The quadruped is not a planning domain (its GHM state is not FB's observation; see planning/gpi.py).
DOMAIN_DIMS: dict[str, tuple[int, int]] = {"maze": (4, 2), "walker": (24, 6), "cheetah": (17, 6)}


@dataclass(frozen=True)
class PlanLatencyConfig:
    domain: str = "maze"
    study: str = "paper"  # the planning study preset whose FB, GHM and GPI sizes are timed (paper: 256 x 128)
    method: str = "td2-cfm"
    episodes: int = 1  # E states planned together
    precision: str = "fp32"  # fp32 (what the study samples in) or bf16 (autocast around the whole step)
    repeats: int = 5
    warmup: int = 1
    device: str = "cpu"
    seed: int = 0
    settings: tuple[tuple[str, Any], ...] = ()  # --set: on top of the study preset's GHM overrides


def ghm_settings(cfg: PlanLatencyConfig) -> dict[str, Any]:
    """The study preset's GHM overrides with ``--set`` on top, checked as ``tdflow.train`` checks them."""
    if cfg.domain not in DOMAIN_DIMS:
        raise TdflowError(f"unknown planning domain {cfg.domain!r}; choose from {', '.join(DOMAIN_DIMS)}")
    sp = get_study_preset(cfg.domain, cfg.study)
    merged = {**dict(sp.ghm_overrides), **dict(cfg.settings)}
    check_settings(sp.ghm_preset, cfg.method, merged)
    return merged


def build_untrained(cfg: PlanLatencyConfig, device: torch.device) -> tuple[GHM, FBModel, GPIConfig]:
    """An untrained policy-conditioned GHM and FB model of the study preset's sizes for ``cfg.domain``,
    and the preset's GPI config (candidates, samples)."""
    if cfg.domain not in DOMAIN_DIMS:
        raise TdflowError(f"unknown planning domain {cfg.domain!r}; choose from {', '.join(DOMAIN_DIMS)}")
    sp = get_study_preset(cfg.domain, cfg.study)
    ds, da = DOMAIN_DIMS[cfg.domain]
    fb_cfg = get_fb_preset(cfg.domain, sp.fb_preset, **dict(sp.fb_overrides))
    torch.manual_seed(cfg.seed)
    fwd, bwd, actor = build_networks(ds, da, fb_cfg)
    fb = FBModel(fwd, bwd, actor, torch.zeros(ds), torch.ones(ds), cfg.domain, fb_cfg).to(device)
    cls = get_method(cfg.method)
    # the study's own routing of its GHM overrides (as `tdflow.train` does), so net and method sizes match
    overrides = ghm_settings(cfg) if cfg.settings else dict(sp.ghm_overrides)
    tcfg, mcfg = apply_overrides(get_preset(sp.ghm_preset), cls.config_cls(), overrides)
    method = cls(mcfg, tcfg.net)
    nets = method.build(ds, ds + da + fb.z_dim).to(device)
    meta = {"method": cfg.method, "gamma": sp.gamma, "state_dim": ds, "action_dim": da, "z_dim": fb.z_dim}
    gp = gpi_preset(sp.planner_preset, **dict(sp.planner_overrides))
    return GHM(method, nets, meta, torch.zeros(ds), torch.ones(ds), device), fb, gp


def run_plan_latency(cfg: PlanLatencyConfig) -> dict[str, Any]:
    """Median / min wall seconds of one GHM-GPI and one FB-GPI planning step (all ``E`` states)."""
    if cfg.precision not in ("fp32", "bf16"):
        raise TdflowError(f"--precision must be fp32 or bf16, got {cfg.precision!r}")
    if cfg.repeats < 1 or cfg.episodes < 1 or cfg.warmup < 0:
        raise TdflowError("--repeats and --episodes must be >= 1 and --warmup >= 0")
    device = resolve_device(cfg.device, "--device")
    ghm, fb, gp = build_untrained(cfg, device)
    k, m, e = gp.num_candidates, gp.num_samples, cfg.episodes
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    obs = torch.randn(e, ghm.state_dim, generator=gen, device=device)
    z = fb.sample_z_uniform(e * k, gen).reshape(e, k, fb.z_dim)  # where z lies does not change the cost
    w_r = fb.project(torch.randn(fb.z_dim, generator=gen, device=device))

    def reward(x: torch.Tensor) -> torch.Tensor:
        return -(x**2).sum(-1)

    def ghm_step() -> torch.Tensor:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16"):
            return ghm_values(ghm, fb.act, reward, obs, z, m, gen, chunk=default_chunk(device))

    def fb_step() -> torch.Tensor:
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bf16"):
            return fb_values(fb, obs, z, w_r)

    out: dict[str, Any] = {"config": asdict(cfg), "num_candidates": k, "num_samples": m,
                           "ghm_samples_per_step": e * k * m, "device_name": _device_name(device)}
    for name, fn in (("ghm_gpi", ghm_step), ("fb_gpi", fb_step)):
        for _ in range(cfg.warmup):
            fn()
        _sync(device)
        times, cpus = [], []
        for _ in range(cfg.repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            v = fn()
            _sync(device)
            times.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        if tuple(v.shape) != (e, k) or not torch.isfinite(v).all():
            raise TdflowError(f"{name}: values of shape {tuple(v.shape)} (expected {(e, k)}) or not finite")
        times.sort()
        cpus.sort()
        # On a shared CPU the process CPU time is the cost; wall time also counts waiting for a core.
        out[name] = {"median_s": times[len(times) // 2], "min_s": times[0], "max_s": times[-1],
                     "cpu_median_s": cpus[len(cpus) // 2], "repeats": cfg.repeats}
    return out


def _device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({torch.get_num_threads()} threads)"


def format_result(r: dict[str, Any]) -> str:
    c = r["config"]
    head = (f"{c['domain']}, planning study preset {c['study']}: untrained {c['method']} GHM and FB of its "
            f"sizes, K = {r['num_candidates']} x M = {r['num_samples']}, E = {c['episodes']} "
            f"({r['ghm_samples_per_step']:,} GHM samples a step), {c['precision']}, {r['device_name']}")
    g, f = r["ghm_gpi"], r["fb_gpi"]
    return (head + f"\n  GHM-GPI planning step: median {g['median_s'] * 1e3:,.1f} ms wall (min {g['min_s'] * 1e3:,.1f}; "
            f"CPU {g['cpu_median_s'] * 1e3:,.1f} ms; {g['repeats']} repeats)"
            f"\n  FB-GPI planning step:  median {f['median_s'] * 1e3:,.2f} ms wall (CPU {f['cpu_median_s'] * 1e3:,.2f} ms)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = PlanLatencyConfig()
    p.add_argument("--domain", default=d.domain, help=f"{', '.join(DOMAIN_DIMS)} (default {d.domain})")
    p.add_argument("--study", default=d.study, help="planning study preset whose sizes are timed: paper "
                   "(256 candidates x 128 samples, paper-multi GHM, Table 8 FB), cpu or tiny (default paper)")
    p.add_argument("--method", default=d.method, help=f"the GHM's method (default {d.method})")
    p.add_argument("--episodes", type=int, default=d.episodes, help="states planned together (E)")
    p.add_argument("--precision", default=d.precision, help="fp32 or bf16")
    p.add_argument("--repeats", type=int, default=d.repeats, help=f"timed planning steps (default {d.repeats})")
    p.add_argument("--warmup", type=int, default=d.warmup, help=f"untimed planning steps first (default {d.warmup})")
    p.add_argument("--device", default=d.device, help=f"cpu or cuda (default {d.device})")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed of the untrained networks and states (default {d.seed})")
    p.add_argument("--json", type=Path, default=None, help="also write the result here")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="FIELD=VALUE",
                   help="override one network or method setting of the GHM on top of the study preset's, checked "
                        "as tdflow.train checks it, e.g. --set widths=[512,512] (repeatable)")


def run(args: argparse.Namespace) -> int:
    if args.threads is not None:
        torch.set_num_threads(max(1, args.threads))
    cfg = PlanLatencyConfig(domain=args.domain, study=args.study, method=args.method, episodes=args.episodes,
                            precision=args.precision, repeats=args.repeats, warmup=args.warmup,
                            device=args.device, seed=args.seed, settings=tuple(parse_set(args.settings).items()))
    if cfg.settings:
        ghm_settings(cfg)  # unknown fields and bad values: one line, before any work
    r = run_plan_latency(cfg)
    print(format_result(r))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(r, indent=1))
    return 0
