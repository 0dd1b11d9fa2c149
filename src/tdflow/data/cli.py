"""``tdflow collect DOMAIN --algo rnd|random --steps N --out DIR [--seed S] [--preset cpu|urlb]``; for OGBench's
point mazes ``--algo oracle-noisy|explore`` (OGBench's data recipe, docs/ogbench.md)."""

from __future__ import annotations

import argparse
import json
from dataclasses import fields
from pathlib import Path
from typing import Any

import torch

from tdflow.cliargs import nonneg_int, out_dir, positive_int
from tdflow.data import envs_adapter as ea
from tdflow.data.collect import ALGOS, OGBENCH_ALGOS, CollectConfig, collect
from tdflow.data.coverage import dataset_coverage, format_fractions
from tdflow.data.rnd import PRESETS, RNDConfig
from tdflow.errors import TdflowError
from tdflow.training.logging import Logger, add_logging_arguments
from tdflow.training.precision import flush_denormals


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("domain", choices=ea.DOMAINS, help="environment domain")
    parser.add_argument("--algo", choices=ALGOS + OGBENCH_ALGOS, default=None,
                        help="explorer: rnd (default) or random; for the ogbench-* domains oracle-noisy (default, "
                             "OGBench's navigate data) or explore")
    parser.add_argument("--steps", type=positive_int, default=200_000, help="environment steps (default 200000)")
    parser.add_argument("--out", type=out_dir, default=None, help="output folder (default datasets/DOMAIN/ALGO)")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="seed of the env starts and the explorer (default 0)")
    parser.add_argument("--preset", choices=tuple(PRESETS), default="cpu",
                        help="rnd settings: cpu (scaled for 2 CPU cores) or urlb (URLB's, for a GPU)")
    parser.add_argument("--device", default="auto", help="torch device for rnd (default: cuda if available)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                        help="override one RNDConfig field of the preset, e.g. --set lr=3e-4 (repeatable)")
    parser.add_argument("--threads", type=positive_int, default=1,
                        help="torch CPU threads (default 1: the simulator runs in between, on the same core)")
    add_logging_arguments(parser, "OUT/logs")


@flush_denormals()  # denormals in tiny gradients can slow CPU matmuls many-fold
def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(max(1, args.threads))
    ogb = args.domain in ea.OGBENCH_DOMAINS
    if args.algo is None:
        args.algo = "oracle-noisy" if ogb else "rnd"
    if (args.algo in OGBENCH_ALGOS) != ogb:
        raise TdflowError(f"--algo {args.algo} is not for domain {args.domain}; choose from "
                          f"{', '.join(OGBENCH_ALGOS if ogb else ALGOS)}")
    out = Path(args.out) if args.out else Path("datasets") / args.domain / args.algo
    cfg = CollectConfig(args.domain, args.algo, args.steps, out, args.seed, args.preset, args.device,
                        overrides=parse_overrides(args.overrides))
    log_dir = Path(args.log_dir) if args.log_dir else out / "logs"
    logger = Logger(log_dir, wandb=args.wandb, name=f"collect-{args.domain}-{args.algo}-s{args.seed}",
                    config={**vars(cfg), "out": str(out)})
    result = collect(cfg, logger=logger)
    curves = log_dir / "metrics.csv"
    print(f"wrote {result.num_episodes} episodes ({result.steps} transitions) to {result.buffer}"
          + (f"; explorer curves in {curves}" if curves.is_file() else ""))
    print(f"collector throughput: {result.steps_per_s:.0f} env steps/s overall ({result.wall_s:.1f} s); "
          f"simulator only ({args.domain}): {result.sim_steps_per_s:.0f} steps/s")
    if args.domain == "maze":
        fractions, fig = dataset_coverage(out, out / "coverage.png")
        print(f"coverage (visited fraction of 0.02 m cells per room): {format_fractions(fractions)}")
        print(f"figure: {fig}")
        _add_coverage(out, fractions)
    return 0


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["lr=3e-4", "bf16=true"]`` -> ``{"lr": 0.0003, "bf16": True}``, typed like the RNDConfig field."""
    types = {f.name: f.type for f in fields(RNDConfig)}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in types:
            raise TdflowError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(types)}")
        t = types[key]
        kind = t if isinstance(t, str) else t.__name__
        try:
            if kind == "bool":
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                out[key] = value.lower() in ("true", "1")
            else:
                out[key] = int(value) if kind == "int" else float(value)
        except ValueError:
            raise TdflowError(f"--set {item!r}: {value!r} is not a valid {kind}") from None
    return out


def _add_coverage(out: Path, fractions: dict[str, float]) -> None:
    meta_path = out / "metadata.json"
    meta = json.loads(meta_path.read_text())
    meta["coverage"] = {"cell": 0.02, "rooms": fractions}
    meta_path.write_text(json.dumps(meta, indent=2))
