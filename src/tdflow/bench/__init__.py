"""``tdflow bench <name>``: each benchmark is a module here with ``add_arguments(parser)`` and
``run(args)``; this file only dispatches, so benchmarks are added without touching each other."""

from __future__ import annotations

import argparse
import importlib

from tdflow.errors import TdflowError

BENCHES: dict[str, tuple[str, str]] = {
    "exact": ("tdflow.bench.exact", "all methods on worlds with exact successor measures: KL/dim, EMD, ratios"),
    "sampler": ("tdflow.bench.sampler", "the diffusion samplers with the exact noise predictor: variance kept or lost"),
    "speed": ("tdflow.bench.speed", "matmul rate, train-step throughput and FLOP utilisation, sampling/NLL"),
    "horizon": ("tdflow.bench.horizon", "time and error of V at horizon 100: GHM (10 ODE steps) vs one-step rollouts"),
    "gradvar": ("tdflow.bench.gradvar", "per-step gradient variance of the TD losses against gamma"),
    "plan-latency": ("tdflow.bench.plan_latency", "one GHM-GPI / FB-GPI planning step at a planner preset, no simulator"),
    "accuracy": ("tdflow.bench.accuracy", "a GHM's EMD, MSE(V) and effective discount against training CPU-seconds"),
    "quality": ("tdflow.bench.quality", "maze loop, gamma 0.99, all 7 methods: EMD, NLL, MSE(V) with CIs and ratios"),
    "ogbench": ("tdflow.bench.ogbench", "OGBench pointmaze-medium or -large (--maze): data, oracle success, TD²-CFM vs TD-CFM"),
}


# Help for flags a benchmark declares without one, by (bench, flag): used only while the flag has none.
FALLBACK_HELP: dict[tuple[str, str], str] = {
    ("accuracy", "--task"): "the task (default maze-loop)",
    ("accuracy", "--method"): "the GHM training method (default td2-cfm)",
    ("accuracy", "--starts"): "start states of the validation ground truth (default 32)",
    ("accuracy", "--samples"): "ground-truth and model samples per start (default 1024)",
    ("accuracy", "--cache"): "cache folder of the data, policy and ground truth (default runs/cache)",
    ("accuracy", "--threads"): "torch CPU threads (default 1)",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # `tdflow bench --help` lists every benchmark with its line below
    sub = parser.add_subparsers(dest="bench", metavar="BENCH", required=True,
                                help="the benchmark (`tdflow bench BENCH --help` for its flags):")
    for name, (module, help_) in BENCHES.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_bench_module=module)
        try:
            importlib.import_module(module).add_arguments(p)
        except ModuleNotFoundError as e:
            if e.name != module:
                raise
            p.set_defaults(_bench_missing=True)
        for action in p._actions:
            if action.help is None and action.option_strings:
                action.help = FALLBACK_HELP.get((name, action.option_strings[-1]))


def run(args: argparse.Namespace) -> int:
    if getattr(args, "_bench_missing", False):
        raise TdflowError(f"benchmark {args.bench!r} is not implemented in this version")
    return int(importlib.import_module(args._bench_module).run(args) or 0)
