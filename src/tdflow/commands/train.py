"""``tdflow train --data PATH --policy SPEC --out DIR``: a GHM of your policy's successor measure from your data.

Writes into ``DIR``:

* ``model.safetensors``: the GHM (``tdflow.load("DIR/model.safetensors")``; ``tdflow eval --model DIR``); a folder
  an older tdflow trained holds ``model.pt`` instead, which ``tdflow eval`` and ``--resume`` still read,
* ``model.json``: what it was trained on and how (data, policy and its id, method, gamma, preset, overrides,
  seed, steps, times, versions), read back by ``tdflow eval``,
* ``curves.csv``: the training curves (one row every ``log_every`` steps: losses, steps/s), and ``logs/`` with
  the same curves for TensorBoard,
* ``report.md``: a short report of the above.

While it trains, ``DIR/checkpoint.ckpt`` holds the last checkpoint: ``--resume`` continues a stopped run from
it (the run's data, policy and settings must be the same ones; ``--force-resume`` overrides that).
"""

from __future__ import annotations

import argparse
import csv
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy
import torch

import tdflow
from tdflow import envs
from tdflow.cliargs import discount, nonneg_int, out_dir, parse_set, positive_int
from tdflow.commands.common import (
    CHECKPOINT,
    CURVES,
    FORMAT,
    LEGACY_MODEL_FILE,
    MODEL_FILE,
    REPORT,
    SIDECAR,
    VERSION,
    trained_model,
    write_json,
    write_text,
)
from tdflow.config import PRESETS
from tdflow.data import envs_adapter as ea
from tdflow.data.formats import FORMATS, detect_format, read_data
from tdflow.errors import TdflowError
from tdflow.methods import METHODS
from tdflow.policies.spec import resolve_policy
from tdflow.training.settings import check_settings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, metavar="PATH",
                        help="the transitions: a folder of ExORL or URLB episodes, a Minari dataset folder, or a "
                             ".npz / .parquet file of obs, action, next_obs arrays (docs/data.md)")
    parser.add_argument("--format", choices=("auto", *FORMATS), default="auto",
                        help="the data format (default auto: from the path)")
    parser.add_argument("--policy", required=True, metavar="SPEC",
                        help="the evaluated policy: module:function, file.py:function, a TorchScript .pt file, a "
                             "tdflow TD3 .safetensors file, zero or const:a1,a2,... (docs/cli.md)")
    parser.add_argument("--method", choices=tuple(METHODS), default="td2-cfm",
                        help="the GHM training method (default td2-cfm)")
    parser.add_argument("--gamma", type=discount, default=0.99, help="discount in (0, 1) (default 0.99)")
    parser.add_argument("--preset", choices=tuple(PRESETS), default="cpu",
                        help="training settings: cpu (default, minutes on a CPU), paper (Table 5, for a GPU), "
                             "paper-multi, tiny (tests)")
    parser.add_argument("--steps", type=positive_int, default=None, help="gradient steps (default: the preset's)")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="seed of the initialisation and every draw (default 0)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                        help="override one training, network or method setting, e.g. --set lr=1e-4 or "
                             "--set widths=[256,256] (repeatable; values are JSON where they parse)")
    parser.add_argument("--task", default=None,
                        help="the tdflow task the data and policy belong to (e.g. maze-loop): its dims are checked "
                             "now and `tdflow eval` uses it by default")
    parser.add_argument("--out", type=out_dir, required=True, metavar="DIR", help="output folder (created if missing)")
    parser.add_argument("--device", default="auto", help="cpu, cuda or auto (default: cuda when available)")
    parser.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--resume", action="store_true",
                        help=f"continue a stopped run from DIR/{CHECKPOINT}")
    parser.add_argument("--force-resume", action="store_true",
                        help="with --resume: resume even if the checkpoint's data, policy, seed or settings differ "
                             "(the checkpoint's provenance is kept next to this run's in the model's meta)")
    parser.add_argument("--overwrite", action="store_true", help=f"replace a model already in DIR/{MODEL_FILE}")


def _policy_obs_dim(loaded: Any) -> int:
    """The observation size the policy takes: a domain's observation for ExORL / URLB data (the quadruped's GHM
    state is longer), else the data's state size."""
    if loaded.domain is not None:
        return ea.domain_dims(loaded.domain)[0]
    return int(loaded.transitions.state_dim)


def _check_task(task: str, loaded: Any) -> None:
    spec = envs.task_spec(task)
    t = loaded.transitions
    if (t.state_dim, t.action_dim) != (spec.state_dim, spec.action_dim):
        raise TdflowError(f"--task {task}: its states have {spec.state_dim} dims and its actions {spec.action_dim}, "
                          f"the data's {t.state_dim} and {t.action_dim}")
    if loaded.domain is not None and loaded.domain != spec.domain:
        raise TdflowError(f"--task {task}: the data is of domain {loaded.domain!r}, the task of {spec.domain!r}")


def _versions() -> dict[str, str]:
    return {"tdflow": tdflow.__version__, "torch": torch.__version__, "numpy": numpy.__version__,
            "python": sys.version.split()[0]}


def _curve_summary(path: Path) -> list[tuple[str, str, str]]:
    """``(column, first, last)`` of every logged column of the curves CSV."""
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return []
    return [(k, rows[0][k], rows[-1][k]) for k in rows[0] if k != "step"]


def _report(info: dict[str, Any], curves: list[tuple[str, str, str]], out: Path) -> str:
    d, p = info["data"], info["policy"]
    over = ", ".join(f"{k}={v}" for k, v in info["overrides"].items()) or "none"
    lines = [
        f"# tdflow train: {info['method']} GHM, gamma = {info['gamma']}", "",
        "| | |", "|---|---|",
        f"| data | `{d['path']}` ({d['format']}{', domain ' + d['domain'] if d['domain'] else ''}): "
        f"{d['num_transitions']} transitions, state dim {d['state_dim']}, action dim {d['action_dim']}, "
        f"{d['terminal']} marked terminal |",
        f"| policy | `{p['spec']}` ({p['kind']}; id `{p['id']}`) |",
        f"| task | {info['task'] or 'none given'} |",
        f"| training | preset {info['preset']}, overrides: {over}; {info['steps']} steps, seed {info['seed']}, "
        f"device {info['device']} |",
        f"| time | {info['train_s']:.1f} s ({info['steps_done'] / max(info['train_s'], 1e-9):.1f} steps/s) |",
        f"| model | `{MODEL_FILE}` |", "",
    ]
    if curves:
        lines += [f"Training curves: `{CURVES}` (and `logs/` for TensorBoard); first and last logged values:", "",
                  "| column | first | last |", "|---|---|---|"]
        lines += [f"| {k} | {a} | {b} |" for k, a, b in curves]
        lines.append("")
    lines += ["Score it against Monte-Carlo ground truth in a tdflow world:", "",
              f"    tdflow eval --model {out} --task {info['task'] or 'TASK'}", ""]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if args.force_resume and not args.resume:
        raise TdflowError("--force-resume needs --resume")
    if out.exists() and not out.is_dir():
        raise TdflowError(f"--out {out}: is a file, expected a folder")
    if (done := trained_model(out)) is not None and not args.overwrite:
        if not args.resume:
            raise TdflowError(f"--out {out}: already holds a trained {done.name}; pass --overwrite to replace it, "
                              f"or another --out")
        if not (out / CHECKPOINT).exists():
            # --resume would otherwise train from scratch and replace the finished model
            raise TdflowError(f"--out {out}: nothing to resume, its run finished ({done.name} is there and no "
                              f"{CHECKPOINT}); pass --overwrite to retrain it, or another --out")
    overrides = parse_set(args.overrides)
    for reserved in ("steps", "seed", "gamma", "method", "preset"):
        if reserved in overrides:
            raise TdflowError(f"--set {reserved}=...: use --{reserved} instead")
    check_settings(args.preset, args.method, overrides)  # unknown fields and bad values: one line, before any work
    if args.threads is not None:
        if args.threads < 1:
            raise TdflowError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    if args.task is not None:
        envs.domain_of(args.task)  # an unknown task is one line, before the data is read
    # an ExORL / URLB folder is checked against the task's domain (and its rewards relabelled for it)
    loaded = read_data(args.data, format=args.format, progress=sys.stderr.isatty(),
                       task=args.task if _is_episode_folder(args.data, args.format) else None)
    if args.task is not None:
        _check_task(args.task, loaded)
    obs_dim = _policy_obs_dim(loaded)
    resolved = resolve_policy(args.policy, obs_dim, loaded.transitions.action_dim)
    # start-up cost: experiments.runner loads POT (about 1.5 s), only for a policy of observations
    from tdflow.experiments.runner import ObsPolicy

    policy = resolved.policy if obs_dim == loaded.transitions.state_dim else ObsPolicy(resolved.policy, obs_dim)
    print(f"data: {loaded.summary()}", flush=True)
    print(f"policy: {resolved.spec} ({resolved.kind}, id {resolved.policy_id})", flush=True)
    n_terminal = int(loaded.terminal.sum()) if loaded.terminal is not None else 0
    if n_terminal:
        print(f"tdflow: note: {n_terminal} transitions are marked terminal; a GHM bootstraps through every "
              f"transition (terminal ones are not treated as absorbing)", file=sys.stderr, flush=True)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / CHECKPOINT
    t0 = time.perf_counter()
    ghm = tdflow.train(loaded.transitions, policy, method=args.method, gamma=args.gamma, steps=args.steps,
                       seed=args.seed, device=args.device, preset=args.preset, log_dir=out / "logs",
                       checkpoint=ckpt, resume=args.resume, force_resume=args.force_resume,
                       progress=sys.stderr.isatty(), **overrides)
    train_s = time.perf_counter() - t0
    ghm.save(out / MODEL_FILE)
    (out / LEGACY_MODEL_FILE).unlink(missing_ok=True)  # an older tdflow's model this run replaced (--overwrite)
    if (out / "logs" / "metrics.csv").is_file():
        shutil.copyfile(out / "logs" / "metrics.csv", out / CURVES)
    data_path = Path(args.data).expanduser().resolve()
    info = {
        "format": FORMAT, "version": VERSION, "model": MODEL_FILE,
        "data": {"path": str(data_path), "format": loaded.format, "domain": loaded.domain,
                 "num_transitions": len(loaded), "state_dim": loaded.transitions.state_dim,
                 "action_dim": loaded.transitions.action_dim, "terminal": n_terminal},
        "policy": {"spec": resolved.portable_spec, "id": resolved.policy_id, "kind": resolved.kind,
                   "sha256": resolved.file_sha256, "obs_dim": obs_dim},
        "task": args.task, "method": args.method, "gamma": ghm.gamma, "preset": args.preset,
        "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()},
        "seed": args.seed, "steps": int(ghm.meta["train_config"]["steps"]), "steps_done": int(ghm.meta["step"]),
        "train_s": train_s, "device": str(ghm.device), "amp": ghm.meta.get("amp_resolved"),
        "versions": _versions(), "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    write_json(out / SIDECAR, info)
    write_text(out / REPORT, _report(info, _curve_summary(out / CURVES), out))
    ckpt.unlink(missing_ok=True)  # the saved model replaces it
    print(f"trained {args.method} for {info['steps_done']} steps in {train_s:.1f} s")
    print(f"wrote {out / MODEL_FILE}, {out / SIDECAR}, {out / CURVES}, {out / REPORT}")
    if args.task:
        print(f"next: tdflow eval --model {out} --task {args.task}")
    return 0


def _is_episode_folder(path: str, fmt: str) -> bool:
    if fmt in ("exorl", "urlb"):
        return True
    if fmt != "auto":
        return False

    return detect_format(path) in ("exorl", "urlb")
