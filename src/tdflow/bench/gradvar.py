"""``tdflow bench gradvar``: measured per-sample gradient variance of TD-CFM, TD-CFM(C) and TD²-CFM
against gamma on an exact world (paper Theorems 2, 3).

One TD²-CFM GHM is trained on the world's off-policy data; its networks are then *fixed* and every
method's loss is evaluated on them at each gamma, so the only thing that changes between columns is
the loss (and between rows the discount in that loss). ``--target ema`` (default) uses the run's EMA
target network as the target, as in training; ``--target online`` uses the online network for both.
See ``docs/gradient_variance.md`` for what is measured.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

import tdflow
from tdflow.cliargs import parse_set
from tdflow.envs.toy import make_world
from tdflow.errors import TdflowError, check_gamma
from tdflow.eval.gradvar import BatchSource, compare_methods, mean_gradient_difference, path_curvature
from tdflow.models.vector_field import NetConfig
from tdflow.training.checkpoint import load_checkpoint
from tdflow.training.settings import check_settings
from tdflow.training.trainer import DeviceData

WORLD_NAMES = {"linear": "linear-gaussian", "ring": "ring"}
METHODS = ("td-cfm", "td-cfm-c", "td2-cfm")
LABELS = {"td-cfm": "TD-CFM", "td-cfm-c": "TD-CFM(C)", "td2-cfm": "TD²-CFM", "td-dd": "TD-DD",
          "td2-dd": "TD²-DD"}


@dataclass(frozen=True)
class Setup:
    """Fixed networks and a batch source on an exact world (states normalised as the GHM saw them)."""

    nets: nn.ModuleDict
    target: nn.ModuleDict
    batch_source: BatchSource
    meta: dict[str, Any]


def trained_setup(world: str = "linear", steps: int = 1000, train_gamma: float = 0.9, seed: int = 0,
                  target: str = "ema", dataset_size: int = 20_000, net: NetConfig | None = None,
                  method: str = "td2-cfm", progress: bool = False, **overrides: Any) -> Setup:
    """Train a GHM (TD²-CFM by default, ``preset="tiny"``) on ``world`` and return its fixed networks.

    Args:
        world: ``"linear"`` (LinearGaussianWorld) or ``"ring"``.
        steps: training steps. train_gamma: the discount it is trained with.
        target: ``"ema"`` (the run's EMA target network) or ``"online"`` (online net as target too).
        net: network sizes (default: the tiny preset's).
    """
    _check_world(world)
    if target not in ("ema", "online"):
        raise TdflowError(f"target must be 'ema' or 'online', got {target!r}")
    w = make_world(WORLD_NAMES[world])
    data = w.dataset(dataset_size, seed=seed)
    if net is not None:
        overrides.update(widths=net.widths, cond_widths=net.cond_widths, time_freq_dim=net.time_freq_dim,
                         time_widths=net.time_widths)
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "gradvar.pt"
        ghm = tdflow.train(data, w.policy, method=method, gamma=check_gamma(train_gamma), steps=steps,
                           seed=seed, device="cpu", preset="tiny", checkpoint=ckpt, progress=progress,
                           **overrides)
        payload = load_checkpoint(ckpt)
    nets = ghm.nets.train()
    tgt = nets
    if target == "ema":
        tgt = copy.deepcopy(nets)
        tgt.load_state_dict(payload["target"])
    tgt.requires_grad_(target == "online")  # the online net must keep requires_grad when it is the target
    next_action = torch.as_tensor(w.policy(data.next_obs.numpy()), dtype=torch.float32)
    def norm(s: torch.Tensor) -> torch.Tensor:  # the GHM works on standardised states
        return (s - ghm.mean) / ghm.std

    dd = DeviceData(norm(data.obs), data.action.float(), norm(data.next_obs), next_action)
    meta = {"world": WORLD_NAMES[world], "method": method, "steps": steps, "train_gamma": train_gamma,
            "seed": seed,
            "target": target, "num_params": sum(p.numel() for p in nets.parameters())}
    return Setup(nets, tgt, dd.sample, meta)


def _check_world(world: str) -> None:
    if world not in WORLD_NAMES:
        raise TdflowError(f"world must be one of {', '.join(WORLD_NAMES)}, got {world!r}")


def format_table(rows: list[dict[str, Any]], methods: tuple[str, ...], key: str = "sigma2",
                 ref: str = "td2-cfm") -> str:
    """The γ table: ``key`` ± s.e. per method, then for each other method its ratio to ``ref``, the
    paired gap ``key(m) - key(ref)`` ± s.e. and ``gap / gamma²`` (constant if the gap scales as γ²)."""
    lab = lambda m: LABELS.get(m, m)  # noqa: E731
    others = [m for m in methods if m != ref]
    head = ["gamma"] + [f"{key}({lab(m)})" for m in methods]
    for m in others:
        head += [f"{lab(m)}/{lab(ref)}", f"gap {lab(m)}-{lab(ref)}", "gap/gamma²"]
    lines = [" | ".join(head), " | ".join("---" for _ in head)]
    for row in rows:
        g = row["gamma"]
        cells = [f"{g:.2f}"] + [f"{row[m][key]:.4g} ± {row[m][key + '_se']:.2g}" for m in methods]
        for m in others:
            d, se = row["gap"][key][m]
            cells += [f"{row[m][key] / row[ref][key]:.3g}", f"{d:.4g} ± {se:.2g}", f"{d / g**2:.4g}"]
        lines.append(" | ".join(cells))
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], methods: tuple[str, ...], path: str) -> None:
    # start-up cost: matplotlib, only for the figure
    import matplotlib

    matplotlib.use("Agg")
    # start-up cost: matplotlib, only for the figure
    import matplotlib.pyplot as plt

    gammas = [r["gamma"] for r in rows]
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for m in methods:
        ax.errorbar(gammas, [r[m]["sigma2"] for r in rows], yerr=[2 * r[m]["sigma2_se"] for r in rows],
                    marker="o", capsize=3, label=LABELS.get(m, m))
    ax.set_xlabel("gamma")
    ax.set_ylabel("per-sample Tr Cov[grad] (σ²)")
    ax.set_yscale("log")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", default="linear", choices=sorted(WORLD_NAMES), help="exact world")
    parser.add_argument("--steps", type=int, default=1000, help="TD²-CFM training steps (tiny preset)")
    parser.add_argument("--train-gamma", type=float, default=0.9,
                        help="discount the checkpoint is trained with")
    parser.add_argument("--gammas", type=float, nargs="+", default=[0.5, 0.8, 0.9, 0.95, 0.99],
                        help="discounts the gradient variance is measured at (default 0.5 0.8 0.9 0.95 0.99)")
    parser.add_argument("--methods", nargs="+", default=list(METHODS), help="registry names (flow/diffusion)")
    parser.add_argument("--train-method", default="td2-cfm",
                        help="method that trains the fixed checkpoint (td2-dd for the diffusion losses)")
    parser.add_argument("--target", default="ema", choices=["ema", "online"], help="target network")
    parser.add_argument("--num-batches", type=int, default=8,
                        help="groups (standard errors from their spread)")
    parser.add_argument("--batch-size", type=int, default=256, help="transitions per group")
    parser.add_argument("--replicas", type=int, default=1,
                        help="noise draws per transition; > 1 also reports the algorithm-noise variance")
    parser.add_argument("--per-gamma", action="store_true",
                        help="train one checkpoint per gamma (at that gamma) instead of one at --train-gamma")
    parser.add_argument("--seed", type=int, default=0, help="seed of training and the batches (default 0)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--out", default=None, help="PNG figure of sigma² vs gamma")
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="FIELD=VALUE",
                        help="override one setting of the trained GHM (tiny preset), checked as tdflow.train "
                             "checks it, e.g. --set lr=1e-4 (repeatable; values are JSON where they parse)")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    _check_world(args.world)
    if args.steps < 1:
        raise TdflowError(f"--steps must be >= 1, got {args.steps}")
    gammas = [check_gamma(g) for g in args.gammas]
    settings = parse_set(args.settings)
    for reserved in ("steps", "seed", "gamma", "method", "preset"):
        if reserved in settings:
            raise TdflowError(f"--set {reserved}=...: not a setting of this bench's GHM (see --help)")
    check_settings("tiny", args.train_method, settings)  # as tdflow.train checks it, before any work
    methods = tuple(args.methods)
    ref = next((m for m in ("td2-cfm", "td2-dd") if m in methods), methods[0])
    kw = dict(reference=ref, num_batches=args.num_batches, batch_size=args.batch_size, replicas=args.replicas,
              seed=args.seed + 1, progress=True)
    # Default: one checkpoint, every gamma evaluated on the same fixed networks. --per-gamma: a checkpoint
    # trained at each gamma (the situation of a practitioner who trains at that horizon).
    train_gammas = gammas if args.per_gamma else [args.train_gamma]
    rows = []
    for tg in train_gammas:
        setup = trained_setup(args.world, args.steps, tg, args.seed, args.target, method=args.train_method,
                              progress=True, **settings)
        probe = setup.batch_source(4096, torch.Generator().manual_seed(args.seed))
        curv = (path_curvature(setup.target, probe, torch.Generator().manual_seed(args.seed + 1))
                if args.train_method.endswith("cfm") else float("nan"))
        print(f"# {setup.meta}; target path curvature {curv:.4f}")
        rows += compare_methods(methods, setup.nets, setup.target, setup.batch_source,
                                [tg] if args.per_gamma else gammas, **kw)
    keys = ["sigma2"] + (["sigma2_algo"] if args.replicas > 1 else [])
    for key in keys:
        print(f"\n## {key} (per-sample; ± = standard error over {args.num_batches} groups, gaps paired)")
        print(format_table(rows, methods, key, ref))
    print("\n## mean gradient ||E g||² and SNR = ||E g||² / sigma2")
    for row in rows:
        cells = [f"{LABELS.get(m, m)} {row[m]['mean_sq_norm']:.3g} (snr {row[m]['snr']:.3g})"
                 for m in methods]
        print(f"{row['gamma']:.2f}: " + "; ".join(cells))
    print(f"\n## ||mean g(method) - mean g({LABELS.get(ref, ref)})||² (noise-only bound in brackets)")
    for row in rows:
        cells = []
        for m in methods:
            if m != ref:
                d, floor = mean_gradient_difference(row[m], row[ref])
                cells.append(f"{LABELS.get(m, m)} {d:.3g} [<= {floor:.3g}]")
        print(f"{row['gamma']:.2f}: " + "; ".join(cells))
    if args.out:
        plot(rows, methods, args.out)
        print(f"# figure written to {args.out}")
    return 0
