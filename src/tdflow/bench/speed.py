"""``tdflow bench speed``: how close the GHM train step runs to the machine's matmul rate.

In one run it measures

(a) the dense matmul rate (FLOP/s, best of ``matmul_repeats``) in fp32 and bf16 at the layer shapes
    the model uses;
(b) for every method and every size (``paper`` = width 512 / batch 1024, ``cpu`` preset): steps/s of
    :meth:`Trainer.train_step` in fp32 and bf16 autocast, the matmul FLOPs of one step (PyTorch's
    ``FlopCounterMode``, forward + backward) and the achieved fraction of (a) in that precision;
(c) sampling throughput (states/s, 10-step midpoint via :meth:`GHM.sample`) and exact-divergence NLL
    throughput (:meth:`GHM.log_prob`);
(d) the plain reference TD²-CFM step of :mod:`tdflow.bench.reference`, with the ratio real/reference;
and, with ``--scaling``, time per TD²-CFM step against state dim, width, batch and gamma.

Data are synthetic standard-normal transitions on the device: the step's cost does not depend on the
values. Everything is timed with a wall clock after a warm-up step (the warm-up runs under the FLOP
counter); per-config times are the median over ``repeats`` steps.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode
from torchdiffeq import odeint

from tdflow.api import GHM
from tdflow.bench.reference import ReferenceField, ReferenceTrainer
from tdflow.cliargs import parse_set
from tdflow.config import TrainConfig, auto_ema, get_preset
from tdflow.devices import resolve_device
from tdflow.errors import TdflowError
from tdflow.methods import METHODS, get_method
from tdflow.training.settings import check_settings
from tdflow.training.trainer import DeviceData, Trainer, enable_tf32

# (m, k, n): the products of the paper-size net on a batch of 1024 (target / sampling rows), 2048 (the
# fused online pass), the U-Net decoder's concat input and the time-FiLM projection (256 -> 6 * 1024).
MATMUL_SHAPES: tuple[tuple[int, int, int], ...] = (
    (1024, 512, 512), (2048, 1024, 512), (1024, 768, 3072), (1024, 256, 6144),
)
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}


@dataclass(frozen=True)
class SpeedConfig:
    """What ``bench speed`` measures. ``presets`` name :data:`tdflow.config.PRESETS` entries."""

    device: str = "cpu"
    presets: tuple[str, ...] = ("paper", "cpu")
    methods: tuple[str, ...] = tuple(sorted(METHODS))
    precisions: tuple[str, ...] = ("fp32", "bf16")
    state_dim: int = 24
    """Synthetic data: walker's observation (24) and action (6) sizes."""
    action_dim: int = 6
    gamma: float = 0.99
    repeats: int = 3
    matmul_shapes: tuple[tuple[int, int, int], ...] = MATMUL_SHAPES
    matmul_repeats: int = 5
    sample_conditions: int = 64
    sample_per_condition: int = 64
    nll_states: int = 512
    ode_steps: int = 10
    reference: bool = True
    scaling: bool = False
    scaling_preset: str = "cpu"
    scaling_dims: tuple[int, ...] = (4, 24, 78)
    scaling_widths: tuple[int, ...] = (128, 256, 512)
    scaling_batches: tuple[int, ...] = (256, 1024)
    scaling_gammas: tuple[float, ...] = (0.9, 0.99, 0.999)
    settings: tuple[tuple[str, Any], ...] = ()
    """``--set`` overrides of each timed training step's train/method config (the training table only)."""
    seed: int = 0


# ---------------------------------------------------------------------------------------- timing
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_calls(fn: Callable[[], Any], repeats: int, device: torch.device) -> list[float]:
    """Wall-clock seconds of ``repeats`` calls of ``fn`` (device synchronised around each)."""
    out = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        out.append(time.perf_counter() - t0)
    return out


class _GlobalOnly:
    """Stand-in for ``FlopCounterMode``'s module tracker: everything is counted under "Global".

    Why: the tracker's autograd hooks raise inside ``torch.autograd.grad(create_graph=True)`` (the GAN's
    R1/R2 penalties); per-module attribution is not needed here, only the total.
    """

    parents = frozenset({"Global"})

    def __enter__(self) -> _GlobalOnly:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


def count_flops(fn: Callable[[], Any]) -> int:
    """Matmul-class FLOPs (mm/addmm/bmm/conv, forward and backward) of one call of ``fn``."""
    counter = FlopCounterMode(display=False)
    counter.mod_tracker = _GlobalOnly()  # type: ignore[assignment]
    with counter:
        fn()
    return int(counter.get_total_flops())


def linear_flops(rows: int, in_features: int, out_features: int, backward: bool = False) -> int:
    """Analytic FLOPs of ``nn.Linear`` on ``rows`` inputs: ``2 m k n`` forward, ``x3`` with the backward
    (gradients of the input and the weight are one product each)."""
    fwd = 2 * rows * in_features * out_features
    return 3 * fwd if backward else fwd


def matmul_rate(m: int, k: int, n: int, dtype: torch.dtype, device: torch.device, repeats: int,
                min_seconds: float = 0.05) -> float:
    """Best-of-``repeats`` FLOP/s of ``(m, k) @ (k, n)``; each repeat loops until ``min_seconds``."""
    g = torch.Generator(device=device).manual_seed(0)
    a = torch.randn(m, k, generator=g, device=device).to(dtype)
    b = torch.randn(k, n, generator=g, device=device).to(dtype)
    out = torch.empty(m, n, device=device, dtype=dtype)
    torch.mm(a, b, out=out)  # warm-up (kernel selection, packing)
    best = 0.0
    for _ in range(repeats):
        _sync(device)
        t0, calls = time.perf_counter(), 0
        while True:
            torch.mm(a, b, out=out)
            calls += 1
            _sync(device)
            dt = time.perf_counter() - t0
            if dt >= min_seconds:
                break
        best = max(best, 2.0 * m * k * n * calls / dt)
    return best


def base_precision(precision: str) -> str:
    """``fp32`` or ``bf16`` of a precision such as ``bf16+compile``."""
    return precision.partition("+")[0]


def base_precisions(precisions: tuple[str, ...]) -> list[str]:
    """:func:`base_precision` of each, in order and without repeats."""
    return list(dict.fromkeys(map(base_precision, precisions)))


def bench_matmul(cfg: SpeedConfig, device: torch.device) -> list[dict]:
    rows = []
    for m, k, n in cfg.matmul_shapes:
        for prec in base_precisions(cfg.precisions):
            rate = matmul_rate(m, k, n, DTYPES[prec], device, cfg.matmul_repeats)
            rows.append({"shape": f"({m}x{k})@({k}x{n})", "precision": prec, "gflops": rate / 1e9})
    return rows


def peak_rates(matmul_rows: list[dict]) -> dict[str, float]:
    """Best measured matmul GFLOP/s per precision (the denominator of the achieved fraction)."""
    peaks: dict[str, float] = {}
    for r in matmul_rows:
        peaks[r["precision"]] = max(peaks.get(r["precision"], 0.0), r["gflops"])
    return peaks


# ---------------------------------------------------------------------------------------- real path
def synthetic_data(n: int, state_dim: int, action_dim: int, device: torch.device, seed: int) -> DeviceData:
    """``n`` standard-normal normalised transitions on ``device`` (values do not change the cost)."""
    g = torch.Generator().manual_seed(seed)
    obs, nxt = torch.randn(n, state_dim, generator=g), torch.randn(n, state_dim, generator=g)
    act, nact = torch.randn(n, action_dim, generator=g), torch.randn(n, action_dim, generator=g)
    return DeviceData(obs.to(device), act.to(device), nxt.to(device), nact.to(device))


def train_config(preset: str, amp: str = "none", compile: bool = False, **net_overrides: Any) -> TrainConfig:
    cfg = get_preset(preset)
    net = dataclasses.replace(cfg.net, **net_overrides) if net_overrides else cfg.net
    return dataclasses.replace(cfg, amp=amp, compile=compile, net=net)


def precision_config(preset: str, precision: str) -> TrainConfig:
    """``precision`` is ``fp32`` or ``bf16``, optionally with ``+compile`` (``TrainConfig.compile``)."""
    base, extra = base_precision(precision), precision.partition("+")[2]
    if base not in DTYPES or extra not in ("", "compile"):
        raise TdflowError(f"unknown precision {precision!r}; use fp32 or bf16, optionally with +compile")
    return train_config(preset, amp="bf16" if base == "bf16" else "none", compile=extra == "compile")


def make_trainer(method: str, cfg: TrainConfig, data: DeviceData, gamma: float, device: torch.device,
                 seed: int, method_cfg: Any = None) -> Trainer:
    """A :class:`Trainer` of ``method`` on ``data``, exactly as ``tdflow.train`` builds it."""
    cls = get_method(method)
    method_obj = cls(cls.config_cls() if method_cfg is None else method_cfg, cfg.net)
    torch.manual_seed(seed)
    ds, da = data.obs.shape[1], data.action.shape[1]
    nets = method_obj.build(ds, ds + da).to(device)
    ema = cfg.ema if cfg.ema is not None else auto_ema(gamma, cfg.steps)
    gen = torch.Generator(device=device).manual_seed(seed)
    return Trainer(method_obj, nets, data, cfg, gamma, ema, gen, device, progress=False)


def step_stats(step: Callable[[], Any], repeats: int, device: torch.device, flops: float | None = None
               ) -> dict[str, float]:
    """Warm up (counting FLOPs unless given) then time ``repeats`` steps: steps/s from the median."""
    if flops is None:
        flops = count_flops(step)
    else:
        step()
    times = time_calls(step, repeats, device)
    med = statistics.median(times)
    return {"steps_per_s": 1.0 / med, "ms_per_step": 1e3 * med, "ms_best": 1e3 * min(times), "flops": flops}


def bench_train(cfg: SpeedConfig, device: torch.device, peaks: dict[str, float], data: DeviceData) -> list[dict]:
    rows = []
    for preset in cfg.presets:
        for method in cfg.methods:
            flops = None
            for prec in cfg.precisions:
                tc, mcfg = precision_config(preset, prec), None
                if cfg.settings:
                    base, mcfg = check_settings(preset, method, dict(cfg.settings))
                    tc = dataclasses.replace(base, amp=tc.amp, compile=tc.compile)
                trainer = make_trainer(method, tc, data, cfg.gamma, device, cfg.seed, mcfg)
                st = step_stats(trainer.train_step, cfg.repeats, device, flops)
                flops = st["flops"]
                gflops_s = flops * st["steps_per_s"] / 1e9
                rows.append({"preset": preset, "method": method, "precision": prec, "width": tc.net.widths[0],
                             "batch": tc.batch_size, **st, "gflops_per_s": gflops_s,
                             "fraction_of_peak": gflops_s / peaks[base_precision(prec)]
                             if base_precision(prec) in peaks else None})
    return rows


# ---------------------------------------------------------------------------------------- reference
def time_interleaved(fns: dict[str, Callable[[], Any]], repeats: int, device: torch.device) -> dict[str, float]:
    """Median seconds per call of each ``fns`` entry, timed in alternation (A, B, C, A, B, C, ...).

    Why: on a shared machine the load drifts over minutes; alternating the calls exposes every
    implementation to the same load, so their ratio is robust where sequential blocks are not.
    """
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            times[k] += time_calls(fn, 1, device)
    return {k: statistics.median(v) for k, v in times.items()}


def bench_reference(cfg: SpeedConfig, device: torch.device, data: DeviceData) -> list[dict]:
    """Reference TD²-CFM step (fp32) per preset, timed interleaved with the real td2-cfm step in each
    precision; ``speedup_<prec>`` = real steps/s ÷ reference steps/s from that interleaved run."""
    rows = []
    ds, da = data.obs.shape[1], data.action.shape[1]
    for preset in cfg.presets:
        tc = get_preset(preset)
        torch.manual_seed(cfg.seed)
        field = ReferenceField(ds, ds + da, tc.net).to(device)
        assert data.next_action is not None  # a fixed policy's pi(S')
        ref = ReferenceTrainer(field, data.obs, data.action, data.next_obs, data.next_action, tc.batch_size,
                               cfg.gamma, ema=tc.ema or 1e-3, lr=tc.lr, num_steps=cfg.ode_steps, seed=cfg.seed)
        fns: dict[str, Callable[[], Any]] = {"reference": ref.train_step}
        for prec in cfg.precisions:
            tr = make_trainer("td2-cfm", precision_config(preset, prec), data, cfg.gamma, device, cfg.seed)
            fns[prec] = tr.train_step
        flops = count_flops(ref.train_step)  # also the reference's warm-up
        for k, fn in fns.items():
            if k != "reference":
                fn()
        med = time_interleaved(fns, cfg.repeats, device)
        rows.append({"preset": preset, "steps_per_s": 1.0 / med["reference"], "ms_per_step": 1e3 * med["reference"],
                     "flops": flops, **{f"real_ms_{p}": 1e3 * med[p] for p in cfg.precisions},
                     **{f"speedup_{p}": med["reference"] / med[p] for p in cfg.precisions}})
    return rows


# ---------------------------------------------------------------------------------------- sampling
def _ghm(trainer: Trainer, data: DeviceData, gamma: float, device: torch.device) -> GHM:
    ds, da = data.obs.shape[1], data.action.shape[1]
    meta = {"method": trainer.method.name, "gamma": gamma, "state_dim": ds, "action_dim": da, "z_dim": 0}
    return GHM(trainer.method, trainer.nets, meta, torch.zeros(ds), torch.ones(ds), device)


def bench_sampling(cfg: SpeedConfig, device: torch.device, data: DeviceData) -> list[dict]:
    """States/s of a ``ode_steps`` midpoint sample (real td2-cfm in each precision, and the reference in
    fp32 via ``odeint``) and of the exact-divergence NLL (fp32)."""
    rows = []
    nc, ns = cfg.sample_conditions, cfg.sample_per_condition
    obs, act = data.obs[:nc], data.action[:nc]
    ds, da = data.obs.shape[1], data.action.shape[1]
    for preset in cfg.presets:
        tc = train_config(preset)  # fp32 networks (a Trainer takes an explicit precision, never "auto")
        ghm = _ghm(make_trainer("td2-cfm", tc, data, cfg.gamma, device, cfg.seed), data, cfg.gamma, device)
        for prec in base_precisions(cfg.precisions):
            def sample(prec: str = prec, ghm: GHM = ghm) -> torch.Tensor:  # bound now: called in this loop
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=prec == "bf16"):
                    return ghm.sample(obs, act, ns, seed=0, num_steps=cfg.ode_steps)
            st = step_stats(sample, cfg.repeats, device)
            rows.append({"preset": preset, "what": "sample", "impl": "real", "precision": prec,
                         "states_per_s": nc * ns * st["steps_per_s"], "ms": st["ms_per_step"]})
        field = ReferenceField(ds, ds + da, tc.net).to(device)
        cond = torch.cat([obs, act], -1).repeat(ns, 1)
        grid = torch.linspace(0.0, 1.0, cfg.ode_steps + 1, device=device)

        @torch.no_grad()
        def ref_sample(field: ReferenceField = field, cond: torch.Tensor = cond,
                       grid: torch.Tensor = grid) -> torch.Tensor:
            x_0 = torch.randn(cond.shape[0], ds, device=device)
            return odeint(lambda t, x_t: field(x_t, t.expand(x_t.shape[0]), cond), x_0, grid,
                          method="midpoint")[-1]
        st = step_stats(ref_sample, cfg.repeats, device)
        rows.append({"preset": preset, "what": "sample", "impl": "reference", "precision": "fp32",
                     "states_per_s": nc * ns * st["steps_per_s"], "ms": st["ms_per_step"]})
        n_nll = max(1, cfg.nll_states // nc)
        x = torch.randn(n_nll, nc, ds, device=device)
        st = step_stats(partial(ghm.log_prob, x, obs, act, num_steps=cfg.ode_steps), cfg.repeats, device)
        rows.append({"preset": preset, "what": "nll-exact", "impl": "real", "precision": "fp32",
                     "states_per_s": n_nll * nc * st["steps_per_s"], "ms": st["ms_per_step"]})
    return rows


# ---------------------------------------------------------------------------------------- scaling
def bench_scaling(cfg: SpeedConfig, device: torch.device) -> list[dict]:
    """TD²-CFM ms/step varying one of state dim, width, batch, gamma around the ``scaling_preset`` base."""
    base = get_preset(cfg.scaling_preset)
    w0, ds0, b0, g0 = base.net.widths[0], cfg.state_dim, base.batch_size, cfg.gamma
    points = ([("state_dim", d, d, w0, b0, g0) for d in cfg.scaling_dims]
              + [("width", w, ds0, w, b0, g0) for w in cfg.scaling_widths]
              + [("batch", b, ds0, w0, b, g0) for b in cfg.scaling_batches]
              + [("gamma", g, ds0, w0, b0, g) for g in cfg.scaling_gammas])
    rows = []
    for factor, value, ds, w, b, gamma in points:
        depth, cdepth = len(base.net.widths), len(base.net.cond_widths)
        tc = dataclasses.replace(train_config(cfg.scaling_preset, widths=(w,) * depth, cond_widths=(w,) * cdepth),
                                 batch_size=b)
        data = synthetic_data(max(4 * b, 4096), ds, cfg.action_dim, device, cfg.seed)
        st = step_stats(make_trainer("td2-cfm", tc, data, gamma, device, cfg.seed).train_step, cfg.repeats, device)
        rows.append({"factor": factor, "value": value, "state_dim": ds, "width": w, "batch": b, "gamma": gamma,
                     "ms_per_step": st["ms_per_step"], "gflop_per_step": st["flops"] / 1e9})
    return rows


# ---------------------------------------------------------------------------------------- driver
def machine_info(device: torch.device) -> dict:
    info = {"torch": torch.__version__, "threads": torch.get_num_threads(), "device": str(device),
            "cpu": platform.processor() or platform.machine()}
    if hasattr(os, "getloadavg"):
        info["loadavg"] = list(os.getloadavg())
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def run_speed(cfg: SpeedConfig) -> dict:
    """Run every part of the benchmark; returns a JSON-serialisable dict of rows."""
    for m in cfg.methods:
        get_method(m)
    for p in cfg.presets:
        get_preset(p)
    for prec in cfg.precisions:
        precision_config(cfg.presets[0], prec)  # one-line error for an unknown precision
    device = resolve_device(cfg.device, "--device")
    enable_tf32(device)  # fp32 matmuls on the GPU use TF32, as the real path (the Trainer) does
    result: dict[str, Any] = {"config": asdict(cfg), "machine": machine_info(device)}
    result["matmul"] = bench_matmul(cfg, device)
    peaks = peak_rates(result["matmul"])
    result["peak_gflops"] = peaks
    batch = max(get_preset(p).batch_size for p in cfg.presets)
    data = synthetic_data(max(8 * batch, 8192), cfg.state_dim, cfg.action_dim, device, cfg.seed)
    result["train"] = bench_train(cfg, device, peaks, data)
    if cfg.reference:
        result["reference"] = bench_reference(cfg, device, data)
    result["sampling"] = bench_sampling(cfg, device, data)
    if cfg.scaling:
        result["scaling"] = bench_scaling(cfg, device)
    if hasattr(os, "getloadavg"):
        result["machine"]["loadavg_end"] = list(os.getloadavg())
    return result


# ---------------------------------------------------------------------------------------- output
def _f(v: float | None, spec: str) -> str:
    return "—" if v is None else format(v, spec)


def format_tables(result: dict) -> str:
    """Human-readable tables of every part of the result."""
    mi = result["machine"]
    load = f" load {mi['loadavg'][0]:.1f} -> {mi.get('loadavg_end', [float('nan')])[0]:.1f}" if "loadavg" in mi else ""
    out = [f"device {mi['device']} ({mi.get('gpu', mi['cpu'])}), torch {mi['torch']}, {mi['threads']} threads{load}",
           "", "(a) dense matmul, best of repeats", f"{'shape':28s} {'prec':5s} {'GFLOP/s':>9s}"]
    out += [f"{r['shape']:28s} {r['precision']:5s} {r['gflops']:9.1f}" for r in result["matmul"]]
    out += ["", "(b) Trainer.train_step (matmul FLOPs from FlopCounterMode, fwd+bwd; fraction of the best (a))",
            f"{'preset':7s} {'method':9s} {'prec':12s} {'width':>5s} {'batch':>5s} {'steps/s':>8s} {'ms/step':>9s} "
            f"{'GFLOP/step':>10s} {'GFLOP/s':>8s} {'of peak':>7s}"]
    for r in result["train"]:
        out.append(f"{r['preset']:7s} {r['method']:9s} {r['precision']:12s} {r['width']:5d} {r['batch']:5d} "
                   f"{r['steps_per_s']:8.3f} {r['ms_per_step']:9.1f} {r['flops'] / 1e9:10.2f} "
                   f"{r['gflops_per_s']:8.1f} {_f(r['fraction_of_peak'], '7.1%')}")
    out += ["", "(c) sampling (10-step midpoint) and exact-divergence NLL throughput",
            f"{'preset':7s} {'what':10s} {'impl':10s} {'prec':5s} {'states/s':>10s} {'ms/call':>9s}"]
    out += [f"{r['preset']:7s} {r['what']:10s} {r['impl']:10s} {r['precision']:5s} {r['states_per_s']:10.0f} "
            f"{r['ms']:9.1f}" for r in result["sampling"]]
    if "reference" in result:
        precs = result["config"]["precisions"]
        out += ["", "(d) reference TD²-CFM step (fp32, plain MLP field, torchdiffeq midpoint, no fusion), timed "
                "interleaved with the real td2-cfm step",
                f"{'preset':7s} {'ref ms':>9s} {'ref GFLOP':>9s} "
                + " ".join(f"{p + ' ms':>13s}" for p in precs) + " "
                + " ".join(f"{p + '/ref':>13s}" for p in precs) + "  (speed-up = ref time / real time)"]
        out += [f"{r['preset']:7s} {r['ms_per_step']:9.1f} {r['flops'] / 1e9:9.2f} "
                + " ".join(_f(r.get(f"real_ms_{p}"), "13.1f") for p in precs) + " "
                + " ".join(_f(r.get(f"speedup_{p}"), "13.2f") for p in precs) for r in result["reference"]]
    if "scaling" in result:
        out += ["", "scaling: TD²-CFM ms/step, one factor varied at a time (fp32)",
                f"{'factor':9s} {'value':>6s} {'ds':>4s} {'width':>5s} {'batch':>5s} {'gamma':>6s} "
                f"{'ms/step':>9s} {'GFLOP/step':>10s}"]
        out += [f"{r['factor']:9s} {r['value']:>6} {r['state_dim']:4d} {r['width']:5d} {r['batch']:5d} "
                f"{r['gamma']:6.3f} {r['ms_per_step']:9.1f} {r['gflop_per_step']:10.2f}" for r in result["scaling"]]
    return "\n".join(out)


QUICK = {"repeats": 1, "matmul_repeats": 1, "matmul_shapes": ((256, 128, 128),), "sample_conditions": 8,
         "sample_per_condition": 8, "nll_states": 16}


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = SpeedConfig()
    p.add_argument("--device", default=d.device, help="cpu, cuda or auto")
    p.add_argument("--quick", action="store_true",
                   help="one repeat, one small matmul shape, few sampled states (for tests and smoke runs)")
    p.add_argument("--presets", default=",".join(d.presets), help="comma-separated presets (default paper,cpu)")
    p.add_argument("--methods", default="all", help="comma-separated method names, or 'all'")
    p.add_argument("--precisions", default=",".join(d.precisions),
                   help=f"comma-separated precisions to time (default {','.join(d.precisions)})")
    p.add_argument("--state-dim", type=int, default=d.state_dim,
                   help=f"state dimension of the synthetic data (default {d.state_dim}, walker's)")
    p.add_argument("--action-dim", type=int, default=d.action_dim,
                   help=f"action dimension of the synthetic data (default {d.action_dim})")
    p.add_argument("--repeats", type=int, default=None, help=f"timed steps per config (default {d.repeats})")
    p.add_argument("--sample-conditions", type=int, default=None,
                   help=f"conditions in the sampling/NLL benchmark (default {d.sample_conditions})")
    p.add_argument("--sample-per-condition", type=int, default=None,
                   help=f"samples per condition (default {d.sample_per_condition})")
    p.add_argument("--nll-states", type=int, default=None, help=f"states for the NLL benchmark (default {d.nll_states})")
    p.add_argument("--no-reference", action="store_true", help="skip the reference TD²-CFM step")
    p.add_argument("--scaling", action="store_true", help="also time TD²-CFM against ds, width, batch, gamma")
    p.add_argument("--scaling-preset", default=d.scaling_preset, help="base of the scaling table")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--json", type=Path, default=None, help="write all numbers to this JSON file")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="FIELD=VALUE",
                   help="override one training, network or method setting of the timed training steps, checked "
                        "as tdflow.train checks it, e.g. --set widths=[256,256] (repeatable)")


def config_from_args(args: argparse.Namespace) -> SpeedConfig:
    kw: dict[str, Any] = dict(QUICK) if args.quick else {}
    if args.repeats is not None:
        if args.repeats < 1:
            raise TdflowError(f"--repeats must be >= 1, got {args.repeats}")
        kw["repeats"] = args.repeats
    for name in ("sample_conditions", "sample_per_condition", "nll_states"):
        if (v := getattr(args, name)) is not None:
            if v < 1:
                raise TdflowError(f"--{name.replace('_', '-')} must be >= 1, got {v}")
            kw[name] = v
    methods = tuple(sorted(METHODS)) if args.methods == "all" else tuple(args.methods.split(","))
    for name, v in (("--state-dim", args.state_dim), ("--action-dim", args.action_dim)):
        if v < 1:
            raise TdflowError(f"{name} must be >= 1, got {v}")
    if args.quick and args.scaling:
        kw.update(scaling_dims=(2, 4), scaling_widths=(16, 32), scaling_batches=(16,), scaling_gammas=(0.9, 0.99))
    settings = parse_set(args.settings)
    for reserved in ("amp", "compile"):
        if reserved in settings:
            raise TdflowError(f"--set {reserved}=...: use --precisions instead")
    presets = tuple(args.presets.split(","))
    for preset in presets if settings else ():  # as tdflow.train checks them, before any work
        for method in methods:
            check_settings(preset, method, settings)
    kw["settings"] = tuple(settings.items())
    return SpeedConfig(device=args.device, presets=presets, methods=methods,
                       precisions=tuple(args.precisions.split(",")), state_dim=args.state_dim,
                       action_dim=args.action_dim, reference=not args.no_reference, scaling=args.scaling,
                       scaling_preset=args.scaling_preset, **kw)


def run(args: argparse.Namespace) -> int:
    if args.threads is not None:
        if args.threads < 1:
            raise TdflowError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    result = run_speed(config_from_args(args))
    print(format_tables(result))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return 0
