"""``tdflow train-ghm DOMAIN --fb FB_FILE``: train a policy-conditioned GHM of an FB policy family (§5.2).

Example::

    tdflow train-ghm maze --fb policies/fb-maze_s0.safetensors --data datasets/maze/rnd --preset cpu \\
        --out models/ghm-maze_g0.99.safetensors
    tdflow train-ghm maze --fb policies/fb-maze_s0.safetensors --gamma 0.95 \\
        --out models/ghm-maze_g0.95.safetensors

The GHM models ``m^{π_z}(· | s, a)`` for every ``z`` of the FB actor ``π_z = fb.act(·, z)``: the network
is conditioned on ``(s, a, z)``, each batch draws its ``z`` from FB's training distribution
(``fb.sample_z`` with the dataset's states as the goal pool, spec §9 item 10) and bootstraps with
``A' = π_z(S')``. The file records the domain and a SHA-256 of the FB file, which ``tdflow plan`` checks.
A second GHM at a lower discount (``--gamma 0.95``) is what ``tdflow plan --planner switching`` needs.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path
from typing import Any

import torch

import tdflow
from tdflow.cliargs import discount, nonneg_int, out_file, parse_set, positive_int
from tdflow.config import get_preset
from tdflow.data import load
from tdflow.devices import resolve_device
from tdflow.envs import domains
from tdflow.errors import TdflowError, check_gamma
from tdflow.fb import load_fb
from tdflow.policies.cli import DATA_ENV_VAR, default_data_dir
from tdflow.runs.hashing import file_sha256
from tdflow.training.logging import WANDB_ENV_VAR, Logger, add_logging_arguments, log_dir_beside
from tdflow.training.settings import check_settings


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("domain", help="maze, walker or cheetah (the quadruped's GHM state is not its "
                        "observation)")
    parser.add_argument("--fb", required=True, help="FB model file (`tdflow train-fb`)")
    parser.add_argument("--data", default=None,
                        help=f"offline dataset folder (default: ${DATA_ENV_VAR}/<domain>/rnd if set, else "
                        "datasets/<domain>/rnd)")
    parser.add_argument("--method", default="td2-cfm", help="GHM method (default td2-cfm)")
    parser.add_argument("--gamma", type=discount, default=0.99, help="GHM discount (default 0.99)")
    parser.add_argument("--preset", default="cpu",
                        help="GHM training preset: cpu, tiny, paper or paper-multi (Table 5 multi-policy)")
    parser.add_argument("--steps", type=positive_int, default=None, help="gradient steps (overrides the preset)")
    parser.add_argument("--out", type=out_file, default=None,
                        help="GHM file (default: models/ghm-<domain>_<method>_g<gamma>_s<seed>.safetensors)")
    parser.add_argument("--checkpoint", type=out_file, default=None,
                        help="training checkpoint file (written every --checkpoint-every steps)")
    parser.add_argument("--checkpoint-every", type=positive_int, default=500, help="checkpoint cadence (default 500)")
    parser.add_argument("--resume", action="store_true", help="continue from --checkpoint if it exists")
    parser.add_argument("--force-resume", action="store_true",
                        help="with --resume: continue even if the checkpoint was trained on other data, FB model, "
                             "seed or settings (both provenances are recorded in the GHM file)")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="training seed (default 0)")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or auto (default cpu)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--set", dest="settings", action="append", default=[], metavar="FIELD=VALUE",
                        help="override one training, network or method setting of the GHM, checked as tdflow.train "
                             "checks it, e.g. --set lr=1e-4 (repeatable; values are JSON where they parse)")
    add_logging_arguments(parser, "logs/<model file name> beside the model file")


def load_fb_file(path: str | Path, domain: str, device: str = "cpu") -> Any:
    """``tdflow.fb.load_fb(path, domain)`` on ``device`` (a seam for tests)."""
    return load_fb(path, domain=domain, device=device)


def resolve_data_dir(data: str | None, domain: str) -> Path:
    """``--data`` or the default dataset folder of ``domain``; a missing folder is a one-line error."""
    d = Path(data) if data else default_data_dir(domain)
    if not d.exists():
        raise TdflowError(f"{d}: dataset not found; pass --data DIR or set ${DATA_ENV_VAR}")
    return d


def run(args: argparse.Namespace) -> int:
    if args.domain not in domains():
        raise TdflowError(f"unknown domain {args.domain!r}; choose from {', '.join(domains())}")
    if args.domain == "quadruped":
        raise TdflowError("quadruped: the GHM state adds physics (root height, quaternion) to the "
                          "observation, so FB's actor cannot act on GHM samples; not supported")
    gamma = check_gamma(args.gamma)
    if args.resume and not args.checkpoint:
        raise TdflowError("--resume needs --checkpoint FILE")
    if args.force_resume and not args.resume:
        raise TdflowError("--force-resume needs --resume")
    settings = parse_set(args.settings)
    for reserved in ("steps", "seed", "gamma", "method", "preset", "checkpoint_every"):
        if reserved in settings:
            raise TdflowError(f"--set {reserved}=...: use --{reserved.replace('_', '-')} instead")
    check_settings(args.preset, args.method, settings)  # unknown fields and bad values: one line, before any work
    ckpt: dict[str, Any] = {}
    if args.checkpoint:
        every = max(1, args.checkpoint_every)
        # the trainer checkpoints only on logging steps: log on a divisor of both cadences
        log_every = int(settings.pop("log_every", get_preset(args.preset).log_every))
        ckpt = dict(checkpoint=args.checkpoint, resume=args.resume, force_resume=args.force_resume,
                    checkpoint_every=every, log_every=math.gcd(log_every, every))
    torch.set_num_threads(max(1, args.threads))
    device = resolve_device(args.device, "--device")
    fb = load_fb_file(args.fb, args.domain, str(device))
    data_dir = resolve_data_dir(args.data, args.domain)
    data = load(data_dir, domain=args.domain, progress=not args.no_progress).transitions()
    if data.state_dim != fb.obs_dim or data.action_dim != fb.action_dim:
        raise TdflowError(f"{data_dir}: state/action dims ({data.state_dim}, {data.action_dim}) differ "
                          f"from the FB model's ({fb.obs_dim}, {fb.action_dim})")
    pool = data.next_obs.to(device)
    default = Path("models") / f"ghm-{args.domain}_{args.method}_g{gamma}_s{args.seed}.safetensors"
    out = Path(args.out) if args.out else default
    log_dir = Path(args.log_dir) if args.log_dir else log_dir_beside(out)
    if args.wandb:
        # The GHM trainer's logger reads the W&B project from the environment (tdflow.training.logging).
        os.environ[WANDB_ENV_VAR] = args.wandb
        Logger(None, wandb=args.wandb)  # wandb missing: the one-line error now, before any training
    print(f"{args.domain}: {data.obs.shape[0]} transitions from {data_dir}; FB z_dim {fb.z_dim}; "
          f"{args.method} at gamma {gamma}, preset {args.preset}")
    t0, c0 = time.perf_counter(), time.process_time()
    ghm = tdflow.train(data, fb.act, method=args.method, gamma=gamma, steps=args.steps, seed=args.seed,
                       device=device, preset=args.preset, progress=not args.no_progress, log_dir=log_dir,
                       z_sampler=lambda n, g: fb.sample_z(n, g, obs_pool=pool), **settings, **ckpt)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    ghm.meta.update(domain=args.domain, data=str(data_dir),
                    fb={"path": str(args.fb), "sha256": file_sha256(args.fb), "z_dim": int(fb.z_dim)},
                    train_seconds={"wall": wall, "cpu": cpu})
    ghm.save(out)
    print(f"saved {out}  ({ghm.meta['step']} steps, {wall:.0f} s wall, {cpu:.0f} s CPU); "
          f"curves in {log_dir / 'metrics.csv'}")
    return 0
