"""The ``tdflow`` console command.

Each subcommand lives next to the code it drives, in a module that defines
``add_arguments(parser)`` and ``run(args) -> int``. This file only holds the table below and the
error handling, so adding a command never touches another area's code, and ``tdflow --help`` stays
fast because modules are imported only when their command runs.

Bad input never ends in a traceback: a bad flag value (``tdflow.cliargs``: every numeric flag has a checked
type) is one usage line with exit status 2, a ``TdflowError`` is ``tdflow: error: <message>`` with status 2,
and an operating-system error (a file that cannot be read or written) is one line with status 1.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from tdflow import __version__
from tdflow.cliargs import OneLineParser, harden
from tdflow.errors import TdflowError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "tasks": ("tdflow.envs.cli", "list every task; --check compares batched rewards with the simulator"),
    "collect": ("tdflow.data.cli", "collect an ExORL-format offline dataset (rnd or random explorer)"),
    "coverage": ("tdflow.data.coverage", "plot and print the state coverage of a maze dataset"),
    "train-policy": ("tdflow.policies.cli", "train an offline TD3(+BC) evaluation policy for a task"),
    "train-fb": ("tdflow.fb.cli", "pre-train a Forward-Backward representation; zero-shot returns per task"),
    "ground-truth": ("tdflow.eval.cli", "compute and cache Monte-Carlo successor-measure ground truth"),
    "bench": ("tdflow.bench", "benchmarks: exact, speed, horizon, gradvar, plan-latency, accuracy, quality"),
    "demo": ("tdflow.demo", "the main job: data, TD3, TD²-CFM and TD-CFM on maze loop, report and figure"),
    "run": ("tdflow.experiments.cli", "run an experiment's rows (table1, horizon, ode-steps, curved) at a preset"),
    "gpi-study": ("tdflow.experiments.planning_study",
                  "the planning study (Table 15/17, Fig. 3): FB, FB-GPI, GHM-GPI, switching, MPPI"),
    "report": ("tdflow.experiments.report", "Markdown/CSV tables with bootstrap CIs next to the paper's numbers"),
    "train-ghm": ("tdflow.planning.train_ghm", "train a policy-conditioned GHM of an FB policy family (for GPI)"),
    "plan": ("tdflow.planning.cli", "GPI planning in the simulator (gpi, gpi-crn, fb, fb-gpi, switching); return and latency"),
    "train": ("tdflow.commands.train", "train a GHM of your policy from your data (any format); model, curves, report"),
    "eval": ("tdflow.commands.eval", "score a saved GHM against Monte-Carlo ground truth in a tdflow world"),
}


def _version() -> str:
    return f"tdflow {__version__}"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tdflow", description="Temporal Difference Flows.")
    parser.add_argument("-V", "--version", action="version", version=_version(), help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
        # Arguments are added lazily in main(), once we know which command runs.
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``tdflow ARGV``; returns the exit status. Output cut short by its reader (``tdflow run ... --list |
    head``) ends quietly with status 141, as a command killed by SIGPIPE would, instead of a traceback."""
    try:
        status = _main(argv)
        sys.stdout.flush()  # inside the try: a reader gone by now is the same quiet end
        return status
    except BrokenPipeError:
        _discard_stdout()
        return 141
    finally:
        # a Ray instance a command started stops with the command (not at interpreter exit, so that a caller
        # running several commands in one process, or its own ray.init after one, finds Ray as it was)
        executors = sys.modules.get("tdflow.runs.executors")
        if executors is not None:
            executors.close_executors()


def _discard_stdout() -> None:
    """Point stdout at /dev/null, so that the interpreter's last flush of a closed pipe raises nothing."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # no real stdout (a test's capture): nothing will be flushed to a pipe
        pass


def _main(argv: list[str] | None) -> int:
    os.environ.setdefault("MUJOCO_GL", "disable")  # never open a window; rendering is not used
    argv = sys.argv[1:] if argv is None else argv

    top = build_parser()
    if argv and argv[0] in ("-V", "--version"):
        print(_version())
        return 0
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if argv and argv[0] not in ("-h", "--help"):
            top.print_usage(sys.stderr)
            print(f"tdflow: error: unknown command {argv[0]!r}; choose from {', '.join(COMMANDS)}",
                  file=sys.stderr)
            return 2
        top.print_help()
        return 0
    name = argv[0]
    module_name, help_ = COMMANDS[name]

    module = importlib.import_module(module_name)
    parser = OneLineParser(prog=f"tdflow {name}", description=help_)
    module.add_arguments(parser)
    try:
        args = harden(parser).parse_args(argv[1:])
    except SystemExit as e:  # --help, or a bad flag (one line already printed): the status, not an exit
        return e.code if isinstance(e.code, int) else 2
    try:
        return int(module.run(args) or 0)
    except TdflowError as e:
        print(f"tdflow: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        raise  # the reader of stdout went away: main() ends quietly
    except OSError as e:
        print(f"tdflow: error: {' '.join(str(e).split()) or type(e).__name__}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("tdflow: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
