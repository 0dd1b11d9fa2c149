"""``tdflow run EXPERIMENT --preset SCALE ...``: run the rows of one experiment (restartable)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import torch

from tdflow.cliargs import nonneg_int, out_dir, parse_set, positive_int, seed_list
from tdflow.errors import TdflowError
from tdflow.experiments.presets import EXPERIMENTS, PRESETS, ExperimentPreset, get_preset
from tdflow.experiments.runner import default_jobs, plan_rows, run_experiment, with_settings
from tdflow.runs.cache import default_cache
from tdflow.runs.executors import DEFAULT_RETRIES, EXECUTORS, make_executor

# default_cache: its old import path (bench and scripts import it from here)
__all__ = ["add_arguments", "add_executor_arguments", "add_reuse_argument", "add_set_argument", "default_cache",
           "executor_from", "parse_data", "run", "settings_from"]


def _csv(s: str | None) -> list[str] | None:
    return None if s is None else [x.strip() for x in s.split(",") if x.strip()]


# One line per experiment for `tdflow run --help` (an experiment missing here is still listed, with its scales).
DESCRIPTIONS: dict[str, str] = {
    "table1": "Tables 1 and 11: every method on the single-policy tasks, gamma 0.99",
    "horizon": "Fig. 2: maze loop over gamma (effective horizons 5 to 100)",
    "ode-steps": "Table 10: TD²-CFM with k midpoint ODE steps in training and evaluation",
    "curved": "Tables 2, 12, 13: straight against curved (cosine) probability paths",
    "quality": "the quality bench's rows: maze loop, gamma 0.99, every method",
    "precision": "fp32 against bf16 autocast, TD²-CFM on maze loop",
    "demo": "what `tdflow demo` runs: maze loop, TD²-CFM and TD-CFM",
    "ogbench": "OGBench pointmaze-medium (the ogbench extra): TD²-CFM and TD-CFM, the distilled waypoint oracle",
    "ogbench-large": "OGBench pointmaze-large (the ogbench extra): TD²-CFM and TD-CFM, the distilled waypoint oracle",
}


def experiment_list() -> str:
    """Every experiment with its scales, for ``tdflow run --help``."""
    width = max(map(len, EXPERIMENTS))
    lines = []
    for e in EXPERIMENTS:
        scales = ", ".join(s for x, s in PRESETS if x == e)
        lines.append(f"  {e:<{width}}  {DESCRIPTIONS.get(e, '')} [--preset {scales}]".replace("  [", " ["))
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = f"experiments:\n{experiment_list()}"
    scales = sorted({s for _, s in PRESETS})
    parser.add_argument("experiment", choices=EXPERIMENTS, help="which table/figure to reproduce")
    parser.add_argument("--preset", default="cpu", help=f"scale: {', '.join(scales)} (default cpu)")
    parser.add_argument("--domains", default=None, help="comma list, e.g. maze,walker (default: the preset's)")
    parser.add_argument("--tasks", default=None, help="comma list of tasks (default: the preset's)")
    parser.add_argument("--methods", default="all", help="comma list of methods, or 'all' (the preset's)")
    parser.add_argument("--seeds", type=seed_list, default=None, metavar="N|a,b|a-b",
                        help="N: seeds 0..N-1; or the seeds themselves, e.g. 3,4 or 0-2 or 0-2,7 "
                             "(default: the preset's count)")
    parser.add_argument("--out", type=out_dir, default=None, help="run folder (default runs/<experiment>-<preset>)")
    parser.add_argument("--cache", type=out_dir, default=None,
                        help="data/policy/ground-truth cache (default $TDFLOW_CACHE or runs/cache)")
    parser.add_argument("--data", action="append", default=[], metavar="DOMAIN=DIR",
                        help="use an existing dataset for a domain (e.g. ExORL's), repeatable")
    parser.add_argument("--jobs", type=positive_int, default=None, help="parallel rows (default: available cores)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads per job (default 1)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (rows spread over the GPUs)")
    parser.add_argument("--episodes", type=positive_int, default=10,
                        help="episodes for the evaluation policy's return (TD3) or success rate (OGBench)")
    parser.add_argument("--list", action="store_true", help="print the planned rows and exit")
    add_set_argument(parser)
    add_executor_arguments(parser)
    add_reuse_argument(parser)


SET_HELP = ("override one GHM training, network or method setting of the preset, e.g. --set lr=1e-4 or --set "
            "widths=[256,256] (repeatable; values are JSON where they parse; checked as tdflow.train checks them)")


def add_set_argument(parser: argparse.ArgumentParser, help_text: str = SET_HELP) -> None:
    """``--set FIELD=VALUE`` (repeatable) into ``args.settings``; ``help_text``: a command's own wording of where the
    overrides go."""
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="FIELD=VALUE", help=help_text)


def settings_from(args: argparse.Namespace, preset: ExperimentPreset) -> ExperimentPreset:
    """``preset`` with the command's ``--set`` overrides (``runner.with_settings``: one line for a bad one)."""
    return with_settings(preset, parse_set(getattr(args, "settings", []) or []))


def add_executor_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--executor", default="local", choices=EXECUTORS,
                        help="where rows run: local (processes on this machine, --jobs of them) or ray (a Ray task "
                             "per row; pip install 'tdflow[ray]')")
    parser.add_argument("--address", default=None,
                        help="with --executor ray: the cluster, 'auto' (started here with `ray start`) or HOST:PORT "
                             "(default: start a local Ray instance)")
    parser.add_argument("--cpus-per-row", type=_positive_float, default=1.0,
                        help="with --executor ray: CPUs each row's task asks for (default 1)")
    parser.add_argument("--gpus-per-row", type=_nonneg_float, default=0.0,
                        help="with --executor ray: GPUs each row's task asks for, fractions allowed (e.g. 0.5: two "
                             "rows share a GPU); needed for --device cuda (default 0)")
    parser.add_argument("--retries", type=nonneg_int, default=DEFAULT_RETRIES,
                        help=f"times a row whose worker died is run again, from its checkpoint (default "
                             f"{DEFAULT_RETRIES})")


def _positive_float(text: str) -> float:
    return _float(text, lambda v: v > 0, "> 0")


def _nonneg_float(text: str) -> float:
    return _float(text, lambda v: v >= 0, ">= 0")


def _float(text: str, ok: Any, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number {what}, got {text!r}") from None
    if not (v == v and abs(v) != float("inf")) or not ok(v):
        raise argparse.ArgumentTypeError(f"must be a number {what}, got {text!r}")
    return v


def executor_from(args: argparse.Namespace, jobs: int | None) -> Any:
    """The executor of ``--executor`` and its flags (``None``: the runner's default local pool)."""
    name = getattr(args, "executor", "local")
    device = getattr(args, "device", "cpu")  # a command without --device (gpi-study, bench exact) has none to check
    if name == "ray" and device in ("cuda", "auto") and not args.gpus_per_row:
        raise TdflowError(f"--device {device} with --executor ray needs --gpus-per-row > 0 (Ray hides the GPUs "
                          "from a task that asks for none)")
    address, gpus = getattr(args, "address", None), getattr(args, "gpus_per_row", 0.0)
    retries = getattr(args, "retries", DEFAULT_RETRIES)
    if name == "local" and address is None and not gpus and retries == DEFAULT_RETRIES:
        return None
    return make_executor(name, jobs or default_jobs(), address, getattr(args, "cpus_per_row", 1.0), gpus, retries)


def add_reuse_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--reuse-models", action="append", default=[], metavar="RUN_DIR",
                        help="another run folder: rows trained there exactly as here (same training fingerprint) "
                             "copy its model instead of training; repeatable")


def parse_data(items: list[str]) -> dict[str, Path]:
    out = {}
    for it in items:
        if "=" not in it:
            raise TdflowError(f"--data expects DOMAIN=DIR, got {it!r}")
        dom, d = it.split("=", 1)
        if not Path(d).is_dir():
            raise TdflowError(f"--data {it}: folder {d} does not exist")
        out[dom] = Path(d)
    return out


def run(args: argparse.Namespace) -> int:
    # The prepare stage (data collection, TD3, ground truth) runs in this process: without this it would use
    # every core's OpenMP threads, which on a shared or busy machine slows small-network updates ~40x.
    torch.set_num_threads(max(1, args.threads))
    preset = settings_from(args, get_preset(args.experiment, args.preset))
    if args.jobs is not None and args.jobs < 1:
        raise TdflowError(f"--jobs must be >= 1, got {args.jobs}")
    tasks, methods, domains = _csv(args.tasks), _csv(args.methods), _csv(args.domains)
    if args.list:
        for key, v in plan_rows(preset, tasks, methods, args.seeds, domains):
            print(f"{key.row_id}  gamma={v.gamma} {dict(v.overrides)}")
        return 0
    out = Path(args.out) if args.out else Path("runs") / f"{args.experiment}-{args.preset}"
    cache = Path(args.cache) if args.cache else default_cache()
    summary = run_experiment(preset, out, cache, args.jobs, tasks, methods, args.seeds, domains, args.device,
                             parse_data(args.data), args.episodes, args.threads, args.reuse_models,
                             executor=executor_from(args, args.jobs))
    print(f"[run] {len(summary['done'])} rows computed, {summary['skipped']} skipped (already done); "
          f"`tdflow report {out}` writes the tables")
    return 0
